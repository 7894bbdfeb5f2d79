"""Bad input to `popesfm reconstruct` gives one clear line and a documented exit code, never a traceback,
and nothing already in the folder is lost. (Cases that fail before any model is loaded: fast.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image


def _img(path: Path, size=(64, 48), mode="RGB"):
    import zlib

    rng = np.random.default_rng(zlib.crc32(path.name.encode()))  # different files, different pixels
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
    p = subprocess.run([sys.executable, "-m", "popesfm", *args], cwd=cwd, capture_output=True, text=True, timeout=120)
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
    if kind in ("user folder --overwrite", "user folder --resume"):
        (out / "masks").mkdir(parents=True)  # a user's folder that happens to use popesfm's names
        (out / "notes.txt").write_text("precious")
        (out / "masks" / "x.png").write_bytes(b"the user's own mask")
        (out / "report.json").write_text('{"mine": true}')
        return [str(images), "--prompt", str(prompt), "--out", str(out), kind.split()[-1]]
    if kind.startswith("option "):  # "option --segmenter nope"
        return [str(images), "--prompt", str(prompt), "--out", str(out), *kind.split()[1:]]
    if kind == "resume and overwrite":
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--resume", "--overwrite"]
    if kind == "unknown config key":
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--set", "mapper.nope=1"]
    if kind.startswith("bad config value "):  # "bad config value mapper.cell_size=-1"
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--set", kind.split()[-1]]
    if kind == "invalid prompt intrinsics":
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--prompt-intrinsics", "1,2"]
    if kind == "truncated prompt":
        bad = root / "trunc.png"
        data = (prompt.parent / "prompt.png").read_bytes()
        bad.write_bytes(data[: len(data) // 2])
        return [str(images), "--prompt", str(bad), "--out", str(out)]
    if kind == "single view":
        one = root / "one"
        one.mkdir()
        _img(one / "000.png")
        return [str(one), "--prompt", str(prompt), "--out", str(out)]
    if kind == "duplicate images only":
        dup = root / "dup"
        dup.mkdir()
        _img(dup / "000.png")
        (dup / "001.png").write_bytes((dup / "000.png").read_bytes())
        return [str(dup), "--prompt", str(prompt), "--out", str(out)]
    if kind == "missing masks folder":
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--masks", str(root / "nope")]
    masks = root / "masks"
    masks.mkdir()
    for i in range(2):  # the object is in no view: every mask is empty
        Image.fromarray(np.zeros((48, 64), np.uint8)).save(masks / f"{i:03d}.png")
    if kind == "object absent from every view":
        return [str(images), "--prompt", str(prompt), "--out", str(out), "--masks", str(masks)]
    if kind == "all frames black or white":
        bw = root / "bw"
        bw.mkdir()
        Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(bw / "000.png")
        Image.fromarray(np.full((48, 64, 3), 255, np.uint8)).save(bw / "001.png")
        return [str(bw), "--prompt", str(prompt), "--out", str(out), "--masks", str(masks)]
    if kind == "prompt much larger than the views":
        big = root / "big_prompt.png"
        _img(big, (640, 640))
        return [str(images), "--prompt", str(big), "--out", str(out), "--masks", str(masks)]
    raise KeyError(kind)


CASES = [  # (case, phrase of the one-line error, exit code, phrase of an expected warning line)
    ("missing folder", "image folder does not exist", 2, None),
    ("empty folder", "no images", 2, None),
    ("only non-image files", "can be read", 2, None),
    ("prompt not an image", "prompt", 2, None),
    ("missing prompt", "prompt", 2, None),
    ("truncated prompt", "prompt: cannot read image", 2, None),
    ("invalid intrinsics", "invalid intrinsics", 2, None),
    ("invalid prompt intrinsics", "--prompt-intrinsics: invalid intrinsics", 2, None),
    ("existing output folder", "exists and is not empty", 2, None),
    ("resume and overwrite", "exclude each other", 2, None),
    # a folder popesfm did not make is never written to, whatever the flags
    ("user folder --overwrite", "is not a popesfm output folder", 2, None),
    ("user folder --resume", "is not a popesfm output folder", 2, None),
    # every model option is checked before anything is written (no folder is left to block the fixed command)
    ("option --segmenter nope", "unknown segmenter 'nope'", 2, None),
    ("option --matcher nope", "unknown matcher 'nope'", 2, None),
    ("option --device cuda", "CUDA is not available", 2, None),
    ("option --set models.device=tpu", "unknown device 'tpu'", 2, None),
    # intrinsics that no camera of a 64x48 image has (1e9 used to abort the process inside Ceres)
    ("option --intrinsics 500,500,1e9,24", "cx = 1e+09 px is not near a 64x48 image", 2, None),
    ("option --intrinsics 1e-3,1e-3,32,24", "fx = 0.001 px is not a focal length", 2, None),
    ("option --prompt-intrinsics 50,50,1e12,16", "--prompt-intrinsics: cx = 1e+12 px", 2, None),
    ("option --set bundle.huber_px=inf", "huber_px must be a positive number, got inf", 2, None),
    ("option --set twoview.confidence=nan", "bad value for 'twoview.confidence'", 2, None),
    ("unknown config key", "unknown config key", 2, None),
    # values no stage can use: a one-line reason before any work (they used to end in a traceback or a
    # misleading failure deep inside the run)
    (
        "bad config value mapper.cell_size=-1",
        "bad value for 'mapper.cell_size': cell_size must be a number at least 0",
        2,
        None,
    ),
    ("bad config value mapper.crop_enlarge=0", "crop_enlarge must be a number at least 1", 2, None),
    ("bad config value mapper.crop_size=0", "crop_size must be a number at least 32", 2, None),
    ("bad config value mapper.camera_model=FOO", "unknown camera_model 'FOO'", 2, None),
    ("bad config value bundle.huber_px=-1", "huber_px must be a positive number", 2, None),
    (
        "bad config value mapper.final_max_reproj_error=-1",
        "final_max_reproj_error must be a number at least 0",
        2,
        None,
    ),
    ("bad config value twoview.confidence=2", "confidence must be a number between 0 and 1", 2, None),
    ("single view", "need at least 2 views", 2, None),
    ("duplicate images only", "duplicate of 000.png", 2, None),
    ("missing masks folder", "--masks", 2, None),
    # these run detection (here: the masks) first, so they leave OUT/report.json with every view's reason
    ("object absent from every view", "the object was not found in any of the 2 views", 1, None),
    ("all frames black or white", "blank frame: all black", 1, None),
    ("prompt much larger than the views", "not found in any", 1, "larger than the views"),
]


@pytest.mark.parametrize("kind,message,code,warning", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gives_one_line_and_its_exit_code(case, kind, message, code, warning):
    if kind == "option --device cuda":
        import torch

        if torch.cuda.is_available():
            pytest.skip("CUDA is available here")
    root, images, prompt = case
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    args = _setup(kind, root, images, prompt)
    before.update({p: p.read_bytes() for p in root.rglob("*") if p.is_file() and p not in before})
    rc, out, err = _run(["reconstruct", *args, "--quiet"], root)  # no progress lines on stderr
    assert rc == code, (rc, err)
    assert "Traceback" not in err + out
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("popesfm: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], err  # one error line, last
    assert all(ln.startswith("popesfm: warning:") for ln in lines[:-1]), err
    assert message in errors[0], errors[0]
    if warning:
        assert any(warning in ln for ln in lines[:-1]), err
    else:
        assert len(lines) == 1, err
    for p, data in before.items():  # nothing that was there is lost or changed
        assert p.is_file() and p.read_bytes() == data, p
    if code == 2 and kind != "existing output folder" and not kind.startswith("user folder"):
        assert not (root / "out").exists()  # a bad input leaves no output folder behind
    elif code == 1:  # the job ran: every view's reason is in the report
        report = json.loads((root / "out" / "report.json").read_text())
        assert report["finished"] and all(v["status"] == "failed" and v["reason"] for v in report["views"])


# ---------------------------------------------------------------------------------------------------------
# Cases that reach the models: one real `reconstruct` on a tiny synthetic scene (320x240, GT masks so that
# detection is not the point) whose images folder holds every kind of awkward file at once. Each row of the
# table is checked against that one run: its per-view status and reason in report.json, and for the image
# layouts that the view registered where the ground truth says.
# ---------------------------------------------------------------------------------------------------------
# (file, expected status, a phrase of the reason); the layouts must also register at their GT pose
MESSY = [
    ("000.png", "registered", ""),
    ("001.png", "registered", ""),  # grayscale
    ("002.png", "registered", ""),  # RGBA
    ("003.png", "registered", ""),  # 16-bit
    ("004.png", "registered", ""),  # palette
    ("005.jpg", "registered", ""),  # EXIF orientation 6
    ("006.png", "registered", ""),  # 4x larger image: its own camera, --intrinsics scaled to it
    ("007.png", "registered", ""),
    ("fake.png", "failed", "not an image"),
    ("trunc.jpg", "failed", "cannot read image"),
    ("trunc.png", "failed", "cannot read image"),
    ("black.png", "failed", "blank frame: all black"),
    ("white.png", "failed", "blank frame: all white"),
    ("000_copy.png", "failed", "duplicate of 000.png"),
]


def test_messy_folder_run_succeeds_quietly(messy_run):
    r = messy_run
    assert r["rc"] == 0, r["stderr"][-2000:]
    assert "Traceback" not in r["stderr"] + r["stdout"]
    for p, data in r["before"].items():  # inputs and the user's own files are untouched
        assert p.is_file() and p.read_bytes() == data, p
    report = json.loads((r["out"] / "report.json").read_text())
    assert report["finished"] is True
    names = [v["name"] for v in report["views"]]
    assert sorted(names) == sorted(n for n, _, _ in MESSY)  # every image file has a status; notes.txt none
    assert len(set(names)) == len(names)


@pytest.mark.parametrize("name,status,reason", MESSY, ids=[m[0] for m in MESSY])
def test_messy_folder_per_view_status(messy_run, name, status, reason):
    from popesfm.eval.reconstruction import evaluate_poses, poses_of
    from popesfm.sfm.state import load_output

    r = messy_run
    report = json.loads((r["out"] / "report.json").read_text())
    entry = next(v for v in report["views"] if v["name"] == name)
    assert entry["status"] == status, entry
    assert reason in entry["reason"] and "\n" not in entry["reason"], entry
    if status == "failed":
        assert name in r["stdout"]  # the summary lists it with its reason
        return
    rec, _ = load_output(r["out"])
    img = next(im for im in rec.images.values() if im.name == name)
    cam = rec.camera(img.camera_id)
    size = (1280, 960) if name == "006.png" else (320, 240)
    assert (cam.width, cam.height) == size  # one camera per image size, in the original pixels
    K = np.asarray(r["gt"]["images"][int(name[:3])]["K"], float) * ([[size[0] / 320]] * 2 + [[1]])
    assert np.allclose(cam.calibration_matrix(), K, atol=1e-6)
    gt = {im["name"].replace("005.png", "005.jpg"): (im["R"], im["t"]) for im in r["gt"]["images"]}
    ev = evaluate_poses(poses_of(rec), gt)
    assert ev["rot_err_aligned"][name] < 3.0, ev["rot_err_aligned"]  # 320x240 images: about 1-2 deg


def test_very_large_views_are_downscaled_for_the_detector(tmp_path):
    """A 3200x2400 view reaches the detector at mapper.max_image_side (1600) px with its K scaled; the mask,
    box and intrinsics it leaves are in the original pixels."""
    from types import SimpleNamespace

    from popesfm.io import load_mask
    from popesfm.sfm.config import ReconstructConfig
    from popesfm.sfm.inputs import views_from_inputs
    from popesfm.sfm.masks import detect_objects
    from popesfm.sfm.run import RunState

    images = tmp_path / "images"
    images.mkdir()
    yy, xx = np.mgrid[0:2400, 0:3200]
    big = np.dstack([(xx // 16 % 200), (yy // 16 % 200), np.full_like(xx, 60)]).astype(np.uint8)
    big[1000:1800, 2000:2800] = 255  # the object, box (2000, 1000, 2800, 1800)
    Image.fromarray(big).save(images / "big.png", compress_level=1)
    _img(images / "small.png", (320, 240))
    prompt = tmp_path / "prompt.png"
    _img(prompt, (64, 64))
    from popesfm.sfm.outdir import claim_output

    claim = claim_output(tmp_path / "out")
    run = RunState(claim.layout, ReconstructConfig())
    run.prompt, run.views, _ = views_from_inputs(images, prompt, None, None)
    run.all = [run.prompt] + run.views
    run.report["images_dir"] = str(images)
    seen = []

    class Detector:  # stands in for the models: finds the white square in whatever size it is given
        def prepare_prompt(self, img, K, mask):
            return SimpleNamespace(mask=np.ones(img.shape[:2], bool))

        def detect(self, prompt_img, prompt_mask, image, K_prompt=None, K_target=None, prompt=None, matches=True):
            seen.append((image.shape[:2], np.asarray(K_target).copy()))
            return SimpleNamespace(ok=True, mask=image.min(axis=2) == 255, score=1.0, reason="")

    run.loaded["detector"] = Detector()
    detect_objects(run, None)
    v = next(v for v in run.views if v.name == "big.png")
    (shape, K), (shape_small, K_small) = seen  # files in name order: big.png, small.png
    assert shape == (1200, 1600) and shape_small == (240, 320)
    assert np.allclose(K[:2], v.K[:2] * 0.5) and np.allclose(K_small, run.views[1].K)
    assert (v.width, v.height) == (3200, 2400) and v.K[0, 2] == 1600  # the view keeps its own pixels
    mask = load_mask(v.mask_path)
    assert mask.shape == (2400, 3200)
    assert np.allclose(v.box, [2000, 1000, 2800, 1800], atol=2), v.box
    assert v.info["detected_at"] == [1600, 1200]
    claim.release()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_randomly_corrupted_view_never_crashes_reconstruct(tmp_path_factory, data):
    """Corrupted bytes in one view: reconstruct gives that view a one-line status and goes on (here up to its
    one-line 'object not found' end, since every mask is empty: no models needed)."""
    from popesfm.sfm.pipeline import reconstruct
    from popesfm.sfm.run import ReconstructError

    root = tmp_path_factory.mktemp("corrupt")
    images, masks = root / "images", root / "masks"
    images.mkdir()
    masks.mkdir()
    for i in range(2):
        _img(images / f"{i:03d}.png")
        Image.fromarray(np.zeros((48, 64), np.uint8)).save(masks / f"{i:03d}.png")
    fmt = data.draw(st.sampled_from(["PNG", "JPEG", "BMP", "TIFF"]))
    import io

    buf = io.BytesIO()
    Image.open(images / "000.png").save(buf, format=fmt)
    raw = bytearray(buf.getvalue())
    for _ in range(data.draw(st.integers(0, 12))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    raw = raw[: data.draw(st.integers(1, len(raw)))]
    bad = images / f"bad.{fmt.lower()}"
    bad.write_bytes(bytes(raw))
    Image.fromarray(np.zeros((48, 64), np.uint8)).save(masks / "bad.png")
    prompt = root / "prompt.png"
    _img(prompt, (32, 32))
    with pytest.raises(ReconstructError) as exc:
        reconstruct(images, prompt, root / "out", masks=masks)
    assert "\n" not in str(exc.value)
    if exc.value.code == 2:  # only possible when the corrupt file left fewer than 2 views
        assert "need at least 2 views" in str(exc.value)
        return
    assert exc.value.code == 1 and "not found in any" in str(exc.value)
    report = json.loads((root / "out" / "report.json").read_text())
    entry = next(v for v in report["views"] if v["name"] == bad.name)
    assert entry["status"] == "failed" and entry["reason"] and "\n" not in entry["reason"], entry


def _rotation_only_scene(root: Path, n: int = 4):
    """Views (and the prompt, a crop of one more) all taken from one camera centre, turning only."""
    import cv2

    from popesfm.synthetic import SceneConfig, intrinsics, look_at, make_scene

    scene = make_scene(SceneConfig(seed=1, width=320, height=240))
    K = intrinsics(320, 240)
    C = np.array([2.8, 1.6, 2.2])
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    offsets = [(0.15 * np.cos(a), 0.15 * np.sin(a), 0.1 * np.sin(2 * a)) for a in np.linspace(0, 2 * np.pi, n + 1)]
    for i, off in enumerate(offsets):
        R, t = look_at(C, off, roll_deg=4.0 * i)
        rgb, _, _ = scene.render(K, R, t, 320, 240)
        vis, _, _ = scene.visibility(K, R, t, 320, 240)
        if i < n:
            cv2.imwrite(str(root / "images" / f"{i:03d}.png"), rgb[:, :, ::-1])
            cv2.imwrite(str(root / "masks" / f"{i:03d}.png"), vis.astype(np.uint8) * 255)
        else:  # the prompt: a tight crop of the object, its K shifted with it
            ys, xs = np.nonzero(vis)
            x0, y0, x1, y1 = max(0, xs.min() - 6), max(0, ys.min() - 6), xs.max() + 7, ys.max() + 7
            cv2.imwrite(str(root / "prompt.png"), rgb[y0:y1, x0:x1, ::-1])
            cv2.imwrite(str(root / "masks" / "prompt.png"), vis[y0:y1, x0:x1].astype(np.uint8) * 255)
            Kp = K.copy()
            Kp[0, 2] -= x0
            Kp[1, 2] -= y0
    return K, Kp


@pytest.mark.parametrize("n", [4, pytest.param(3, marks=pytest.mark.slow)])
def test_pure_rotation_no_parallax_is_one_clear_line(tmp_path, n):
    """Every camera at one place: nothing can be triangulated; the run says so in one line (exit 1), with
    every view's reason in report.json (with 3 views a homography bootstrap is accepted today, and then no
    3-D point survives: the same exit 1, another line)."""
    from _messy import kstr

    K, Kp = _rotation_only_scene(tmp_path, n)
    rc, out, err = _run(
        [
            "reconstruct",
            str(tmp_path / "images"),
            "--prompt",
            str(tmp_path / "prompt.png"),
            "--out",
            str(tmp_path / "out"),
            "--masks",
            str(tmp_path / "masks"),
            "--quiet",
            "--intrinsics",
            kstr(K),
            "--prompt-intrinsics",
            kstr(Kp),
            "--set",
            "mapper.num_neighbors=2",
        ],
        tmp_path,
    )
    assert "Traceback" not in err + out
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("popesfm: error:"), (rc, err)
    assert "parallax" in lines[0], lines[0]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["finished"]
    if "no 3-D point survived" not in lines[0]:
        assert all(v["status"] == "failed" and v["reason"] for v in report["views"])


_TINY: dict = {}


def _tiny_scene(tmp_path_factory):
    """6 views of a synthetic scene with GT masks (built once per session)."""
    if "root" not in _TINY:
        import shutil

        from popesfm.synthetic import SceneConfig, generate_scene, load_gt

        root = tmp_path_factory.mktemp("tiny")
        generate_scene(root, SceneConfig(views=6, seed=1, width=320, height=240, elevation_deg=(25, 40)))
        gt = load_gt(root)
        (root / "masks").mkdir()
        for im in gt["images"]:
            shutil.copy(root / im["mask"], root / "masks" / im["name"])
        _TINY.update(root=root, gt=gt)
    return _TINY["root"], _TINY["gt"]


@pytest.mark.slow
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_randomly_corrupted_view_through_the_whole_pipeline(tmp_path_factory, data):
    """One view's bytes corrupted at random in a real scene: the run ends normally (exit 0, or a one-line
    ReconstructError), and the corrupted view has a status; the other views are not affected by it."""
    import io
    import shutil

    from _messy import kstr

    from popesfm.sfm.config import ReconstructConfig
    from popesfm.sfm.pipeline import reconstruct
    from popesfm.sfm.run import ReconstructError

    root, gt = _tiny_scene(tmp_path_factory)
    work = tmp_path_factory.mktemp("run")
    images = work / "images"
    shutil.copytree(root / "images", images)
    fmt = data.draw(st.sampled_from(["PNG", "JPEG"]))
    buf = io.BytesIO()
    Image.open(images / "002.png").convert("RGB").save(buf, format=fmt)
    raw = bytearray(buf.getvalue())
    for _ in range(data.draw(st.integers(1, 8))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    raw = raw[: data.draw(st.integers(len(raw) // 2, len(raw)))]
    (images / "002.png").unlink()
    (images / f"002.{fmt.lower()}").write_bytes(bytes(raw))
    cfg = ReconstructConfig()
    cfg.mapper.num_neighbors = 2
    try:
        res = reconstruct(
            images,
            root / "prompt.png",
            work / "out",
            cfg,
            masks=root / "masks",
            intrinsics=kstr(gt["images"][0]["K"]),
            prompt_intrinsics=kstr(gt["prompt"]["K"]),
        )
        report = res.report
    except ReconstructError as exc:
        assert "\n" not in str(exc)
        report = json.loads((work / "out" / "report.json").read_text())
    entry = next(v for v in report["views"] if v["name"] == f"002.{fmt.lower()}")
    assert entry["status"] in ("registered", "failed") and "\n" not in entry.get("reason", "")
    assert entry["status"] == "registered" or entry["reason"]
