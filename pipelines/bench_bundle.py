"""Bundle adjustment: popesfm's GTSAM BA vs ``pycolmap.bundle_adjustment`` (Ceres) on the same problems.

Problems (``popesfm.synthetic.make_synthetic_problem``, seeded): N cameras on a band around a unit
sphere of points (object-centric; a point is seen where its normal faces the camera), one shared
SIMPLE_RADIAL camera (f = 600 px, k = -0.03, 640x480), observation noise 0.5 px, 2 % of the observations
moved 15-40 px (outliers); the start perturbs every pose but image 1's by 1 deg / 5 % of the camera distance
and every point by 0.02 (sphere radius 1).  Both solvers get a copy of the same start, the same Huber loss
(2 px) and the same parameters (poses + points; intrinsics fixed).  GTSAM: gauge = image 1 fixed + one
point coordinate (popesfm's default); pycolmap: its own default gauge.

Reported per problem and solver (errors measured the same way for all rows, in pixels, over all
observations): wall seconds, RMSE (outliers included), median error, RMSE of the inlier observations, the
mean relative rotation error over all image pairs (deg; gauge-free) and the camera-centre error after a
Sim(3) alignment to ground truth (% of the camera distance).  "start" is the trivial baseline (no BA), and
"ground truth" the error of the exact model on the noisy observations (the noise floor).

Usage (writes the markdown table to --out and prints it)::

    python -m pipelines.bench_bundle --out out/bench_bundle.md
    python -m pipelines.bench_bundle --problems 20x2000,80x4000 --seeds 0,1
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from itertools import combinations
from pathlib import Path

import numpy as np
import pycolmap

from popesfm.eval.metrics import ate
from popesfm.geometry.bundle import BundleConfig, bundle_adjust
from popesfm.geometry.observations import gather_observations, observation_errors
from popesfm.synthetic import make_synthetic_problem

from .datasets import ROOT

RADIUS = 4.0


def measure(rec: pycolmap.Reconstruction, prob) -> dict[str, float]:
    obs = gather_observations(rec)
    err, _ = observation_errors(rec, obs)
    out = np.array([(i, k) in prob.outliers for i, k in zip(obs.image_ids.tolist(), obs.point2D_idx.tolist())])
    ids = sorted(prob.gt.reg_image_ids())
    est = {i: rec.image(i).cam_from_world() for i in ids}
    gt = {i: prob.gt.image(i).cam_from_world() for i in ids}
    rel = []
    for a, b in combinations(ids, 2):
        r_est = est[b].rotation * est[a].rotation.inverse()
        r_gt = gt[b].rotation * gt[a].rotation.inverse()
        rel.append(np.degrees(r_est.angle_to(r_gt)))
    c_est = np.array([rec.image(i).projection_center() for i in ids])
    c_gt = np.array([prob.gt.image(i).projection_center() for i in ids])
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "median": float(np.median(err)),
        "inlier_rmse": float(np.sqrt(np.mean(err[~out] ** 2))),
        "rel_rot_deg": float(np.mean(rel)),
        "centre_pct": 100.0 * ate(c_est, c_gt)["rmse"] / RADIUS,
    }


def run_gtsam(rec, huber: float, max_iter: int) -> tuple[float, str]:
    rep = bundle_adjust(rec, fixed_image_ids=[1], config=BundleConfig(huber_px=huber, max_iterations=max_iter))
    return rep.seconds, f"{rep.iterations} it"


def run_pycolmap(rec, huber: float, max_iter: int) -> tuple[float, str]:
    opt = pycolmap.BundleAdjustmentOptions()
    opt.print_summary = False
    opt.refine_focal_length = False
    opt.refine_principal_point = False
    opt.refine_extra_params = False
    opt.ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    opt.ceres.loss_function_scale = huber
    opt.ceres.solver_options.max_num_iterations = max_iter
    t0 = time.perf_counter()
    pycolmap.bundle_adjustment(rec, opt)
    return time.perf_counter() - t0, ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", default="20x2000,80x4000", help="comma list of IMAGESxPOINTS")
    ap.add_argument("--seeds", default="0", help="comma list of seeds (one problem per seed)")
    ap.add_argument("--huber", type=float, default=2.0, help="Huber threshold (px), both solvers")
    ap.add_argument("--max-iterations", type=int, default=50, help="both solvers")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_bundle.md")
    args = ap.parse_args(argv)

    rows = []
    for spec in args.problems.split(","):
        n_img, n_pts = (int(v) for v in spec.lower().split("x"))
        for seed in (int(s) for s in args.seeds.split(",")):
            prob = make_synthetic_problem(
                num_images=n_img, num_points=n_pts, noise_px=0.5, outlier_fraction=0.02, seed=seed
            )
            n_obs = prob.rec.compute_num_observations()
            label = f"{n_img} cams, {prob.rec.num_points3D()} pts, {n_obs} obs (seed {seed})"
            rows.append((label, "ground truth (noise floor)", float("nan"), "", measure(prob.gt, prob)))
            rows.append((label, "start (no BA)", float("nan"), "", measure(prob.rec, prob)))
            for name, fn in (("GTSAM (popesfm)", run_gtsam), ("pycolmap.bundle_adjustment (Ceres)", run_pycolmap)):
                rec = pycolmap.Reconstruction(prob.rec)
                sec, note = fn(rec, args.huber, args.max_iterations)
                rows.append((label, name, sec, note, measure(rec, prob)))
                print(f"{label} | {name}: {sec:.2f} s {note}", file=sys.stderr, flush=True)

    head = (
        "| problem | solver | seconds | RMSE px | median px | inlier RMSE px | rel. rotation err deg "
        "| centre err % |\n|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for label, name, sec, note, m in rows:
        s = "—" if np.isnan(sec) else (f"{sec:.2f}" + (f" ({note})" if note else ""))
        lines.append(
            f"| {label} | {name} | {s} | {m['rmse']:.3f} | {m['median']:.3f} | {m['inlier_rmse']:.3f} "
            f"| {m['rel_rot_deg']:.4f} | {m['centre_pct']:.3f} |"
        )
    from importlib.metadata import version

    machine = f"{platform.machine()}, {__import__('os').cpu_count()} CPUs, Python {platform.python_version()}"
    text = (
        f"Command: `python -m pipelines.bench_bundle --problems {args.problems} --seeds {args.seeds} "
        f"--huber {args.huber:g} --max-iterations {args.max_iterations}`  \n"
        f"pycolmap {pycolmap.__version__}, gtsam {version('gtsam')}; {machine}\n\n" + "\n".join(lines) + "\n"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
