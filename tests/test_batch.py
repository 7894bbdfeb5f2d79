"""``popesfm batch`` (popesfm/batch.py): reading JOBS (no Ray needed), and real batches on a local Ray of 2
worker processes on 127.0.0.1: three tiny synthetic jobs, one broken on purpose and one whose worker is
killed mid-run, then ``--resume``.  The Ray tests skip, with the reason, when the ``ray`` extra is absent."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from popesfm.batch import BatchError, Job, read_jobs
from popesfm.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason="the ray extra is not installed (pip install 'popesfm[ray]'; `make test` installs it)",
)


def _case(root: Path, n_images: int = 2) -> Path:
    (root / "images").mkdir(parents=True)
    for i in range(n_images):
        (root / "images" / f"{i:03d}.png").write_bytes(b"not read by read_jobs")
    (root / "prompt.png").write_bytes(b"")
    return root


# ------------------------------------------------------------------------------------- read_jobs (no Ray)
def test_read_jobs_csv(tmp_path):
    _case(tmp_path / "a")
    _case(tmp_path / "b")
    (tmp_path / "b" / "masks").mkdir()
    (tmp_path / "K.txt").write_text("500,500,160,120\n")
    (tmp_path / "jobs.csv").write_text(
        "# my shelf\nname,images,prompt,intrinsics,masks\n"
        "a,a/images,a/prompt.png,K.txt,\n"
        '\nb,b/images,b/prompt.png,"400,400,160,120",b/masks\n'
    )
    jobs = read_jobs(tmp_path / "jobs.csv")
    assert jobs == [
        Job("a", (tmp_path / "a/images").resolve(), (tmp_path / "a/prompt.png").resolve(), "500,500,160,120", None),
        Job(
            "b",
            (tmp_path / "b/images").resolve(),
            (tmp_path / "b/prompt.png").resolve(),
            "400,400,160,120",
            (tmp_path / "b/masks").resolve(),
        ),
    ]


def test_read_jobs_folder(tmp_path):
    _case(tmp_path / "cases" / "mug")
    shelf = _case(tmp_path / "cases" / "shelf-2")
    (shelf / "intrinsics.txt").write_text("600,600,320,240")
    (shelf / "masks").mkdir()
    (tmp_path / "cases" / ".hidden").mkdir()
    jobs = read_jobs(tmp_path / "cases")
    assert [j.name for j in jobs] == ["mug", "shelf-2"]
    assert jobs[0].intrinsics is None and jobs[0].masks is None and jobs[0].images.is_absolute()
    assert jobs[1].intrinsics == "600,600,320,240" and jobs[1].masks == (shelf / "masks").resolve()


@pytest.mark.parametrize(
    "text, expected",
    [
        ("", "no jobs"),
        ("name,images\na,a/images\n", "the first line must be the header"),
        ("name,images,prompt,colour\n", "the first line must be the header"),
        ("name,images,prompt\na,a/images\n", "line 2: 2 fields, the header has 3"),
        (
            "name,images,prompt\na,a/images,a/prompt.png\na,a/images,a/prompt.png\n",
            "line 3: job name 'a' already used on line 2",
        ),
        ("name,images,prompt\na,nowhere,a/prompt.png\n", "images folder"),
        ("name,images,prompt\na,a/images,a/missing.png\n", "prompt"),
        ("name,images,prompt,masks\na,a/images,a/prompt.png,a/masks\n", "masks folder"),
        ("name,images,prompt,intrinsics\na,a/images,a/prompt.png,K.txt\n", "intrinsics file"),
        ('name,images,prompt,intrinsics\na,a/images,a/prompt.png,"0,1,2,3"\n', "focal lengths must be > 0"),
        ("name,images,prompt\n../up,a/images,a/prompt.png\n", "job name '../up'"),
        ("name,images,prompt\nsummary.csv,a/images,a/prompt.png\n", "job name 'summary.csv'"),
        ("name,images,prompt\n,a/images,a/prompt.png\n", "empty name"),
    ],
)
def test_read_jobs_bad_csv(tmp_path, text, expected):
    _case(tmp_path / "a")
    (tmp_path / "jobs.csv").write_text(text)
    with pytest.raises(BatchError, match=None) as err:
        read_jobs(tmp_path / "jobs.csv")
    assert expected in str(err.value) and "\n" not in str(err.value)


def test_read_jobs_bad_folder(tmp_path):
    with pytest.raises(BatchError, match="no such file or folder"):
        read_jobs(tmp_path / "nothing")
    one = _case(tmp_path / "one")
    with pytest.raises(BatchError, match="is one case"):
        read_jobs(one)
    (tmp_path / "cases" / "empty").mkdir(parents=True)
    with pytest.raises(BatchError, match="no images/ folder"):
        read_jobs(tmp_path / "cases")
    shutil.rmtree(tmp_path / "cases" / "empty")
    (tmp_path / "cases" / "noprompt" / "images").mkdir(parents=True)
    with pytest.raises(BatchError, match="no prompt.png"):
        read_jobs(tmp_path / "cases")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(BatchError, match="not a text"):
        read_jobs(tmp_path / "bin.csv")


def test_cli_bad_jobs_one_line(tmp_path):
    r = CliRunner().invoke(main, ["batch", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2
    assert r.output.strip().count("\n") == 0 and r.output.startswith("popesfm: error: jobs ")
    assert not (tmp_path / "out").exists()


def test_cli_without_ray_says_how_to_install(tmp_path, monkeypatch):
    _case(tmp_path / "cases" / "a")
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    r = CliRunner().invoke(main, ["batch", str(tmp_path / "cases"), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2
    assert r.output.strip() == "popesfm: error: popesfm batch needs Ray: pip install 'popesfm[ray]'"


# ------------------------------------------------------------------------------- real batches on Ray
def _scene(root: Path, views: int, seed: int) -> Path:
    from popesfm.synthetic import SceneConfig, generate_scene

    generate_scene(root, SceneConfig(views=views, seed=seed, width=320, height=240, elevation_deg=(25, 40)))
    return root


def _files(folder: Path) -> dict[str, float]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*"))}


def _rows(out: Path) -> dict[str, dict]:
    with open(out / "summary.csv", newline="") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def _finished(folder: Path) -> bool:
    try:
        return json.loads((folder / "report.json").read_text()).get("finished") is True
    except (OSError, ValueError):
        return False


def _kill_when_running(folder: Path, deadline_s: float, killed: list[int]) -> None:
    """SIGKILL the Ray worker that runs the job of ``folder`` (its pid is in the job's lock file), a moment
    after the job has started its stages (cache/settings.json written)."""
    t_end = time.time() + deadline_s
    while time.time() < t_end:
        lock, settings = folder / ".popesfm.lock", folder / "cache" / "settings.json"
        if lock.is_file() and settings.is_file():
            time.sleep(1.0)
            try:
                pid = int(lock.read_text().split()[1])
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            except (OSError, ValueError, IndexError):
                continue
            if b"ray::" in cmd and not _finished(folder):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            return
        time.sleep(0.1)


@pytest.fixture(scope="module")
def batch_run(tmp_path_factory):
    """One `popesfm batch` on 2 local workers: jobs a (5 views), b (4 views) and broken (1 image); a's
    worker is killed mid-run."""
    root = tmp_path_factory.mktemp("batch")
    for name, views, seed in (("a", 5, 1), ("b", 4, 2), ("c", 4, 3)):
        _scene(root / name, views, seed)
    broken = root / "broken_images"
    broken.mkdir()
    first = sorted((root / "c" / "images").iterdir())[0]
    shutil.copy(first, broken / first.name)
    (root / "jobs.csv").write_text(
        "name,images,prompt,masks\n"
        "a,a/images,a/prompt.png,a/gt_masks\n"
        "b,b/images,b/prompt.png,b/gt_masks\n"
        "broken,broken_images,c/prompt.png,c/gt_masks\n"
    )
    out = root / "out"
    killed: list[int] = []
    killer = threading.Thread(target=_kill_when_running, args=(out / "a", 150.0, killed), daemon=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "popesfm", "batch", str(root / "jobs.csv"), "--out", str(out), "--num-cpus", "2"]
    killer.start()
    t0 = time.time()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    seconds = time.time() - t0
    killer.join(timeout=5)
    return {"root": root, "out": out, "proc": proc, "killed": killed, "seconds": seconds}


@needs_ray
def test_batch_finished_and_failed(batch_run):
    proc, out = batch_run["proc"], batch_run["out"]
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "2 of 3 jobs finished, 1 failed" in proc.stdout
    assert "Traceback" not in proc.stderr
    rows = _rows(out)
    assert list(rows) == ["a", "b", "broken"]
    for name, views in (("a", 5), ("b", 4)):
        r = rows[name]
        report = json.loads((out / name / "report.json").read_text())
        assert r["status"] == "finished" and report["finished"] is True
        assert int(r["total"]) == views and int(r["registered"]) == report["totals"]["registered"] >= 2
        assert int(r["points"]) == report["totals"]["points"] > 0 and float(r["seconds"]) > 0
        assert r["reason"] == ""
        assert (out / name / "sparse" / "0" / "images.bin").is_file() and (out / name / ".popesfm").is_file()
    bad = rows["broken"]
    assert bad["status"] == "failed" and "usable" in bad["reason"] and int(bad["registered"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["finished"] == 2 and summary["failed"] == 1
    assert [{k: str(v) for k, v in row.items()} for row in summary["jobs"]] == list(rows.values())
    for name in ("a", "b", "broken"):  # one line per job on stderr
        assert any(line.split()[1:2] == [f"{name}:"] for line in proc.stderr.splitlines()), proc.stderr[-2000:]


@needs_ray
def test_killed_worker_is_retried(batch_run):
    """The worker of job a was SIGKILLed mid-run: Ray ran the task again on a new worker, which continued a's
    folder (--resume); b was not disturbed."""
    out = batch_run["out"]
    assert batch_run["killed"], "the worker of job a was never seen running"
    starts = [ln for ln in (out / "a" / "log.txt").read_text().splitlines() if "popesfm reconstruct" in ln]
    assert len(starts) == 2 and starts[1].endswith("resumed)"), starts
    lock = (out / "a" / ".popesfm.lock").read_text()
    assert int(lock.split()[1]) != batch_run["killed"][0]
    assert "--node-ip-address=127.0.0.1" in lock  # the local Ray is bound to the loopback address
    b_starts = [ln for ln in (out / "b" / "log.txt").read_text().splitlines() if "popesfm reconstruct" in ln]
    assert len(b_starts) == 1
    assert _rows(out)["a"]["status"] == "finished"


@needs_ray
def test_resume_redoes_only_unfinished(batch_run):
    from popesfm.batch import run_batch

    root, out = batch_run["root"], batch_run["out"]
    before = {n: _files(out / n) for n in ("a", "b")}
    for p in sorted((root / "c" / "images").iterdir()):  # the broken job's images are complete now
        shutil.copy(p, root / "broken_images" / p.name)
    seen = []
    results = run_batch(read_jobs(root / "jobs.csv"), out, resume=True, num_cpus=2, on_result=seen.append)
    assert [r.name for r in results] == ["a", "b", "broken"]
    assert [r.skipped for r in results] == [True, True, False]
    assert all(r.status == "finished" for r in results), [r.reason for r in results]
    assert {r.name for r in seen} == {"a", "b", "broken"}
    assert results[2].total == 4 and results[2].worker
    for n in ("a", "b"):  # finished jobs untouched
        assert _files(out / n) == before[n]
    assert {r["status"] for r in _rows(out).values()} == {"finished"}


@needs_ray
def test_existing_job_folder_needs_resume(batch_run, tmp_path):
    from popesfm.batch import run_batch

    with pytest.raises(BatchError, match="pass --resume"):
        run_batch(read_jobs(batch_run["root"] / "jobs.csv"), batch_run["out"])


@needs_ray
def test_unreachable_cluster_is_one_line(tmp_path):
    from popesfm.batch import run_batch

    _case(tmp_path / "cases" / "a")
    with pytest.raises(BatchError, match=r"cannot connect to the Ray cluster at 127\.0\.0\.1:1: .* does not answer"):
        run_batch(read_jobs(tmp_path / "cases"), tmp_path / "out", address="127.0.0.1:1")
    assert not (tmp_path / "out").exists()
