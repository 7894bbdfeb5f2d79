"""Which views of a set can be linked by right matches at all: every pair matched, checked against GT.

For a multi-view set with ground truth (``pipelines.datasets``: lego, lego-ring, dtu24, dtu37, synthetic) every
pair of its views is matched on the object crops exactly as the reconstruction matches them
(``sfm.matching.match_views``, GT masks, the mapper's crop size and enlargement), and each pair reports
the GT relative rotation, the matches, the fundamental-matrix RANSAC inliers (OpenCV MAGSAC, 4 px) and how
many of those inliers agree with the GT epipolar geometry (Sampson distance < 3 px).  A pair is "right"
when at least ``--min-right`` of its inliers agree with GT and they are the majority, "wrong" when it has
that many inliers and most disagree (mirror or repeated-structure matches), and the views are grouped
into the connected components of the right pairs: views in different components cannot be placed
relative to each other by any method built on these correspondences, whatever its pair selection.
The prompt is one of the nodes (its crop K and mask), as in the reconstruction, where it is paired with
every view; each pair also reports the relative rotation the essential matrix gives (``relative_pose`` with
the defaults) and its error against GT, so a "wrong" pair shows what pose it would put in the model.

    python -m pipelines.bench_pairs --set lego --matcher xfeat --out /tmp/pairs_lego_xfeat.md
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from .datasets import SETS, prepare_set


def _components(nodes: list[str], edges: list[tuple[str, str]]) -> list[list[str]]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    idx = {n: k for k, n in enumerate(nodes)}
    a = [idx[e[0]] for e in edges]
    b = [idx[e[1]] for e in edges]
    _, label = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(len(nodes),) * 2), directed=False)
    groups = [sorted(n for n in nodes if label[idx[n]] == g) for g in set(label)]
    return sorted(groups, key=lambda g: (-len(g), g))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", default="lego", choices=SETS, help="the multi-view set")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--matcher", default="xfeat")
    ap.add_argument("--min-right", type=int, default=30, help="GT-consistent inliers for a right pair")
    ap.add_argument("--no-prompt", action="store_true", help="pairs of the views only, without the prompt")
    ap.add_argument(
        "--rotations",
        type=int,
        default=None,
        help="in-plane rotation search angles (default: the mapper's mapper.rotation_search; 1 = upright)",
    )
    ap.add_argument("--work", default="/tmp/popesfm_bench_pairs")
    ap.add_argument("--out", default=None, help="markdown report (default: WORK/SET_MATCHER.md)")
    args = ap.parse_args(argv)

    from scipy.spatial.transform import Rotation

    from popesfm.crop import mask_box
    from popesfm.eval.metrics import relative_pose
    from popesfm.geometry.epipolar import sampson_error
    from popesfm.geometry.rotations import rotation_angle_deg
    from popesfm.geometry.twoview import relative_pose as estimate_relative_pose
    from popesfm.models.matchers import build_matcher
    from popesfm.sfm.config import MapperConfig, ReconstructConfig
    from popesfm.sfm.matching import match_views
    from popesfm.sfm.views import View

    work = Path(args.work) / args.set
    s = prepare_set(args.set, work, views=args.views)
    names = sorted(s.gt) + ([] if args.no_prompt else ["prompt.png"])
    gt = dict(s.gt, **({} if args.no_prompt else {"prompt.png": s.prompt_gt}))
    mc = MapperConfig()
    rotations = mc.rotation_search if args.rotations is None else args.rotations
    models = ReconstructConfig().models
    kp = models.max_keypoints if args.matcher == models.matcher else None
    matcher = build_matcher(args.matcher, **({"max_keypoints": kp} if kp else {}))

    views = []
    for n in names:
        path = s.prompt if n == "prompt.png" else s.images / n
        img = cv2.imread(str(path))
        m = cv2.imread(str(s.root / "masks" / n), cv2.IMREAD_GRAYSCALE) > 0
        views.append(
            View(
                n,
                path,
                img.shape[1],
                img.shape[0],
                s.prompt_K if n == "prompt.png" else s.K,
                is_prompt=n == "prompt.png",
                mask_path=s.root / "masks" / n,
                box=mask_box(m),
            )
        )
    rows = []
    t0 = time.time()
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            R, t = relative_pose(gt[names[a]], gt[names[b]])  # X_b = R X_a + t
            m = match_views(
                matcher, views[a], views[b], cache_dir=None, **dict(mc.match_options(), rotations=rotations)
            )
            n_in = n_gt = 0
            est_err = None
            if len(m) >= 8:
                try:
                    _, inl = cv2.findFundamentalMat(m.kpts0, m.kpts1, cv2.USAC_MAGSAC, 4.0, 0.999, 10000)
                except cv2.error:
                    inl = None
                if inl is not None:
                    inl = inl.ravel() > 0
                    n_in = int(inl.sum())
                    # GT epipolar geometry (K and keypoints both in COLMAP pixels)
                    n_gt = int((sampson_error(m.kpts0[inl], m.kpts1[inl], views[a].K, views[b].K, R, t) < 3.0).sum())
                pose = estimate_relative_pose(m.kpts0, m.kpts1, views[a].K, views[b].K)
                if pose.R is not None:
                    est_err = rotation_angle_deg(pose.R @ R.T)
            rows.append(
                {
                    "a": names[a],
                    "b": names[b],
                    "gt_rotation": float(np.degrees(Rotation.from_matrix(R).magnitude())),
                    "matches": len(m),
                    "inliers": n_in,
                    "gt_inliers": n_gt,
                    "pose_error": est_err,
                    "rotation": m.rotation,
                }
            )
            print(
                f"{names[a]} {names[b]} GT {rows[-1]['gt_rotation']:6.1f} deg  matches {len(m):4d}  "
                f"inliers {n_in:4d}  agreeing with GT {n_gt:4d}  essential's rotation error "
                + ("-" if est_err is None else f"{est_err:.1f}")
                + f"  turned {m.rotation:.0f}",
                flush=True,
            )
    secs = time.time() - t0

    def right(r):
        return r["gt_inliers"] >= args.min_right and 2 * r["gt_inliers"] >= r["inliers"]

    def wrong(r):
        return r["inliers"] >= args.min_right and 2 * r["gt_inliers"] < r["inliers"]

    comps = _components(names, [(r["a"], r["b"]) for r in rows if right(r)])
    nearest = {n: min(r["gt_rotation"] for r in rows if n in (r["a"], r["b"])) for n in names}
    lines = [
        f"## {s.name}: {len(names)} views, {len(rows)} pairs, matcher {args.matcher}, rotation search "
        f"{rotations} ({secs:.0f} s; {sum(r['rotation'] != 0 for r in rows)} pairs matched turned)",
        "",
        "| GT rotation | pairs | right | wrong (most inliers disagree with GT) |",
        "|---|---|---|---|",
    ]
    for lo, hi in [(0, 40), (40, 50), (50, 60), (60, 90), (90, 181)]:
        r = [x for x in rows if lo <= x["gt_rotation"] < hi]
        lines.append(f"| [{lo}, {hi}) | {len(r)} | {sum(map(right, r))} | {sum(map(wrong, r))} |")
    lines += [
        "",
        f"Components of the right pairs (>= {args.min_right} inliers agreeing with GT): "
        + "; ".join("{" + ", ".join(c) + "}" for c in comps),
        "",
        "Nearest other view (GT rotation, degrees): " + ", ".join(f"{n} {nearest[n]:.0f}" for n in names),
        "",
    ]
    bad = [r for r in rows if wrong(r)]
    if bad:
        lines += [
            "Wrong pairs (the pose their matches give):",
            "",
            "| pair | GT rotation ° | inliers | agreeing with GT | essential's rotation error ° |",
            "|---|---|---|---|---|",
        ]
        lines += [
            f"| {r['a']} - {r['b']} | {r['gt_rotation']:.0f} | {r['inliers']} | {r['gt_inliers']} | "
            + ("-" if r["pose_error"] is None else f"{r['pose_error']:.0f}")
            + " |"
            for r in bad
        ]
        lines.append("")
    out = Path(args.out) if args.out else Path(args.work) / f"{args.set}_{args.matcher}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    out.with_suffix(".json").write_text(
        json.dumps(
            {"set": s.name, "matcher": args.matcher, "rotations": rotations, "rows": rows, "components": comps},
            indent=1,
        )
    )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
