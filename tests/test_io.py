"""Image loading: every common layout becomes RGB uint8, EXIF orientation is honoured, and any corrupt
bytes give an ImageError (one line naming the file), never another exception."""

from __future__ import annotations

import io as _io

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from popesfm.io import ImageError, image_size, intrinsics_prior, list_images, load_image, parse_intrinsics

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 255, (30, 40, 3), dtype=np.uint8)


@pytest.mark.parametrize(
    "mode,ext",
    [
        ("RGB", "png"),
        ("L", "png"),
        ("RGBA", "png"),
        ("P", "png"),
        ("I;16", "png"),
        ("RGB", "jpg"),
        ("L", "jpg"),
        ("LA", "png"),
        ("RGB", "bmp"),
        ("RGB", "tiff"),
    ],
)
def test_layouts_become_rgb_uint8(tmp_path, mode, ext):
    im = Image.fromarray(RGB)
    if mode == "I;16":
        im = Image.fromarray(RGB[:, :, 0].astype(np.uint16) * 257)
    elif mode != "RGB":
        im = im.convert(mode)
    p = tmp_path / f"x.{ext}"
    im.save(p)
    arr = load_image(p)
    assert arr.dtype == np.uint8 and arr.shape == (30, 40, 3)
    if mode == "I;16":  # 16-bit scaled to 8 bits, not clipped
        assert abs(int(arr[0, 0, 0]) - int(RGB[0, 0, 0])) <= 1


def test_rgba_alpha_is_a_mask(tmp_path):
    a = np.zeros((30, 40), np.uint8)
    a[5:20, 10:30] = 255
    Image.fromarray(np.dstack([RGB, a])).save(tmp_path / "a.png")
    rgb, mask = load_image(tmp_path / "a.png", with_alpha=True)
    assert mask.sum() == 15 * 20 and (rgb[~mask] == 0).all()


def test_exif_orientation_is_honoured(tmp_path):
    im = Image.fromarray(RGB)  # 40 wide, 30 high
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise for display
    im.save(tmp_path / "o.jpg", exif=exif.tobytes(), quality=95)
    arr = load_image(tmp_path / "o.jpg")
    assert arr.shape[:2] == (40, 30)
    assert image_size(tmp_path / "o.jpg") == (30, 40)


def test_truncated_and_non_images(tmp_path):
    Image.fromarray(RGB).save(tmp_path / "t.jpg")
    data = (tmp_path / "t.jpg").read_bytes()
    (tmp_path / "t.jpg").write_bytes(data[: len(data) // 2])
    (tmp_path / "n.png").write_text("not an image")
    for name in ("t.jpg", "n.png", "missing.png"):
        with pytest.raises(ImageError) as exc:
            load_image(tmp_path / name)
        assert name in str(exc.value) and "\n" not in str(exc.value)


def test_list_images_filters_and_fails_clearly(tmp_path):
    Image.fromarray(RGB).save(tmp_path / "b.png")
    Image.fromarray(RGB).save(tmp_path / "a.JPG")
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in list_images(tmp_path)] == ["a.JPG", "b.png"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImageError, match="no images"):
        list_images(tmp_path / "empty")


def test_intrinsics_parsing_and_prior():
    assert parse_intrinsics("500,510,320,240").K[1, 1] == 510
    assert parse_intrinsics("500,320,240").K[0, 0] == 500
    for bad in ("1,2", "a,b,c,d", "0,1,2,3", "500,500,-1,2", "nan,1,1,1"):
        with pytest.raises(ValueError):
            parse_intrinsics(bad)
    pr = intrinsics_prior(None, 640, 480)
    assert pr.fx == pytest.approx(1.2 * 640) and (pr.cx, pr.cy) == (320, 240)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_corrupted_bytes_never_crash(tmp_path, data):
    buf = _io.BytesIO()
    Image.fromarray(RGB).save(buf, format=data.draw(st.sampled_from(["PNG", "JPEG", "BMP"])))
    raw = bytearray(buf.getvalue())
    for _ in range(data.draw(st.integers(1, 20))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(raw)))
    p = tmp_path / "c.img"
    p.write_bytes(bytes(raw[:cut]))
    try:
        arr = load_image(p)
    except ImageError as exc:
        assert str(p) in str(exc)
    else:
        assert arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3
