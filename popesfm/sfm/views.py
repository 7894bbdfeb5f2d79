"""Per-view inputs of a reconstruction: file, size, camera, object mask and crop (lazy: no pixels kept)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..crop import make_crop
from ..io import load_image
from ..types import Crop


@dataclass
class View:
    """One input image (or the prompt). ``K`` in COLMAP pixel convention; ``box`` is the object's box."""

    name: str
    path: Path
    width: int
    height: int
    K: np.ndarray
    intrinsics_source: str = "given"
    is_prompt: bool = False
    image_id: int = -1  # id in the COLMAP database / reconstruction
    camera_key: tuple = ()
    box: np.ndarray | None = None
    mask_path: Path | None = None
    status: str = "pending"  # pending | detected | registered | failed
    reason: str = ""
    info: dict = field(default_factory=dict)  # per-view numbers for the report

    def load(self) -> np.ndarray:
        return load_image(self.path)

    def load_mask(self) -> np.ndarray | None:
        if self.mask_path is None or not Path(self.mask_path).is_file():
            return None
        from ..io import load_mask

        return load_mask(self.mask_path)

    def crop(self, size: int, enlarge: float, image: np.ndarray | None = None, mask: np.ndarray | None = None) -> Crop:
        """The object crop used for matching (box enlarged, longer side ``size`` px), with its mask."""
        image = self.load() if image is None else image
        mask = self.load_mask() if mask is None else mask
        box = self.box if self.box is not None else np.array([0, 0, self.width, self.height], float)
        return make_crop(image, box, self.K, size=size, mask=mask, enlarge=enlarge, square=True)
