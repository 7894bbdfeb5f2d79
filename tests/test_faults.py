"""Faults in the middle of a run: CUDA out of memory (retry smaller, then on the CPU, with a warning), a full
disk while writing (the previous checkpoint survives, the error says so), and ``kill -9`` then ``--resume``
(the output folder stays valid; at most the view in progress is lost)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _messy import kstr, run_cli


# ------------------------------------------------------------------------------------------ CUDA OOM
def _oom():
    return torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB (simulated)")


def _textured(h, w, seed):
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    return img


@pytest.mark.parametrize("failures", [1, 2, 3])
def test_matcher_out_of_memory_retries_smaller_then_on_cpu(monkeypatch, caplog, failures):
    from popesfm.config import ModelConfig
    from popesfm.models import matchers as M
    from popesfm.models.matchers.sift import SIFT

    matcher = M.build_matcher("sift", ModelConfig(device="cpu"), max_size=400, min_size=200)
    img0 = _textured(300, 400, 0)
    img1 = np.ascontiguousarray(np.roll(img0, 7, axis=1))
    expected = matcher.match(img0, img1)
    matcher.device = "cuda"  # as on a GPU; the simulated OOM below is what a full GPU raises
    seen = []
    orig = SIFT._match_resized

    def flaky(self, r0, r1, m0, m1):
        seen.append((max(r0.shape[:2]), self.device))
        if len(seen) <= failures:
            raise _oom()
        return orig(self, r0, r1, m0, m1)

    monkeypatch.setattr(SIFT, "_match_resized", flaky)
    caplog.set_level(logging.WARNING, logger="popesfm")
    if failures == 3:  # out of memory on the CPU too: a real error, not swallowed
        with pytest.raises(torch.cuda.OutOfMemoryError):
            matcher.match(img0, img1)
        assert [d for _, d in seen] == ["cuda", "cuda", "cpu"]
        return
    m = matcher.match(img0, img1)
    assert seen[0] == (400, "cuda") and seen[1] == (200, "cuda")  # first retry: half the size
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "CUDA out of memory in matcher sift; retrying at 200 px" in warnings[0]
    if failures == 1:
        assert len(seen) == 2 and matcher.device == "cuda" and len(warnings) == 1
    else:  # second failure: continue on the CPU, at the full size again, for good
        assert seen[2] == (400, "cpu") and matcher.device == "cpu"
        assert "continuing on the CPU" in warnings[1]
        assert np.allclose(m.kpts0, expected.kpts0) and np.allclose(m.kpts1, expected.kpts1)
    # matches come back in the original image's pixels whatever size they were computed at
    shift = m.kpts1[:, 0] - m.kpts0[:, 0]
    assert len(m) > 20 and abs(np.median(shift) - 7) < 1.0


def test_other_errors_are_not_taken_for_out_of_memory(monkeypatch):
    from popesfm.config import ModelConfig
    from popesfm.models import matchers as M
    from popesfm.models.matchers.sift import SIFT

    matcher = M.build_matcher("sift", ModelConfig(device="cpu"))
    calls = []

    def broken(self, *a):
        calls.append(1)
        raise RuntimeError("shape mismatch")

    monkeypatch.setattr(SIFT, "_match_resized", broken)
    with pytest.raises(RuntimeError, match="shape mismatch"):
        matcher.match(_textured(64, 64, 1), _textured(64, 64, 2))
    assert len(calls) == 1  # no retry


def test_segmenter_out_of_memory_half_precision_then_cpu(monkeypatch, caplog):
    from popesfm.models import segment as S

    loaded = []
    seg = S.SamSegmenter(
        model="gpu-model",
        name="mobilesam",
        device="cuda",
        half=False,
        cpu_model=lambda: loaded.append(("mobilesam", "cpu")) or "cpu-model",
    )
    seen = []

    def encode(image):
        seen.append((seg.device, seg.half, seg.model))
        if len(seen) <= 2:
            raise _oom()
        return S._Embedding(torch.zeros(1, 256, 64, 64), image.shape[:2], (48, 64), 0.0)

    monkeypatch.setattr(seg, "_encode", encode)
    caplog.set_level(logging.WARNING, logger="popesfm")
    emb = seg._embedding(_textured(48, 64, 3))
    assert emb.features.device.type == "cpu"
    assert seen == [("cuda", False, "gpu-model"), ("cuda", True, "gpu-model"), ("cpu", False, "cpu-model")]
    assert loaded == [("mobilesam", "cpu")]
    msgs = [r.getMessage() for r in caplog.records]
    assert any("retrying at half precision" in m for m in msgs) and any("on the CPU" in m for m in msgs)


def test_descriptor_out_of_memory_smaller_batches_then_cpu(monkeypatch, caplog):
    from popesfm.models import describe as D

    desc = D.DinoV2Descriptor.__new__(D.DinoV2Descriptor)  # without loading the weights
    desc.params, desc.device, desc.name, desc.half = D.DescriptorParams(), "cuda", "dinov2", False
    batches = []

    class Net:
        def __init__(self, where):
            self.where = where

        def forward_features(self, x):
            batches.append((self.where, len(x)))
            if self.where == "gpu":
                raise _oom()
            return torch.ones(len(x), 2, 384)

    desc.model = Net("gpu")
    monkeypatch.setattr(D, "load_dinov2", lambda device, allow, size: Net(device))
    monkeypatch.setattr(torch, "as_tensor", lambda a, device=None: torch.from_numpy(np.asarray(a)))
    caplog.set_level(logging.WARNING, logger="popesfm")
    out = desc.embed([_textured(40, 40, i) for i in range(40)])
    assert out.shape == (40, 384)
    assert batches[0] == ("gpu", 32) and batches[1] == ("gpu", 4) and batches[2] == ("cpu", 4)
    assert desc.device == "cpu"
    assert sum(b[0] == "cpu" for b in batches) == 10


# ------------------------------------------------------------------------------------------ disk full
def _userns_tmpfs_works() -> str | None:
    """None when `unshare -rm` + a tmpfs mount work here (root, or unprivileged user namespaces), else why not."""
    if not shutil.which("unshare"):
        return "no `unshare` (util-linux) on this machine"
    p = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "d=$(mktemp -d) && mount -t tmpfs -o size=64k tmpfs $d"],
        capture_output=True,
        text=True,
    )
    if p.returncode != 0:
        return f"cannot mount a private tmpfs here (unshare -rm: {p.stderr.strip() or p.returncode})"
    return None


def test_disk_full_keeps_the_previous_checkpoint(messy_run, tmp_path):
    """OUT/sparse on a real 512 KiB tmpfs (private mount namespace): the model outgrows it mid-run."""
    from _messy import reconstruct_args

    why = _userns_tmpfs_works()
    if why:
        pytest.skip(why)
    assert messy_run["rc"] == 0
    out = tmp_path / "out"
    (out / "sparse").mkdir(parents=True)
    shutil.copy(messy_run["out"] / ".popesfm", out / ".popesfm")  # the marker: a popesfm folder to resume
    shutil.copytree(messy_run["out"] / "cache", out / "cache")  # this test is about writing the model
    shutil.copytree(messy_run["out"] / "masks", out / "masks")
    (out / "cache" / "database.db").unlink()
    snap = tmp_path / "snapshot"
    cmd = [sys.executable, "-m", "popesfm", *reconstruct_args(messy_run["root"], messy_run["gt"], out, "--resume")]
    script = (
        'mount -t tmpfs -o size=512k tmpfs "$1" || exit 99; shift; "$@"; rc=$?; '
        f"cp -a {out / 'sparse'} {snap}; exit $rc"
    )
    p = subprocess.run(
        ["unshare", "-rm", "sh", "-c", script, "sh", str(out / "sparse"), *cmd],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert p.returncode == 1, (p.returncode, p.stderr[-3000:])
    assert "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("popesfm: warning:")]
    assert len(lines) == 1 and lines[0].startswith("popesfm: error: disk full while writing"), p.stderr
    assert "No space left on device" in lines[0]
    assert "previous checkpoint is intact" in lines[0] and "--resume" in lines[0]
    # the surviving checkpoint: the model (no half-written temp folders beside it) and the report agree
    assert sorted(q.name for q in snap.iterdir()) == ["0"]
    import pycolmap

    rec = pycolmap.Reconstruction(str(snap / "0"))
    report = json.loads((out / "report.json").read_text())
    assert report["finished"] is False
    reg = {im.name for im in rec.images.values() if im.has_pose} - {report["prompt"]["name"]}
    assert len(reg) == report["totals"]["registered"] >= 2
    assert reg == {v["name"] for v in report["views"] if v["status"] == "registered"}
    assert len(reg) < 8  # it did run out of space before the end


# ------------------------------------------------------------------------------------- kill -9, resume
def _registered(out: Path) -> tuple[int, bool]:
    """(views registered, finished) from OUT/report.json; (-1, False) while it does not exist yet."""
    try:
        r = json.loads((out / "report.json").read_text())  # atomic writes: never half a file
    except FileNotFoundError:
        return -1, False
    return int(r["totals"]["registered"]), bool(r["finished"])


def _kill_when(proc: subprocess.Popen, cond, timeout: float = 300, sig=signal.SIGKILL) -> bool:
    """Send ``sig`` to ``proc`` as soon as ``cond()`` holds (polled every 10 ms); False when it ended first."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            proc.send_signal(sig)
            proc.wait(timeout=120)
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    proc.kill()
    raise TimeoutError("the condition never held")


@pytest.mark.slow
def test_kill_9_then_resume_matches_an_uninterrupted_run(tmp_path):
    """SIGTERM during matching, resume, kill -9 after 3 registered views, resume: same views and poses as a
    run that was never interrupted; nothing computed before an interruption is computed again."""
    from popesfm.eval.reconstruction import evaluate_poses, poses_of
    from popesfm.sfm.state import load_output
    from popesfm.synthetic import SceneConfig, generate_scene, load_gt

    scene = tmp_path / "scene"
    generate_scene(scene, SceneConfig(views=8, seed=1, width=320, height=240, elevation_deg=(25, 40)))
    gt = load_gt(scene)
    args = lambda out, *extra: [
        "reconstruct",
        str(scene / "images"),
        "--prompt",
        str(scene / "prompt.png"),  # noqa
        "--out",
        str(out),
        "--masks",
        str(scene / "gt_masks"),
        "--quiet",
        "--intrinsics",
        kstr(gt["images"][0]["K"]),
        "--prompt-intrinsics",
        kstr(gt["prompt"]["K"]),
        "--set",
        "mapper.num_neighbors=3",
        *extra,
    ]
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    ref = tmp_path / "ref"
    rc, _, err = run_cli(args(ref), tmp_path, env=env)
    assert rc == 0, err[-2000:]
    rec_ref, rep_ref = load_output(ref)

    out = tmp_path / "out"
    popen = lambda *extra: subprocess.Popen(
        [sys.executable, "-m", "popesfm", *args(out, *extra)],
        cwd=tmp_path,  # noqa
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    matches = out / "cache" / "matches"
    # 1. SIGTERM in the middle of matching: handled as Ctrl-C
    p = popen()
    assert _kill_when(p, lambda: len(list(matches.glob("*__*.npz"))) >= 6, sig=signal.SIGTERM)
    err = p.stderr.read().decode()
    assert p.returncode == 130 and "Traceback" not in err, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("popesfm: interrupted; the output folder is valid")
    done = {f: f.stat().st_mtime_ns for f in matches.glob("*.npz") if not f.name.endswith(".tmp.npz")}
    for f in done:  # every cached match is whole (written to a temp file, then renamed)
        with np.load(f) as d:
            assert d["kpts0"].shape == d["kpts1"].shape
    # 2. resumed, killed again after 3 registered views
    p = popen("--resume")
    assert _kill_when(p, lambda: _registered(out)[0] >= 3), "finished before it could be killed"
    rec, report = load_output(out)  # a valid output folder: the model loads, the report parses
    assert report["finished"] is False
    in_model = sum(im.has_pose for im in rec.images.values()) - 1  # without the prompt
    assert report["totals"]["registered"] >= 3
    assert in_model - report["totals"]["registered"] in (0, 1)  # killed between the model and the report
    for f, mtime in done.items():  # matched before the first kill: not computed again
        assert f.stat().st_mtime_ns == mtime, f
    # 3. resumed to the end
    rc, _, err = run_cli(args(out, "--resume"), tmp_path, env=env)
    assert rc == 0 and "Traceback" not in err, err[-2000:]
    rec_res, rep_res = load_output(out)
    assert rep_res["finished"] is True and rep_res["resumed"] >= 1
    reg = lambda rep: {v["name"] for v in rep["views"] if v["status"] == "registered"}  # noqa: E731
    assert reg(rep_res) == reg(rep_ref)
    ev = evaluate_poses(poses_of(rec_res), poses_of(rec_ref))  # the uninterrupted run as the reference
    assert ev["rot_err_aligned_max"] < 0.5, ev["rot_err_aligned"]
    assert ev["ATE_rel"] < 0.01


# ------------------------------------------------------------------------------------------ viewer host
def test_viewer_listens_on_localhost_only_by_default():
    import psutil

    from popesfm.viewer import LiveViewer

    with LiveViewer(port=0, verbose=False) as live:
        port = live.port
        mine = [
            c
            for c in psutil.Process().net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN and c.laddr.port == port
        ]
    assert mine and all(c.laddr.ip == "127.0.0.1" for c in mine), mine


# ------------------------------------------------------------------------------------------ memory
def test_match_store_keeps_matches_on_disk(tmp_path):
    from popesfm.sfm.matching import MatchStore, match_views
    from popesfm.sfm.views import View
    from popesfm.types import Matches

    class FakeMatcher:
        def match(self, a, b, ma=None, mb=None):
            n = 50
            k = np.random.default_rng(0).uniform(1, 60, (n, 2))
            return Matches(k, k + 1, np.full(n, 0.5))

    from PIL import Image

    views = []
    for i in range(3):
        p = tmp_path / f"{i}.png"
        Image.fromarray(_textured(64, 64, i)).save(p)
        views.append(View(name=p.name, path=p, width=64, height=64, K=np.eye(3)))
    store = MatchStore(tmp_path / "cache", [v.name for v in views])
    for i, j in ((0, 1), (1, 2)):
        store[(i, j)] = match_views(FakeMatcher(), views[i], views[j], 64, 1.0, False, cache_dir=tmp_path / "cache")
    store[(0, 2)] = Matches(np.zeros((3, 2)), np.ones((3, 2)), np.ones(3))  # no cache file: kept in memory
    assert list(store) == [(0, 1), (1, 2), (0, 2)] and len(store) == 3
    assert set(store._mem) == {(0, 2)}  # the others only as file names
    m = store[(1, 2)]
    assert len(m) == 50 and np.allclose(m.kpts1 - m.kpts0, 1)
    assert len(store[(0, 2)]) == 3 and (2, 0) not in store
    shifted = Matches(m.kpts0 + 5.0, m.kpts1, m.confidence)  # changed after matching (same length)
    store[(1, 2)] = shifted
    assert np.allclose(store[(1, 2)].kpts0, m.kpts0 + 5.0) and set(store._mem) == {(0, 2), (1, 2)}


def test_sigterm_mid_run_is_an_interrupt(tmp_path):
    """SIGTERM once the run has started (pycolmap, whose glog claims SIGTERM at import, is loaded by then):
    exit 130, one line, a valid folder."""
    from PIL import Image

    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir()
    masks.mkdir()
    for i in range(3):
        Image.fromarray(_textured(240, 320, i)).save(images / f"{i:03d}.png")
        Image.fromarray(np.full((240, 320), 255, np.uint8)).save(masks / f"{i:03d}.png")
    Image.fromarray(_textured(120, 120, 9)).save(tmp_path / "prompt.png")
    out = tmp_path / "out"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "popesfm",
            "reconstruct",
            str(images),
            "--prompt",
            str(tmp_path / "prompt.png"),
            "--out",
            str(out),
            "--masks",
            str(masks),
            "--quiet",
        ],
        cwd=tmp_path,
        env=dict(os.environ, OMP_WAIT_POLICY="PASSIVE"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    assert _kill_when(p, lambda: (out / "report.json").is_file(), timeout=120, sig=signal.SIGTERM)
    err = p.stderr.read().decode()
    assert p.returncode == 130, (p.returncode, err[-2000:])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == ["popesfm: interrupted; the output folder is valid, continue with --resume"], err
    assert json.loads((out / "report.json").read_text())["finished"] is False
