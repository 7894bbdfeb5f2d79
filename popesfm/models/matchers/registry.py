"""The matcher backends by name: :func:`build_matcher`, :func:`available_backends` and ``BACKENDS``."""

from __future__ import annotations

import dataclasses
from typing import Any

from ...config import ModelConfig
from ...device import get_device
from .. import weights as _weights
from .base import BackendInfo, BaseMatcher, Matcher, MatcherConfig
from .lightglue import AlikedLightGlue, DiskLightGlue
from .loftr import LoFTR, LoFTRIndoor
from .sift import SIFT
from .xfeat import XFeatLighterGlue, XFeatStar

_CLASSES: dict[str, type[BaseMatcher]] = {
    c.info.name: c for c in (DiskLightGlue, AlikedLightGlue, XFeatLighterGlue, XFeatStar, LoFTR, LoFTRIndoor, SIFT)
}
# Static description of each backend (its defaults), by name
BACKENDS: dict[str, BackendInfo] = {name: c.info for name, c in _CLASSES.items()}


def build_matcher(name: str | None = None, config: ModelConfig | None = None, **overrides: Any) -> Matcher:
    """Build the matcher ``name`` (default: ``config.matcher``) from a :class:`popesfm.config.ModelConfig`.

    ``overrides`` set :class:`MatcherConfig` fields (``max_size=640``, ``max_keypoints=1024``, ...);
    ``config.max_keypoints`` (``--set models.max_keypoints=N``) is the keypoint budget unless overridden.
    Weights are resolved immediately (a missing file raises
    :class:`~popesfm.models.weights.MissingWeightsError`); the networks load on the first ``match`` call and
    are cached per (backend, device, weight file).
    """
    config = config if config is not None else ModelConfig()
    name = name or config.matcher
    if name not in BACKENDS:
        raise ValueError(f"unknown matcher {name!r}; choose one of: {', '.join(BACKENDS)}")
    fields = {f.name for f in dataclasses.fields(MatcherConfig)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"unknown matcher option(s) {bad}; known: {', '.join(sorted(fields))}")
    budget = getattr(config, "max_keypoints", None)
    if budget is not None:
        overrides.setdefault("max_keypoints", int(budget))
    cfg = MatcherConfig(**overrides)
    if getattr(config, "weights", None):
        _weights.update_explicit(config.weights)
    device = get_device(config.device)
    return _CLASSES[name](cfg, device, config.half, config.allow_download)


def available_backends() -> list[dict[str, Any]]:
    """One row per matcher backend for ``popesfm models``.

    Keys: kind ("matcher"), name, default, weights (registry keys), available, source, description.
    """
    default = ModelConfig().matcher
    rows = []
    for info in BACKENDS.values():
        sources, ok = [], True
        for key in info.weights:
            hit = _weights.locate_quiet(key)
            if hit is None:
                ok = False
            else:
                sources.append(hit[0])
        if not info.weights:
            source = "built in (no weights)"
        elif ok:
            source = ", ".join(dict.fromkeys(sources))
        else:
            source = "weights missing: " + "; ".join(
                _weights.how_to_provide(k) for k in info.weights if _weights.locate_quiet(k) is None
            )
        rows.append(
            {
                "kind": "matcher",
                "name": info.name,
                "default": info.name == default,
                "weights": list(info.weights),
                "available": ok,
                "source": source,
                "description": info.description,
            }
        )
    return rows
