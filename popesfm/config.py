"""Configuration dataclasses (one per stage) with defaults, and ``key=value`` overrides from the CLI.

Every stage module defines its own config dataclass next to its code; this module gathers them in
:class:`Config` so one object (and one ``--set section.key=value`` flag) reaches every constant.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

# The SAM-family segmenters' input geometry, here because ModelConfig.check validates encoder_canvas
# against it and config sits below models/ (popesfm.models.segment and models.tinyvit import it from here).
SAM_INPUT_SIZE = 1024  # every SAM-family encoder takes a 1024x1024 padded input
SAM_INPUT_LONG_SIDE = 512  # default longest image side inside that input (SegmenterParams.input_long_side)
SAM_EMBED_STRIDE = 16  # one embedding cell per 16x16 pixels of that input


@dataclass
class ModelConfig:
    """Which backends run, on which device, and where their weights come from."""

    segmenter: str = "mobilesam"
    matcher: str = "lightglue-aliked"  # chosen by pipelines/bench_models.py (docs/benchmarks.md)
    descriptor: str = "color"
    # matcher keypoint budget per image (None = the backend's default, see popesfm.models.matchers.BACKENDS);
    # spent inside the object mask where one is given
    max_keypoints: int | None = None
    # side of the square canvas MobileSAM's image encoder runs on (popesfm.models.segment.SegmenterParams)
    encoder_canvas: int = 1024
    device: str = "auto"  # auto = cuda if available, else cpu
    weights: dict[str, str] = field(default_factory=dict)  # explicit weight paths: {"mobilesam": "/p/x.pt"}
    allow_download: bool = False  # fetch missing weights from their public URL (needs network)
    half: bool = True  # half precision on GPU where the backend supports it

    def check(self) -> None:
        """Raise ValueError (one line) for a value no backend can use."""
        c, lo = self.encoder_canvas, SAM_INPUT_LONG_SIDE  # the canvas holds the resized image
        if not isinstance(c, int) or c % 64 or not lo <= c <= SAM_INPUT_SIZE:
            raise ValueError(
                f"models.encoder_canvas must be {lo}, {lo + 64}, ... or {SAM_INPUT_SIZE} (a multiple of "
                f"64 that holds the image resized to {lo} px), got {c!r}"
            )
        k = self.max_keypoints
        if k is not None and (not isinstance(k, int) or k < 1):
            raise ValueError(f"models.max_keypoints must be a positive integer or null, got {k!r}")


def _coerce(value: str, current: Any) -> Any:
    if isinstance(current, bool):
        v = value.strip().lower()
        if v in ("1", "true", "yes", "on"):
            return True
        if v in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {value!r}")
    if isinstance(current, int) and not isinstance(current, bool):
        return int(value)
    if isinstance(current, float):
        number = float(value)
        if math.isnan(number):
            raise ValueError(f"expected a number, got {value!r}")
        return number
    if isinstance(current, (list, tuple, dict)) or current is None:
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value


def check_fields(
    obj: Any,
    ranges: dict[str, tuple[float | None, float | None]] | None = None,
    choices: dict[str, tuple[str, ...]] | None = None,
) -> None:
    """Raise ``ValueError`` (one line) for a field of ``obj`` outside its inclusive ``(low, high)`` range
    (None: open, but finite; ``math.inf``: infinity allowed, e.g. a threshold that is off) or not among its
    ``choices``; a config's ``check()`` (run by :func:`apply_overrides`)."""
    for name, (lo, hi) in (ranges or {}).items():
        v = getattr(obj, name)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and (math.isfinite(v) or hi == math.inf)
        if not ok or (lo is not None and v < lo) or (hi is not None and v > hi):
            if hi is None and lo is not None and 0 < lo < 1e-3:  # a tiny bound stands for "> 0"
                raise ValueError(f"{name} must be a positive number, got {v!r}")
            want = (
                f"between {lo:g} and {hi:g}"
                if lo is not None and hi is not None
                else f"at least {lo:g}"
                if lo is not None
                else f"at most {hi:g}"
            )
            raise ValueError(f"{name} must be a number {want}, got {v!r}")
    for name, allowed in (choices or {}).items():
        v = getattr(obj, name)
        if v not in allowed:
            raise ValueError(f"unknown {name} {v!r}; choose one of {', '.join(allowed)}")


def apply_overrides(cfg: Any, overrides: list[str] | tuple[str, ...]) -> Any:
    """Apply ``["section.key=value", ...]`` to a (nested) dataclass config in place and return it.

    Raises ``ValueError`` with a one-line message for an unknown key or a value of the wrong type.
    """
    for item in overrides or ():
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        path, value = item.split("=", 1)
        obj = cfg
        parts = path.strip().split(".")
        for p in parts[:-1]:
            if not dataclasses.is_dataclass(obj) or not hasattr(obj, p):
                raise ValueError(f"unknown config section {p!r} in {path!r}")
            obj = getattr(obj, p)
        key = parts[-1]
        if not dataclasses.is_dataclass(obj) or key not in {f.name for f in dataclasses.fields(obj)}:
            names = ", ".join(f.name for f in dataclasses.fields(obj)) if dataclasses.is_dataclass(obj) else ""
            raise ValueError(f"unknown config key {path!r} (known here: {names})")
        try:
            setattr(obj, key, _coerce(value, getattr(obj, key)))
            check = getattr(obj, "check", None)
            if callable(check):
                check()
        except ValueError as exc:
            raise ValueError(f"bad value for {path!r}: {exc}") from None
    return cfg
