"""Viewer overhead: what the live viewer costs the mapper.

Part 1 (always): time spent *inside* the observer calls the mapper makes, on a model of ``--points`` 3-D points
(every point seen by ``--views`` cameras), and the wall time of a simulated mapper loop (``--steps`` steps of
``--work-ms`` of pure-Python work holding the GIL, one ``on_stage`` + ``on_update`` per step).  Baselines on the
same model: the no-op observer, and a naive viewer that walks every point of the model in each ``on_update``
(what an unthrottled viewer copying per-point data would cost).

Part 2 (``--scene``): wall time of ``reconstruct`` on a synthetic scene with and without the live viewer (each
run from scratch into a fresh folder, ``--repeats`` times, alternating).

Usage (prints the markdown table and writes it to --out)::

    python -m pipelines.bench_viewer --out /tmp/bench_viewer.md
    python -m pipelines.bench_viewer --scene /tmp/scene8 --views 8 --repeats 2 --out /tmp/bench_viewer.md
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def build_model(n_views: int, n_points: int, seed: int = 0):
    """A pycolmap model: ``n_views`` cameras on a ring (cam_from_world, OpenCV axes) around a ball of points."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480))
    X = rng.normal(size=(n_points, 3)) * 0.3
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        C = 2.5 * np.array([np.sin(a), -0.2, -np.cos(a)])
        z = -C / np.linalg.norm(C)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(Rotation.from_matrix(R).as_quat()), -R @ C)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{i:03d}.png", keypoints=np.zeros((n_points, 2)), camera_id=1, image_id=i + 1), pose
        )
    col = rng.integers(0, 255, (n_points, 3), dtype=np.uint8)
    for j in range(n_points):
        track = pycolmap.Track()
        for i in range(n_views):
            track.add_element(i + 1, j)
        pid = rec.add_point3D(X[j], track, col[j])
        for i in range(n_views):
            rec.image(i + 1).set_point3D_for_point2D(j, pid)
    return rec


class NaiveObserver:
    """Walks every point in on_update (per-point xyz, colour, error, track length): the unthrottled baseline."""

    def on_start(self, view_names, prompt_name):
        pass

    def on_stage(self, view_name, stage, image=None, mask=None):
        pass

    def on_update(self, rec, report):
        from popesfm.viewer import points_from_reconstruction

        self.last = points_from_reconstruction(rec, with_attributes=True)

    def on_finish(self, report):
        pass


def _busy(ms: float) -> None:
    """Pure-Python work holding the GIL for ``ms`` milliseconds (the worst case for a viewer thread)."""
    t_end = time.perf_counter() + ms / 1e3
    x = 0
    while time.perf_counter() < t_end:
        x += 1


def simulate(observer, rec, steps: int, work_ms: float, n_views: int) -> dict:
    """A mapper loop: ``steps`` x (work, on_stage, on_update); returns wall and in-call times (s)."""
    report = {
        "version": 1,
        "images_dir": "/nonexistent",
        "prompt": {"name": "000.png", "path": "/nonexistent"},
        "views": [{"name": f"{i:03d}.png", "status": "registered", "reason": ""} for i in range(n_views)],
        "totals": {"registered": n_views, "views": n_views},
        "finished": False,
    }
    image = np.zeros((480, 640, 3), np.uint8)
    mask = np.zeros((480, 640), bool)
    observer.on_start([f"{i:03d}.png" for i in range(n_views)], "000.png")
    calls = []
    t0 = time.perf_counter()
    for s in range(steps):
        _busy(work_ms)
        t = time.perf_counter()
        observer.on_stage(f"{s % n_views:03d}.png", "pnp", image=image, mask=mask)
        observer.on_update(rec, report)
        calls.append(time.perf_counter() - t)
    t = time.perf_counter()
    observer.on_finish(dict(report, finished=True))
    finish = time.perf_counter() - t
    return {"wall": time.perf_counter() - t0, "calls": calls, "finish": finish}


def part1(args) -> list[str]:
    from popesfm.sfm.observer import ReconstructionObserver
    from popesfm.viewer import LiveViewer, ViewerConfig

    print(f"building a model with {args.points} points x {args.views} views ...", flush=True)
    rec = build_model(args.views, args.points)
    rows = []

    def row(name, res, extra=""):
        c = np.array(res["calls"]) * 1e3
        rows.append(
            f"| {name} | {np.median(c):.3f} | {c.mean():.2f} | {c.max():.1f} | {res['finish'] * 1e3:.1f} | "
            f"{res['wall']:.2f} | {extra} |"
        )

    base = simulate(ReconstructionObserver(), rec, args.steps, args.work_ms, args.views)
    row("no-op observer (baseline)", base, "")
    naive = simulate(NaiveObserver(), rec, args.steps, args.work_ms, args.views)
    row("naive: walk every point per update", naive, f"{100 * (naive['wall'] / base['wall'] - 1):+.1f} %")
    for label, attrs in (("LiveViewer, default", False), ("LiveViewer, track/error filter on", True)):
        with LiveViewer(port=0, config=ViewerConfig(), verbose=False) as v:
            v._need_attributes = attrs
            res = simulate(v, rec, args.steps, args.work_ms, args.views)
            v.wait_until_idle(60)
            caps = np.array(v.stats.capture_s) * 1e3
            note = (
                f"{100 * (res['wall'] / base['wall'] - 1):+.1f} %; {v.stats.captures} model copies, "
                f"{np.median(caps):.1f} ms each (median)"
            )
            row(label, res, note)
    # the single-capture cost in isolation (fast path / attribute path), mapper thread only
    import pycolmap

    from popesfm.viewer import camera_views_from_reconstruction, points_from_reconstruction

    t_copy, t_read, t_walk = [], [], []
    for _ in range(5):
        t = time.perf_counter()
        camera_views_from_reconstruction(rec)
        cp = pycolmap.Reconstruction(rec)
        t_copy.append(time.perf_counter() - t)
        t = time.perf_counter()
        points_from_reconstruction(cp, with_attributes=False)
        t_read.append(time.perf_counter() - t)
        t = time.perf_counter()
        points_from_reconstruction(cp, with_attributes=True)
        t_walk.append(time.perf_counter() - t)
    ms = lambda a: f"{1e3 * statistics.median(a):.1f}"  # noqa: E731
    head = [
        f"Model: {args.points:,} points, {args.views} cameras, {args.points * args.views:,} observations. "
        f"Loop: {args.steps} steps of {args.work_ms:g} ms pure-Python work + on_stage(640x480 image, mask) "
        "+ on_update.",
        "",
        "| observer | in-call median (ms) | in-call mean (ms) | in-call max (ms) | on_finish (ms) | loop wall (s) "
        "| overhead vs no-op |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"One model copy in the mapper thread: cameras + C++ model copy {ms(t_copy)} ms; its points read in the "
        f"viewer thread in {ms(t_read)} ms (xyz, colour), {ms(t_walk)} ms with the attributes (filters on).",
    ]
    return head


def part2(args) -> list[str]:
    from popesfm.sfm.config import ReconstructConfig
    from popesfm.sfm.observer import CompositeObserver
    from popesfm.sfm.pipeline import reconstruct
    from popesfm.synthetic import SceneConfig, generate_scene, load_gt
    from popesfm.viewer import LiveViewer

    scene = Path(args.scene)
    if not (scene / "gt.json").is_file():
        generate_scene(scene, SceneConfig(views=args.views, seed=args.seed))
    gt = load_gt(scene)
    fmt = lambda K: f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"  # noqa: E731
    K, pK = np.asarray(gt["images"][0]["K"]), np.asarray(gt["prompt"]["K"])
    walls = {"without viewer": [], "with --viewer": []}
    regs = {}
    for rep in range(args.repeats):
        for label in ("without viewer", "with --viewer") if rep % 2 == 0 else ("with --viewer", "without viewer"):
            with tempfile.TemporaryDirectory(prefix="popesfm-bench-") as tmp:
                live = LiveViewer(port=0, verbose=False) if label == "with --viewer" else None
                t = time.perf_counter()
                # GT masks replace the detector so that the runs measure the mapper + viewer, not MobileSAM
                res = reconstruct(
                    scene / "images",
                    scene / "prompt.png",
                    Path(tmp) / "out",
                    ReconstructConfig(),
                    intrinsics=fmt(K),
                    prompt_intrinsics=fmt(pK),
                    masks=scene / "gt_masks",
                    observer=CompositeObserver(live),
                )
                walls[label].append(time.perf_counter() - t)
                regs[label] = res.num_registered
                if live is not None:
                    inside = live.stats.total_s
                    walls.setdefault("time inside viewer calls", []).append(inside)
                    live.close()
            print(f"  {label}: {walls[label][-1]:.1f} s", flush=True)
    w0, w1 = statistics.median(walls["without viewer"]), statistics.median(walls["with --viewer"])
    inside = statistics.median(walls["time inside viewer calls"])
    return [
        "",
        f"`reconstruct` on the synthetic scene `{scene.name}` ({args.views} views, seed {args.seed}), "
        f"{args.repeats} runs each, alternating, GT masks instead of the detector, no browser attached:",
        "",
        "| run | wall (s), median | all runs (s) | registered |",
        "|---|---|---|---|",
        f"| without viewer | {w0:.1f} | {', '.join(f'{w:.1f}' for w in walls['without viewer'])} "
        f"| {regs['without viewer']} |",
        f"| with --viewer | {w1:.1f} | {', '.join(f'{w:.1f}' for w in walls['with --viewer'])} "
        f"| {regs['with --viewer']} |",
        "",
        f"Difference {w1 - w0:+.1f} s ({100 * (w1 / w0 - 1):+.1f} %); time spent inside the viewer's observer calls: "
        f"{inside:.3f} s per run.",
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--work-ms", type=float, default=100.0)
    ap.add_argument("--scene", default=None, help="also time reconstruct with / without the viewer on this scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--skip-part1", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    lines = [
        f"Machine: {platform.machine()}, {platform.processor() or platform.system()}; "
        f"command: `python -m pipelines.bench_viewer {' '.join(sys.argv[1:])}`",
        "",
    ]
    if not args.skip_part1:
        lines += part1(args)
    if args.scene:
        lines += part2(args)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    raise SystemExit(main())
