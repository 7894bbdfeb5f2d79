"""Resuming an output folder: what its cache was made with (:func:`cache_settings`, ``cache/settings.json``),
why a ``--resume`` with other inputs or settings is refused (:func:`resume_refusal`), the no-op of a finished
folder (:func:`finished_result`) and the continuation from the checkpointed model (:func:`resume_model`).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from .config import ReconstructConfig, config_dict
from .pairs import sync_keypoints
from .report import ReconstructResult
from .run import ReconstructError, RunState, renew_mapper
from .state import OutputLayout, atomic_write_json, load_output, read_model, read_report

log = logging.getLogger(__name__)


# what the files of cache/ (detections, masks, descriptors, matches, the database's keypoint ids: they follow
# the pair list, so the pair selection too) and the checkpointed model's cameras were computed with: a resume
# with other values would mix the two
_CACHE_MAPPER_KEYS = (
    "num_neighbors",
    "sequential_neighbors",
    "crop_size",
    "crop_enlarge",
    "cell_size",
    "rotation_search",
    "rotation_gate_inliers",
    "rotation_gain_ratio",
    "rotation_gain_margin",
    "use_background",
    "blank_std",
    "camera_model",
)


_CACHE_MODEL_SKIP = ("device", "weights", "allow_download", "half")  # how a model runs, not what it computes


_DETECTOR_ONLY_MODEL_KEYS = ("segmenter", "encoder_canvas")


def input_differences(old, new) -> list[str]:
    """What changed between two :func:`input_digests` (names of changed, added and removed views)."""
    if not isinstance(old, dict) or not isinstance(new, dict):
        return []
    out = ["the prompt image changed"] if "prompt" in old and "prompt" in new and old["prompt"] != new["prompt"] else []
    a, b = old.get("views"), new.get("views")
    if isinstance(a, dict) and isinstance(b, dict):
        for label, names in (
            ("changed", [k for k in a if k in b and a[k] != b[k]]),
            ("new", [k for k in b if k not in a]),
            ("gone", [k for k in a if k not in b]),
        ):
            if names:
                names = sorted(names)
                out.append(f"{len(names)} image(s) {label}: {', '.join(names[:3])}{', ...' if len(names) > 3 else ''}")
    return out


def cache_settings(
    cfg: ReconstructConfig, masks, intrinsics: str | None, prompt_intrinsics: str | None, inputs: dict | None = None
) -> dict:
    """The settings the cached results of an output folder depend on (``cache/settings.json``), as JSON reads
    them back; ``inputs`` (:func:`input_digests`): the input files themselves."""
    c = config_dict(cfg)
    skip = _CACHE_MODEL_SKIP + (_DETECTOR_ONLY_MODEL_KEYS if masks is not None else ())
    mapper = {k: c["mapper"][k] for k in _CACHE_MAPPER_KEYS}
    if masks is None:
        mapper["max_image_side"] = c["mapper"]["max_image_side"]  # the detector's input size

    def numbers(text: str | None):
        return None if text is None else [round(float(x), 6) for x in str(text).split(",")]

    out = {
        "models": {k: v for k, v in c["models"].items() if k not in skip},
        "detect": c["detect"] if masks is None else "(--masks given)",
        "mapper": mapper,
        "masks": str(Path(masks).resolve()) if masks is not None else None,
        "intrinsics": numbers(intrinsics),
        "prompt_intrinsics": numbers(prompt_intrinsics),
    }
    if inputs is not None:
        out["inputs"] = inputs
    return json.loads(json.dumps(out, default=str))  # tuples as lists, as they read back


def settings_differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """``"key old -> new"`` for each setting recorded on both sides that differs (a key only one side has,
    e.g. one a later version added, is not compared)."""
    out = []
    for k in sorted(set(old) & set(new)):
        a, b = old[k], new[k]
        if isinstance(a, dict) and isinstance(b, dict):
            out += settings_differences(a, b, f"{prefix}{k}.")
        elif a != b:
            show = [x if not isinstance(x, dict) else "(the detector's settings)" for x in (a, b)]
            out.append(f"{prefix}{k} {show[0]!r} -> {show[1]!r}")
    return out


def resume_refusal(layout: OutputLayout, settings: dict) -> str:
    """Why ``layout``'s cache cannot be resumed with ``settings`` (the first differences from the settings it
    was made with, ``cache/settings.json``; that file missing or unreadable), or "" when it can (also when
    nothing is cached yet)."""
    cached = any(any((layout.cache / d).glob("*.npz")) for d in ("detections", "matches"))
    if not cached:
        return ""
    path = layout.cache / "settings.json"
    if not path.is_file():
        return f"{layout.root} holds cached results but no {path.name} saying what they were made with"
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        old = None
    if not isinstance(old, dict):
        return f"{path} is damaged, so what its cached results were made with is unknown"
    inputs = input_differences(old.get("inputs"), settings.get("inputs"))
    others = settings_differences(
        {k: v for k, v in old.items() if k != "inputs"}, {k: v for k, v in settings.items() if k != "inputs"}
    )
    diff = inputs + others
    if not diff:
        return ""
    what = " and ".join(w for w, d in (("other input images", inputs), ("other settings", others)) if d)
    return (
        f"{layout.root} was made with {what} ({'; '.join(diff[:3])}{'; ...' if len(diff) > 3 else ''}); "
        f"its cached detections and matches belong to those"
    )


def check_cache_settings(layout: OutputLayout, settings: dict, resume: bool) -> None:
    """Refuse a ``--resume`` whose settings differ from those the folder's cache was made with (its
    detections and matches would be mixed with new ones, silently); else record them."""
    if resume:
        why = resume_refusal(layout, settings)
        if why:
            raise ReconstructError(
                f"--resume: {why}: resume with the same inputs and settings, or start again with --overwrite", code=2
            )
    atomic_write_json(layout.cache / "settings.json", settings)


def previous_report(layout: OutputLayout, resume: bool) -> dict:
    """The report of the run a ``--resume`` continues ({} when there is none)."""
    return read_report(layout.root) if resume and layout.report.is_file() else {}


def finished_result(layout: OutputLayout, prev: dict, num_views: int, observer=None) -> ReconstructResult | None:
    """The result of a folder that the same inputs and settings already finished (nothing is redone and the
    model is not rewritten), else None."""
    if not (prev.get("finished") and (layout.sparse / "images.bin").is_file()):
        return None
    rec, prev = load_output(layout.root)
    log.info("already finished; nothing to do")
    if observer is not None:
        try:
            observer.on_update(rec, prev)
            observer.on_finish(prev)
        except Exception as exc:
            log.warning("viewer: %s", exc)
    reg = sum(1 for e in prev.get("views", []) if e.get("status") == "registered")
    return ReconstructResult(layout.root, rec, prev, reg, num_views)


def resume_model(run: RunState, prev: dict) -> bool:
    """Continue from the checkpointed model when there is one (False: none, bootstrap instead): its views are
    registered again, and what the checks of the finished part decided is kept (the bootstrap view, never
    taken out; each view's evictions, at most ``mapper.max_evictions`` in the whole run; registration order)."""
    layout = run.layout
    if not (layout.sparse / "images.bin").is_file():
        return False
    rec = read_model(layout.sparse)
    run.rec = rec
    sync_keypoints(rec, run.db)  # the database may hold more keypoints (retry pairs) than the checkpoint
    renew_mapper(run)
    for v in run.all:
        if rec.exists_image(v.image_id) and rec.image(v.image_id).has_pose:
            v.status, v.reason = "registered", ""
    if "bootstrap" in prev:
        run.report["bootstrap"] = prev["bootstrap"]
        if prev["bootstrap"].get("warning"):
            run.report["warnings"].append(prev["bootstrap"]["warning"])
    before = {e.get("name"): e for e in prev.get("views", []) if isinstance(e, dict)}
    for v in run.views:
        for key in ("evicted", "registration_order"):
            if key in before.get(v.name, {}) and (key == "evicted" or v.status == "registered"):
                v.info[key] = before[v.name][key]
    run.report["resumed"] = run.report.get("resumed", 0) + 1
    return True
