"""Segmentation proposals on real LM-O frames: recall of the visible annotated objects vs seconds per frame.

Recall: an annotated instance (visib_fract >= --min-visib) counts as found when some proposal's box has
IoU > 0.5 with its ``bbox_visib``. Trivial baseline on the same frames: a sliding-window "proposer" that
returns the same number of boxes as the proposer, placed on a regular grid of square boxes at three scales
(what a detector with no image content would propose).

Also times ``set_image`` (the encoder) and one point / box prompt decode.

Usage (writes the markdown table to --out and prints it)::

    python -m pipelines.bench_segment --frames 8 --out /tmp/bench_segment.md
    python -m pipelines.bench_segment --settings "1024:16,640:12:skip" --frames 4
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from .datasets import LMO, box_iou_matrix, load_lmo


def grid_boxes(h: int, w: int, n: int) -> np.ndarray:
    """``n`` content-free square boxes on regular grids at three sizes (the trivial baseline)."""
    out = []
    per = max(1, n // 3)
    for side in (48, 96, 160):
        k = max(1, int(round(np.sqrt(per * w / h))))
        m = max(1, int(np.ceil(per / k)))
        xs = (np.arange(k) + 0.5) * w / k
        ys = (np.arange(m) + 0.5) * h / m
        for y in ys:
            for x in xs:
                out.append([x - side / 2, y - side / 2, x + side / 2, y + side / 2])
    return np.array(out[:n] if len(out) >= n else out, float).reshape(-1, 4)


_KEYS = {
    "iou": ("pred_iou_thresh", float),
    "stab": ("stability_score_thresh", float),
    "max": ("max_proposals", int),
    "bs": ("points_per_batch", int),
    "canvas": ("encoder_canvas", int),
    "stem": ("stem_margin", int),
}


def parse_settings(text: str) -> list[dict]:
    """Items "L:n[:skip][:single][:iou=X][:stab=X][:max=N][:canvas=N][:stem=N]" separated by commas,
    e.g. "1024:16,640:12:skip"; unspecified keys take the SegmenterParams defaults."""
    out = []
    for item in text.split(","):
        parts = item.strip().split(":")
        s = {
            "input_long_side": int(parts[0]),
            "points_per_side": int(parts[1]),
            "skip_covered": "skip" in parts[2:],
            "multimask": "single" not in parts[2:],
        }
        for extra in parts[2:]:
            if "=" in extra:
                k, v = extra.split("=", 1)
                name, typ = _KEYS[k]
                s[name] = typ(v)
        out.append(s)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=LMO, help="the LM-O folder (../shared/data/lmo)")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--settings", default="1024:16,1024:12,1024:8,640:16,640:12,640:8,640:16:skip,512:16")
    ap.add_argument("--segmenter", default="mobilesam")
    ap.add_argument("--top", type=int, default=30, help="also report the recall of the best TOP proposals")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)

    import torch

    from popesfm.models.segment import SegmenterParams
    from popesfm.models.segmenters import build_segmenter

    data = load_lmo(args.data)
    rng = np.random.default_rng(args.seed)
    ids = sorted(
        int(i) for i in rng.choice(sorted(data.instances), size=min(args.frames, len(data.instances)), replace=False)
    )
    images = {i: data.rgb(i) for i in ids}
    gts = {
        i: np.array([g.box_visib for g in data.instances[i].values() if g.visib_fract >= args.min_visib]) for i in ids
    }
    n_gt = sum(len(v) for v in gts.values())
    print(
        f"frames {ids}; {n_gt} visible instances (visib_fract >= {args.min_visib}); "
        f"torch threads {torch.get_num_threads()}",
        flush=True,
    )

    rows = []
    for s in parse_settings(args.settings):
        params = SegmenterParams(**s)
        seg = build_segmenter(args.segmenter, params=params)
        found = 0
        found_top = 0
        base_found = 0
        n_props, t_enc, t_dec, n_prompts, c_enc, c_dec = [], [], [], [], [], []
        for i in ids:
            img = images[i]
            seg.clear_cache()
            t0, c0 = time.perf_counter(), time.process_time()
            seg.set_image(img)
            t_enc.append(time.perf_counter() - t0)
            c_enc.append(time.process_time() - c0)
            t0, c0 = time.perf_counter(), time.process_time()
            props = seg.propose(img)
            t_dec.append(time.perf_counter() - t0)
            c_dec.append(time.process_time() - c0)
            n_prompts.append(seg.last_timing.get("prompts", 0))
            n_props.append(len(props))
            boxes = np.array([p.box for p in props]).reshape(-1, 4)
            if len(gts[i]):
                if len(boxes):
                    found += int((box_iou_matrix(gts[i], boxes).max(1) > 0.5).sum())
                    found_top += int((box_iou_matrix(gts[i], boxes[: args.top]).max(1) > 0.5).sum())
                base = grid_boxes(*img.shape[:2], max(1, len(props)))
                base_found += int((box_iou_matrix(gts[i], base).max(1) > 0.5).sum())
            print(
                f"  {s} frame {i}: {len(props)} proposals, encode {t_enc[-1]:.2f}s, propose {t_dec[-1]:.2f}s",
                flush=True,
            )
        # single prompt decodes on the last frame (embedding cached)
        g = gts[ids[-1]][0] if len(gts[ids[-1]]) else np.array([100, 100, 200, 200.0])
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(3):
            seg.segment(images[ids[-1]], points=np.array([[(g[0] + g[2]) / 2, (g[1] + g[3]) / 2]]))
        t_pt, c_pt = (time.perf_counter() - t0) / 3, (time.process_time() - c0) / 3
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(3):
            seg.segment(images[ids[-1]], box=g, multimask=False)
        t_box, c_box = (time.perf_counter() - t0) / 3, (time.process_time() - c0) / 3
        rows.append(
            {
                "setting": s,
                "recall": found / max(n_gt, 1),
                "baseline": base_found / max(n_gt, 1),
                "recall_top": found_top / max(n_gt, 1),
                "point_cpu": c_pt,
                "box_cpu": c_box,
                "proposals": float(np.mean(n_props)),
                "prompts": float(np.mean(n_prompts)),
                "encode": float(np.median(t_enc)),
                "propose": float(np.median(t_dec)),
                "encode_cpu": float(np.median(c_enc)),
                "propose_cpu": float(np.median(c_dec)),
                "point": t_pt,
                "box": t_box,
            }
        )
        print(rows[-1], flush=True)

    lines = [
        f"MobileSAM proposals ({args.segmenter}) on {len(ids)} LM-O frames ({ids}), {n_gt} instances with "
        f"visib_fract >= {args.min_visib}; found = a proposal box with IoU > 0.5 against bbox_visib.",
        "",
        "Times are medians per frame: wall seconds (inflated when the CPU is shared) and process CPU "
        "seconds (all threads; / number of threads ~ wall time on an idle machine).",
        "",
        f"| input long side | grid | options | prompts decoded | proposals | recall | recall of the best "
        f"{args.top} | grid-box baseline | encode wall / cpu s | propose wall / cpu s | total cpu s/frame "
        "| point prompt wall / cpu s | box prompt wall / cpu s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    from popesfm.models.segment import SegmenterParams as _P

    dflt = _P()
    for r in rows:
        s = r["setting"]
        opts = [k for k, v in (("skip covered", s["skip_covered"]), ("single mask", not s["multimask"])) if v]
        for key, (name, _) in _KEYS.items():
            if name in s and s[name] != getattr(dflt, name):
                opts.append(f"{key}={s[name]}")
        lines.append(
            f"| {s['input_long_side']} | {s['points_per_side']}x{s['points_per_side']} "
            f"| {', '.join(opts) or '-'} "
            f"| {r['prompts']:.0f} | {r['proposals']:.1f} | {r['recall']:.2f} | {r['recall_top']:.2f} "
            f"| {r['baseline']:.2f} "
            f"| {r['encode']:.2f} / {r['encode_cpu']:.2f} | {r['propose']:.2f} / {r['propose_cpu']:.2f} "
            f"| {r['encode_cpu'] + r['propose_cpu']:.2f} | {r['point']:.3f} / {r['point_cpu']:.3f} "
            f"| {r['box']:.3f} / {r['box_cpu']:.3f} |"
        )
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
