"""Model backends: speed and accuracy of every matcher backend (one function per kind, more kinds can be added).

Matchers (``bench_matchers``):

* **speed**: seconds per ``match`` call on one 640x480 pair (a synthetic homography pair), median of
  ``--repeats`` calls after one warm-up call (the warm-up loads the model);
* **synthetic homography pairs** (``--synthetic-pairs``, seeded): skimage photos at 640x480 warped by random
  homographies (rotation up to 30 deg, scale 0.7-1.3, perspective). Reported: matches per pair, precision
  (fraction of matches within 3 px of the true homography) and the median corner error of the homography
  fitted to the matches (``cv2.findHomography``, RANSAC, 3 px). Trivial baseline: the identity homography.
* **LM-O crops** (``--lmo-pairs``, POPE's "paper" protocol of ``pipelines.datasets``: one object, GT
  relative rotation in 0-30 deg, both instances >= 70 % visible): prompt = frame a's ``bbox_visib``
  enlarged 30 %, square, 512 px; target = the same crop of frame b around its GT ``bbox_visib``; matches are
  restricted to the object's CAD silhouette rendered at the GT pose (the objects moved during the recording,
  so background matches carry the wrong motion; ``--no-masks`` matches the whole crops). Relative
  pose from the essential matrix (``cv2.findEssentialMat`` on normalised coordinates of the crops'
  intrinsics, RANSAC, 1 px of the original image; fewer than 8 matches = failure = 90 deg). Reported: matches
  per pair, epipolar precision (fraction of matches within 3 original-image px of the GT epipolar lines,
  symmetric distance), median rotation error (smallest over the object's symmetries), Acc@15 / Acc@30
  (fraction of pairs within 15 / 30 deg), beside the trivial baseline R = identity on the same pairs.

Pose convention: ``X_b = R X_a + t`` (camera a = prompt, camera b = target, OpenCV axes).

Usage (writes the markdown table to --out and prints it)::

    python -m pipelines.bench_models --out /tmp/bench_models.md
    python -m pipelines.bench_models --backends sift,xfeat --lmo-pairs 8 --device cuda
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP: no spinning on shared CPUs

import argparse
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from .datasets import LMO, load_lmo, make_pairs, object_silhouette, symmetric_rotation_error

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket")
_T = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # COLMAP -> OpenCV pixel coordinates: p_cv = p - 0.5


# ----------------------------------------------------------------------------------------------------
# Synthetic homography pairs
# ----------------------------------------------------------------------------------------------------
def apply_h(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def random_homography(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A homography (COLMAP pixels, p1 = H p0) that keeps the image centre roughly in view."""
    ang = np.radians(rng.uniform(-30, 30))
    s = rng.uniform(0.7, 1.3)
    c, sn = np.cos(ang) * s, np.sin(ang) * s
    C = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    A = np.array([[c, -sn, rng.uniform(-0.08, 0.08) * w], [sn, c, rng.uniform(-0.08, 0.08) * h], [0, 0, 1.0]])
    P = np.array([[1, 0, 0], [0, 1, 0], [rng.uniform(-4e-4, 4e-4), rng.uniform(-4e-4, 4e-4), 1.0]])
    return np.linalg.inv(C) @ P @ A @ C


def synthetic_pairs(n: int, seed: int = 0, w: int = 640, h: int = 480):
    from skimage import data

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img0 = cv2.resize(getattr(data, PHOTOS[i % len(PHOTOS)])(), (w, h), interpolation=cv2.INTER_AREA)
        if img0.ndim == 2:
            img0 = np.repeat(img0[..., None], 3, axis=2)
        H = random_homography(rng, w, h)
        img1 = cv2.warpPerspective(img0, np.linalg.inv(_T) @ H @ _T, (w, h), flags=cv2.INTER_LINEAR)
        out.append((img0, img1, H))
    return out


def corner_error(H_est: np.ndarray | None, H: np.ndarray, w: int, h: int) -> float:
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    if H_est is None:
        return float("inf")
    return float(np.mean(np.linalg.norm(apply_h(H_est, corners) - apply_h(H, corners), axis=1)))


def fit_homography(m) -> np.ndarray | None:
    if len(m) < 4:
        return None
    Hc, _ = cv2.findHomography(m.kpts0 - 0.5, m.kpts1 - 0.5, cv2.RANSAC, 3.0, maxIters=2000, confidence=0.999)
    return None if Hc is None else _T @ Hc @ np.linalg.inv(_T)  # back to COLMAP coordinates


# ----------------------------------------------------------------------------------------------------
# LM-O crop pairs
# ----------------------------------------------------------------------------------------------------
def lmo_crop_pairs(root: Path, n: int, protocol: str = "paper"):
    """``n`` pairs of the POPE "paper" protocol, spread over objects and rotation bins: (pair, prompt, target).

    Prompt and target are :class:`popesfm.types.Crop` with the object's CAD silhouette as ``mask``.
    """
    from popesfm.crop import make_crop
    from popesfm.io import load_image

    data = load_lmo(root)
    pairs = make_pairs(data, protocol=protocol, pairs_per_bin=1, seed=0)
    if n < len(pairs):
        pairs = [pairs[int(i)] for i in np.linspace(0, len(pairs) - 1, n).round()]
    out = []
    for p in pairs:
        crops = []
        for frame, box in ((p.frame_a, p.box_a), (p.frame_b, p.box_b)):
            img = load_image(data.image_path(frame))
            sil = object_silhouette(data, frame, p.obj_id, img.shape[:2])
            crops.append(make_crop(img, box, K=data.K[frame], size=512, mask=sil, enlarge=1.3, square=True))
        out.append((p, crops[0], crops[1]))
    return data, out


def essential_pose(m, K0: np.ndarray, K1: np.ndarray, thr_px: float = 1.0, scales=(1.0, 1.0)):
    """(R, t) with ``X_1 = R X_0 + t`` from matches (COLMAP pixels of crops with intrinsics K0, K1), or None.

    ``thr_px`` is the RANSAC threshold in pixels of the *original* images (``scales`` = crop px per original
    px of each crop): an upscaled crop does not localise better than its source image.
    """
    if len(m) < 8:
        return None
    x0 = (np.c_[m.kpts0, np.ones(len(m))] @ np.linalg.inv(K0).T)[:, :2]
    x1 = (np.c_[m.kpts1, np.ones(len(m))] @ np.linalg.inv(K1).T)[:, :2]
    f = 0.25 * (K0[0, 0] / scales[0] + K0[1, 1] / scales[0] + K1[0, 0] / scales[1] + K1[1, 1] / scales[1])
    cv2.setRNGSeed(0)  # reproducible RANSAC
    E, inl = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=thr_px / f)
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, _ = cv2.recoverPose(E, x0, x1, np.eye(3), mask=inl)
    return R, t.ravel()


def epipolar_errors(m, K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray, scales=(1.0, 1.0)):
    """Symmetric distance of each match to the GT epipolar lines (``X_1 = R X_0 + t``), in original-image px."""
    if len(m) == 0:
        return np.zeros(0)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K1).T @ tx @ R @ np.linalg.inv(K0)
    p0, p1 = np.c_[m.kpts0, np.ones(len(m))], np.c_[m.kpts1, np.ones(len(m))]
    l1, l0 = p0 @ F.T, p1 @ F  # line in image 1 of each p0, line in image 0 of each p1
    d1 = np.abs(np.sum(l1 * p1, 1)) / np.linalg.norm(l1[:, :2], axis=1) / scales[1]
    d0 = np.abs(np.sum(l0 * p0, 1)) / np.linalg.norm(l0[:, :2], axis=1) / scales[0]
    return 0.5 * (d0 + d1)


# ----------------------------------------------------------------------------------------------------
# Matchers
# ----------------------------------------------------------------------------------------------------
def bench_matchers(args) -> str:
    from popesfm.config import ModelConfig
    from popesfm.models import matchers as M
    from popesfm.models.weights import MissingWeightsError
    from popesfm.types import Matches

    names = args.backends.split(",") if args.backends else list(M.BACKENDS)
    cfg = ModelConfig(device=args.device)
    syn = synthetic_pairs(max(1, args.synthetic_pairs), seed=args.seed)
    lmo_data, lmo = (None, [])
    if args.lmo_pairs > 0 and Path(args.lmo).is_dir():
        lmo_data, lmo = lmo_crop_pairs(Path(args.lmo), args.lmo_pairs, args.protocol)
    ident_syn = [corner_error(np.eye(3), H, 640, 480) for _, _, H in syn[: args.synthetic_pairs]]
    ident_lmo = [symmetric_rotation_error(lmo_data, p, np.eye(3)) for p, _, _ in lmo]
    # chance level of the precisions: random point pairs (inside the masks on LM-O)
    rng = np.random.default_rng(args.seed)
    rand_syn = [
        float(
            np.mean(
                np.linalg.norm(
                    apply_h(H, rng.uniform([0, 0], [640, 480], (2000, 2))) - rng.uniform([0, 0], [640, 480], (2000, 2)),
                    axis=1,
                )
                < 3
            )
        )
        for _, _, H in syn[: args.synthetic_pairs]
    ]
    rand_lmo = []
    for p, prompt, target in lmo:
        pts = []
        for c in (prompt, target):
            valid = c.mask if (c.mask is not None and not args.no_masks) else np.ones(c.image.shape[:2], bool)
            ys, xs = np.nonzero(valid)
            i = rng.integers(0, len(xs), 2000)
            pts.append(np.c_[xs[i], ys[i]] + rng.uniform(0, 1, (2000, 2)))
        rm = Matches(pts[0], pts[1], np.ones(2000))
        ep = epipolar_errors(
            rm, prompt.K, target.K, p.R_gt, p.t_gt, (float(np.mean(prompt.scale)), float(np.mean(target.scale)))
        )
        rand_lmo.append(float(np.mean(ep < 3.0)))
    rows = []
    for name in names:
        row = {"name": name}
        try:
            matcher = M.build_matcher(name, cfg)
        except MissingWeightsError as exc:
            row["skip"] = f"weights missing ({str(exc).split(';')[0]})"
            rows.append(row)
            print(f"{name}: skipped, {row['skip']}", flush=True)
            continue
        img0, img1, _ = syn[0]
        t0 = time.perf_counter()
        matcher.match(img0, img1)  # warm-up: loads the model
        row["load_s"] = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            matcher.match(img0, img1)
            times.append(time.perf_counter() - t0)
        row["s_per_call"] = float(np.median(times)) if times else float("nan")
        nm, prec, cerr = [], [], []
        for img0, img1, H in syn[: args.synthetic_pairs]:
            m = matcher.match(img0, img1)
            nm.append(len(m))
            err = np.linalg.norm(apply_h(H, m.kpts0) - m.kpts1, axis=1) if len(m) else np.zeros(0)
            prec.append(float(np.mean(err < 3.0)) if len(m) else 0.0)
            cerr.append(corner_error(fit_homography(m), H, 640, 480))
        row.update(
            syn_matches=np.mean(nm) if nm else np.nan,
            syn_prec=np.mean(prec) if prec else np.nan,
            syn_cerr=np.median(cerr) if cerr else np.nan,
        )
        errs, nml, tl, eprec, ncorrect = [], [], [], [], []
        for p, prompt, target in lmo:
            t0 = time.perf_counter()
            masks = (None, None) if args.no_masks else (prompt.mask, target.mask)
            m = matcher.match(prompt.image, target.image, *masks)
            tl.append(time.perf_counter() - t0)
            nml.append(len(m))
            sc = (float(np.mean(prompt.scale)), float(np.mean(target.scale)))
            ep = epipolar_errors(m, prompt.K, target.K, p.R_gt, p.t_gt, sc)
            eprec.append(float(np.mean(ep < 3.0)) if len(ep) else 0.0)
            ncorrect.append(int(np.sum(ep < 3.0)))
            pose = essential_pose(m, prompt.K, target.K, args.ransac_px, sc)
            if args.save_matches:
                args.save_matches.mkdir(parents=True, exist_ok=True)
                np.savez(
                    args.save_matches / f"{name}_{p.id}.npz",
                    kpts0=m.kpts0,
                    kpts1=m.kpts1,
                    confidence=m.confidence,
                    K0=prompt.K,
                    K1=target.K,
                    s0=prompt.scale,
                    s1=target.scale,
                )
            errs.append(symmetric_rotation_error(lmo_data, p, None if pose is None else pose[0]))
        if lmo:
            e = np.asarray(errs)
            row.update(
                lmo_med=float(np.median(e)),
                lmo_acc15=float(np.mean(e < 15)),
                lmo_acc30=float(np.mean(e < 30)),
                lmo_matches=float(np.mean(nml)),
                lmo_s=float(np.median(tl)),
                lmo_eprec=float(np.mean(eprec)),
                lmo_correct=float(np.median(ncorrect)),
                per_pair_prec=np.asarray(eprec),
                per_pair_correct=np.asarray(ncorrect),
            )
        rows.append(row)
        print(f"{name}: {row}", flush=True)

    lines = [
        "| backend | s / call 640x480 | load s | synthetic: matches | precision @3px | H corner err (px) "
        "| LM-O: matches | epipolar precision @3px | correct matches (median) | median rot err (deg) | Acc@15 "
        "| Acc@30 | s / pair |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def f(v, fmt):
        return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)

    for r in rows:
        if "skip" in r:
            lines.append(f"| {r['name']} | {r['skip']} |  |  |  |  |  |  |  |  |  |  |  |")
            continue
        lines.append(
            f"| {r['name']} | {f(r['s_per_call'], '.3f')} | {f(r['load_s'], '.1f')} | {f(r['syn_matches'], '.0f')} "
            f"| {f(r['syn_prec'], '.3f')} | {f(r['syn_cerr'], '.2f')} | {f(r.get('lmo_matches'), '.0f')} "
            f"| {f(r.get('lmo_eprec'), '.3f')} | {f(r.get('lmo_correct'), '.0f')} | {f(r.get('lmo_med'), '.1f')} "
            f"| {f(r.get('lmo_acc15'), '.2f')} | {f(r.get('lmo_acc30'), '.2f')} | {f(r.get('lmo_s'), '.3f')} |"
        )
    if args.synthetic_pairs or lmo:

        def agg(values, fn, fmt):
            return f(float(fn(np.asarray(values))), fmt) if len(values) else "-"

        lines.append(
            "| *baseline: random matches / identity H / identity R* | | | "
            f"| {agg(rand_syn, np.mean, '.3f')} | {agg(ident_syn, np.median, '.2f')} | "
            f"| {agg(rand_lmo, np.mean, '.3f')} | | {agg(ident_lmo, np.median, '.1f')} "
            f"| {agg(ident_lmo, lambda e: np.mean(e < 15), '.2f')} "
            f"| {agg(ident_lmo, lambda e: np.mean(e < 30), '.2f')} | |"
        )
    # paired comparison over the LM-O pairs (same pairs for every backend)
    done = [r for r in rows if "per_pair_prec" in r]
    paired = []
    for i, a in enumerate(done):
        for b in done[i + 1 :]:
            d = a["per_pair_prec"] - b["per_pair_prec"]
            boot = [np.mean(d[rng.integers(0, len(d), len(d))]) for _ in range(2000)]
            more = np.mean(a["per_pair_correct"] > b["per_pair_correct"])
            paired.append(
                f"- {a['name']} - {b['name']}: epipolar precision {np.mean(d):+.3f} (bootstrap 95 % CI "
                f"{np.percentile(boot, 2.5):+.3f}..{np.percentile(boot, 97.5):+.3f}), higher on "
                f"{np.mean(d > 0):.0%} of the pairs; more correct matches on {more:.0%}"
            )
    note = (
        f"{args.synthetic_pairs} synthetic homography pairs (seed {args.seed}), {len(lmo)} LM-O pairs "
        f"({args.protocol} protocol, {'whole crops' if args.no_masks else 'matches inside the CAD silhouettes'})"
        + ("" if lmo else " [LM-O data not found: skipped]")
    )
    text = "\n".join(lines) + "\n\n" + note + "\n"
    if paired:
        text += "\nPaired over the LM-O pairs:\n\n" + "\n".join(paired) + "\n"
    return text


KINDS: dict[str, Callable] = {"matcher": bench_matchers}  # add "segmenter" / "descriptor" benches here


def machine_line(device: str) -> str:
    import torch

    from popesfm.device import get_device

    dev = get_device(device)
    gpu = f", GPU {torch.cuda.get_device_name(0)}" if dev.startswith("cuda") else ""
    return (
        f"device {dev}{gpu}; {os.cpu_count()} CPU cores ({platform.processor() or platform.machine()}), "
        f"torch {torch.__version__}, {torch.get_num_threads()} intra-op threads, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", default="matcher", help=f"comma list of {', '.join(KINDS)}")
    ap.add_argument("--backends", default=None, help="comma list of backends (default: all of each kind)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls after the warm-up")
    ap.add_argument("--synthetic-pairs", type=int, default=6)
    ap.add_argument("--lmo-pairs", type=int, default=16)
    ap.add_argument("--protocol", default="paper", help="LM-O pair protocol of pipelines.datasets: paper | wide")
    ap.add_argument("--lmo", type=Path, default=LMO, help="../shared/data/lmo")
    ap.add_argument(
        "--ransac-px", type=float, default=1.0, help="LM-O essential-matrix RANSAC threshold in original-image pixels"
    )
    ap.add_argument("--save-matches", type=Path, default=None, help="save the LM-O matches here (npz)")
    ap.add_argument("--no-masks", action="store_true", help="LM-O: match whole crops (default: object masks)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="write the markdown here")
    args = ap.parse_args(argv)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    parts = []
    for kind in args.kinds.split(","):
        if kind not in KINDS:
            ap.error(f"unknown kind {kind!r}; known: {', '.join(KINDS)}")
        parts.append(f"### {kind}s\n\n" + KINDS[kind](args))
    cmd = "python -m pipelines.bench_models " + " ".join(argv if argv is not None else sys.argv[1:])
    text = (
        f"Command: `{cmd.strip()}`\n\nMachine: {machine_line(args.device)}\n\n"
        + "\n".join(parts)
        + f"\nTotal benchmark time {time.perf_counter() - t0:.0f} s.\n"
    )
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
