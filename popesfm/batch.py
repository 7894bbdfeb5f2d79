"""Many objects at once: ``popesfm batch JOBS --out DIR``, one :func:`~popesfm.sfm.pipeline.reconstruct` per
job, run as Ray tasks on this machine or on a Ray cluster.

* **Jobs** (:func:`read_jobs`): a CSV ``name,images,prompt[,intrinsics][,masks]`` (paths relative to the CSV)
  or a folder of case folders, each ``images/`` + ``prompt.png`` [+ ``intrinsics.txt``] [+ ``masks/``].  A
  problem with JOBS (a missing file, a duplicate name, a malformed CSV) is one :class:`BatchError` line
  before Ray starts.
* **One job, one output folder.** Job ``name`` writes ``DIR/name/`` exactly as ``popesfm reconstruct --out
  DIR/name`` would (the same config, the folder's marker and lock rules of :mod:`popesfm.sfm.outdir`).
* **Failures are rows, not stops.** Whatever a job raises becomes a ``failed`` row with a one-line reason;
  a worker process that dies (killed, crashed, stopped by Ray's memory monitor) is retried by Ray
  (``max_retries``) and the retry continues the job's last checkpoint; after the last retry it is a failed
  row.  The other jobs go on.
* **Models once per worker process.** Ray keeps its worker processes for the next task
  (``max_calls=0``, also for GPU tasks), and popesfm's networks are cached per process (the segmenter,
  matcher and descriptor caches of :mod:`popesfm.models`), so a worker loads them for its first job only.
* **Resume.** ``resume=True`` reports the jobs whose ``report.json`` says finished from that report without
  touching their folder, and runs the others, continuing an interrupted job from its checkpoint.
* **Summary.** ``DIR/summary.csv`` and ``DIR/summary.json`` (:data:`SUMMARY_FIELDS`), rewritten after every
  job.

Paths are made absolute on the driver; on a cluster every worker must see them at the same paths (a shared
filesystem), and popesfm must be installed on every node.
"""

from __future__ import annotations

import csv
import dataclasses
import io as _io
import json
import logging
import os
import re
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .io import atomic_write_bytes, parse_intrinsics
from .sfm.config import ReconstructConfig
from .sfm.outdir import is_output_folder
from .sfm.pipeline import checked_config, reconstruct
from .sfm.state import atomic_write_json

SUMMARY_FIELDS = ("name", "status", "registered", "total", "points", "seconds", "reason")
CSV_COLUMNS = ("name", "images", "prompt", "intrinsics", "masks")
PROMPT_NAMES = ("prompt.png", "prompt.jpg", "prompt.jpeg")
# a job's name is its output folder's name: no separators, no hidden or special names
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
RESERVED_NAMES = ("summary.csv", "summary.json")
INSTALL_HINT = "popesfm batch needs Ray: pip install 'popesfm[ray]'"


class BatchError(ValueError):
    """A batch that cannot start (bad JOBS, an output folder in the way, Ray missing): one line, the CLI's
    exit code 2."""


@dataclass(frozen=True)
class Job:
    """One object to reconstruct: ``reconstruct(images, prompt, DIR/name, intrinsics=..., masks=...)``.

    ``intrinsics`` is the ``fx,fy,cx,cy`` text of ``--intrinsics`` (None: EXIF, else the prior); ``masks`` a
    folder of object masks named like the images (None: the detector finds the object).
    """

    name: str
    images: Path
    prompt: Path
    intrinsics: str | None = None
    masks: Path | None = None


@dataclass
class JobResult:
    """The outcome of one job: a row of the summary (:meth:`row`) plus where it ran."""

    name: str
    status: str  # "finished" | "failed"
    registered: int = 0  # registered views (the prompt not counted)
    total: int = 0  # views
    points: int = 0
    seconds: float = 0.0  # the reconstruction's own seconds (report.json, earlier attempts included)
    reason: str = ""  # one line, for a failed job
    skipped: bool = False  # --resume: finished earlier, reported from its report.json
    worker: str = ""  # host:pid of the process that ran it
    warm: bool = False  # that process had already run a job with the same models (networks loaded)

    @property
    def ok(self) -> bool:
        return self.status == "finished"

    def row(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in SUMMARY_FIELDS}


# ------------------------------------------------------------------------------------------------ jobs
def read_jobs(path: str | Path) -> list[Job]:
    """The jobs of a CSV file or a folder of case folders (see the module's docstring), with absolute
    paths; raises :class:`BatchError` (one line naming the file, line or case) for anything wrong."""
    p = Path(path)
    if p.is_dir():
        jobs = _jobs_from_folder(p)
    elif p.is_file():
        jobs = _jobs_from_csv(p)
    else:
        raise BatchError(f"jobs {p}: no such file or folder")
    if not jobs:
        raise BatchError(f"jobs {p}: no jobs in it")
    check_jobs(jobs)
    return jobs


def check_jobs(jobs: Sequence[Job]) -> None:
    """Raise :class:`BatchError` for a bad or duplicate name or a missing input of any job."""
    seen: set[str] = set()
    for job in jobs:
        if not NAME_RE.fullmatch(job.name) or job.name in RESERVED_NAMES:
            raise BatchError(
                f"job name {job.name!r}: use letters, digits, '.', '_' and '-' (it names the job's output folder)"
            )
        if job.name in seen:
            raise BatchError(f"job name {job.name!r} appears twice: each job needs its own output folder")
        seen.add(job.name)
        if not Path(job.images).is_dir():
            raise BatchError(f"job {job.name}: images folder {job.images} not found")
        if not Path(job.prompt).is_file():
            raise BatchError(f"job {job.name}: prompt {job.prompt} not found")
        if job.masks is not None and not Path(job.masks).is_dir():
            raise BatchError(f"job {job.name}: masks folder {job.masks} not found")
        if job.intrinsics is not None:
            try:
                parse_intrinsics(job.intrinsics)
            except ValueError as exc:
                raise BatchError(f"job {job.name}: {exc}") from None


def _intrinsics_text(value: str, base: Path, where: str) -> str | None:
    """``value`` of an intrinsics column: a file (relative to ``base``) holding ``fx,fy,cx,cy``, or the four
    numbers themselves."""
    if not value:
        return None
    f = base / value
    if f.is_file():
        lines = [ln.strip() for ln in f.read_text(errors="replace").splitlines() if ln.strip()]
        if not lines:
            raise BatchError(f"{where}: intrinsics file {f} is empty (expected fx,fy,cx,cy)")
        return lines[0]
    if "," not in value:
        raise BatchError(f'{where}: intrinsics file {f} not found (or give the numbers: "fx,fy,cx,cy")')
    try:
        parse_intrinsics(value)
    except ValueError as exc:
        raise BatchError(f"{where}: {exc}") from None
    return value


def _jobs_from_csv(path: Path) -> list[Job]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise BatchError(f"jobs {path}: not a text (UTF-8) CSV file") from None
    base = path.resolve().parent
    header: list[str] | None = None
    jobs: list[Job] = []
    lines: dict[str, int] = {}
    try:
        reader = csv.reader(_io.StringIO(text))
        for row in reader:
            where = f"{path} line {reader.line_num}"
            if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
                continue
            cells = [c.strip() for c in row]
            if header is None:
                header = [c.lower() for c in cells]
                unknown = [c for c in header if c not in CSV_COLUMNS]
                missing = [c for c in ("name", "images", "prompt") if c not in header]
                if unknown or missing or len(set(header)) != len(header):
                    raise BatchError(
                        f"jobs {path}: the first line must be the header name,images,prompt[,intrinsics][,masks] "
                        f"(got {','.join(cells)})"
                    )
                continue
            if len(cells) != len(header):
                raise BatchError(f"{where}: {len(cells)} fields, the header has {len(header)}")
            rec = dict(zip(header, cells))
            for col in ("name", "images", "prompt"):
                if not rec[col]:
                    raise BatchError(f"{where}: empty {col}")
            name = rec["name"]
            if name in lines:
                raise BatchError(f"{where}: job name {name!r} already used on line {lines[name]}")
            lines[name] = reader.line_num
            masks = rec.get("masks") or ""
            jobs.append(
                Job(
                    name,
                    (base / rec["images"]).resolve(),
                    (base / rec["prompt"]).resolve(),
                    _intrinsics_text(rec.get("intrinsics") or "", base, where),
                    (base / masks).resolve() if masks else None,
                )
            )
    except csv.Error as exc:
        raise BatchError(f"jobs {path}: not a valid CSV file ({exc})") from None
    return jobs


def _jobs_from_folder(root: Path) -> list[Job]:
    if (root / "images").is_dir():
        raise BatchError(f"jobs {root} is one case (it holds images/): give the folder that holds the case folders")
    jobs = []
    for case in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if not (case / "images").is_dir():
            raise BatchError(f"case {case}: no images/ folder")
        prompt = next((case / n for n in PROMPT_NAMES if (case / n).is_file()), None)
        if prompt is None:
            raise BatchError(f"case {case}: no prompt.png")
        intr = case / "intrinsics.txt"
        jobs.append(
            Job(
                case.name,
                (case / "images").resolve(),
                prompt.resolve(),
                _intrinsics_text("intrinsics.txt", case, f"case {case}") if intr.is_file() else None,
                (case / "masks").resolve() if (case / "masks").is_dir() else None,
            )
        )
    return jobs


# --------------------------------------------------------------------------------------------- results
def _report(folder: Path) -> dict | None:
    try:
        report = json.loads((folder / "report.json").read_text())
    except (OSError, ValueError):
        return None
    return report if isinstance(report, dict) else None


def result_from_report(name: str, report: dict, **extra: Any) -> JobResult:
    """A finished job's row from its report: failed when the run registered nothing or kept no 3-D point
    (as ``popesfm reconstruct`` exits 1 then)."""
    t = report.get("totals", {})
    reg, pts = int(t.get("registered", 0)), int(t.get("points", 0))
    reason = ""
    if reg == 0:
        reason = "no view registered (report.json says why, per view)"
    elif pts == 0:
        reason = "no 3-D point survived filtering (too little parallax?)"
    return JobResult(
        name,
        "failed" if reason else "finished",
        reg,
        int(t.get("views", 0)),
        pts,
        round(float(t.get("seconds", 0.0)), 2),
        reason,
        **extra,
    )


def finished_earlier(folder: Path) -> dict | None:
    """The report of a finished run in ``folder`` (its report.json says finished), else None."""
    report = _report(folder)
    return report if report is not None and report.get("finished") is True else None


def write_summary(out: Path, results: Sequence[JobResult]) -> None:
    """``out/summary.csv`` and ``out/summary.json`` (one row per job, :data:`SUMMARY_FIELDS`), atomically."""
    rows = [r.row() for r in results]
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_bytes(Path(out) / "summary.csv", buf.getvalue().encode())
    counts = {s: sum(1 for r in results if r.status == s) for s in ("finished", "failed")}
    atomic_write_json(Path(out) / "summary.json", {"jobs": rows, **counts})


# ---------------------------------------------------------------------------------------------- worker
_WARM: set[str] = set()  # model configs this process has run a job with (their networks are cached)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def run_job(job: Job, out: str, config: ReconstructConfig, resume: bool) -> JobResult:
    """Run one job in this process (the body of the Ray task): ``reconstruct`` into ``out/job.name``.

    Never raises: an exception is a failed :class:`JobResult` with a one-line reason (the traceback of an
    unexpected one is in the job's ``log.txt``).  A folder an earlier attempt of this task left (Ray's retry
    after the worker died) is continued with ``resume``.
    """
    from .models import weights
    from .sfm.run import ReconstructError

    folder = Path(out) / job.name
    key = json.dumps(dataclasses.asdict(config.models), sort_keys=True, default=str)
    worker, warm = f"{socket.gethostname()}:{os.getpid()}", key in _WARM
    weights.update_explicit(config.models.weights)
    t0 = time.time()

    def failed(reason: str) -> JobResult:
        return JobResult(
            job.name, "failed", seconds=round(time.time() - t0, 2), reason=reason, worker=worker, warm=warm
        )

    try:
        result = reconstruct(
            job.images,
            job.prompt,
            folder,
            config,
            intrinsics=job.intrinsics,
            masks=job.masks,
            resume=resume or is_output_folder(folder),
        )
    except (ReconstructError, weights.MissingWeightsError, OSError, ValueError) as exc:
        return failed(_first_line(exc))
    except MemoryError:
        return failed("out of memory")
    except Exception as exc:
        return failed(f"unexpected {type(exc).__name__}: {_first_line(exc)} (traceback in {folder / 'log.txt'})")
    finally:
        _WARM.add(key)
    return result_from_report(job.name, result.report, worker=worker, warm=warm)


def _lost_reason(exc: Exception, retries: int) -> str:
    """One line for a task Ray gave up on (its worker died on every attempt)."""
    import ray.exceptions as rx

    tries = f"{retries + 1} attempt{'s' if retries else ''}"
    if isinstance(exc, rx.OutOfMemoryError):
        return f"out of memory: Ray's memory monitor stopped the worker ({tries})"
    if isinstance(exc, rx.WorkerCrashedError):
        return f"the worker process died: killed, crashed or out of memory ({tries})"
    if isinstance(exc, rx.TaskCancelledError):
        return "cancelled"
    return f"{type(exc).__name__}: {_first_line(exc)}"


# ------------------------------------------------------------------------------------------------- ray
def import_ray() -> Any:
    """The ``ray`` module; :class:`BatchError` with the install line when the extra is missing."""
    try:
        import ray
    except ImportError:
        raise BatchError(INSTALL_HINT) from None
    return ray


def start_ray(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Connect to Ray: a local instance of this machine's cores (``num_cpus``), bound to 127.0.0.1, without
    the dashboard, when ``address`` is None; else the cluster at ``address`` (``auto``, ``HOST:PORT`` or
    ``ray://HOST:PORT``).  Returns whether this call connected (False: Ray was already initialised by the
    caller, whose settings stay)."""
    if address is None:
        # Ray's single-machine mode: its node address (which every Ray server binds to) is the loopback one,
        # not this machine's network address. Read when ray is first imported, and by the processes it starts.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report sent anywhere
    ray = import_ray()
    if ray.is_initialized():
        return False
    # the workers' threads: OpenMP's busy wait makes small networks 10-30x slower on a shared CPU
    glog = os.environ.get("GLOG_minloglevel", "1")  # noqa: SIM112 - glog's own spelling
    env = {"OMP_WAIT_POLICY": "PASSIVE", "GLOG_minloglevel": glog}
    # Ray's own notices stay off the console (its errors show); a job's log is in its log.txt
    kw: dict[str, Any] = {"logging_level": logging.ERROR, "log_to_driver": False, "runtime_env": {"env_vars": env}}
    try:
        if address is None:
            ray.init(
                address="local",
                num_cpus=num_cpus or os.cpu_count() or 1,
                include_dashboard=False,
                object_store_memory=128 * 1024 * 1024,  # results are small rows; inputs travel as paths
                **kw,
            )
        else:
            _check_reachable(address)
            ray.init(address=address, **kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        what = f"connect to the Ray cluster at {address}" if address else "start a local Ray"
        raise BatchError(f"cannot {what}: {_first_line(exc)}") from None
    return True


def _check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """A ``HOST:PORT`` or ``ray://HOST:PORT`` address that answers a TCP connection (Ray itself keeps
    retrying an unreachable one for minutes); ``auto`` is left to Ray."""
    hostport = address.removeprefix("ray://")
    if hostport == "auto" or ":" not in hostport:
        return
    host, port = hostport.rsplit(":", 1)
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except (OSError, ValueError) as exc:
        raise ConnectionError(f"{hostport} does not answer ({getattr(exc, 'strerror', None) or exc})") from None


def _slots(ray: Any, cpus_per_job: float, gpus_per_job: float) -> int:
    """How many jobs the cluster can run at once (its CPUs / GPUs over a job's)."""
    res = ray.cluster_resources()
    n = int(res.get("CPU", 0) // cpus_per_job) if cpus_per_job > 0 else 1 << 30
    if gpus_per_job > 0:
        n = min(n, int(res.get("GPU", 0) // gpus_per_job))
    return max(n, 0)


def run_batch(
    jobs: Sequence[Job],
    out: str | Path,
    config: ReconstructConfig | None = None,
    address: str | None = None,
    cpus_per_job: float = 1,
    gpus_per_job: float = 0,
    resume: bool = False,
    on_result: Callable[[JobResult], None] | None = None,
    *,
    num_cpus: int | None = None,
    max_retries: int = 2,
    progress: bool = False,
) -> list[JobResult]:
    """Reconstruct every job on Ray, each into ``out/<name>/``; returns one :class:`JobResult` per job, in
    the jobs' order, and writes ``out/summary.csv`` / ``out/summary.json``.

    ``address``: None starts a local Ray (``num_cpus``: default all cores) for this call and stops it at the
    end; else the cluster to use.  A job takes ``cpus_per_job`` CPUs and ``gpus_per_job`` GPUs (fractions
    share a GPU), so the jobs in flight follow from the cluster's size.  ``resume``: skip the finished jobs
    (reported from their report.json), continue the others.  ``on_result`` is called in the driver as each
    job ends (skipped ones first); ``progress`` shows the overall bar and one line per job on stderr.
    Raises :class:`BatchError` before any work for bad jobs, a job folder in the way (without ``resume``),
    bad resources or a missing Ray; :class:`~popesfm.sfm.run.ReconstructError` (code 2) for a bad config.
    """
    from .progress import BatchBar

    out = Path(out).resolve()
    check_jobs(jobs)
    if cpus_per_job <= 0 or gpus_per_job < 0 or max_retries < 0:
        raise BatchError("cpus per job must be > 0, gpus per job and retries >= 0")
    cfg = checked_config(config)
    if out.exists() and not out.is_dir():
        raise BatchError(f"output folder {out} exists and is not a folder")
    done: dict[str, JobResult] = {}
    todo: list[Job] = []
    for job in jobs:
        folder = out / job.name
        if folder.exists() and not folder.is_dir():
            raise BatchError(f"{folder} exists and is not a folder")
        if not resume and folder.is_dir() and any(folder.iterdir()):
            raise BatchError(
                f"{folder} exists (an earlier batch?): pass --resume to continue it, or choose a new --out"
            )
        report = finished_earlier(folder) if resume else None
        if report is not None:
            done[job.name] = result_from_report(job.name, report, skipped=True)
        else:
            todo.append(job)
    started = start_ray(address, num_cpus) if todo else False  # first: it sets Ray's environment up
    ray = import_ray() if todo else None
    bar = BatchBar(len(jobs), enabled=progress)

    def record(r: JobResult) -> None:
        done[r.name] = r
        write_summary(out, [done[j.name] for j in jobs if j.name in done])
        bar.job_done(job_line(r), failed=not r.ok)
        if on_result is not None:
            on_result(r)

    try:
        out.mkdir(parents=True, exist_ok=True)
        for r in list(done.values()):
            record(r)
        if ray is not None:
            # max_calls=0: keep the worker (and its loaded models) for the next job, GPU tasks too
            task = ray.remote(max_calls=0)(run_job).options(
                num_cpus=cpus_per_job,
                num_gpus=gpus_per_job,
                max_retries=max_retries,
                retry_exceptions=False,  # run_job returns its failures; only a lost worker is retried
            )
            cfg_ref = ray.put(cfg)
            refs = {task.remote(job, str(out), cfg_ref, resume): job for job in todo}
            pending = list(refs)
            slots = _slots(ray, cpus_per_job, gpus_per_job)
            bar.running(min(len(pending), slots))
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=2.0)
                for ref in ready:
                    try:
                        r = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        r = JobResult(refs[ref].name, "failed", reason=_lost_reason(exc, max_retries))
                    record(r)
                if not ready:
                    slots = _slots(ray, cpus_per_job, gpus_per_job)  # a cluster may grow or shrink
                bar.running(min(len(pending), slots))
    finally:
        bar.close()
        if started and ray is not None:
            ray.shutdown()
    results = [done[j.name] for j in jobs]
    write_summary(out, results)
    return results


def job_line(r: JobResult) -> str:
    """The line printed when a job ends."""
    earlier = " (finished earlier)" if r.skipped else ""
    if not r.ok:
        return f"failed    {r.name}: {r.reason}{earlier}"
    return f"finished  {r.name}: registered {r.registered}/{r.total}, {r.points} points, {r.seconds:.1f} s{earlier}"
