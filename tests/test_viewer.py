"""The viewer: pose conversions, observer cost / throttling, and the page in a real headless chromium.

Browser tests need Debian's chromium (``make test-sysdeps`` installs it when root); they skip with a reason
where it is missing.  The scenes are built here: a pycolmap model of a few cameras around a ball of pure-red
points, images, masks and a report.json as the mapper writes them (schema: popesfm/sfm/state.py).
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from _browser import count_color
from scipy.spatial.transform import Rotation

from popesfm.sfm.observer import ObserverProtocol, ReconstructionObserver
from popesfm.sfm.state import OutputLayout, atomic_write_json, write_model_atomic
from popesfm.viewer import (
    LiveViewer,
    SceneSnapshot,
    ViewerConfig,
    camera_views_from_reconstruction,
    filter_points,
    overlay_mask,
    points_from_reconstruction,
    view_output,
    world_from_cam,
    wxyz_from_matrix,
)

ROOT = Path(__file__).resolve().parents[1]
W, H, F = 320, 240, 300.0
CENTRE = np.array([0.0, 0.0, 2.5])  # world = prompt camera frame: the object is 2.5 in front of the prompt
RED = (255, 0, 0)


# ------------------------------------------------------------------------------------------------ scenes --
def look_at_pose(C, target, down=(0.0, 1.0, 0.0)) -> pycolmap.Rigid3d:
    """cam_from_world of a camera at ``C`` looking at ``target`` (OpenCV axes, image y along ``down``)."""
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(down, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return pycolmap.Rigid3d(pycolmap.Rotation3d(Rotation.from_matrix(R).as_quat()), -R @ C)


def view_names(n_views: int) -> list[str]:
    return [f"{i:03d}.png" for i in range(n_views)]


def make_reconstruction(
    n_views: int,
    n_points: int,
    registered: int | None = None,
    color=RED,
    seed: int = 0,
    n_points_shown: int | None = None,
) -> pycolmap.Reconstruction:
    """The prompt (identity pose) and ``registered`` of ``n_views`` cameras on a ring around a ball of
    ``n_points`` points (only the first ``n_points_shown`` are added); every point is seen by every camera."""
    rng = np.random.default_rng(seed)
    registered = n_views if registered is None else registered
    n_add = n_points if n_points_shown is None else n_points_shown
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "PINHOLE", F, W, H))
    d = rng.normal(size=(n_points, 3))
    X = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.4 * rng.uniform(0.5, 1.0, (n_points, 1)) + CENTRE
    names = ["prompt.png"] + view_names(n_views)
    poses = [pycolmap.Rigid3d()]
    for i in range(n_views):
        a = 2 * np.pi * (i + 1) / (n_views + 1)
        poses.append(look_at_pose(CENTRE + 2.5 * np.array([np.sin(a), -0.3, -np.cos(a)]), CENTRE))
    n_reg = 1 + registered
    for k in range(n_reg):
        im = pycolmap.Image(name=names[k], keypoints=np.zeros((n_add, 2)), camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(im, poses[k])
    col = np.array(color, np.uint8)
    for j in range(n_add):
        track = pycolmap.Track()
        for k in range(n_reg):
            track.add_element(k + 1, j)
        pid = rec.add_point3D(X[j], track, col)
        for k in range(n_reg):
            rec.image(k + 1).set_point3D_for_point2D(j, pid)
    return rec


def make_report(out: Path, n_views: int, registered: int, finished: bool, n_points: int) -> dict:
    views = [
        {
            "name": n,
            "status": "registered" if i < registered else "failed",
            "reason": "" if i < registered else "too few PnP inliers (12 < 30)",
            "num_inliers": 200 if i < registered else 12,
            "seconds": {},
        }
        for i, n in enumerate(view_names(n_views))
    ]
    return {
        "version": 1,
        "images_dir": str((out / "images").resolve()),
        "prompt": {"name": "prompt.png", "path": str((out / "prompt.png").resolve())},
        "views": views,
        "totals": {"registered": registered, "views": n_views, "points": n_points},
        "config": {},
        "finished": finished,
    }


def write_images(out: Path, n_views: int) -> None:
    lay = OutputLayout(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    lay.masks.mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(["prompt.png"] + view_names(n_views)):
        img = np.full((H, W, 3), 235, np.uint8)
        cv2.circle(img, (W // 2, H // 2), 60, (200, 40, 30), -1)  # BGR: a blue disc
        cv2.putText(img, name, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 2)
        cv2.imwrite(str((out if k == 0 else out / "images") / name), img)
        m = np.zeros((H, W), np.uint8)
        cv2.circle(m, (W // 2, H // 2), 60, 255, -1)
        cv2.imwrite(str(lay.mask_path(name)), m)


def make_output(
    out: Path,
    n_views: int = 6,
    n_points: int = 3000,
    registered: int | None = None,
    finished: bool = True,
    images: bool = True,
) -> pycolmap.Reconstruction:
    """A popesfm output folder (sparse/0, report.json, images, masks) of the ring scene."""
    out = Path(out)
    registered = n_views if registered is None else registered
    rec = make_reconstruction(n_views, n_points, registered)
    if images:
        write_images(out, n_views)
    write_model_atomic(rec, OutputLayout(out).sparse)
    atomic_write_json(OutputLayout(out).report, make_report(out, n_views, registered, finished, n_points))
    return rec


def _wait(cond, timeout: float = 10.0, interval: float = 0.05):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = cond()
        if v:
            return v
        time.sleep(interval)
    raise TimeoutError("condition not met in time")


# ------------------------------------------------------------------------------------------ conversions --
def test_world_from_cam_matches_pycolmap_and_scipy():
    rec = make_reconstruction(4, 10)
    for image in rec.images.values():
        R, c = world_from_cam(image.cam_from_world())
        np.testing.assert_allclose(c, image.projection_center(), atol=1e-9)
        np.testing.assert_allclose(R[:, 2], image.viewing_direction(), atol=1e-9)
        # wxyz (scalar first) is the same rotation as the world_from_cam matrix
        q = wxyz_from_matrix(R)
        np.testing.assert_allclose(Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), R, atol=1e-9)
    cams = {c.name: c for c in camera_views_from_reconstruction(rec)}
    assert set(cams) == {"prompt.png", *view_names(4)}
    np.testing.assert_allclose(cams["prompt.png"].center, 0, atol=1e-12)
    np.testing.assert_allclose(cams["prompt.png"].wxyz, [1, 0, 0, 0], atol=1e-12)
    assert cams["000.png"].fov_y == pytest.approx(2 * np.arctan(H / 2 / F))
    assert cams["000.png"].aspect == pytest.approx(W / H)
    # every camera looks at the object centre
    for c in cams.values():
        to_centre = CENTRE - c.center
        assert np.dot(c.R_world_cam[:, 2], to_centre / np.linalg.norm(to_centre)) > 0.999


def test_points_fast_path_equals_attribute_path():
    rec = make_reconstruction(3, 500)
    rec.point3D(next(iter(rec.point3D_ids()))).color = np.array([0, 255, 0], np.uint8)
    fast = points_from_reconstruction(rec, with_attributes=False)
    slow = points_from_reconstruction(rec, with_attributes=True)
    assert fast["xyz"].shape == slow["xyz"].shape == (500, 3)
    key = lambda d: np.lexsort(d["xyz"].T)  # noqa: E731 - orders may differ between the two paths
    np.testing.assert_allclose(fast["xyz"][key(fast)], slow["xyz"][key(slow)], atol=1e-6)
    np.testing.assert_array_equal(fast["rgb"][key(fast)], slow["rgb"][key(slow)])
    assert (slow["rgb"] == [0, 255, 0]).all(axis=1).sum() == 1
    assert (slow["track_length"] == 4).all()
    empty = points_from_reconstruction(pycolmap.Reconstruction(), with_attributes=False)
    assert empty["xyz"].shape == (0, 3)


def test_filter_points_and_mask_overlay():
    snap = SceneSnapshot(
        xyz=np.zeros((4, 3), np.float32),
        rgb=np.zeros((4, 3), np.uint8),
        cameras=[],
        track_length=np.array([2, 3, 5, 8]),
        error=np.array([0.5, 3.0, np.nan, 1.0]),
    )
    assert filter_points(snap).all()
    assert filter_points(snap, min_track_length=4).tolist() == [False, False, True, True]
    assert filter_points(snap, max_error=1.0).tolist() == [True, False, True, True]
    no_attr = SceneSnapshot(xyz=snap.xyz, rgb=snap.rgb, cameras=[])
    assert filter_points(no_attr, min_track_length=9, max_error=0.1).all()
    img = np.zeros((20, 30, 3), np.uint8)
    mask = np.zeros((20, 30), bool)
    mask[5:15, 10:20] = True
    out = overlay_mask(img, mask)
    assert out[10, 15].any() and not out[0, 0].any() and not img.any()


# ------------------------------------------------------------------------------------- observer contract --
def test_observer_calls_are_cheap_and_throttled():
    """The mapper-side cost of on_update on a 50k-point model: throttled copies, microsecond calls between."""
    rec = make_reconstruction(8, 50_000)
    report = make_report(Path("/nonexistent"), 8, 8, False, 50_000)
    assert issubclass(LiveViewer, ReconstructionObserver)
    assert isinstance(ReconstructionObserver(), ObserverProtocol)
    with LiveViewer(port=0, config=ViewerConfig(update_interval_s=0.5), verbose=False) as v:
        v.on_start(view_names(8), "prompt.png")
        t0 = time.perf_counter()
        for i in range(30):
            v.on_stage(
                f"{i % 8:03d}.png", "pnp", image=np.zeros((480, 640, 3), np.uint8), mask=np.ones((480, 640), bool)
            )
            v.on_update(rec, report)
        loop_s = time.perf_counter() - t0
        s = v.stats
        assert s.calls == 61
        assert 1 <= s.captures <= 2 + int(loop_s / 0.5)  # at most one model copy per interval
        cheap = (s.total_s - sum(s.capture_s)) / (s.calls - s.captures)
        assert cheap < 0.005, f"non-copying observer calls take {cheap * 1e3:.2f} ms on average"
        assert v.wait_until_idle(30)
        assert v._snapshot is not None and v._snapshot.num_points == 50_000
        assert len(v._snapshot.cameras) == 9
        # on_finish always delivers the final state, with the per-point attributes for the filters
        v.on_finish(dict(report, finished=True))
        assert v.wait_until_idle(30)
        assert v._snapshot.has_attributes and v._report["finished"]


def test_view_output_follows_a_growing_folder(tmp_path):
    out = tmp_path / "out"
    make_output(out, n_views=4, n_points=200, registered=2, finished=False, images=False)
    v = view_output(out, port=0, config=ViewerConfig(poll_s=0.1), block=False, verbose=False)
    try:
        _wait(lambda: v._snapshot is not None and len(v._snapshot.cameras) == 3)
        assert v._snapshot.has_attributes
        make_output(out, n_views=4, n_points=900, registered=4, finished=True, images=False)
        _wait(lambda: v._snapshot.num_points == 900 and len(v._snapshot.cameras) == 5 and v._report["finished"])
    finally:
        v.close()


def test_view_cli_rejects_a_folder_that_is_not_an_output(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "popesfm", "view", str(tmp_path)], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "not a popesfm output folder" in r.stderr


# ----------------------------------------------------------------------------------------------- browser --
def _red(img: np.ndarray) -> int:
    return count_color(img, RED, tol=70)


def test_view_command_renders_cloud_and_status_list(tmp_path, browser):
    out = tmp_path / "out"
    make_output(out, n_views=6, n_points=3000, registered=5)
    # SIGINT at its default in the child, whatever this process inherited: a test suite started as a
    # background job (`make test &`) ignores SIGINT, the child would inherit that and Python would then
    # install no KeyboardInterrupt handler (so the Ctrl-C below would go unheard)
    proc = subprocess.Popen(
        [sys.executable, "-m", "popesfm", "view", str(out), "--port", "0"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        line = proc.stdout.readline()
        m = re.search(r"(http://127\.0\.0\.1:\d+)", line)
        assert m, f"no URL printed: {line!r}"
        b = browser
        b.goto(m.group(1))
        b.wait_for("document.body.innerText.includes('005.png')", timeout=30)
        text = b.text()
        for name in ["prompt.png", *view_names(6)]:
            assert name in text
        assert "5 / 6 views registered" in text and "too few PnP inliers" in text
        shots = []
        _wait(lambda: shots.append(b.screenshot()) or _red(shots[-1]) > 3000, timeout=20, interval=0.3)
        img = shots[-1]
        assert img.shape == (800, 1280, 3)
        assert count_color(img, (255, 140, 0), tol=40) > 200  # the orange prompt frustum
        proc.send_signal(signal.SIGINT)  # Ctrl-C stops the server cleanly
        # communicate, not wait: it drains the pipe, which a chatty server could otherwise fill and block on
        rest, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, rest[-2000:]
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)


def test_live_viewer_shows_growth_and_flies_to_a_view(browser):
    """A feeding loop plays the mapper: the second screenshot, after more views and points, shows more red."""
    n_views, n_points = 6, 6000
    cfg = ViewerConfig(update_interval_s=0.0)
    b = browser
    with LiveViewer(port=0, config=cfg, verbose=False) as v:
        b.goto(v.url)  # the browser is attached before the run starts
        b.wait_for("document.body.innerText.includes('Progress')", timeout=30)
        v.on_start(view_names(n_views), "prompt.png")
        report = make_report(Path("/nonexistent"), n_views, 0, False, 0)
        for v_ in report["views"]:
            v_["status"] = "pending"
        counts = []
        for registered, shown in ((2, 1000), (6, 6000)):
            rec = make_reconstruction(n_views, n_points, registered, n_points_shown=shown)
            for v_ in report["views"][:registered]:
                v_["status"] = "registered"
            img = np.full((H, W, 3), 200, np.uint8)
            mask = np.zeros((H, W), bool)
            mask[60:180, 100:220] = True
            v.on_stage(f"{registered - 1:03d}.png", "pnp", image=img, mask=mask)
            drawn = v.version
            v.on_update(rec, report)
            # the mapper goes on with the next view; a throttled model copy is taken at one of its next calls
            _wait(
                lambda r=registered, d=drawn: v.on_stage(f"{r % n_views:03d}.png", "detect") or v.version > d,
                timeout=20,
                interval=0.2,
            )
            assert v.wait_until_idle(20)
            b.wait_for(f"document.body.innerText.includes('{registered} / {n_views} views registered')", timeout=20)
            # more points drawn: at least 150 red pixels at first, then more than twice as many
            need = 150 if not counts else 2 * counts[0]
            shots = []
            try:
                _wait(lambda s=shots, n=need: s.append(_red(b.screenshot())) or s[-1] > n, timeout=20, interval=0.3)
            except TimeoutError:
                pytest.fail(f"red pixels {shots[-3:]} never exceeded {need} (earlier screenshots: {counts})")
            counts.append(shots[-1])
        # the current view with its mask is an image in the GUI panel (320 x 240, the panel's size)
        px = b.evaluate("""(() => { const i = [...document.querySelectorAll('img')].find(i => i.naturalWidth === 320
                                && i.naturalHeight === 240); if (!i) return null;
                              const c = document.createElement('canvas'); c.width = 320; c.height = 240;
                              const g = c.getContext('2d'); g.drawImage(i, 0, 0);
                              return [Array.from(g.getImageData(160, 120, 1, 1).data),
                                      Array.from(g.getImageData(10, 10, 1, 1).data)]; })()""")
        assert px is not None, "no current-view image in the panel"
        inside, outside = np.array(px[0][:3]), np.array(px[1][:3])
        assert np.abs(outside - 200).max() <= 12  # the image itself
        assert inside[2] > inside[0] + 60  # the mask is tinted cyan
        # clicking a view in the status list moves the browser's camera to that view
        target = {c.name: c for c in v._snapshot.cameras}["003.png"]
        assert b.click_text("003.png")
        client = next(iter(v.server.get_clients().values()))
        _wait(lambda: np.linalg.norm(client.camera.position - target.center) < 1e-3, timeout=10)
        look = client.camera.look_at - client.camera.position
        assert np.dot(look / np.linalg.norm(look), target.R_world_cam[:, 2]) > 0.999
