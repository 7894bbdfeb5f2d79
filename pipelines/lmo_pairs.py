"""LINEMOD-Occluded (BOP scene 000002) two-view pairs for the POPE benchmark: data loading, pair protocols,
ground truth and the prompt crop.

Pose convention: BOP's ``cam_R_m2c`` / ``cam_t_m2c`` are object-to-camera (``X_cam = R X_obj + t``, mm,
OpenCV axes).  The GT relative pose of a pair (a, b) of one object is ``T_ab = T_b @ inv(T_a)``:
``X_b = R_ab X_a + t_ab`` maps camera-a coordinates to camera-b coordinates as seen from that object (the
objects moved during the recording, so only object-relative poses are valid).  The prompt is a crop of
frame a (same camera, crop intrinsics), so ``T_ab`` is also the prompt-to-target pose.

Pixel convention: BOP's ``cam_K`` has pixel centres at integers (OpenCV); popesfm uses COLMAP's (centre of
the top-left pixel at (0.5, 0.5)), so ``cx``, ``cy`` are shifted by +0.5 here.  BOP boxes ``(x, y, w, h)``
in pixel indices become corner boxes ``(x, y, x + w, y + h)``.

Protocols (both: one object, both instances with ``visib_fract >= 0.7``, pairs balanced over bins of the
GT relative rotation angle, the smallest over the object's discrete symmetries):

* ``paper``: 6 bins [0, 5), [5, 10), ..., [25, 30) degrees, as the POPE authors' pair lists;
* ``wide``: 6 bins [0, 30), [30, 60), ..., [150, 180) degrees.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

OBJECTS = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}
PROTOCOLS = {
    "paper": [(5.0 * i, 5.0 * (i + 1)) for i in range(6)],
    "wide": [(30.0 * i, 30.0 * (i + 1)) for i in range(6)],
}
SCENE = "test/000002"


@dataclass
class LmoInstance:
    frame: int
    obj_id: int
    R: np.ndarray  # cam_R_m2c (3, 3)
    t: np.ndarray  # cam_t_m2c (3,), mm
    box_visib: np.ndarray  # (x0, y0, x1, y1) corners
    box_obj: np.ndarray
    visib_fract: float


@dataclass
class LmoData:
    root: Path
    K: dict[int, np.ndarray]  # per frame, COLMAP convention
    instances: dict[int, dict[int, LmoInstance]]  # frame -> obj_id -> instance
    models_info: dict[int, dict[str, Any]]

    def image_path(self, frame: int) -> Path:
        return self.root / SCENE / "rgb" / f"{frame:06d}.jpg"

    def symmetries(self, obj_id: int) -> list[np.ndarray]:
        return [np.asarray(s, np.float64).reshape(4, 4) for s in self.models_info[obj_id].get("symmetries_discrete", [])]


@dataclass
class LmoPair:
    id: str
    obj_id: int
    frame_a: int
    frame_b: int
    R_gt: np.ndarray  # X_b = R_gt X_a + t_gt (identity symmetry)
    t_gt: np.ndarray  # mm
    angle_gt: float  # smallest GT rotation angle over the symmetries (degrees)
    bin: int
    box_a: np.ndarray  # bbox_visib in frame a
    box_b: np.ndarray  # bbox_visib in frame b
    extra: dict[str, Any] = field(default_factory=dict)


def _box(xywh) -> np.ndarray:
    x, y, w, h = [float(v) for v in xywh]
    return np.array([x, y, x + w, y + h])


def load_lmo(root: Path | str) -> LmoData:
    """Read scene 000002's cameras, GT and models_info from ``root`` (= ../shared/data/lmo)."""
    root = Path(root)
    d = root / SCENE
    cams = json.loads((d / "scene_camera.json").read_text())
    gts = json.loads((d / "scene_gt.json").read_text())
    infos = json.loads((d / "scene_gt_info.json").read_text())
    K: dict[int, np.ndarray] = {}
    inst: dict[int, dict[int, LmoInstance]] = {}
    for k, cam in cams.items():
        f = int(k)
        if not (d / "rgb" / f"{f:06d}.jpg").is_file():
            continue
        Kf = np.asarray(cam["cam_K"], np.float64).reshape(3, 3).copy()
        Kf[0, 2] += 0.5
        Kf[1, 2] += 0.5
        K[f] = Kf
        inst[f] = {}
        for g, i in zip(gts[k], infos[k]):
            inst[f][int(g["obj_id"])] = LmoInstance(
                frame=f, obj_id=int(g["obj_id"]), R=np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3),
                t=np.asarray(g["cam_t_m2c"], np.float64).reshape(3), box_visib=_box(i["bbox_visib"]),
                box_obj=_box(i["bbox_obj"]), visib_fract=float(i["visib_fract"]))
    mi = json.loads((root / "models" / "models_info.json").read_text())
    return LmoData(root=root, K=K, instances=inst, models_info={int(k): v for k, v in mi.items()})


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def relative_gt(a: LmoInstance, b: LmoInstance, symmetries: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
    """GT ``T_b @ inv(T_a)`` (R, t) and the smallest rotation angle over ``T_b S inv(T_a)``."""
    Ta_inv = np.linalg.inv(_T(a.R, a.t))
    Tb = _T(b.R, b.t)
    T = Tb @ Ta_inv
    best = 180.0
    for S in [np.eye(4)] + list(symmetries):
        Rs = (Tb @ S @ Ta_inv)[:3, :3]
        ang = float(np.degrees(np.arccos(np.clip((np.trace(Rs) - 1) / 2, -1, 1))))
        best = min(best, ang)
    return T[:3, :3], T[:3, 3], best


def make_pairs(data: LmoData, protocol: str = "paper", pairs_per_bin: int = 1,
               objects: list[int] | None = None, seed: int = 0, min_visib: float = 0.7) -> list[LmoPair]:
    """Pairs of ``protocol`` ("paper" | "wide"): per object, ``pairs_per_bin`` pairs drawn (seeded) in each
    rotation bin among all ordered frame pairs whose two instances have ``visib_fract >= min_visib``.
    A bin with fewer candidates gives what it has."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose from {list(PROTOCOLS)}")
    bins = PROTOCOLS[protocol]
    objects = list(objects or OBJECTS)
    rng = np.random.default_rng(seed)
    pairs: list[LmoPair] = []
    for obj in objects:
        frames = sorted(f for f, d in data.instances.items() if obj in d and d[obj].visib_fract >= min_visib)
        sym = data.symmetries(obj)
        cand: dict[int, list[tuple[int, int, float]]] = {i: [] for i in range(len(bins))}
        for fa in frames:
            for fb in frames:
                if fa == fb:
                    continue
                _, _, ang = relative_gt(data.instances[fa][obj], data.instances[fb][obj], sym)
                for i, (lo, hi) in enumerate(bins):
                    if lo <= ang < hi:
                        cand[i].append((fa, fb, ang))
                        break
        for i in range(len(bins)):
            c = cand[i]
            if not c:
                continue
            pick = rng.choice(len(c), size=min(pairs_per_bin, len(c)), replace=False)
            for j in sorted(pick):
                fa, fb, ang = c[int(j)]
                a, b = data.instances[fa][obj], data.instances[fb][obj]
                R, t, _ = relative_gt(a, b, sym)
                pairs.append(LmoPair(id=f"{protocol}-o{obj:02d}-b{i}-{fa:04d}-{fb:04d}", obj_id=obj, frame_a=fa,
                                     frame_b=fb, R_gt=R, t_gt=t, angle_gt=ang, bin=i, box_a=a.box_visib.copy(),
                                     box_b=b.box_visib.copy()))
    return pairs


def prompt_crop(data: LmoData, pair: LmoPair, enlarge: float = 1.3, size: int = 512):
    """The prompt of a pair: frame a cropped to the object's ``bbox_visib`` enlarged by ``enlarge`` (square),
    resized to ``size`` px, with the crop's intrinsics. Returns a :class:`popesfm.types.Crop`."""
    from popesfm.crop import make_crop
    from popesfm.io import load_image

    img = load_image(data.image_path(pair.frame_a))
    return make_crop(img, pair.box_a, K=data.K[pair.frame_a], size=size, enlarge=enlarge, square=True)


def symmetric_rotation_error(data: LmoData, pair: LmoPair, R_pred: np.ndarray | None) -> float:
    """Rotation error (degrees) of a predicted ``X_b = R X_a + t`` against ``T_b S inv(T_a)``, smallest over
    the object's symmetries S; 90 for a failure (``None``)."""
    if R_pred is None:
        return 90.0
    try:
        from popesfm.eval.metrics import rotation_error
    except ImportError:  # pragma: no cover
        def rotation_error(Rp, Rg):
            return float(np.degrees(np.arccos(np.clip((np.trace(Rp.T @ Rg) - 1) / 2, -1, 1))))
    a = data.instances[pair.frame_a][pair.obj_id]
    b = data.instances[pair.frame_b][pair.obj_id]
    Ta_inv = np.linalg.inv(_T(a.R, a.t))
    Tb = _T(b.R, b.t)
    return min(rotation_error(R_pred, (Tb @ S @ Ta_inv)[:3, :3]) for S in [np.eye(4)] + data.symmetries(pair.obj_id))


def box_iou(a: np.ndarray | None, b: np.ndarray) -> float:
    if a is None:
        return 0.0
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / ua) if ua > 0 else 0.0
