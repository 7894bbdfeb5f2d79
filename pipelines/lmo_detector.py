"""Where does POPE's detector lose the object on LM-O?  Proposal recall, retrieval rank and re-rank choice.

For each pair of ``pipelines/lmo.py``'s protocol (the prompt crop of frame a, the full frame b) the default
detector runs once and the script records: whether any proposal covers the object (box IoU with GT
``bbox_visib`` > 0.5: the segmenter's recall), the global-retrieval rank of the best such proposal (is it in
the re-ranked top-K?), whether the re-rank's winner before the mask refinement is right, and whether the
final (refined) box is right.  ``--set detect.top_k=10`` etc. compare settings on the same pairs.

Example::

    python -m pipelines.lmo_detector --protocol paper --out out/lmo_detector.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .datasets import SHARED, box_iou, load_lmo, make_pairs, prompt_crop


def run(data_root: Path, protocol: str, overrides: list[str], log=print) -> list[dict]:
    from popesfm.config import apply_overrides
    from popesfm.detect import Detector
    from popesfm.io import load_image
    from popesfm.pose import PoseConfig, load_models

    data = load_lmo(data_root / "lmo")
    cfg = PoseConfig()
    apply_overrides(cfg, overrides)
    det = Detector(load_models(cfg), cfg.detect)
    rows = []
    t0 = time.perf_counter()
    for pair in make_pairs(data, protocol, 1, None, seed=0):
        crop = prompt_crop(data, pair)
        d = det.detect(crop.image, None, load_image(data.image_path(pair.frame_b)), crop.K, data.K[pair.frame_b])
        props = d.proposals or []
        ious = [box_iou(np.asarray(p["box"]), pair.box_b) for p in props]
        order = sorted(range(len(props)), key=lambda j: -props[j]["global"])
        good = [j for j in range(len(props)) if ious[j] > 0.5]
        reranked = [j for j, p in enumerate(props) if p["criterion"] is not None]
        winner = max(reranked, key=lambda j: props[j]["criterion"]) if reranked else None
        rows.append(
            {
                "id": pair.id,
                "obj": pair.obj_id,
                "proposals": len(props),
                "covered": bool(good),
                "gt_rank": min(order.index(j) for j in good) if good else None,
                "winner_right": winner is not None and ious[winner] > 0.5,
                "final_right": d.box is not None and box_iou(d.box, pair.box_b) > 0.5,
                "criteria": [(order.index(j), float(props[j]["criterion"]), round(ious[j], 3)) for j in reranked],
                "seconds": round(float(d.seconds.get("total", 0.0)), 2),
            }
        )
        r = rows[-1]
        log(
            f"{pair.id}: {r['proposals']} proposals, covered {r['covered']}, GT rank {r['gt_rank']}, "
            f"winner right {r['winner_right']}, final right {r['final_right']} ({time.perf_counter() - t0:.0f} s)"
        )
    return rows


def table(rows: list[dict], top_k: int, title: str) -> str:
    n = len(rows)
    cov = np.mean([r["covered"] for r in rows])
    ranks = [r["gt_rank"] for r in rows]
    in_k = np.mean([rk is not None and rk < top_k for rk in ranks])
    in_10 = np.mean([rk is not None and rk < 10 for rk in ranks])
    top1 = np.mean([rk == 0 for rk in ranks])
    win = np.mean([r["winner_right"] for r in rows])

    def win_at(k: int) -> float:  # the winner had only the k best retrieved been re-ranked
        right = []
        for r in rows:
            c = [x for x in r["criteria"] if x[0] < k]
            right.append(bool(c) and max(c, key=lambda x: x[1])[2] > 0.5)
        return float(np.mean(right))

    fewer = [k for k in (1, 3) if k < top_k]
    fin = np.mean([r["final_right"] for r in rows])
    props = np.mean([r["proposals"] for r in rows])
    return "\n".join(
        [
            f"**{title}**, {n} pairs, {props:.1f} proposals per frame",
            "",
            f"| object covered by a proposal | GT retrieved top-1 | GT in the re-ranked top-{top_k} | GT in top-10 | "
            "re-rank winner right | final box right (after refinement) |",
            "|---|---|---|---|---|---|",
            f"| {cov:.2f} | {top1:.2f} | {in_k:.2f} | {in_10:.2f} | {win:.2f} | {fin:.2f} |",
            "",
        ]
        + (
            [
                "Had only the k best retrieved been re-ranked (same criteria): "
                + ", ".join(f"k={k}: winner right {win_at(k):.2f}" for k in fewer),
                "",
            ]
            if fewer
            else []
        )
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(SHARED))
    ap.add_argument("--protocol", default="paper")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--out", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--from-json", default=None, help="only rebuild the table from an earlier run's --json")
    args = ap.parse_args(argv)
    if not (Path(args.data) / "lmo").is_dir():
        print(f"error: no LM-O data under {args.data}", file=sys.stderr)
        return 2
    from popesfm.config import apply_overrides
    from popesfm.pose import PoseConfig

    cfg = PoseConfig()
    apply_overrides(cfg, args.overrides)
    if args.from_json:
        rows = json.loads(Path(args.from_json).read_text())
    else:
        rows = run(Path(args.data), args.protocol, args.overrides, log=lambda s: print(s, flush=True))
    text = table(rows, cfg.detect.top_k, f"{args.protocol} protocol, overrides: {args.overrides or 'none'}")
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    if args.json and not args.from_json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
