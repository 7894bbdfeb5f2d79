"""The three networks a run shares (segmenter, descriptor, matcher), built lazily and once.

:class:`Models` builds each network on first use, so a run that never segments (a reconstruction with
``--masks``) never loads the segmenter; :func:`load_models` with ``eager=True`` builds all three at once (a
missing weight then fails before any work).  Nothing is loaded at import time.  The detector
(:class:`popesfm.detect.Detector`), the pose task (:func:`popesfm.pose.load_models`, with the pose task's
default backends) and the mapper take their models from here.
"""

from __future__ import annotations

from typing import Any

from ..config import ModelConfig

__all__ = ["Models", "load_models"]


class Models:
    """The segmenter, descriptor and matcher named in a :class:`~popesfm.config.ModelConfig`, each built on
    first use (``models.segmenter`` etc.) and then shared by every call.

    Objects given to the constructor are used as they are.  ``config`` defaults to ``ModelConfig()``.
    """

    def __init__(
        self, segmenter: Any = None, descriptor: Any = None, matcher: Any = None, config: ModelConfig | None = None
    ):
        self.config = config if config is not None else ModelConfig()
        self._segmenter, self._descriptor, self._matcher = segmenter, descriptor, matcher

    @property
    def segmenter(self) -> Any:
        if self._segmenter is None:
            from .segmenters import build_segmenter

            self._segmenter = build_segmenter(self.config.segmenter, self.config)
        return self._segmenter

    @property
    def descriptor(self) -> Any:
        if self._descriptor is None:
            from .describe import build_descriptor

            # only the SAM-pooling descriptor needs the segmenter (it shares its image embedding)
            seg = self.segmenter if "sam" in str(self.config.descriptor) else None
            self._descriptor = build_descriptor(self.config.descriptor, self.config, segmenter=seg)
        return self._descriptor

    @property
    def matcher(self) -> Any:
        if self._matcher is None:
            from .matchers import build_matcher

            self._matcher = build_matcher(self.config.matcher, self.config)
        return self._matcher

    def __repr__(self) -> str:
        c = self.config
        return f"Models(segmenter={c.segmenter!r}, descriptor={c.descriptor!r}, matcher={c.matcher!r})"


def load_models(config: ModelConfig | None = None, eager: bool = True) -> Models:
    """The segmenter, descriptor and matcher named in ``config`` (default ``ModelConfig()``).

    ``eager`` (default) builds all three now; ``eager=False`` builds each on first use.  Raises
    :class:`popesfm.models.weights.MissingWeightsError` (one-line message) when a weight is missing.
    """
    models = Models(config=config)
    if eager:
        models.segmenter, models.descriptor, models.matcher  # noqa: B018 - build them now
    return models
