"""Incremental reconstruction benchmark: popesfm vs pycolmap's own SIFT pipeline, same images, same run.

For each object-centric set (synthetic, DTU scan24 / scan37 with masks, lego; ``lego-ring``: lego views
within 15-45 degrees of elevation, see ``datasets.prepare_lego``) it runs

* ``popesfm``: ``reconstruct`` with the object masks given (``--masks``) and the true intrinsics,
  default matcher; ``popesfm-detector``: the same without masks (the product path: the detector finds the
  object in every view and segments the prompt);
* ``colmap-sift``: ``pycolmap.extract_features`` (SIFT, the same masks as ``mask_path``, the same fixed
  intrinsics) → ``match_exhaustive`` → ``incremental_mapping`` (the largest model is scored);
* ``identity``: the trivial baseline (every camera with the same rotation) for the pairwise metrics;

and reports registration rate, RRA / RTA @5 and @15 degrees, mAA@30 (AUC of max(rot, trans) error), mean
reprojection error and wall time.  Poses: ``cam_from_world`` (OpenCV) on both sides; the metrics are
gauge-free (relative poses of all pairs).  Writes a markdown table (``--out``) and a JSON file beside it.

    python -m pipelines.bench_reconstruct --sets synthetic,dtu24,dtu37,lego --views 12 --out /tmp/rb.md
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from popesfm.eval.reconstruction import evaluate_poses, poses_of

from .datasets import SETS, MultiViewSet, identity_poses, kstr, prepare_set

METHODS = ("popesfm", "popesfm-detector", "colmap", "identity")


def run_popesfm(s: MultiViewSet, work: Path, matcher: str | None, overrides: list[str], detector: bool = False) -> dict:
    from popesfm.config import apply_overrides
    from popesfm.sfm.config import ReconstructConfig
    from popesfm.sfm.pipeline import reconstruct
    from popesfm.sfm.run import ReconstructError

    cfg = ReconstructConfig()
    if matcher:
        cfg.models.matcher = matcher
    apply_overrides(cfg, overrides)
    out = work / ("popesfm-detector" if detector else "popesfm")
    label = f"popesfm ({cfg.models.matcher}{', detector' if detector else ''})"
    t = time.time()
    try:
        res = reconstruct(
            s.images,
            s.prompt,
            out,
            cfg,
            intrinsics=kstr(s.K),
            prompt_intrinsics=kstr(s.prompt_K),
            masks=None if detector else s.masks,
            overwrite=True,
        )
    except ReconstructError as exc:
        return {"method": label, "error": str(exc), "seconds": time.time() - t, "registered": 0}
    sec = time.time() - t
    ev = evaluate_poses(poses_of(res.reconstruction), s.gt)
    ev.update(
        {
            "method": label,
            "seconds": sec,
            "reproj": res.report["totals"]["mean_reprojection_error"],
            "points": res.report["totals"]["points"],
            "stage_seconds": res.report["totals"].get("stage_seconds", {}),
        }
    )
    return ev


def colmap_sift_mapping(db: Path, images: Path, names: list[str], reader_options, sparse: Path) -> dict:
    """pycolmap's own pipeline, the baseline of every reconstruction benchmark: SIFT extraction (one camera,
    ``reader_options`` carry the true intrinsics and the mask folder), exhaustive matching, incremental
    mapping with the intrinsics held fixed. Returns pycolmap's reconstructions (possibly empty)."""
    import pycolmap

    pycolmap.extract_features(
        db,
        images,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader_options,
        device=pycolmap.Device.cpu,
    )
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    return pycolmap.incremental_mapping(db, images, sparse, opts)


def run_colmap(s: MultiViewSet, work: Path, use_masks: bool = True) -> dict:
    import pycolmap

    out = work / "colmap"
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    db = out / "database.db"
    t = time.time()
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = "PINHOLE"
    ro.camera_params = ",".join(f"{v:.6f}" for v in (s.K[0, 0], s.K[1, 1], s.K[0, 2], s.K[1, 2]))
    if use_masks:
        # COLMAP reads the mask of image NAME from mask_path/NAME.png (0 = ignore)
        mdir = out / "masks"
        mdir.mkdir()
        for m in s.masks.glob("*.png"):
            if m.name != "prompt.png":
                shutil.copy(m, mdir / (m.name + ".png"))
        ro.mask_path = str(mdir)
    names = sorted(p.name for p in s.images.iterdir())
    recs = colmap_sift_mapping(db, s.images, names, ro, out / "sparse")
    sec = time.time() - t
    if not recs:
        return {"method": "colmap-sift", "registered": 0, "seconds": sec, "error": "no model"}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    ev = evaluate_poses(poses_of(rec), s.gt)
    ev.update(
        {
            "method": "colmap-sift" + (" (masks)" if use_masks else ""),
            "seconds": sec,
            "reproj": rec.compute_mean_reprojection_error(),
            "points": rec.num_points3D(),
            "models": len(recs),
        }
    )
    return ev


def run_identity(s: MultiViewSet) -> dict:
    ev = evaluate_poses(identity_poses(s.gt), s.gt)
    ev.update({"method": "identity rotation (GT centres)", "seconds": 0.0})
    return ev


def fmt_row(set_name: str, r: dict) -> str:
    if "error" in r and r.get("registered", 0) == 0:
        n = len(r.get("gt", [])) or "-"
        return f"| {set_name} | {r['method']} | 0/{n} | failed: {r['error'][:60]} | | | | | {r['seconds']:.0f} |"
    return (
        f"| {set_name} | {r['method']} | {r['registered']}/{r['views']} | {r['RRA@5']:.3f} | {r['RTA@5']:.3f} | "
        f"{r['RRA@15']:.3f} | {r['RTA@15']:.3f} | {r['mAA@30']:.3f} | "
        f"{r.get('reproj', float('nan')):.2f} | {r['seconds']:.0f} |"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", default="synthetic,dtu24,dtu37,lego", help=f"comma list of {', '.join(SETS)}")
    ap.add_argument("--views", type=int, default=12, help="views of the real sets")
    ap.add_argument("--synthetic-views", type=int, default=24, help="views of the synthetic set")
    ap.add_argument(
        "--methods",
        default="popesfm,colmap,identity",
        help=f"comma list of {', '.join(METHODS)} (popesfm: GT masks given)",
    )
    ap.add_argument("--matcher", default=None, help="popesfm's matcher (default: the reconstruction's)")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="popesfm config override (repeatable)",
    )
    ap.add_argument("--work", default="/tmp/popesfm_bench_reconstruct")
    ap.add_argument("--out", default="/tmp/popesfm_bench_reconstruct/results.md")
    args = ap.parse_args(argv)
    work = Path(args.work)
    rows, results = [], []
    names = [n.strip() for n in args.sets.split(",") if n.strip()]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for name in names:
        if name not in SETS:
            ap.error(f"unknown set {name!r}; choose from {', '.join(SETS)}")
    for m in methods:
        if m not in METHODS:
            ap.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    for name in names:
        w = work / name
        s = prepare_set(
            name, w if name == "synthetic" else w / "data", views=args.views, synthetic_views=args.synthetic_views
        )
        for m in methods:
            print(f"[{name}] {m} ...", flush=True)
            if m in ("popesfm", "popesfm-detector"):
                r = run_popesfm(s, w, args.matcher, args.overrides, detector=m == "popesfm-detector")
            elif m == "colmap":
                r = run_colmap(s, w)
            else:
                r = run_identity(s)
            r["set"] = s.name
            results.append({k: v for k, v in r.items() if k != "rot_err_aligned"})
            rows.append(fmt_row(s.name, r))
            print(rows[-1], flush=True)
    head = (
        "| set | method | registered | RRA@5 | RTA@5 | RRA@15 | RTA@15 | mAA@30 | reproj px | seconds |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    table = head + "\n" + "\n".join(rows)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(table + "\n")
    Path(args.out).with_suffix(".json").write_text(json.dumps(results, indent=1, default=float))
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
