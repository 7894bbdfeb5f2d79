"""Benchmark data with ground truth, shared by every runner in ``pipelines/``.

Multi-view sets (``prepare_*``, ``prepare_set``): each writes ``ROOT/images/*.png``, ``ROOT/masks/*.png``
(object masks, same names), ``ROOT/prompt.png`` (a crop of the object from an extra view that is not among
the images) and returns a :class:`MultiViewSet` with the GT ``cam_from_world`` poses (OpenCV axes) and
intrinsics (COLMAP pixel convention).  Sets: ``synthetic`` (``popesfm.synthetic``), ``dtu24`` / ``dtu37``,
``lego`` (hemisphere) and ``lego-ring``.

LINEMOD-Occluded (``load_lmo`` and the two-view pair protocols below): BOP scene 000002, its GT, the
prompt crop and CAD-rendered object masks.

Data comes from ``../shared/data`` (read-only; never copied into the repository) or from the synthetic
generator.

LM-O pose convention: BOP's ``cam_R_m2c`` / ``cam_t_m2c`` are object-to-camera (``X_cam = R X_obj + t``,
mm, OpenCV axes).  The GT relative pose of a pair (a, b) of one object is ``T_ab = T_b @ inv(T_a)``:
``X_b = R_ab X_a + t_ab`` maps camera-a coordinates to camera-b coordinates as seen from that object (the
objects moved during the recording, so only object-relative poses are valid).  The prompt is a crop of
frame a (same camera, crop intrinsics), so ``T_ab`` is also the prompt-to-target pose.

LM-O pixel convention: BOP's ``cam_K`` has pixel centres at integers (OpenCV); popesfm uses COLMAP's
(centre of the top-left pixel at (0.5, 0.5)), so ``cx``, ``cy`` are shifted by +0.5 here.  BOP boxes
``(x, y, w, h)`` in pixel indices become corner boxes ``(x, y, x + w, y + h)``.

LM-O pair protocols (both: one object, both instances with ``visib_fract >= 0.7``, pairs balanced over
bins of the GT relative rotation angle, the smallest over the object's discrete symmetries):

* ``paper``: 6 bins [0, 5), [5, 10), ..., [25, 30) degrees, as the POPE authors' pair lists;
* ``wide``: 6 bins [0, 30), [30, 60), ..., [150, 180) degrees.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
LMO = SHARED / "lmo"
SETS = ("synthetic", "dtu24", "dtu37", "lego", "lego-ring")


@dataclass
class MultiViewSet:
    name: str
    root: Path
    K: np.ndarray  # views' intrinsics (all views share them)
    prompt_K: np.ndarray
    gt: dict[str, tuple[np.ndarray, np.ndarray]]  # image name -> (R, t) cam_from_world
    prompt_gt: tuple[np.ndarray, np.ndarray]
    info: dict = field(default_factory=dict)

    @property
    def images(self) -> Path:
        return self.root / "images"

    @property
    def masks(self) -> Path:
        return self.root / "masks"

    @property
    def prompt(self) -> Path:
        return self.root / "prompt.png"


def kstr(K: np.ndarray) -> str:
    return f"{K[0, 0]:.6f},{K[1, 1]:.6f},{K[0, 2]:.6f},{K[1, 2]:.6f}"


def _even(n_total: int, n: int, skip: int | None = None) -> list[int]:
    idx = [int(round(i)) for i in np.linspace(0, n_total - 1, n + (1 if skip is not None else 0))]
    return idx


def _write_prompt(root: Path, rgb: np.ndarray, mask: np.ndarray, K: np.ndarray, margin: float = 0.08) -> np.ndarray:
    """Crop ``rgb`` to the mask's box (+ margin), write prompt.png, return the crop's K."""
    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    mw, mh = (x1 - x0) * margin, (y1 - y0) * margin
    x0, y0 = int(max(0, np.floor(x0 - mw))), int(max(0, np.floor(y0 - mh)))
    x1, y1 = int(min(rgb.shape[1], np.ceil(x1 + mw))), int(min(rgb.shape[0], np.ceil(y1 + mh)))
    cv2.imwrite(str(root / "prompt.png"), cv2.cvtColor(rgb[y0:y1, x0:x1], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(root / "masks" / "prompt.png"), (mask[y0:y1, x0:x1] > 0).astype(np.uint8) * 255)
    Kc = np.asarray(K, float).copy()
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    return Kc


def _fresh(root: Path) -> None:
    if root.exists():
        shutil.rmtree(root)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()


def prepare_synthetic(root: Path, views: int = 24, seed: int = 0, **scene_kw) -> MultiViewSet:
    from popesfm.synthetic import SceneConfig, generate_scene, load_gt

    scene = root / "scene"
    if not (scene / "gt.json").is_file():
        generate_scene(scene, SceneConfig(views=views, seed=seed, **scene_kw), overwrite=True)
    gt = load_gt(scene)
    masks = scene / "masks"
    if not masks.is_dir():
        masks.mkdir()
        for im in gt["images"]:
            shutil.copy(scene / im["mask"], masks / im["name"])
    s = MultiViewSet(
        f"synthetic-{views}",
        scene,
        np.asarray(gt["images"][0]["K"]),
        np.asarray(gt["prompt"]["K"]),
        {im["name"]: (np.asarray(im["R"]), np.asarray(im["t"])) for im in gt["images"]},
        (np.asarray(gt["prompt"]["R"]), np.asarray(gt["prompt"]["t"])),
    )
    return s


def prepare_dtu(root: Path, scan: int = 24, views: int = 12) -> MultiViewSet:
    src = SHARED / "dtu" / f"dtu_scan{scan}"
    cams = json.loads((src / "cameras.json").read_text())["frames"]
    _fresh(root)
    picks = _even(len(cams), views)
    # the prompt: the view half-way between the first two picks (not among the images)
    p_idx = (picks[0] + picks[1]) // 2 if picks[1] - picks[0] > 1 else picks[0] + 1
    gt = {}
    K = None
    for i in picks:
        f = cams[i]
        name = f"{i:03d}.png"
        rgb = cv2.imread(str(src / f["image"]))
        cv2.imwrite(str(root / "images" / name), rgb)
        m = cv2.imread(str(src / f["mask"]), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(root / "masks" / name), ((m > 127) * 255).astype(np.uint8))
        # IDR's K has OpenCV pixel centres at integers: COLMAP adds 0.5
        K = np.asarray(f["K"], float).copy()
        K[0, 1] = 0.0
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        gt[name] = (np.asarray(f["R"], float), np.asarray(f["t"], float))
    f = cams[p_idx]
    rgb = cv2.cvtColor(cv2.imread(str(src / f["image"])), cv2.COLOR_BGR2RGB)
    m = cv2.imread(str(src / f["mask"]), cv2.IMREAD_GRAYSCALE) > 127
    Kp = np.asarray(f["K"], float).copy()
    Kp[0, 1] = 0.0
    Kp[0, 2] += 0.5
    Kp[1, 2] += 0.5
    pK = _write_prompt(root, rgb, m, Kp)
    return MultiViewSet(
        f"dtu{scan}",
        root,
        K,
        pK,
        gt,
        (np.asarray(f["R"], float), np.asarray(f["t"], float)),
        {"prompt_view": p_idx, "views": picks},
    )


LEGO_RING_ELEVATION = (15.0, 45.0)  # degrees above the ground plane: a walk around the model


def prepare_lego(root: Path, views: int = 12, layout: str = "hemisphere") -> MultiViewSet:
    """NeRF-synthetic lego, ``views`` training renders and a prompt from another one.

    ``layout="hemisphere"``: the renders lie at random on the upper hemisphere; the views are every
    (100 / views)-th in azimuth order, whatever their elevation (7-86 degrees for 12 views), so some have
    no other view within 45-57 degrees.  ``layout="ring"``: only renders between 15 and 45 degrees of
    elevation (46 of the 100), the nearest to ``views`` azimuths evenly spaced: a photo walk around the
    model, as DTU's arc and the synthetic orbits are.
    """
    if layout not in ("hemisphere", "ring"):
        raise ValueError(f"layout must be 'hemisphere' or 'ring', not {layout!r}")
    src = SHARED / "lego"
    meta = json.loads((src / "transforms_train.json").read_text())
    frames = meta["frames"]
    _fresh(root)
    W = H = 400
    f = 0.5 * W / np.tan(0.5 * meta["camera_angle_x"])
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    # frames are random on the sphere: pick views evenly in azimuth
    c2w = [np.asarray(fr["transform_matrix"], float) @ flip for fr in frames]
    az = np.array([np.arctan2(T[1, 3], T[0, 3]) for T in c2w])
    order = np.argsort(az)
    if layout == "hemisphere":
        picks = [int(order[int(round(i))]) for i in np.linspace(0, len(order) - 1, views, endpoint=False)]
    else:
        el = np.degrees([np.arcsin(T[2, 3] / np.linalg.norm(T[:3, 3])) for T in c2w])
        band = [int(i) for i in order if LEGO_RING_ELEVATION[0] <= el[i] < LEGO_RING_ELEVATION[1]]
        if views >= len(band):
            raise ValueError(f"lego-ring: at most {len(band) - 1} views (one render of the band is the prompt)")
        picks = []
        for target in np.linspace(-np.pi, np.pi, views, endpoint=False):
            free = [i for i in band if i not in picks]
            picks.append(min(free, key=lambda i: abs(np.angle(np.exp(1j * (az[i] - target))))))
        order = np.array(band)  # the prompt comes from the same band
    rest = [int(i) for i in order if int(i) not in picks]
    p_idx = rest[len(rest) // 3]
    gt = {}

    def read(i):
        img = cv2.imread(str(src / (frames[i]["file_path"].lstrip("./") + ".png")), cv2.IMREAD_UNCHANGED)
        a = img[:, :, 3] > 127
        rgb = img[:, :, :3].copy()
        rgb[~a] = 255  # white background, as the NeRF renders are usually shown
        return rgb, a

    for i in picks:
        rgb, a = read(i)
        name = f"r_{i:03d}.png"
        cv2.imwrite(str(root / "images" / name), rgb)
        cv2.imwrite(str(root / "masks" / name), a.astype(np.uint8) * 255)
        w2c = np.linalg.inv(c2w[i])
        gt[name] = (w2c[:3, :3], w2c[:3, 3])
    rgb, a = read(p_idx)
    pK = _write_prompt(root, cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB), a, K)
    w2c = np.linalg.inv(c2w[p_idx])
    name = "lego" if layout == "hemisphere" else "lego-ring"
    return MultiViewSet(name, root, K, pK, gt, (w2c[:3, :3], w2c[:3, 3]), {"prompt_view": p_idx, "views": picks})


def prepare_set(name: str, root: Path, views: int = 12, synthetic_views: int | None = None) -> MultiViewSet:
    """The set called ``name`` (one of :data:`SETS`) written under ``root``; ``synthetic`` is the seed-0
    scene with ``synthetic_views`` views (default: ``views``)."""
    if name == "synthetic":
        return prepare_synthetic(root, views=synthetic_views or views, seed=0)
    if name in ("dtu24", "dtu37"):
        return prepare_dtu(root, scan=int(name[3:]), views=views)
    if name in ("lego", "lego-ring"):
        return prepare_lego(root, views=views, layout="ring" if name == "lego-ring" else "hemisphere")
    raise ValueError(f"unknown set {name!r}; choose from {', '.join(SETS)}")


def identity_poses(gt: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The trivial baseline: every camera at the GT centre with the same rotation (``cam_from_world``)."""
    R0 = np.eye(3)
    return {n: (R0, -R0 @ (-(R.T @ t))) for n, (R, t) in gt.items()}


# --------------------------------------------------------------------------------------------------
# LINEMOD-Occluded
# --------------------------------------------------------------------------------------------------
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

    def rgb(self, frame: int) -> np.ndarray:
        """Frame ``frame`` as an (H, W, 3) uint8 RGB array."""
        img = cv2.imread(str(self.image_path(frame)), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"frame {frame} not found under {self.root}")
        return np.ascontiguousarray(img[:, :, ::-1])

    def symmetries(self, obj_id: int) -> list[np.ndarray]:
        return [
            np.asarray(s, np.float64).reshape(4, 4) for s in self.models_info[obj_id].get("symmetries_discrete", [])
        ]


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
                frame=f,
                obj_id=int(g["obj_id"]),
                R=np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3),
                t=np.asarray(g["cam_t_m2c"], np.float64).reshape(3),
                box_visib=_box(i["bbox_visib"]),
                box_obj=_box(i["bbox_obj"]),
                visib_fract=float(i["visib_fract"]),
            )
    mi = json.loads((root / "models" / "models_info.json").read_text())
    return LmoData(root=root, K=K, instances=inst, models_info={int(k): v for k, v in mi.items()})


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def relative_gt(a: LmoInstance, b: LmoInstance, symmetries: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
    """GT ``T_b @ inv(T_a)`` (R, t) and the smallest rotation angle over ``T_b S inv(T_a)``."""
    from popesfm.geometry.rotations import rotation_angle_deg

    Ta_inv = np.linalg.inv(_T(a.R, a.t))
    Tb = _T(b.R, b.t)
    T = Tb @ Ta_inv
    best = 180.0
    for S in [np.eye(4)] + list(symmetries):
        Rs = (Tb @ S @ Ta_inv)[:3, :3]
        ang = rotation_angle_deg(Rs)
        best = min(best, ang)
    return T[:3, :3], T[:3, 3], best


def make_pairs(
    data: LmoData,
    protocol: str = "paper",
    pairs_per_bin: int = 1,
    objects: list[int] | None = None,
    seed: int = 0,
    min_visib: float = 0.7,
) -> list[LmoPair]:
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
                pairs.append(
                    LmoPair(
                        id=f"{protocol}-o{obj:02d}-b{i}-{fa:04d}-{fb:04d}",
                        obj_id=obj,
                        frame_a=fa,
                        frame_b=fb,
                        R_gt=R,
                        t_gt=t,
                        angle_gt=ang,
                        bin=i,
                        box_a=a.box_visib.copy(),
                        box_b=b.box_visib.copy(),
                    )
                )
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
    from popesfm.eval.metrics import rotation_error

    if R_pred is None:
        return 90.0
    a = data.instances[pair.frame_a][pair.obj_id]
    b = data.instances[pair.frame_b][pair.obj_id]
    Ta_inv = np.linalg.inv(_T(a.R, a.t))
    Tb = _T(b.R, b.t)
    return min(rotation_error(R_pred, (Tb @ S @ Ta_inv)[:3, :3]) for S in [np.eye(4)] + data.symmetries(pair.obj_id))


def box_iou(a: np.ndarray | None, b: np.ndarray) -> float:
    """IoU of two corner boxes ``(x0, y0, x1, y1)``; 0 when ``a`` is None."""
    if a is None:
        return 0.0
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / ua) if ua > 0 else 0.0


def box_iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix between boxes a (N, 4) and b (M, 4) (x0, y0, x1, y1)."""
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda z: (z[:, 2] - z[:, 0]) * (z[:, 3] - z[:, 1])  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


# CAD-rendered masks (``models_eval``, mm): the objects are not masked in BOP's LM-O release
_MESHES: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}


def cad_mesh(data: LmoData, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (mm) and triangles of the object's ``models_eval`` mesh (read once)."""
    key = (str(data.root), obj_id)
    if key not in _MESHES:
        import open3d as o3d

        m = o3d.io.read_triangle_mesh(str(data.root / "models_eval" / f"obj_{obj_id:06d}.ply"))
        _MESHES[key] = (np.asarray(m.vertices), np.asarray(m.triangles))
    return _MESHES[key]


def _triangles_px(Xc: np.ndarray, F: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Triangles of camera points ``Xc`` in OpenCV pixel centres (K in COLMAP pixels), 4 fractional bits."""
    uv = Xc[:, :2] / Xc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]] - 0.5
    return np.round(uv[F] * 16).astype(np.int32)


def object_silhouette(data: LmoData, frame: int, obj_id: int, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool silhouette of the object's CAD model at its GT pose in ``frame`` (occluders ignored)."""
    V, F = cad_mesh(data, obj_id)
    inst = data.instances[frame][obj_id]
    mask = np.zeros(shape, np.uint8)
    for tri in _triangles_px(V @ inst.R.T + inst.t, F, data.K[frame]):
        # one convex fill per triangle (fillPoly of many overlapping polygons leaves holes)
        cv2.fillConvexPoly(mask, tri, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def visible_mask(data: LmoData, frame: int, obj_id: int, shape: tuple[int, int]) -> np.ndarray:
    """The object's visible pixels in ``frame``: every annotated object's CAD triangles filled far to near
    (painter's algorithm, per-triangle mean depth) with its id; the pixels left with ``obj_id``.  The
    unannotated benchvise and cables are not cut out."""
    tris, ids, depth = [], [], []
    for oid, inst in data.instances[frame].items():
        V, F = cad_mesh(data, oid)
        Xc = V @ inst.R.T + inst.t
        if np.any(Xc[:, 2] <= 1.0):
            continue
        tris.append(_triangles_px(Xc, F, data.K[frame]))
        depth.append(Xc[F, 2].mean(axis=1))
        ids.append(np.full(len(F), oid, np.int32))
    tris, ids, depth = np.concatenate(tris), np.concatenate(ids), np.concatenate(depth)
    label = np.zeros(shape, np.uint8)
    for k in np.argsort(-depth):
        cv2.fillConvexPoly(label, tris[k], int(ids[k]), lineType=cv2.LINE_8, shift=4)
    return label == obj_id
