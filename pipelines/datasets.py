"""Object-centric multi-view sets with ground truth, laid out as a user would have them.

Each ``prepare_*`` writes ``ROOT/images/*.png``, ``ROOT/masks/*.png`` (object masks, same names),
``ROOT/prompt.png`` (a crop of the object from an extra view that is not among the images) and returns a
:class:`MultiViewSet` with the GT ``cam_from_world`` poses (OpenCV axes) and intrinsics (COLMAP pixel
convention).  Data comes from ``../shared/data`` (read-only; never copied into the repository) or from the
synthetic generator.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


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
    s = MultiViewSet(f"synthetic-{views}", scene, np.asarray(gt["images"][0]["K"]), np.asarray(gt["prompt"]["K"]),
                     {im["name"]: (np.asarray(im["R"]), np.asarray(im["t"])) for im in gt["images"]},
                     (np.asarray(gt["prompt"]["R"]), np.asarray(gt["prompt"]["t"])))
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
    return MultiViewSet(f"dtu{scan}", root, K, pK, gt, (np.asarray(f["R"], float), np.asarray(f["t"], float)),
                        {"prompt_view": p_idx, "views": picks})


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
