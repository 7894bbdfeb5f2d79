"""kornia LoFTR backends: ``loftr`` ("outdoor", the POPE paper's matcher) and ``loftr-indoor`` ("indoor_new").

Confidence: LoFTR's coarse dual-softmax score, returned if > ``filter_threshold`` (0.2).  kornia LoFTR
keypoints already have pixel centres at +0.5 (COLMAP's convention).  Matches with an endpoint outside a
mask are dropped after matching (LoFTR has no keypoints to restrict beforehand).
"""

from __future__ import annotations

import copy

from ..checkpoint import load_parameters, torch_load
from .base import BackendInfo, BaseMatcher


def _loftr_config(variant: str) -> dict:
    from kornia.feature.loftr.loftr import default_cfg

    cfg: dict = copy.deepcopy(default_cfg)
    if variant == "indoor":  # the loftr_indoor_ds_new checkpoint is trained with the fixed positional encoding
        cfg["coarse"]["temp_bug_fix"] = True
    return cfg


def _load_loftr(variant: str, path, device: str):
    import kornia.feature as KF

    model = KF.LoFTR(pretrained=None, config=_loftr_config(variant))  # no download
    ckpt = torch_load(path)
    sd = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else ckpt
    load_parameters(model, sd, f"LoFTR ({variant})", path)
    return model.to(device)


class LoFTR(BaseMatcher):
    info = BackendInfo(
        "loftr",
        ("loftr-outdoor",),
        "LoFTR outdoor (kornia), the POPE paper's matcher; weights from a path/cache/download",
        divisor=8,
        filter_threshold=0.2,
    )
    variant = "outdoor"

    def _match_resized(self, image0, image1, mask0, mask1):
        path = self.weight_paths[self.info.weights[0]]
        loftr = self._model(f"loftr-{self.variant}", lambda: _load_loftr(self.variant, path, self.device), path)
        # The coarse threshold of kornia's LoFTR is the confidence threshold (a plain attribute, default 0.2).
        loftr.coarse_matching.thr = float(self.filter_threshold)
        with self._autocast():
            out = loftr({"image0": self._to_tensor(image0, gray=True), "image1": self._to_tensor(image1, gray=True)})
        # kornia LoFTR keypoints are in the reference frame: pixel centres at +0.5 already (COLMAP).
        return (
            out["keypoints0"].float().cpu().numpy(),
            out["keypoints1"].float().cpu().numpy(),
            out["confidence"].float().cpu().numpy(),
        )


class LoFTRIndoor(LoFTR):
    info = BackendInfo(
        "loftr-indoor",
        ("loftr-indoor",),
        "LoFTR indoor_new (kornia); weights from a path/cache/download",
        divisor=8,
        filter_threshold=0.2,
    )
    variant = "indoor"
