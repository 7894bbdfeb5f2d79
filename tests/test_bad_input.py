"""Bad input to `popesfm reconstruct` gives one clear line and a documented exit code, never a traceback,
and nothing already in the folder is lost. (Cases that fail before any model is loaded: fast.)"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image


def _img(path: Path, size=(64, 48), mode="RGB"):
    rng = np.random.default_rng(0)
    arr = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    im = Image.fromarray(arr)
    if mode != "RGB":
        im = im.convert(mode)
    im.save(path)


@pytest.fixture()
def case(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for i in range(2):
        _img(images / f"{i:03d}.png")
    prompt = tmp_path / "prompt.png"
    _img(prompt, (32, 32))
    return tmp_path, images, prompt


def _run(args, cwd):
    p = subprocess.run([sys.executable, "-m", "popesfm", *args], cwd=cwd, capture_output=True, text=True,
                       timeout=120)
    return p.returncode, p.stdout, p.stderr


def _setup(kind, root: Path, images: Path, prompt: Path):
    """Returns the reconstruct arguments for one bad-input case (and prepares its files)."""
    out = root / "out"
    if kind == "missing folder":
        return [str(root / "nope"), "--prompt", str(prompt), "--out", str(out)]
    if kind == "empty folder":
        empty = root / "empty"
        empty.mkdir()
        return [str(empty), "--prompt", str(prompt), "--out", str(out)]
    if kind == "only non-image files":
        junk = root / "junk"
        junk.mkdir()
        (junk / "notes.txt").write_text("hello")
        (junk / "fake.png").write_bytes(b"not a png at all")
        return [str(junk), "--prompt", str(prompt), "--out", str(out)]
    if kind == "prompt not an image":
        bad = root / "prompt.jpg"
        bad.write_bytes(b"\x00\x01garbage")
        return [str(images), "--prompt", str(bad), "--out", str(out)]
    if kind == "missing prompt":
        return [str(images), "--prompt", str(root / "nope.png"), "--out", str(out)]
    if kind == "invalid intrinsics":
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--intrinsics", "500,-1,320"]
    if kind == "existing output folder":
        out.mkdir()
        (out / "keep.txt").write_text("precious")
        return [str(images), "--prompt", str(prompt), "--out", str(out)]
    if kind == "resume and overwrite":
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--resume", "--overwrite"]
    if kind == "unknown config key":
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--set", "mapper.nope=1"]
    raise KeyError(kind)


CASES = [
    ("missing folder", "image folder does not exist"),
    ("empty folder", "no images"),
    ("only non-image files", "can be read"),
    ("prompt not an image", "prompt"),
    ("missing prompt", "prompt"),
    ("invalid intrinsics", "invalid intrinsics"),
    ("existing output folder", "exists and is not empty"),
    ("resume and overwrite", "exclude each other"),
    ("unknown config key", "unknown config key"),
]


@pytest.mark.parametrize("kind,message", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gives_one_line_and_exit_2(case, kind, message):
    root, images, prompt = case
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    args = _setup(kind, root, images, prompt)
    before.update({p: p.read_bytes() for p in root.rglob("*") if p.is_file() and p not in before})
    rc, out, err = _run(["reconstruct", *args], root)
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("popesfm: error:"), err
    assert message in lines[0], lines[0]
    for p, data in before.items():  # nothing that was there is lost or changed
        assert p.is_file() and p.read_bytes() == data, p
    if kind != "existing output folder":
        assert not (root / "out").exists()  # a bad input leaves no output folder behind
