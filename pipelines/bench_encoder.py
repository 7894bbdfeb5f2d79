"""MobileSAM's image encoder on SAM's 1024 canvas: where its time goes, and the stem crop against SAM's forward.

For each frame (LM-O frames from ../shared/data when present, else synthetic 640x480 views) the image is
resized and padded as the segmenter does (input long side 512), then

* per-layer seconds of SAM's own forward (``patch_embed``, ``layers[0..3]``, neck), the median over frames;
* the whole encoder with the stem crop off (``SegmenterParams(stem_margin=0)``: SAM's forward) and on
  (the default), each timed per frame, and the largest absolute difference of their embeddings relative to
  the embedding's largest value (0 means the same to the bit).

    python pipelines/bench_encoder.py --frames 8 --out /tmp/encoder.md
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def frames(n: int, work: Path) -> list[tuple[str, np.ndarray]]:
    from popesfm.io import load_image

    rgb = sorted((SHARED / "lmo" / "test" / "000002" / "rgb").glob("*"))
    if rgb:
        picks = [rgb[int(i)] for i in np.linspace(0, len(rgb) - 1, n)]
        return [(p.name, load_image(p)) for p in picks]
    from popesfm.synthetic import SceneConfig, generate_scene, load_gt

    scene = work / "scene"
    if not (scene / "gt.json").is_file():
        generate_scene(scene, SceneConfig(views=n, seed=0), overwrite=True)
    return [(im["name"], load_image(scene / "images" / im["name"])) for im in load_gt(scene)["images"][:n]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--work", default="/tmp/popesfm_bench_encoder")
    ap.add_argument("--out", default=None, help="markdown file to write")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    from popesfm.config import ModelConfig
    from popesfm.models import segment as S

    cpu = ModelConfig(device="cpu")
    whole = S.build_segmenter("mobilesam", cpu, params=S.SegmenterParams(stem_margin=0))
    crop = S.build_segmenter("mobilesam", cpu, params=S.SegmenterParams())
    enc = whole.model.image_encoder
    parts = ["patch_embed"] + [f"layers[{i}]" for i in range(len(enc.layers))] + ["neck"]
    per_layer: list[list[float]] = []
    rows = []
    shots = frames(args.frames, Path(args.work))
    whole._encode(shots[0][1])  # warm-up (first-call allocations)
    crop._encode(shots[0][1])
    for name, img in shots:
        h, w = img.shape[:2]
        nh, nw = S.preprocess_shape(h, w, whole._long_side)
        x = torch.as_tensor(whole._resize.apply_image(img)).permute(2, 0, 1).contiguous()[None].float()
        with torch.inference_mode():
            x = whole.model.preprocess(x)
            ts, t = [], time.perf_counter()
            y = enc.patch_embed(x)
            ts.append(time.perf_counter() - t)
            for layer in enc.layers:
                t = time.perf_counter()
                y = layer(y)
                ts.append(time.perf_counter() - t)
            t = time.perf_counter()
            b, _, c = y.shape
            enc.neck(y.view(b, 64, 64, c).permute(0, 3, 1, 2))
            ts.append(time.perf_counter() - t)
        per_layer.append(ts)
        a, bb = whole._encode(img), crop._encode(img)
        diff = float((a.features - bb.features).abs().max()) / float(a.features.abs().max())
        rows.append((name, f"{w}x{h}", (nw, nh), a.seconds, bb.seconds, diff))
        print(f"{name}: whole {a.seconds:.2f} s, stem crop {bb.seconds:.2f} s, max rel diff {diff:.1e}", flush=True)
    med = np.median(np.array(per_layer), axis=0)
    lines = [f"MobileSAM encoder, 1024 canvas, input long side {whole._long_side}, {len(shots)} frames, "
             f"load average {os.getloadavg()[0]:.1f}", "",
             "| part | median s | share |", "|---|---|---|"]
    lines += [f"| {p} | {v:.3f} | {v / med.sum():.0%} |" for p, v in zip(parts, med)]
    lines += ["", "| frame | size | resized | whole canvas s | stem crop s | max rel. difference |", "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {s} | {r[0]}x{r[1]} | {ta:.2f} | {tb:.2f} | {d:.1e} |" for n, s, r, ta, tb, d in rows]
    ta, tb = np.mean([r[3] for r in rows]), np.mean([r[4] for r in rows])
    lines += [f"| **mean** | | | **{ta:.2f}** | **{tb:.2f}** | max {max(r[5] for r in rows):.1e} |"]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
