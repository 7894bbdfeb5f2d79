"""Peak memory of ``popesfm reconstruct`` against the number of views (docs/benchmarks.md, "Memory and scale").

For each N a synthetic scene (``popesfm.synthetic``, seed 0, N views rendered at ``--render`` and upscaled
to ``--size`` with their GT masks, so that the images are large while rendering stays cheap) is
reconstructed by the real CLI in a fresh subprocess (GT masks instead of detection, ``--intrinsics`` from
the ground truth, default models). Measured: the child's peak RSS (``ru_maxrss`` of a wrapper process
that runs only it), RSS sampled every 0.25 s with the stage it was in (from OUT/report.json), wall seconds,
and the decoded pixel data of the views (N x W x H x 3 bytes). A run that exceeds ``--budget`` seconds is
stopped with SIGTERM (the CLI's interrupt: the checkpoint stays valid) and reported as capped, with the
stage it reached.

Usage::

    python -m pipelines.bench_memory --views 20,80,200 --out out/bench_memory.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

_WRAPPER = """
import resource, subprocess, sys
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)
print(p.pid, flush=True)
rc = p.wait()
print(rc, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, flush=True)
"""


def make_scene(root: Path, n: int, render: tuple[int, int], size: tuple[int, int]) -> dict:
    import cv2

    from popesfm.synthetic import SceneConfig, generate_scene, load_gt

    if not (root / "gt.json").is_file():
        generate_scene(
            root,
            SceneConfig(views=n, seed=0, width=render[0], height=render[1], elevation_deg=(20, 50)),
            overwrite=True,
        )
        gt = load_gt(root)
        for im in gt["images"]:
            for path, interp in (
                (root / "images" / im["name"], cv2.INTER_CUBIC),
                (root / im["mask"], cv2.INTER_NEAREST),
            ):
                img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                cv2.imwrite(str(path), cv2.resize(img, size, interpolation=interp))
    gt = load_gt(root)
    s = size[0] / render[0]
    K = np.asarray(gt["images"][0]["K"], float)
    K[:2] *= s
    return {"gt": gt, "K": K, "Kp": np.asarray(gt["prompt"]["K"], float)}


def measure(scene: Path, out: Path, K, Kp, extra: list[str], budget: float) -> dict:
    fmt = lambda K: f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"  # noqa: E731
    shutil.rmtree(out, ignore_errors=True)
    cmd = [
        sys.executable,
        "-m",
        "popesfm",
        "reconstruct",
        str(scene / "images"),
        "--prompt",
        str(scene / "prompt.png"),
        "--out",
        str(out),
        "--masks",
        str(scene / "gt_masks"),
        "--quiet",
        "--intrinsics",
        fmt(K),
        "--prompt-intrinsics",
        fmt(Kp),
        *extra,
    ]
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    t0 = time.time()
    w = subprocess.Popen([sys.executable, "-c", _WRAPPER, *cmd], stdout=subprocess.PIPE, text=True, env=env)
    pid = int(w.stdout.readline())
    import psutil

    child = psutil.Process(pid)
    samples, capped = [], False
    while w.poll() is None:
        try:
            rss = child.memory_info().rss
        except psutil.NoSuchProcess:
            break
        try:
            stage = json.loads((out / "report.json").read_text()).get("stage", "")
        except (OSError, ValueError):
            stage = "start"
        samples.append((round(time.time() - t0, 2), rss, stage))
        if not capped and time.time() - t0 > budget:
            child.send_signal(signal.SIGTERM)
            capped = True
        time.sleep(0.25)
    rc, maxrss_kb = (int(v) for v in w.stdout.read().split()[-2:])
    seconds = time.time() - t0
    rep = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
    by_stage: dict[str, int] = {}
    for _, rss, st in samples:
        key = st.split(" ")[0] if st else "start"
        by_stage[key] = max(by_stage.get(key, 0), rss)
    return {
        "rc": rc,
        "peak_rss_mb": round(maxrss_kb / 1024, 1),
        "seconds": round(seconds, 1),
        "capped": capped,
        "stage_reached": rep.get("stage", ""),
        "registered": rep.get("totals", {}).get("registered"),
        "pairs": rep.get("pairs"),
        "points": rep.get("totals", {}).get("points"),
        "peak_rss_mb_by_stage": {k: round(v / 2**20, 1) for k, v in by_stage.items()},
        "rss_mb_samples": [(t, round(r / 2**20, 1), st) for t, r, st in samples[:: max(1, len(samples) // 400)]],
        "stage_seconds": rep.get("totals", {}).get("stage_seconds", {}),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", default="20,80,200")
    ap.add_argument("--render", default="320x240", help="render size of the synthetic views")
    ap.add_argument("--size", default="960x720", help="size the views are upscaled to (the measured input)")
    ap.add_argument("--work", default="out/bench_memory", help="scenes and outputs")
    ap.add_argument("--budget", type=float, default=1500.0, help="seconds per run before SIGTERM")
    ap.add_argument("--set", dest="overrides", action="append", default=["mapper.num_neighbors=2"])
    ap.add_argument("--out", default="out/bench_memory.json")
    a = ap.parse_args(argv)
    render = tuple(int(v) for v in a.render.split("x"))
    size = tuple(int(v) for v in a.size.split("x"))
    work = Path(a.work)
    rows = []
    for n in [int(v) for v in a.views.split(",")]:
        sc = work / f"scene_{n}"
        t = time.time()
        s = make_scene(sc, n, render, size)
        print(f"scene {n}: {time.time() - t:.0f} s", flush=True)
        extra = [x for o in a.overrides for x in ("--set", o)]
        r = measure(sc, work / f"out_{n}", s["K"], s["Kp"], extra, a.budget)
        r.update(
            {
                "views": n,
                "pixel_data_mb": round(n * size[0] * size[1] * 3 / 2**20, 1),
                "image_files_mb": round(sum(p.stat().st_size for p in (sc / "images").iterdir()) / 2**20, 1),
            }
        )
        rows.append(r)
        print(json.dumps({k: v for k, v in r.items() if k != "rss_mb_samples"}), flush=True)
    info = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{round(os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30)} GiB",
        "date": time.strftime("%Y-%m-%d"),
        "size": a.size,
        "render": a.render,
        "overrides": a.overrides,
        "rows": rows,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(info, indent=1))
    print("| views | pixel data (MB) | peak RSS (MB) | stage reached | registered | pairs | seconds |")
    for r in rows:
        print(
            f"| {r['views']} | {r['pixel_data_mb']} | {r['peak_rss_mb']} | {r['stage_reached']}"
            f"{' (capped)' if r['capped'] else ''} | {r['registered']} | {r['pairs']} | {r['seconds']} |"
        )


if __name__ == "__main__":
    raise SystemExit(main())
