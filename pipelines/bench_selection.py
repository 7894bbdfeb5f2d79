"""How the detector chooses the object among its proposals, on photo sets taken of one object.

Per view of each set the detector runs once with the paper's re-rank (``select="rerank"``: the top 3 of
the global retrieval matched against the prompt, best criterion wins, the winner's mask grown by SAM), and
the same proposals are scored by the other rules, so every rule sees identical proposals:

* ``rerank``: the paper's re-rank (the pose task's choice);
* ``global``: the top 1 of the global retrieval (the paper's global-only ablation);
* ``subject``: the reconstruction's detector (``select="subject"``, run a second time on the view: the
  proposals are recomputed, the table says in how many views they differ): among the top 3 of the
  retrieval plus SAM's mask for their union box (when it resembles the prompt at least as much), the
  largest area per distance of the centroid from the image centre, a mask that surrounds another
  candidate excluded (``popesfm.detect.subject.choose_subject``); ``subject without union``: the same on the
  top 3 alone;
* ``largest`` / ``central``: the largest / the most central of the top 3 (the two halves of ``subject``);
* ``best proposal``: the proposal closest to the GT mask (the best any rule could do among the proposals;
  the union candidate of ``subject`` is not one of them).

A view counts as right when the chosen mask's IoU with the GT object mask exceeds 0.5.  Sets: synthetic
scenes (``popesfm.synthetic``, seeds ``--seeds``, ``--views`` views around the object), DTU scan24 /
scan37 and lego (``../shared/data``; skipped when absent), each with the prompt and GT masks of
``pipelines.datasets``.  Also the seconds per view of the re-rank (matching + mask growth), the time the
subject rule saves.

    python -m pipelines.bench_selection --seeds 0,1,2,3,4,5 --sets dtu24,dtu37,lego --out /tmp/sel.md
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from .datasets import SHARED, prepare_set, prepare_synthetic

RULES = ("rerank", "global", "subject", "subject without union", "largest", "central", "best proposal")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / max(float((a | b).sum()), 1.0)


def evaluate_set(
    name: str,
    images: Path,
    masks: Path,
    prompt: Path,
    K: np.ndarray | None,
    prompt_K: np.ndarray | None,
    models,
    top_k: int = 3,
) -> dict:
    """Per view: the GT-mask IoU of each rule's choice (see the module docstring)."""
    from popesfm.detect import DetectConfig, Detector
    from popesfm.detect.subject import centre_distance, choose_subject
    from popesfm.io import load_image, load_mask

    class _Keeping(Detector):  # keeps the proposals of the last call for the other rules
        def _proposals(self, pc, target, seconds):
            self.last = super()._proposals(pc, target, seconds)
            return self.last

    det = _Keeping(models, DetectConfig(select="rerank", top_k=top_k))
    subject = _Keeping(models, DetectConfig(select="subject", top_k=top_k))  # the reconstruction's detector
    p_img, p_alpha = load_image(prompt, with_alpha=True)
    p_mask = p_alpha
    if p_mask is None and (masks / "prompt.png").is_file():
        p_mask = load_mask(masks / "prompt.png")
    pc = det.prepare_prompt(p_img, prompt_K, p_mask)
    views, rerank_s = [], 0.0
    for f in sorted(images.glob("*.png")):
        img, gt = load_image(f), load_mask(masks / f.name)
        d = det.detect(p_img, p_mask, img, K_prompt=prompt_K, K_target=K, prompt=pc)
        rerank_s += d.seconds.get("rerank", 0.0) + d.seconds.get("refine", 0.0)
        props = det.last
        if not props:
            views.append({"name": f.name, **{r: 0.0 for r in RULES}})
            continue
        glob = np.array([r["global"] for r in d.proposals])
        top = [int(i) for i in np.argsort(-glob)[:top_k]]
        ds = subject.detect(p_img, p_mask, img, K_prompt=prompt_K, K_target=K, prompt=pc, matches=False)
        same = len(subject.last) == len(props) and all(
            np.array_equal(a.mask, b.mask) for a, b in zip(subject.last, props)
        )
        pick = {
            "global": top[0],
            "subject without union": top[choose_subject([props[i].mask for i in top])[0]],
            "largest": max(top, key=lambda i: float(props[i].mask.sum())),
            "central": min(top, key=lambda i: centre_distance(props[i].mask)),
        }
        row = {
            "name": f.name,
            "rerank": _iou(d.mask, gt) if d.mask is not None else 0.0,
            "rerank_criterion": float(d.score),
            "subject": _iou(ds.mask, gt) if ds.mask is not None else 0.0,
            "union_chosen": bool(ds.ok and "union_of" in ds.proposals[ds.chosen]),
            "same_proposals": same,
        }
        row.update({r: _iou(props[i].mask, gt) for r, i in pick.items()})
        row["best proposal"] = max(_iou(p.mask, gt) for p in props)
        views.append(row)
        print(f"  {name} {f.name}: " + " ".join(f"{r} {row[r]:.2f}" for r in RULES), flush=True)
    return {
        "set": name,
        "views": views,
        "rerank_seconds_per_view": rerank_s / max(len(views), 1),
        "union_chosen": sum(v.get("union_chosen", False) for v in views),
        "different_proposals": sum(not v.get("same_proposals", True) for v in views),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4,5", help="synthetic scene seeds ('' = none)")
    ap.add_argument("--views", type=int, default=12, help="views per synthetic scene")
    ap.add_argument("--sets", default="dtu24,dtu37,lego", help="real sets (dtu24, dtu37, lego, lego-ring; '' = none)")
    ap.add_argument("--work", default="/tmp/bench_selection")
    ap.add_argument("--out", default=None, help="markdown table (a JSON file with every view beside it)")
    args = ap.parse_args(argv)

    from popesfm.models.loading import load_models
    from popesfm.sfm.config import ReconstructConfig

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    models = load_models(ReconstructConfig().models, eager=False)  # the reconstruction's models
    results = []
    t0 = time.time()
    for seed in [int(s) for s in args.seeds.split(",") if s.strip()]:
        s = prepare_synthetic(work / f"synthetic{args.views}_s{seed}", views=args.views, seed=seed)
        results.append(evaluate_set(f"synthetic seed {seed}", s.images, s.masks, s.prompt, s.K, s.prompt_K, models))
    for name in [s.strip() for s in args.sets.split(",") if s.strip()]:
        if not SHARED.is_dir():
            print(f"skipping {name}: {SHARED} is absent")
            continue
        s = prepare_set(name, work / name)
        results.append(evaluate_set(name, s.images, s.masks, s.prompt, s.K, s.prompt_K, models))

    head = (
        "| set | views | "
        + " | ".join(f"{r} IoU > 0.5" for r in RULES)
        + " | re-rank s / view |\n|---|---|"
        + "---|" * len(RULES)
        + "---|"
    )
    lines = [head]
    tot = {r: 0 for r in RULES}
    n_all = 0
    for res in results:
        v = res["views"]
        n_all += len(v)
        cells = []
        for r in RULES:
            k = sum(x[r] > 0.5 for x in v)
            tot[r] += k
            cells.append(f"{k}/{len(v)} ({np.mean([x[r] for x in v]):.2f})")
        lines.append(f"| {res['set']} | {len(v)} | " + " | ".join(cells) + f" | {res['rerank_seconds_per_view']:.2f} |")
    lines.append(f"| **all** | {n_all} | " + " | ".join(f"**{tot[r]}/{n_all}**" for r in RULES) + " | |")
    diff = sum(r["different_proposals"] for r in results)
    table = "\n".join(lines) + (
        f"\n\n(cells: views right, mean IoU in brackets; the union candidate chosen in "
        f"{sum(r['union_chosen'] for r in results)} views; the subject detector's own run "
        f"proposed differently from the re-rank's in {diff} views; {time.time() - t0:.0f} s)\n"
    )
    print(table)
    if args.out:
        Path(args.out).write_text(table)
        Path(args.out).with_suffix(".json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
