"""The state the stages of one reconstruction share (:class:`RunState`), the error a run raises, and the
pycolmap options and bundle adjustment every mapping stage uses.

A :class:`RunState` holds paths, the views, the report being written, the shared models (loaded on first
use) and the pycolmap objects of the mapping (model, incremental mapper, database and its correspondence
graph); no pixels (views load theirs lazily).  Each stage module (:mod:`popesfm.sfm.masks`,
:mod:`~popesfm.sfm.pairs`, :mod:`~popesfm.sfm.bootstrap`, :mod:`~popesfm.sfm.register`, ...) takes it and
updates it.

Poses in ``RunState.rec`` follow pycolmap: ``cam_from_world`` (OpenCV axes), the prompt camera at the identity.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from typing import Any

import numpy as np

from .config import ReconstructConfig
from .report import update_report
from .state import OutputLayout, atomic_write_json, write_model_atomic
from .views import View

log = logging.getLogger(__name__)


class ReconstructError(RuntimeError):
    """A reconstruction could not start or finish; the message is one line and says what to do.

    ``code`` is the CLI exit code: 2 for bad input (fix the arguments / files), 1 when the job ran and failed.
    """

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


class RunState:
    """State of one reconstruction run (kept small: paths, views, the report; pixels are loaded lazily)."""

    def __init__(self, layout: OutputLayout, config: ReconstructConfig, observer=None):
        self.layout = layout
        self.cfg = config
        self.obs = observer
        self.t0 = time.time()
        self.report: dict[str, Any] = {}
        self.prompt: View = None  # type: ignore[assignment]  # set from the inputs before any stage runs
        self.views: list[View] = []
        self.all: list[View] = []  # prompt first, then views (index = position in the database - 1)
        # the pycolmap objects of the mapping (None until the stage that makes them: bootstrap or resume for
        # the model and its mapper, verify_pairs for the database and its cache)
        self.rec: Any = None  # pycolmap.Reconstruction
        self.mapper: Any = None  # pycolmap.IncrementalMapper on rec and cache
        self.cache: Any = None  # pycolmap.DatabaseCache: the correspondence graph
        self.seconds: dict[str, float] = {}
        # the models loaded so far, by kind (see :meth:`model`); a caller may put its own here beforehand
        self.loaded: dict[str, Any] = {}
        self._logged_stage: tuple[str, str | None] | None = None
        self.descs: np.ndarray | None = None  # global descriptors, one row per entry of ``all`` (None: not computed)
        self.pair_stats: dict = {}  # (i, j) -> database.PairStats of the current correspondence graph
        self.db: Any = None  # pycolmap.Database of the correspondence graph (cache/database.db)

    # ---------------------------------------------------------------- helpers
    def stage(self, name: str, view: str | None = None, image=None, mask=None) -> None:
        self.report["stage"] = name
        if (name, view) != self._logged_stage:  # a stage reports its image, then its mask: one log line
            self._logged_stage = (name, view)
            log.info("%s%s", name, f" {view}" if view else "")
        if self.obs is not None:
            try:
                self.obs.on_stage(view or "", name, image=image, mask=mask)
            except Exception as exc:  # the viewer must never stop a run
                log.warning("viewer: %s", exc)

    def timed(self, key: str, t: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + (time.time() - t)

    def write_report(self, finished: bool = False) -> None:
        """Bring ``report`` up to date (:func:`popesfm.sfm.report.update_report`) and write report.json."""
        update_report(self.report, self.prompt, self.views, self.rec, self.t0, self.seconds, finished)
        atomic_write_json(self.layout.report, self.report)

    def checkpoint(self) -> None:
        if self.rec is not None and self.rec.num_reg_images() > 0:
            write_model_atomic(self.rec, self.layout.sparse)
        self.write_report()
        if self.obs is not None and self.rec is not None:
            try:
                self.obs.on_update(self.rec, self.report)
            except Exception as exc:
                log.warning("viewer: %s", exc)

    def model(self, kind: str):
        """The shared models (loaded lazily, once): ``"models"`` (segmenter, descriptor, matcher) or
        ``"detector"`` (POPE's detector over them)."""
        if kind not in self.loaded:
            if kind == "models":
                from ..models.loading import load_models

                # the segmenter is built only when the detector runs (not with --masks)
                m = load_models(self.cfg.models, eager=False)
                m.matcher, m.descriptor  # noqa: B018 - a missing weight fails here, before any work
                self.loaded[kind] = m
            elif kind == "detector":
                from ..detect import Detector

                self.loaded[kind] = Detector(self.model("models"), self.cfg.detect)
            else:
                raise KeyError(kind)
        return self.loaded[kind]

    @property
    def matcher(self):
        return self.model("models").matcher

    @property
    def descriptor(self):
        return self.model("models").descriptor


def renew_mapper(run: RunState) -> None:
    """A fresh pycolmap ``IncrementalMapper`` on ``run.rec`` and ``run.cache`` (its registration bookkeeping
    rebuilt from the model: after a resume, a new correspondence graph, or views taken out)."""
    import pycolmap

    run.mapper = pycolmap.IncrementalMapper(run.cache)
    run.mapper.begin_reconstruction(run.rec)


def mapper_options(run: RunState):
    """pycolmap ``IncrementalMapperOptions`` from ``mapper.*`` (intrinsics refined unless all were given)."""
    import pycolmap

    mc = run.cfg.mapper
    o = pycolmap.IncrementalMapperOptions()
    o.abs_pose_min_num_inliers = mc.abs_pose_min_inliers
    o.abs_pose_min_inlier_ratio = mc.abs_pose_min_inlier_ratio
    o.abs_pose_max_error = mc.abs_pose_max_error
    o.filter_max_reproj_error = mc.filter_max_reproj_error
    o.filter_min_tri_angle = mc.filter_min_tri_angle
    o.ba_local_num_images = mc.local_ba_images
    o.max_reg_trials = mc.max_reg_trials
    refine = any(v.intrinsics_source != "given" for v in run.views)
    o.abs_pose_refine_focal_length = refine
    o.abs_pose_refine_extra_params = refine
    o.random_seed = mc.seed
    o.num_threads = max(1, os.cpu_count() or 1)
    return o


def tri_options():
    """pycolmap's default ``IncrementalTriangulatorOptions``."""
    import pycolmap

    return pycolmap.IncrementalTriangulatorOptions()


def bundle(run: RunState, image_ids: list[int] | None, stage: str) -> None:
    """GTSAM bundle adjustment of ``image_ids`` (None: all) with the prompt camera fixed (the gauge);
    its numbers are appended to ``report["bundle"]``."""
    from ..geometry.bundle import bundle_adjust

    t = time.time()
    run.stage(stage)
    prompt_id = run.prompt.image_id
    cfg = dataclasses.replace(run.cfg.bundle)
    if any(v.intrinsics_source != "given" for v in run.views):  # a prior: refine it
        cfg.refine_focal_length = True
        cfg.refine_extra_params = True
    # Gauge: the prompt camera (identity pose) is held constant; it is never an optimised image, so its
    # own camera's intrinsics stay as given.
    fixed = [prompt_id] if run.rec.exists_image(prompt_id) and run.rec.image(prompt_id).has_pose else []
    if image_ids is not None:
        image_ids = [i for i in image_ids if i not in fixed]
    rep = bundle_adjust(run.rec, image_ids=image_ids, fixed_image_ids=fixed, config=cfg)
    run.report.setdefault("bundle", []).append(
        {
            "stage": stage,
            "images": None if image_ids is None else len(image_ids),
            "initial_rmse": round(float(rep.initial_rmse), 4),
            "final_rmse": round(float(rep.final_rmse), 4),
            "seconds": round(float(rep.seconds), 3),
        }
    )
    run.timed("bundle", t)
