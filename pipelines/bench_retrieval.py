"""Retrieval descriptors on real LM-O (scene 000002): which global descriptor finds the prompted object?

Protocol (fixed seed):
* a pool of ``--frames`` frames; for each of the 8 objects, ``--prompts`` prompt frames and ``--targets``
  target frames from the pool in which the object has visib_fract >= 0.7, all prompt x target pairs;
* prompt = frame a cropped to the object's ``bbox_visib`` enlarged by 30 %; its mask = MobileSAM's mask for
  that box (the "masked" variants use it, the "box" variants do not);
* candidates in frame b = every annotated instance (its ``bbox_visib``, mask = MobileSAM's box-prompt mask)
  plus up to ``--distractors`` MobileSAM automatic proposals that overlap no annotated box (IoU < 0.3):
  desk, benchvise, cables;
* a descriptor ranks the candidates by cosine similarity to the prompt; top-1 accuracy and top-3 recall
  (K = 3 as POPE), per object and overall, beside chance (1 / #candidates, 3 / #candidates).

Candidates are described as the detector does: ``embed_regions(frame, masks, boxes)`` (crop of the box
enlarged 30 %; ``sam-pool`` pools the full frame's MobileSAM embedding instead), the prompt with
``embed([crop], [mask])``. Combinations ``a+b`` average the parts' cosines.

Usage::

    python -m pipelines.bench_retrieval --out /tmp/bench_retrieval.md
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from .datasets import LMO, OBJECTS, box_iou_matrix, load_lmo


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=LMO, help="the LM-O folder (../shared/data/lmo)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=20, help="size of the frame pool")
    ap.add_argument("--prompts", type=int, default=3, help="prompt frames per object")
    ap.add_argument("--targets", type=int, default=4, help="target frames per object")
    ap.add_argument("--distractors", type=int, default=8, help="background proposals per target frame")
    ap.add_argument("--grid", type=int, default=6, help="points per side of the distractor proposals")
    ap.add_argument("--sam-scales", default="128", help="sam-pool: longest side of the pasted prompt crop")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)

    from popesfm.models.describe import (
        ColorTextureDescriptor,
        DescriptorParams,
        DiskPoolDescriptor,
        SamPoolDescriptor,
        crop_box,
        enlarge_box,
    )
    from popesfm.models.segment import SegmenterParams
    from popesfm.models.segmenters import build_segmenter

    data = load_lmo(args.data)
    rng = np.random.default_rng(args.seed)
    pool = sorted(
        int(i) for i in rng.choice(sorted(data.instances), size=min(args.frames, len(data.instances)), replace=False)
    )

    # pairs: per object, prompt frames x target frames, disjoint, from the pool
    pairs = []  # (obj, frame a, frame b)
    for obj in OBJECTS:
        ok = [f for f in pool if any(g.obj_id == obj and g.visib_fract >= 0.7 for g in data.instances[f].values())]
        ok = list(rng.permutation(ok))
        pa, pb = ok[: args.prompts], ok[args.prompts : args.prompts + args.targets]
        pairs += [(obj, int(a), int(b)) for a in pa for b in pb]
    prompt_keys = sorted({(a, obj) for obj, a, _ in pairs})
    target_frames = sorted({b for _, _, b in pairs})
    frames = sorted({a for a, _ in prompt_keys} | set(target_frames))
    print(f"{len(pairs)} pairs, {len(prompt_keys)} prompts, {len(target_frames)} target frames", flush=True)

    # distractor proposals: the settings of the measured run (docs/benchmarks.md), not the current defaults
    seg = build_segmenter(
        "mobilesam",
        params=SegmenterParams(
            input_long_side=640,
            points_per_side=args.grid,
            pred_iou_thresh=0.8,
            stability_score_thresh=0.85,
            max_proposals=60,
            embedding_cache=2,
        ),
    )
    dparams = DescriptorParams()
    color = ColorTextureDescriptor(dparams)
    colour_only = ColorTextureDescriptor(DescriptorParams(texture_weight=0.0), name="hsv")
    disk = DiskPoolDescriptor("cpu", dparams)
    scales = [int(s) for s in args.sam_scales.split(",") if s]
    sams = {s: SamPoolDescriptor(seg, DescriptorParams(sam_crop_long_side=s)) for s in scales}
    region_descs = {"color": color, "hsv": colour_only, "disk-pool": disk}
    for tw in (0.25, 0.75):
        region_descs[f"color-tex{tw}"] = ColorTextureDescriptor(DescriptorParams(texture_weight=tw), name=f"tex{tw}")
    box_variants = ("color", "hsv")  # unmasked variants evaluated for these (disk-pool's box variant: see docs)

    times = defaultdict(list)  # descriptor -> seconds per embedding
    cand = {}  # frame -> dict(obj_ids, descs{variant: (n, D)})
    prompt = {}  # (frame, obj) -> {variant: (D,)}
    t_start = time.perf_counter()
    for f in frames:
        img = data.rgb(f)
        insts = list(data.instances[f].values())
        t0 = time.perf_counter()
        seg.set_image(img)
        times["mobilesam encode (shared with proposals)"].append(time.perf_counter() - t0)
        gt_boxes = np.array([g.box_visib for g in insts])
        gt_masks = [seg.segment(img, box=b, multimask=False).mask for b in gt_boxes]
        if f in target_frames:
            props = seg.propose(img)
            bg = []
            for p in props:
                if (
                    box_iou_matrix(p.box[None], gt_boxes).max() < 0.3
                    and 300 <= p.area <= 0.2 * img.shape[0] * img.shape[1]
                ):
                    bg.append(p)
                if len(bg) >= args.distractors:
                    break
            boxes = list(gt_boxes) + [p.box for p in bg]
            masks = gt_masks + [p.mask for p in bg]
            ids = [g.obj_id for g in insts] + [0] * len(bg)
            d = {}
            for name, desc in region_descs.items():
                t0 = time.perf_counter()
                d[name + "/masked"] = desc.embed_regions(img, masks, boxes)
                times[name].append((time.perf_counter() - t0) / len(boxes))
                if name in box_variants:
                    d[name + "/box"] = desc.embed_regions(img, None, boxes)
            s0 = sams[scales[0]]
            t0 = time.perf_counter()
            d["sam-pool/masked"] = s0.embed_regions(img, masks, boxes)
            times["sam-pool (region, embedding cached)"].append((time.perf_counter() - t0) / len(boxes))
            d["sam-pool/box"] = s0.embed_regions(img, [None] * len(boxes), boxes)
            cand[f] = {"ids": ids, "d": d, "n_bg": len(bg)}
        for obj in {o for (a, o) in prompt_keys if a == f}:
            j = [g.obj_id for g in insts].index(obj)
            crop, cmask = crop_box(img, enlarge_box(gt_boxes[j], 0.3), gt_masks[j])
            pd = {}
            for name, desc in region_descs.items():
                pd[name + "/masked"] = desc.embed([crop], [cmask])[0]
                if name in box_variants:
                    pd[name + "/box"] = desc.embed([crop])[0]
            # upper bound for sam-pool: the prompt pooled from its own full frame like the candidates
            # (only possible when the prompt is given as a box in a full image)
            pd["sam-frame/masked"] = sams[scales[0]].embed_regions(img, [gt_masks[j]])[0]
            pd["sam-frame/box"] = sams[scales[0]].embed_regions(img, [None], [gt_boxes[j]])[0]
            for s, sd in sams.items():
                # what sd.embed([crop], [mask]) does, pooling the masked and the unmasked crop from one pass
                t0 = time.perf_counter()
                canvas, cm = sd._canvas(crop, cmask)
                _, whole = sd._canvas(crop, None)
                pm, pb = sd.embed_regions(canvas, [cm, whole])
                times[f"sam-pool (prompt crop, 1 encoder pass, {s} px)"].append(time.perf_counter() - t0)
                pd[f"sam-pool@{s}/masked"], pd[f"sam-pool@{s}/box"] = pm, pb
            prompt[(f, obj)] = pd
        print(f"  frame {f} done ({time.perf_counter() - t_start:.0f} s)", flush=True)

    # variants: (label, prompt key per part, candidate key per part)
    def single(name, mode):
        return [(f"{name}/{mode}", f"{name}/{mode}")]

    variants: dict[str, list[tuple[str, str]]] = {}
    for mode in ("masked", "box"):
        for name in region_descs:
            if mode == "masked" or name in box_variants:
                variants[f"{name} ({mode})"] = single(name, mode)
        for s in scales:
            variants[f"sam-pool, prompt crop pasted at {s} px ({mode})"] = [
                (f"sam-pool@{s}/{mode}", f"sam-pool/{mode}")
            ]
        variants[f"sam-pool, prompt pooled from its full frame ({mode})"] = [(f"sam-frame/{mode}", f"sam-pool/{mode}")]
    s_best = scales[0]
    for mode in ("masked",):
        c = ("color/" + mode, "color/" + mode)
        dk = ("disk-pool/" + mode, "disk-pool/" + mode)
        sp = (f"sam-pool@{s_best}/{mode}", f"sam-pool/{mode}")
        variants[f"color+sam-pool ({mode})"] = [c, sp]
        variants[f"color+disk-pool ({mode})"] = [c, dk]
        variants[f"disk-pool+sam-pool ({mode})"] = [dk, sp]
        variants[f"color+disk-pool+sam-pool ({mode})"] = [c, dk, sp]
        variants[f"color+sam-pool from full frame ({mode})"] = [c, ("sam-frame/" + mode, "sam-pool/" + mode)]

    results = {}
    for label, parts in variants.items():
        per = defaultdict(lambda: [0, 0, 0, 0.0, 0.0])  # obj -> [n, top1, top3, chance1, chance3]
        for obj, a, b in pairs:
            cd = cand[b]
            sim = np.zeros(len(cd["ids"]))
            for pk, ck in parts:
                sim += cd["d"][ck] @ prompt[(a, obj)][pk]
            order = np.argsort(-sim, kind="stable")
            ranked = [cd["ids"][i] for i in order]
            n = len(ranked)
            for key in (obj, "all"):
                r = per[key]
                r[0] += 1
                r[1] += ranked[0] == obj
                r[2] += obj in ranked[:3]
                r[3] += 1.0 / n
                r[4] += min(3, n) / n
        results[label] = per

    n_cand = np.mean([len(cand[b]["ids"]) for _, _, b in pairs])
    n_bg = np.mean([cand[b]["n_bg"] for _, _, b in pairs])
    lines = [
        f"LM-O scene 000002, {len(pairs)} pairs (8 objects x {args.prompts} prompts x {args.targets} targets, "
        f"pool of {len(pool)} frames, seed {args.seed}); {n_cand:.1f} candidates per target frame on average "
        f"({n_bg:.1f} background proposals).",
        "",
        "| descriptor | top-1 | top-3 | " + " | ".join(f"{OBJECTS[o]} top-1" for o in OBJECTS) + " |",
        "|---|---|---|" + "---|" * len(OBJECTS),
    ]
    ch = next(iter(results.values()))["all"]
    lines.append(
        f"| chance | {ch[3] / ch[0]:.3f} | {ch[4] / ch[0]:.3f} | "
        + " | ".join(
            f"{next(iter(results.values()))[o][3] / max(next(iter(results.values()))[o][0], 1):.2f}" for o in OBJECTS
        )
        + " |"
    )
    for label, per in sorted(results.items(), key=lambda kv: -kv[1]["all"][1]):
        a = per["all"]
        lines.append(
            f"| {label} | {a[1] / a[0]:.3f} | {a[2] / a[0]:.3f} | "
            + " | ".join(f"{per[o][1] / max(per[o][0], 1):.2f}" for o in OBJECTS)
            + " |"
        )
    lines += ["", "| seconds per embedding (median, wall, shared CPU) | s |", "|---|---|"]
    for k, v in times.items():
        lines.append(f"| {k} | {np.median(v):.4f} |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
