"""popesfm writes only into output folders it made, one run at a time, and a damaged output folder gives one
line naming the file (docs/formats.md, "The output folder"; docs/cli.md, exit codes)."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from popesfm.sfm.outdir import LOCK, MARKER, OWNED, OutputFolderError, claim_output, read_marker


def _cli(args, cwd, timeout=300):
    p = subprocess.run(
        [sys.executable, "-m", "popesfm", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout
    )
    return p.returncode, p.stdout, p.stderr


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip() and not ln.startswith("popesfm: warning:")]
    assert len(lines) == 1 and lines[0].startswith("popesfm: error:"), err
    assert "Traceback" not in err
    return lines[0]


# ------------------------------------------------------------------------------------------ claim_output
def test_a_new_folder_is_marked_first_and_locked(tmp_path):
    with claim_output(tmp_path / "out") as claim:
        assert read_marker(claim.layout.root)["format"] == "popesfm-output"
        assert (claim.layout.root / LOCK).is_file()
        with pytest.raises(OutputFolderError, match=rf"in use by another popesfm run \(pid {os.getpid()}"):
            claim_output(tmp_path / "out", resume=True)
    claim_output(tmp_path / "out", resume=True).release()  # released: usable again


def test_overwrite_removes_only_what_popesfm_wrote(tmp_path):
    out = tmp_path / "out"
    claim_output(out).release()
    for name in OWNED:
        (out / name).mkdir(exist_ok=True) if "." not in name else (out / name).write_text("old")
    (out / "masks" / "a.png").write_bytes(b"old mask")
    (out / ".report.json.abc123.tmp").write_text("half a write")
    (out / "notes.txt").write_text("mine")
    (out / "mine").mkdir()
    (out / "mine" / "masks").mkdir()
    with pytest.raises(OutputFolderError, match="--resume to continue it or --overwrite"):
        claim_output(out)
    claim_output(out, overwrite=True).release()
    left = sorted(p.name for p in out.iterdir())
    assert left == sorted([MARKER, LOCK, "cache", "masks", "mine", "notes.txt"]), left
    assert (out / "notes.txt").read_text() == "mine" and (out / "mine" / "masks").is_dir()
    assert not any((out / "masks").iterdir())


@pytest.mark.parametrize("flags", [{}, {"resume": True}, {"overwrite": True}])
def test_a_folder_without_the_marker_is_never_touched(tmp_path, flags):
    out = tmp_path / "user"
    (out / "masks").mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    (out / "masks" / "x.png").write_bytes(b"mine too")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(OutputFolderError, match="notes.txt"):
        claim_output(out, **flags)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_a_damaged_or_newer_marker_is_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / MARKER).write_text("garbage")
    with pytest.raises(OutputFolderError, match="damaged"):
        claim_output(out, resume=True)
    (out / MARKER).write_text(json.dumps({"format": "popesfm-output", "version": 99}))
    with pytest.raises(OutputFolderError, match="newer popesfm"):
        claim_output(out, overwrite=True)


def test_a_second_process_is_refused_and_a_killed_holder_leaves_no_stale_lock(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom popesfm.sfm.outdir import claim_output\n"
            f"c = claim_output({str(out)!r})\nprint('held', flush=True)\ntime.sleep(600)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OutputFolderError, match=rf"in use by another popesfm run \(pid {holder.pid} "):
            claim_output(out, resume=True)
    finally:
        holder.kill()  # kill -9: the kernel drops the lock with the process
        holder.wait()
    claim_output(out, resume=True).release()


# ------------------------------------------------------------------------- one real run, then its faults
@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished reconstruction of a 6-view 320x240 scene (GT masks) whose images folder also holds a
    symbolic-link loop; built once for this module."""
    from popesfm.synthetic import SceneConfig, generate_scene

    root = tmp_path_factory.mktemp("safety")
    generate_scene(root / "scene", SceneConfig(views=6, seed=1, width=320, height=240, elevation_deg=(25, 40)))
    os.symlink("loop.png", root / "scene" / "images" / "loop.png")
    args = [
        "reconstruct",
        "scene/images",
        "--prompt",
        "scene/prompt.png",
        "--masks",
        "scene/gt_masks",
        "--quiet",
        "--set",
        "mapper.num_neighbors=3",
    ]
    rc, out, err = _cli([*args, "--out", "out"], root)
    assert rc == 0, err
    return root, args


def _copy(finished, tmp_path) -> tuple[Path, list[str]]:
    root, args = finished
    shutil.copytree(root / "out", tmp_path / "out", symlinks=True)
    (tmp_path / "scene").symlink_to(root / "scene")
    return tmp_path / "out", args


def test_the_run_reports_the_link_loop_and_writes_its_log(finished):
    root, _ = finished
    report = json.loads((root / "out" / "report.json").read_text())
    loop = next(v for v in report["views"] if v["name"] == "loop.png")
    assert loop["status"] == "failed" and "symbolic-link loop" in loop["reason"]
    log = (root / "out" / "log.txt").read_text()
    assert "popesfm reconstruct scene/images" in log and "register" in log
    assert "registered 6/6 views + prompt" in log


def test_resume_of_a_finished_folder_changes_nothing(finished, tmp_path):
    out, args = _copy(finished, tmp_path)
    files = [p for p in out.rglob("*") if p.is_file() and p.name not in ("log.txt", LOCK)]
    before = {p: p.read_bytes() for p in files}
    rc, _, err = _cli([*args, "--out", "out", "--resume"], tmp_path)
    assert rc == 0, err
    assert {p: p.read_bytes() for p in files} == before
    assert "already finished" in (out / "log.txt").read_text()


def _garbage_count_points3d(out: Path) -> None:
    path = out / "sparse" / "0" / "points3D.bin"
    data = bytearray(path.read_bytes())
    data[:8] = struct.pack("<Q", 2**62)  # a count field that would allocate exabytes if believed
    path.write_bytes(bytes(data))


DAMAGE = [  # (what, how, phrase of the one-line error)
    ("report.json", lambda out: (out / "report.json").write_text("{not json"), "report.json is damaged"),
    ("images.bin", lambda out: (out / "sparse" / "0" / "images.bin").write_bytes(os.urandom(300)), "images.bin"),
    ("points3D.bin count", _garbage_count_points3d, "points3D.bin"),
    ("settings.json", lambda out: (out / "cache" / "settings.json").write_text("]]"), "settings.json is damaged"),
    ("settings.json missing", lambda out: (out / "cache" / "settings.json").unlink(), "no settings.json"),
]


@pytest.mark.parametrize("what,damage,phrase", DAMAGE, ids=[d[0] for d in DAMAGE])
def test_resume_of_a_damaged_folder_names_the_file(finished, tmp_path, what, damage, phrase):
    out, args = _copy(finished, tmp_path)
    damage(out)
    t0 = time.time()
    rc, _, err = _cli([*args, "--out", "out", "--resume"], tmp_path)
    line = _one_error_line(err)
    assert rc == 2 and phrase in line and "--overwrite" in line, line
    assert time.time() - t0 < 120


def test_a_damaged_cache_file_is_computed_again(finished, tmp_path):
    out, args = _copy(finished, tmp_path)
    report = json.loads((out / "report.json").read_text())
    report["finished"] = False  # a run stopped before its end, whose match cache then got damaged
    (out / "report.json").write_text(json.dumps(report))
    shutil.rmtree(out / "sparse")
    damaged = sorted((out / "cache" / "matches").glob("*.npz"))[0]
    damaged.write_bytes(b"PK\x03\x04 not a zip any more")
    rc, _, err = _cli([*args, "--out", "out", "--resume"], tmp_path)
    assert rc == 0, err
    assert damaged.name in err and "damaged" in err  # a warning naming it
    assert json.loads((out / "report.json").read_text())["totals"]["registered"] == 6


# ------------------------------------------------------------------------------------------ big images
def _png_header(path: Path, w: int, h: int) -> None:
    """A PNG whose header claims ``w`` x ``h`` pixels (the size check must not decode it)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    body = chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + chunk(b"IDAT", zlib.compress(b"\0"))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + body + chunk(b"IEND", b""))


@pytest.mark.filterwarnings("error")  # no raw PIL warning line either
def test_an_image_above_the_pixel_limit_is_refused_without_decoding(tmp_path):
    from popesfm.io import MAX_IMAGE_PIXELS, ImageError, image_size, load_image

    _png_header(tmp_path / "huge.png", 12000, 12000)
    assert MAX_IMAGE_PIXELS < 12000 * 12000
    for read in (image_size, load_image):
        with pytest.raises(ImageError, match=r"image too large \(12000x12000"):
            read(tmp_path / "huge.png")


# ------------------------------------------------------------------------------------------ export
def test_export_refuses_a_non_empty_folder_unless_overwrite(finished, tmp_path):
    root, _ = finished
    to = tmp_path / "exp"
    to.mkdir()
    (to / "notes.txt").write_text("mine")
    rc, _, err = _cli(["export", str(root / "out"), "--format", "colmap-text", "--to", str(to)], tmp_path)
    assert rc == 2 and "is not empty" in _one_error_line(err)
    assert sorted(p.name for p in to.iterdir()) == ["notes.txt"]
    rc, _, err = _cli(
        ["export", str(root / "out"), "--format", "colmap-text", "--to", str(to), "--overwrite"], tmp_path
    )
    assert rc == 0, err
    assert (to / "notes.txt").read_text() == "mine" and len(list(to.iterdir())) > 1


def test_no_traceback_for_an_unexpected_error(tmp_path, monkeypatch, capsys):
    """An error popesfm did not foresee is one line on the console; the traceback goes to OUT/log.txt."""
    from popesfm.sfm import pipeline

    def boom(*a, **k):
        raise KeyError("something unforeseen")

    images = tmp_path / "images"
    images.mkdir()
    from PIL import Image

    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(images / f"{i}.png")
    Image.fromarray(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)).save(tmp_path / "p.png")
    monkeypatch.setattr(pipeline, "run_stages", boom)
    from popesfm import cli

    monkeypatch.delenv("POPESFM_DEBUG", raising=False)
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "popesfm",
            "reconstruct",
            str(images),
            "--prompt",
            str(tmp_path / "p.png"),
            "--out",
            str(tmp_path / "out"),
            "--quiet",
        ],
    )
    with pytest.raises(SystemExit) as exc:
        cli.run()
    err = capsys.readouterr().err
    assert exc.value.code == 1 and "Traceback" not in err, err
    assert "something unforeseen" in _one_error_line(err) and "log.txt" in err
    log = (tmp_path / "out" / "log.txt").read_text()
    assert "Traceback" in log and "KeyError" in log


# ------------------------------------------------------------------------------------------ viewer
@pytest.fixture(scope="module")
def live():
    from popesfm.viewer import LiveViewer

    with LiveViewer(port=0, verbose=False) as v:
        yield v


def _http_status(port: int, host_header: str, origin: str | None = None) -> int:
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    headers = {"Host": host_header} | ({"Origin": origin} if origin else {})
    conn.request("GET", "/", headers=headers)
    status = conn.getresponse().status
    conn.close()
    return status


def test_viewer_serves_its_page_to_localhost_only(live):
    p = live.port
    assert _http_status(p, f"127.0.0.1:{p}") == 200
    assert _http_status(p, f"localhost:{p}") == 200
    assert _http_status(p, "evil.example") == 403  # a DNS name rebound to 127.0.0.1
    assert _http_status(p, f"127.0.0.1:{p}", origin="http://evil.example") == 403


def test_viewer_websocket_refuses_other_origins(live):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    url = f"ws://127.0.0.1:{live.port}"
    with connect(url, origin=f"http://127.0.0.1:{live.port}", subprotocols=["viser-v1"], open_timeout=10) as ws:
        assert ws.response.status_code == 101  # the handshake was accepted
    for origin in ("http://evil.example", "null", "http://127.0.0.1.evil.example"):
        with pytest.raises(InvalidStatus) as exc:
            connect(url, origin=origin, subprotocols=["viser-v1"], open_timeout=10)
        assert exc.value.response.status_code == 403
    with pytest.raises(InvalidStatus):
        connect(url, additional_headers={"Host": "evil.example"}, subprotocols=["viser-v1"], open_timeout=10)


def test_wider_hosts_need_the_same_origin():
    from popesfm.viewer.access import refusal

    assert refusal("0.0.0.0", "192.168.1.5:8080", None) == ""
    assert refusal("0.0.0.0", "192.168.1.5:8080", "http://192.168.1.5:8080") == ""
    assert refusal("0.0.0.0", "192.168.1.5:8080", "http://evil.example")
    assert refusal("0.0.0.0", "192.168.1.5:8080", "http://192.168.1.5:9999")
    assert refusal("127.0.0.1", "[::1]:8080", "http://[::1]:8080") == ""
    assert refusal("127.0.0.1", "localhost.evil.example", None)


def test_viewer_on_all_interfaces_warns_with_the_addresses():
    from popesfm.viewer import LiveViewer

    lines: list[str] = []
    with LiveViewer(host="0.0.0.0", port=0, print_fn=lines.append):
        pass
    warning = next(ln for ln in lines if ln.startswith("warning:"))
    assert "reachable from the network" in warning and "http://" in warning


def test_viewer_opens_only_images_of_the_run(live, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    (images / "a.png").write_bytes(b"x")
    (tmp_path / "secret.png").write_bytes(b"x")
    os.symlink(tmp_path / "secret.png", images / "link.png")
    (tmp_path / "prompt.png").write_bytes(b"x")
    with live._lock:
        live._report = {"views": [], "prompt": {"path": str(tmp_path / "not-an-image.txt")}, "images_dir": str(images)}
        live._prompt_name = "prompt.png"
    assert live._image_path("a.png") == (images / "a.png").resolve()
    for name in ("../secret.png", "link.png", "/etc/passwd", "..", "prompt.png"):
        assert live._image_path(name) is None, name
