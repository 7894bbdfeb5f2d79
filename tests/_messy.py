"""A tiny synthetic scene (popesfm.synthetic, 320x240, 8 views, GT masks) whose images folder holds every
awkward input at once, and one real ``popesfm reconstruct`` of it (tests/test_bad_input.py, test_faults.py).

The views are rewritten as grayscale, RGBA, 16-bit, palette, EXIF-rotated JPEG and a 4x larger image (its
own camera), and the folder gets a text file, a fake PNG, a truncated JPEG and PNG, an all-black and an
all-white frame and a byte-identical duplicate.
"""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image


def kstr(K) -> str:
    K = np.asarray(K, float)
    return f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"


def run_cli(args, cwd, timeout=300, env=None):
    """``python -m popesfm ARGS`` in a subprocess: (exit code, stdout, stderr)."""
    p = subprocess.run(
        [sys.executable, "-m", "popesfm", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )
    return p.returncode, p.stdout, p.stderr


def _bytes(arr, fmt) -> bytes:
    b = io.BytesIO()
    Image.fromarray(arr).save(b, format=fmt)
    return b.getvalue()


def messy_folder(root: Path):
    """Writes ``root/scene`` (synthetic scene) and ``root/masks``; returns (images dir, masks dir, gt)."""
    import cv2

    from popesfm.synthetic import SceneConfig, generate_scene, load_gt

    generate_scene(root / "scene", SceneConfig(views=8, seed=1, width=320, height=240, elevation_deg=(25, 40)))
    gt = load_gt(root / "scene")
    images, masks = root / "scene" / "images", root / "masks"
    masks.mkdir()
    for im in gt["images"]:
        shutil.copy(root / "scene" / im["mask"], masks / im["name"])
    rgb = {im["name"]: np.asarray(Image.open(images / im["name"]).convert("RGB")) for im in gt["images"]}
    Image.fromarray(rgb["001.png"]).convert("L").save(images / "001.png")  # grayscale
    alpha = np.full(rgb["002.png"].shape[:2], 255, np.uint8)
    alpha[:4] = 0  # a real alpha channel (composited on black), not a constant one
    Image.fromarray(np.dstack([rgb["002.png"], alpha])).save(images / "002.png")  # RGBA
    cv2.imwrite(str(images / "003.png"), rgb["003.png"][:, :, ::-1].astype(np.uint16) * 257)  # 16-bit RGB
    Image.fromarray(rgb["004.png"]).convert("P", palette=Image.ADAPTIVE, colors=256).save(images / "004.png")
    exif = Image.Exif()
    exif[0x0112] = 6  # stored rotated; displayed (and reconstructed) upright
    Image.fromarray(np.ascontiguousarray(np.rot90(rgb["005.png"], 1))).save(
        images / "005.jpg", quality=95, exif=exif.tobytes()
    )
    (images / "005.png").unlink()
    big = cv2.resize(rgb["006.png"], (1280, 960), interpolation=cv2.INTER_CUBIC)  # another size, same camera
    Image.fromarray(big).save(images / "006.png")
    m = cv2.imread(str(masks / "006.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(masks / "006.png"), cv2.resize(m, (1280, 960), interpolation=cv2.INTER_NEAREST))
    # files that must each get a per-view status (and not stop the run)
    (images / "notes.txt").write_text("not an image, ignored by extension")
    (images / "fake.png").write_bytes(b"this is not a png")
    buf = _bytes(rgb["007.png"], "JPEG")
    (images / "trunc.jpg").write_bytes(buf[: len(buf) // 2])
    buf = _bytes(rgb["007.png"], "PNG")
    (images / "trunc.png").write_bytes(buf[: len(buf) * 2 // 3])
    Image.fromarray(np.zeros((240, 320, 3), np.uint8)).save(images / "black.png")
    Image.fromarray(np.full((240, 320, 3), 255, np.uint8)).save(images / "white.png")
    shutil.copy(images / "000.png", images / "000_copy.png")
    return images, masks, gt


def reconstruct_args(root: Path, gt, out: Path, *extra: str) -> list[str]:
    return [
        "reconstruct",
        str(root / "scene" / "images"),
        "--prompt",
        str(root / "scene" / "prompt.png"),
        "--out",
        str(out),
        "--masks",
        str(root / "masks"),
        "--quiet",
        "--intrinsics",
        kstr(gt["images"][0]["K"]),
        "--prompt-intrinsics",
        kstr(gt["prompt"]["K"]),
        "--set",
        "mapper.num_neighbors=3",
        *extra,
    ]


def messy_run(root: Path) -> dict:
    """Build the folder and reconstruct it once into ``root/out`` (a popesfm output folder that also holds a
    user's file: ``--overwrite`` must leave it)."""
    images, masks, gt = messy_folder(root)
    from popesfm.sfm.outdir import claim_output

    out = root / "out"
    claim_output(out).release()  # an output folder popesfm made earlier, where the user then added a file
    (out / "notes.md").write_text("the user's own file in the output folder")
    before = {p: p.read_bytes() for p in list(images.iterdir()) + [out / "notes.md"]}
    rc, stdout, stderr = run_cli(reconstruct_args(root, gt, out, "--overwrite"), root)
    return {"root": root, "out": out, "gt": gt, "rc": rc, "stdout": stdout, "stderr": stderr, "before": before}
