"""Many objects at once: ``popesfm batch`` on a local Ray against plain ``reconstruct`` calls.

``--objects`` synthetic scenes (seeds 0..N-1, ``--views`` views at ``--width`` x ``--height``, GT masks, so
the detector is out of the timing) are reconstructed

* plainly, one ``reconstruct`` after another in this process, first (the first one imports torch and
  pycolmap's stages and loads the models, as a fresh process would: "cold"; the next ones find them loaded:
  "warm"), for ``--plain`` objects;
* by :func:`popesfm.batch.run_batch` on a local Ray of ``--cpus`` CPUs, once per entry of
  ``--cpus-per-job`` (2 on 2 cores: one job at a time with both cores; 1: two jobs at once, one core each).

Printed (and written to ``--out`` as markdown): wall time, jobs per minute, the jobs' own seconds (from their
reports; a worker's first job loads the models, its later ones do not), Ray's start-up, the CPU seconds of
Ray's own service processes during the batch, the per-job difference to the plain warm ``reconstruct``, and
each job folder's size (what a shared filesystem carries).

    python -m pipelines.bench_batch --objects 8 --views 4 --out /tmp/bench_batch.md
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import time
from pathlib import Path


def scenes(work: Path, n: int, views: int, width: int, height: int) -> list:
    from popesfm.batch import Job
    from popesfm.synthetic import SceneConfig, generate_scene

    jobs = []
    for seed in range(n):
        d = work / "scenes" / f"obj{seed:02d}"
        if not (d / "gt.json").is_file():
            generate_scene(
                d,
                SceneConfig(views=views, seed=seed, width=width, height=height, elevation_deg=(25, 40)),
                overwrite=True,
            )
        jobs.append(Job(d.name, d / "images", d / "prompt.png", None, d / "gt_masks"))
    return jobs


def folder_mb(p: Path) -> float:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) / 1e6


def plain(jobs: list, work: Path) -> list[float]:
    """Wall seconds of ``reconstruct`` on each job, one after another in this process."""
    from popesfm.sfm.pipeline import reconstruct

    secs = []
    for job in jobs:
        out = work / "plain" / job.name
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        reconstruct(job.images, job.prompt, out, masks=job.masks)
        secs.append(time.perf_counter() - t)
        print(f"plain {job.name}: {secs[-1]:.1f} s", flush=True)
    return secs


def ray_service_cpu_s() -> float:
    """CPU seconds so far of this machine's Ray service processes (GCS, raylet, agents, monitors; not the
    workers that run the jobs)."""
    total = 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            cmd = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ")
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        service = b"/ray/" in cmd and b"default_worker.py" not in cmd
        if service or cmd.startswith((b"ray::DashboardAgent", b"ray::RuntimeEnvAgent")):
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def on_ray(jobs: list, work: Path, cpus: int, cpus_per_job: float) -> dict:
    import ray

    from popesfm.batch import run_batch, start_ray

    out = work / f"ray_cpj{cpus_per_job:g}"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    start_ray(None, num_cpus=cpus)
    t_start = time.perf_counter() - t0
    try:
        results = run_batch(jobs, out, cpus_per_job=cpus_per_job, progress=True)
        service_cpu = ray_service_cpu_s()
    finally:
        ray.shutdown()
    wall = time.perf_counter() - t0
    cold = [r.seconds for r in results if r.ok and not r.warm]
    warm = [r.seconds for r in results if r.ok and r.warm]
    return {
        "cpus_per_job": cpus_per_job,
        "in_flight": int(cpus // cpus_per_job),
        "wall": wall,
        "ray_start": t_start,
        "service_cpu": service_cpu,
        "finished": sum(r.ok for r in results),
        "jobs": len(results),
        "workers": len({r.worker for r in results}),
        "cold": statistics.mean(cold) if cold else float("nan"),
        "warm": statistics.mean(warm) if warm else float("nan"),
        "n_cold": len(cold),
        "mb": statistics.mean(folder_mb(out / j.name) for j in jobs),
        "registered": sum(r.registered for r in results),
        "views": sum(r.total for r in results),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=int, default=8, help="synthetic objects (jobs)")
    ap.add_argument("--views", type=int, default=4, help="views per object")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--plain", type=int, default=3, help="objects reconstructed plainly, one after another")
    ap.add_argument("--cpus", type=int, default=os.cpu_count() or 1, help="CPUs of the local Ray")
    ap.add_argument("--cpus-per-job", default="2,1", help="comma list: one batch per value")
    ap.add_argument("--work", default="/tmp/popesfm_bench_batch")
    ap.add_argument("--out", default="/tmp/popesfm_bench_batch/results.md")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ.setdefault("GLOG_minloglevel", "1")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    jobs = scenes(work, args.objects, args.views, args.width, args.height)
    load0 = os.getloadavg()[0]
    secs = plain(jobs[: args.plain], work)  # first: its first job pays the imports, as a new process would
    runs = [on_ray(jobs, work, args.cpus, float(c)) for c in args.cpus_per_job.split(",")]
    warm_plain = statistics.mean(secs[1:]) if len(secs) > 1 else secs[0]
    rows = [
        f"{args.objects} objects x {args.views} views at {args.width}x{args.height}, GT masks; local Ray of "
        f"{args.cpus} CPUs; load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end",
        "",
        "| run | jobs in flight | finished | wall s | jobs / min | per job s (wall / jobs) | job s, first on a worker "
        "(models load) / later | Ray start s | Ray services CPU s | per job minus plain warm s |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| plain `reconstruct`, one process | 1 | {len(secs)}/{len(secs)} | {sum(secs):.1f} | "
        f"{60 * len(secs) / sum(secs):.2f} | {statistics.mean(secs):.1f} | {secs[0]:.1f} / "
        f"{warm_plain:.1f} | - | - | - |",
    ]
    for r in runs:
        per_job = r["wall"] / r["jobs"]
        rows.append(
            f"| `run_batch`, --cpus-per-job {r['cpus_per_job']:g} | {r['in_flight']} | {r['finished']}/{r['jobs']} "
            f"| {r['wall']:.1f} | {60 * r['jobs'] / r['wall']:.2f} | {per_job:.1f} | {r['cold']:.1f} ({r['n_cold']}) / "
            f"{r['warm']:.1f} | {r['ray_start']:.1f} | {r['service_cpu']:.1f} | {per_job - warm_plain:+.1f} |"
        )
    rows += [
        "",
        f"job folder: {statistics.mean(r['mb'] for r in runs):.1f} MB on average; "
        f"registered {runs[0]['registered']}/{runs[0]['views']} views (first batch)",
    ]
    text = "\n".join(rows) + "\n"
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
