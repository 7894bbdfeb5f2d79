"""Scaling of the incremental reconstruction with the number of views (synthetic scenes, 640x480).

For each N (default 10, 20, 40, 80) a synthetic object-centric scene (``popesfm.synthetic``, seed 0 or ``--seeds``,
cameras evenly around the object) is reconstructed with the default models and the true intrinsics, and the report's
timings are split into

* per added view: (PnP registration + triangulation + local bundle adjustment) / registered views: the
  mapper's per-view work, which must stay flat in N;
* global BA: every ``global_ba_every`` views and at the end (grows with the model, by design);
* matching per view (the pair graph is linear in N: prompt + k neighbours + sequential neighbours);
* detection per view (only with ``--detector``);

plus wall time, the process's CPU seconds (all threads; on a shared machine CPU / cores is closer to what an
idle machine's wall time would be than the wall time), the load average, registered views and the accuracy
against the ground truth (RRA@5, median rotation error after alignment) beside the trivial baseline (every
camera with the same rotation). ``--masks`` (default) gives the GT object masks (the detector is out of the
timing); ``--detector`` runs the product path (the default: the detector finds the object), as for the "40
views in <= 5 minutes" target.

    python -m pipelines.bench_scaling --views 10,20,40,80 --out /tmp/scaling.md
    python -m pipelines.bench_scaling --views 40 --detector --out /tmp/scaling40.md
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from popesfm.eval.reconstruction import evaluate_poses, poses_of

from .datasets import identity_poses, kstr, prepare_synthetic


def split_seconds(report: dict) -> dict:
    st = report["totals"].get("stage_seconds", {})
    bas = report.get("bundle", [])
    local = sum(b["seconds"] for b in bas if b["stage"].startswith("local"))
    glob = sum(b["seconds"] for b in bas if b["stage"].startswith("global"))
    reg = max(1, report["totals"]["registered"])
    n = max(1, report["totals"]["views"])
    per_view = (st.get("register", 0.0) + st.get("triangulate", 0.0) + local) / reg
    return {
        "per_added_view": per_view,
        "register": st.get("register", 0.0),
        "triangulate": st.get("triangulate", 0.0),
        "local_ba": local,
        "global_ba": glob,
        "n_global_ba": sum(1 for b in bas if b["stage"].startswith("global")),
        "match": st.get("match", 0.0),
        "match_per_view": st.get("match", 0.0) / n,
        "detect": st.get("detect", 0.0),
        "detect_per_view": st.get("detect", 0.0) / n,
        "describe": st.get("describe", 0.0),
        "verify": st.get("verify", 0.0),
        "pairs": report.get("pairs", 0),
    }


def mask_coverage(out: Path, gt_masks: Path) -> dict[str, dict[str, float]]:
    """Per view: ``coverage`` = the fraction of its GT object mask that the mask in ``out/masks`` (the
    detector's) covers, ``iou`` = their intersection over union (0 for a view without a mask)."""
    from popesfm.io import load_mask

    cov = {}
    for g in sorted(Path(gt_masks).glob("*.png")):
        if g.name == "prompt.png":
            continue
        m = Path(out) / "masks" / g.name
        gm = load_mask(g)
        dm = load_mask(m) if m.is_file() else np.zeros_like(gm)
        inter = float((gm & dm).sum())
        cov[g.name] = {"coverage": inter / max(float(gm.sum()), 1.0), "iou": inter / max(float((gm | dm).sum()), 1.0)}
    return cov


def coverage_line(cov: dict[str, dict[str, float]]) -> str:
    c = np.array([v["coverage"] for v in cov.values()])
    u = np.array([v["iou"] for v in cov.values()])
    return (
        (
            f"detector masks vs GT: {int((c < 0.8).sum())} of {len(c)} cover < 80 % of the object, "
            f"{int((c < 0.5).sum())} < 50 % (min {c.min():.2f}, median {np.median(c):.2f}); "
            f"IoU > 0.5: {int((u > 0.5).sum())}, > 0.8: {int((u > 0.8).sum())}, mean {u.mean():.2f}"
        )
        if len(c)
        else ""
    )


def contact_sheet(
    out: Path, scene: Path, cov: dict, png: Path, tile: tuple[int, int] = (240, 180), cols: int = 5
) -> None:
    """The prompt, then every view with its detector mask (red tint) and the GT object outline (green),
    labelled with the view's status, its re-rank criterion and the mask's IoU with the GT."""
    import cv2

    from popesfm.io import load_image, load_mask
    from popesfm.sfm.state import read_report

    rep = {v["name"]: v for v in read_report(out)["views"]}
    tiles = []
    p = load_image(scene / "prompt.png")
    tiles.append(cv2.resize(p, tile, interpolation=cv2.INTER_AREA))
    cv2.putText(tiles[0], "prompt", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    for name, q in cov.items():
        img = load_image(scene / "images" / name).copy()
        m = out / "masks" / name
        if m.is_file():
            dm = load_mask(m)
            img[dm] = (0.5 * img[dm] + np.array([127, 0, 0])).astype(np.uint8)
        gm = load_mask(scene / "masks" / name).astype(np.uint8)
        cs, _ = cv2.findContours(gm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, cs, -1, (0, 255, 0), 2)
        t = cv2.resize(img, tile, interpolation=cv2.INTER_AREA)
        v = rep.get(name, {})
        label = f"{name} {v.get('status', '?')[:4]} c{v.get('detection', {}).get('score', 0.0):.2f} IoU {q['iou']:.2f}"
        cv2.rectangle(t, (0, 0), (tile[0], 20), (0, 0, 0), -1)
        cv2.putText(t, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(t)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    sheet = np.vstack([np.hstack(tiles[i : i + cols]) for i in range(0, len(tiles), cols)])
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])


def mask_cell(cov: dict | None) -> str:
    if not cov:
        return "-"
    u = np.array([v["iou"] for v in cov.values()])
    return f"{int((u > 0.5).sum())}/{len(u)}"


def _tag(scene_seed: int) -> str:
    """Folder-name suffix of a scene seed; seed 0 keeps the names of runs from before ``--seeds``."""
    return "" if scene_seed == 0 else f"_s{scene_seed}"


def run(
    n: int, work: Path, detector: bool, overrides: list[str], seed: Path | None = None, scene_seed: int = 0
) -> dict:
    from popesfm.config import apply_overrides
    from popesfm.sfm.config import ReconstructConfig
    from popesfm.sfm.pipeline import reconstruct

    tag = _tag(scene_seed)
    s = prepare_synthetic(work / f"scene{n}{tag}", views=n, seed=scene_seed)
    cfg = ReconstructConfig()
    apply_overrides(cfg, overrides)
    out = work / f"out{n}{tag}{'_det' if detector else ''}"
    cached = False
    if seed is not None and (seed / "cache").is_dir():  # reuse an earlier run's detections / matches
        import shutil

        shutil.rmtree(out, ignore_errors=True)
        (out / "cache").mkdir(parents=True)
        for sub in ("matches", "detections"):
            if (seed / "cache" / sub).is_dir():
                shutil.copytree(seed / "cache" / sub, out / "cache" / sub)
        if (seed / "masks").is_dir():
            shutil.copytree(seed / "masks", out / "masks")
        cached = True
    t, c = time.time(), os.times()
    res = reconstruct(
        s.images,
        s.prompt,
        out,
        cfg,
        intrinsics=kstr(s.K),
        prompt_intrinsics=kstr(s.prompt_K),
        masks=None if detector else s.masks,
        overwrite=not cached,
        resume=cached,
    )
    wall = time.time() - t
    c1 = os.times()
    cpu = (c1.user - c.user) + (c1.system - c.system)  # this process's CPU seconds, all threads
    ev = evaluate_poses(poses_of(res.reconstruction), s.gt)
    base = evaluate_poses(identity_poses(s.gt), s.gt)
    r = {
        "n": n,
        "scene_seed": scene_seed,
        "detector": detector,
        "cached": cached,
        "wall": wall,
        "cpu": cpu,
        "load": os.getloadavg()[0],
        "registered": res.num_registered,
        "RRA@5": ev["RRA@5"],
        "rot_med": ev.get("rot_err_aligned_median", float("nan")),
        "identity_RRA@5": base["RRA@5"],
        "retry": res.report.get("retry", []),
        "completed_masks": {v["name"]: v["mask_completed"] for v in res.report["views"] if v.get("mask_completed")},
    }
    if detector:
        r["mask_coverage"] = mask_coverage(out, s.masks)
    r.update(split_seconds(res.report))
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", default="10,20,40,80", help="comma list of view counts N")
    ap.add_argument("--detector", action="store_true", help="no GT masks: the detector finds the object")
    ap.add_argument(
        "--seeds",
        default="0",
        help="comma-separated seeds of the synthetic scenes (object, "
        "texture, distractors, cameras); one row per N and seed",
    )
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="popesfm config override (repeatable)",
    )
    ap.add_argument(
        "--seed-from",
        default=None,
        help="folder with outN[_det]/ of an earlier run: reuse its "
        "cached detections and matches (the mapping is redone; detect / match times are then cached)",
    )
    ap.add_argument(
        "--coverage",
        default=None,
        metavar="OUT",
        help="only print how much of each GT mask the detector masks of an earlier run's OUT cover "
        "(GT masks from OUT/../sceneN[_sS]/scene/masks)",
    )
    ap.add_argument(
        "--sheet",
        default=None,
        metavar="PNG",
        help="with --coverage: also draw every view with its detector mask (red) and the GT outline "
        "(green), labelled with status, re-rank criterion and IoU, into PNG (.jpg: JPEG)",
    )
    ap.add_argument("--work", default="/tmp/popesfm_bench_scaling")
    ap.add_argument("--out", default="/tmp/popesfm_bench_scaling/results.md")
    args = ap.parse_args(argv)
    if args.coverage:
        out = Path(args.coverage)
        scene = "scene" + out.name[len("out") :].removesuffix("_det")  # outN[_sS][_det] -> sceneN[_sS]
        cov = mask_coverage(out, out.parent / scene / "scene" / "masks")
        print(coverage_line(cov))
        if args.sheet:
            contact_sheet(out, out.parent / scene / "scene", cov, Path(args.sheet))
            print(f"wrote {args.sheet}")
        return 0
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    work = Path(args.work)
    rows = [
        "| N | seed | masks | registered | RRA@5 (identity) | rot. err. median deg | wall s (CPU s, load) "
        "| per added view s (PnP + triangulation + local BA) | global BA s (count) | match s / view (pairs) "
        "| detect s / view | detector masks IoU > 0.5 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    results = []
    runs = [(int(n), int(sd)) for n in args.views.split(",") for sd in args.seeds.split(",")]
    for n, sd in runs:
        print(f"N = {n}, seed {sd} ...", flush=True)
        tag = _tag(sd)
        seed = None
        if args.seed_from:
            seed = Path(args.seed_from) / f"out{n}{tag}{'_det' if args.detector else ''}"
        r = run(n, work, args.detector, args.overrides, seed, scene_seed=sd)
        results.append(r)
        masks = ("detector" if args.detector else "GT") + (" (cached matches)" if r["cached"] else "")
        rows.append(
            f"| {n} | {sd} | {masks} | {r['registered']}/{n} | {r['RRA@5']:.3f} "
            f"({r['identity_RRA@5']:.3f}) | {r['rot_med']:.2f} | {r['wall']:.0f} ({r['cpu']:.0f}, {r['load']:.1f}) | "
            f"{r['per_added_view']:.2f} "
            f"({r['register']:.0f} + {r['triangulate']:.0f} + {r['local_ba']:.0f} s) | {r['global_ba']:.1f} "
            f"({r['n_global_ba']}) | {r['match_per_view']:.2f} ({r['pairs']}) | {r['detect_per_view']:.2f} | "
            f"{mask_cell(r.get('mask_coverage'))} |"
        )
        print(rows[-1], flush=True)
        if r.get("mask_coverage"):
            print(coverage_line(r["mask_coverage"]), flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text("\n".join(rows) + "\n")
        Path(args.out).with_suffix(".json").write_text(json.dumps(results, indent=1, default=float))
    if len(results) > 1:  # totals over the rows
        reg = sum(r["registered"] for r in results)
        tot = sum(r["n"] for r in results)
        rra = np.mean([r["RRA@5"] for r in results])
        covs = [r["mask_coverage"] for r in results if r.get("mask_coverage")]
        good = sum(int(v["iou"] > 0.5) for c in covs for v in c.values())
        nm = sum(len(c) for c in covs)
        rows.append(
            f"| all | {len(results)} runs | | {reg}/{tot} | mean {rra:.3f} | median of rows "
            f"{np.median([r['rot_med'] for r in results]):.2f} | {sum(r['wall'] for r in results):.0f} total | "
            f"| | | | {f'{good}/{nm}' if nm else '-'} |"
        )
        Path(args.out).write_text("\n".join(rows) + "\n")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
