"""Live browser viewer (viser) of a growing reconstruction, and ``popesfm view OUT``.

Two ways in:

* **Live**: the mapper (``popesfm/sfm/mapper.py``) takes a :class:`ReconstructionObserver` and calls it while it
  works.  :class:`LiveViewer` is the observer behind ``popesfm reconstruct --viewer``: it runs a viser server in
  its own thread and shows the point cloud, the registered cameras (frustums with thumbnails, the prompt camera
  highlighted), the view being processed with its retrieved mask, and the progress.
* **From disk**: :func:`view_output` opens an output folder (layout: :mod:`popesfm.sfm.state`), finished or still
  being written by another process; an unfinished one is re-read every ``poll_s`` seconds, so it is seen growing.

Cost to the mapper.  Observer calls return in well under a millisecond, except the throttled ones that copy
the model: ``on_update`` copies only what the viewer needs (camera poses, and the points' xyz / colour through
pycolmap's C++ PLY export, 5-15 ms for 50k points; or a C++ copy of the model while a track-length / error
filter is on) and only when the last copy is older than the update interval (default 0.5 s; it grows so that
copying plus the viewer thread's conversion never take more than ``max_overhead_fraction`` of the wall time).
Calls in between only keep a reference; the newest state is copied at the next observer call after the
interval, and at :meth:`ReconstructionObserver.on_finish`.  Everything else (filtering, thumbnails, mask
overlays, sending to browsers) happens in the viewer's thread.  No browser attached costs nothing more: viser
only keeps the scene state for clients that connect later.

Pose convention: the model's poses are pycolmap ``cam_from_world`` (OpenCV camera axes: x right, y down,
z forward).  viser draws frustums from ``world_from_camera`` with the same OpenCV camera axes and wxyz
quaternions; the conversion is :func:`world_from_cam`, quaternions via scipy.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "ReconstructionObserver",
    "ObserverProtocol",
    "ViewerConfig",
    "CameraView",
    "SceneSnapshot",
    "LiveViewer",
    "view_output",
    "world_from_cam",
    "wxyz_from_matrix",
    "camera_views_from_reconstruction",
    "points_from_reconstruction",
    "snapshot_from_reconstruction",
    "filter_points",
    "overlay_mask",
]

# Colours (RGB) of the scene elements.
PROMPT_COLOR = (255, 140, 0)  # prompt camera: orange
CAMERA_COLOR = (40, 90, 210)  # other registered cameras: blue
CURRENT_COLOR = (20, 170, 60)  # the view being processed: green
MASK_COLOR = (0, 200, 255)  # retrieved mask overlay: cyan


# ---------------------------------------------------------------------------------------------------------------
# The interface the mapper calls
# ---------------------------------------------------------------------------------------------------------------
@runtime_checkable
class ObserverProtocol(Protocol):
    """Structural type of an observer (any object with these four methods will do)."""

    def on_start(self, view_names: list[str], prompt_name: str) -> None: ...

    def on_stage(self, view_name: str, stage: str, image: np.ndarray | None = None,
                 mask: np.ndarray | None = None) -> None: ...

    def on_update(self, rec: Any, report: dict) -> None: ...

    def on_finish(self, report: dict) -> None: ...


class ReconstructionObserver:
    """What the mapper tells whoever watches it.  Every method is a no-op here; subclass and override.

    Calls come from the mapper's thread and must return quickly (an observer must not slow the run).  The mapper
    does not mutate the objects it passes *during* a call; it may mutate them afterwards, so an observer copies
    what it keeps.

    * ``on_start(view_names, prompt_name)``: once, before any work; the input views' file names (prompt excluded)
      and the prompt's image name (its name in the model).
    * ``on_stage(view_name, stage, image=None, mask=None)``: the mapper started a stage on a view (free-form
      stage names, e.g. ``"detect"``, ``"match"``, ``"pnp"``, ``"triangulate"``, ``"bundle"``).  ``image``: (H, W, 3)
      uint8 RGB; ``mask``: (H, W) bool, the retrieved object mask, same size as ``image``.
    * ``on_update(rec, report)``: the model changed (after a view is registered, after bundle adjustment ...).
      ``rec``: ``pycolmap.Reconstruction`` with poses ``cam_from_world`` (OpenCV axes); ``report``: the
      report.json dict (schema in :mod:`popesfm.sfm.state`).
    * ``on_finish(report)``: once, at the end (also after a failure); the model last passed to ``on_update`` is
      final.
    """

    def on_start(self, view_names: list[str], prompt_name: str) -> None:
        pass

    def on_stage(self, view_name: str, stage: str, image: np.ndarray | None = None,
                 mask: np.ndarray | None = None) -> None:
        pass

    def on_update(self, rec: Any, report: dict) -> None:
        pass

    def on_finish(self, report: dict) -> None:
        pass


# ---------------------------------------------------------------------------------------------------------------
# Config and data
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class ViewerConfig:
    """Viewer settings (defaults suit objects of any scale: sizes are relative to the scene)."""

    update_interval_s: float = 0.5  # minimum time between two copies of the model in on_update
    max_overhead_fraction: float = 0.05  # copy + conversion may take at most this fraction of the wall time
    max_points: int = 400_000  # more points are subsampled (uniformly) before they are sent to browsers
    thumbnail_px: int = 160  # longest side of the frustum thumbnails
    panel_px: int = 320  # longest side of the current-view image in the GUI panel
    poll_s: float = 1.0  # view_output: re-read period of an unfinished output folder
    point_size: float | None = None  # world units; None: the scene radius / 80
    frustum_scale: float | None = None  # world units; None: 0.07 x the median camera-to-object distance
    title: str = "popesfm"


@dataclass
class CameraView:
    """One registered image, ready to draw.

    ``R_world_cam`` (3, 3) and ``center`` (3,) are ``world_from_cam`` (OpenCV camera axes): a camera point
    ``X_c`` maps to the world as ``R_world_cam @ X_c + center``.  ``fov_y``: vertical field of view (radians).
    """

    name: str
    R_world_cam: np.ndarray
    center: np.ndarray
    fov_y: float
    aspect: float
    width: int
    height: int

    @property
    def wxyz(self) -> np.ndarray:
        return wxyz_from_matrix(self.R_world_cam)


@dataclass
class SceneSnapshot:
    """What the viewer draws: the points (xyz float32, rgb uint8, optional per-point track length and mean
    reprojection error in pixels) and the registered cameras."""

    xyz: np.ndarray
    rgb: np.ndarray
    cameras: list[CameraView]
    track_length: np.ndarray | None = None
    error: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        return int(len(self.xyz))

    @property
    def has_attributes(self) -> bool:
        return self.track_length is not None and self.error is not None


# ---------------------------------------------------------------------------------------------------------------
# Conversions (pure functions)
# ---------------------------------------------------------------------------------------------------------------
def world_from_cam(cam_from_world) -> tuple[np.ndarray, np.ndarray]:
    """``pycolmap.Rigid3d`` cam_from_world -> (R_world_cam (3, 3), camera centre (3,)) = world_from_cam."""
    inv = cam_from_world.inverse()
    return np.asarray(inv.rotation.matrix(), dtype=np.float64), np.asarray(inv.translation, dtype=np.float64)


def wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) as viser wants it (scipy, scalar first)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat(scalar_first=True)


def camera_views_from_reconstruction(rec) -> list[CameraView]:
    """Every image of ``rec`` that has a pose, as :class:`CameraView` (world_from_cam, OpenCV axes)."""
    views: list[CameraView] = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = image.camera if image.has_camera_ptr else rec.camera(image.camera_id)
        R, c = world_from_cam(image.cam_from_world())
        K = np.asarray(cam.calibration_matrix())
        h, w = int(cam.height), int(cam.width)
        fy = float(K[1, 1]) if K[1, 1] > 0 else float(max(w, h))
        views.append(CameraView(name=image.name, R_world_cam=R, center=c, fov_y=2.0 * math.atan2(h / 2.0, fy),
                                aspect=w / max(h, 1), width=w, height=h))
    return views


_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1", "uint8": "u1",
              "char": "i1", "int8": "i1", "ushort": "<u2", "short": "<i2", "uint": "<u4", "int": "<i4"}


def _read_binary_ply_vertices(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """xyz (float32) and rgb (uint8) of a binary little-endian PLY vertex list (as pycolmap's export_PLY writes)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: not a binary little-endian PLY")
    n, fields, in_vertex = 0, [], False
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                n = int(parts[2])
        elif parts[:1] == ["property"] and in_vertex:
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
    arr = np.frombuffer(data, dtype=np.dtype(fields), count=n, offset=end)
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)
    if "red" in arr.dtype.names:
        rgb = np.stack([arr["red"], arr["green"], arr["blue"]], axis=1).astype(np.uint8)
    else:
        rgb = np.full((n, 3), 200, np.uint8)
    return xyz, rgb


def points_from_reconstruction(rec, with_attributes: bool = True, tmp_dir: str | None = None) -> dict[str, np.ndarray]:
    """The 3-D points of ``rec`` as arrays: ``xyz`` (N, 3) float32, ``rgb`` (N, 3) uint8 and, with
    ``with_attributes``, ``track_length`` (N,) int32 and ``error`` (N,) float32 (mean reprojection error, px).

    Without attributes this uses pycolmap's C++ PLY export (about 5 ms for 50k points); with them it walks the
    points in Python (about 0.2 s for 50k points).
    """
    n = rec.num_points3D()
    if not with_attributes:
        if n == 0:
            return {"xyz": np.zeros((0, 3), np.float32), "rgb": np.zeros((0, 3), np.uint8)}
        fd, tmp = tempfile.mkstemp(prefix="popesfm-viewer-", suffix=".ply", dir=tmp_dir)
        os.close(fd)
        try:
            rec.export_PLY(tmp)
            xyz, rgb = _read_binary_ply_vertices(Path(tmp))
        finally:
            os.unlink(tmp)
        return {"xyz": xyz, "rgb": rgb}
    xyz = np.empty((n, 3), np.float32)
    rgb = np.empty((n, 3), np.uint8)
    tl = np.empty(n, np.int32)
    err = np.empty(n, np.float32)
    for k, p in enumerate(rec.points3D.values()):
        xyz[k] = p.xyz
        rgb[k] = p.color
        tl[k] = p.track.length()
        err[k] = p.error if p.has_error() else np.nan
    return {"xyz": xyz, "rgb": rgb, "track_length": tl, "error": err}


def snapshot_from_reconstruction(rec, with_attributes: bool = True) -> SceneSnapshot:
    """A :class:`SceneSnapshot` of ``rec`` (a ``pycolmap.Reconstruction``, poses cam_from_world)."""
    pts = points_from_reconstruction(rec, with_attributes=with_attributes)
    return SceneSnapshot(xyz=pts["xyz"], rgb=pts["rgb"], cameras=camera_views_from_reconstruction(rec),
                         track_length=pts.get("track_length"), error=pts.get("error"))


def filter_points(snapshot: SceneSnapshot, min_track_length: int = 0, max_error: float = 0.0) -> np.ndarray:
    """Boolean keep-mask of the snapshot's points: track length >= ``min_track_length`` and mean reprojection
    error <= ``max_error`` pixels (``max_error <= 0``: no limit).  Without attributes every point is kept."""
    keep = np.ones(snapshot.num_points, bool)
    if snapshot.track_length is not None and min_track_length > 0:
        keep &= snapshot.track_length >= min_track_length
    if snapshot.error is not None and max_error > 0:
        keep &= ~(snapshot.error > max_error)  # points without an error (NaN) are kept
    return keep


def overlay_mask(image: np.ndarray, mask: np.ndarray | None, color: tuple[int, int, int] = MASK_COLOR,
                 alpha: float = 0.45) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with ``mask`` (H, W) bool blended in ``color`` and its outline drawn."""
    import cv2

    out = np.ascontiguousarray(image[..., :3]).copy()
    if mask is None:
        return out
    m = np.asarray(mask).astype(bool)
    if m.shape != out.shape[:2]:
        m = cv2.resize(m.astype(np.uint8), (out.shape[1], out.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    col = np.array(color, np.float32)
    out[m] = (out[m].astype(np.float32) * (1 - alpha) + col * alpha).astype(np.uint8)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, tuple(int(c) for c in color), max(1, round(max(out.shape[:2]) / 200)))
    return out


def _downscale(image: np.ndarray, max_px: int) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    s = max_px / max(h, w)
    if s >= 1:
        return np.ascontiguousarray(image)
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _subsample_view(a: np.ndarray | None, max_px: int) -> np.ndarray | None:
    """Cheap (strided) copy of an image/mask at most ~2x ``max_px`` on its longest side (mapper thread: µs)."""
    if a is None:
        return None
    a = np.asarray(a)
    step = max(1, int(max(a.shape[:2]) // (2 * max_px)))
    return np.array(a[::step, ::step], copy=True)


def _load_rgb(path: Path, max_px: int) -> np.ndarray | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    return _downscale(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), max_px)


def _load_mask(path: Path) -> np.ndarray | None:
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return None if m is None else m > 127


def _digest_report(report: dict | None) -> dict:
    """The few report fields the viewer shows, copied (the mapper keeps mutating its dict)."""
    report = report or {}
    views = [{"name": str(v.get("name", "")), "status": str(v.get("status", "pending")),
              "reason": str(v.get("reason") or ""), "num_inliers": v.get("num_inliers")}
             for v in report.get("views", []) or []]
    prompt = dict(report.get("prompt") or {})
    return {"images_dir": report.get("images_dir"), "prompt": prompt, "views": views,
            "totals": dict(report.get("totals") or {}), "finished": bool(report.get("finished", False))}


# ---------------------------------------------------------------------------------------------------------------
# The viewer
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class _Capture:
    """What on_update copied in the mapper's thread; turned into a SceneSnapshot in the viewer's thread."""

    cameras: list[CameraView]
    report: dict
    points: dict[str, np.ndarray] | None = None  # fast path: xyz / rgb
    rec_copy: Any = None  # filter path: a C++ copy of the model, walked in the viewer thread


@dataclass
class _Stage:
    view_name: str
    stage: str
    image: np.ndarray | None = None
    mask: np.ndarray | None = None


@dataclass
class _Stats:
    """Mapper-side cost of the observer calls (seconds), for benchmarks."""

    calls: int = 0
    captures: int = 0
    total_s: float = 0.0
    max_s: float = 0.0
    capture_s: list[float] = field(default_factory=list)


class LiveViewer(ReconstructionObserver):
    """viser viewer of a reconstruction; also the mapper's observer for ``reconstruct --viewer``.

    Starts a viser server on ``host:port`` (localhost by default; the next free port when ``port`` is taken,
    ``port=0``: any free port) with its own threads, prints the URL and returns.  ``out_dir`` (optional) lets the
    view list show a view's stored mask (``OUT/masks``) when it is clicked.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, config: ViewerConfig | None = None,
                 out_dir: str | Path | None = None, verbose: bool = True,
                 print_fn: Callable[[str], None] | None = None):
        import viser

        self.config = config or ViewerConfig()
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self._print = print_fn or (lambda s: print(s, flush=True))
        from .viewer_access import guarded_serve

        # viser always prints a banner (we print one line); the guard refuses pages of other sites
        with contextlib.redirect_stdout(io.StringIO()), guarded_serve(host):
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host = host
        self.port = int(self.server.get_port())
        self.stats = _Stats()

        # Shared state between the mapper thread (observer calls), viser's callback threads and our thread.
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pending_capture: _Capture | None = None
        self._pending_snapshot: tuple[SceneSnapshot, dict] | None = None
        self._pending_stage: _Stage | None = None
        self._pending_report: dict | None = None
        self._rec_ref: Any = None  # the mapper's model, only read inside observer calls
        self._report_ref: dict | None = None
        self._view_names_pending: list[str] | None = None
        self._prompt_pending: str | None = None
        self._busy = False
        self._rec_dirty = False
        self._last_capture_t = -math.inf
        self._interval = self.config.update_interval_s
        self._capture_cost = 0.0  # seconds, last model copy in the mapper thread
        self._convert_cost = 0.0  # seconds, last conversion + drawing of a copy in the viewer thread
        self._need_attributes = False
        self._gui_dirty = {"points": False, "cameras": False}
        self._finished = False

        # Viewer-thread state.
        self._snapshot: SceneSnapshot | None = None
        self._report: dict = _digest_report(None)
        self._view_names: list[str] = []
        self._prompt_name: str | None = None
        self._current: _Stage | None = None
        self._frustums: dict[str, Any] = {}
        self._camera_by_name: dict[str, CameraView] = {}
        self._thumbs: dict[str, np.ndarray | None] = {}
        self._view_buttons: dict[str, Any] = {}
        self._points_handle = None
        self._scale: dict[str, float] | None = None  # radius, frustum scale, point size
        self._framed = False
        self.version = 0  # bumped every time the scene is redrawn (tests / benchmarks)

        self._build_gui()
        self._thread = threading.Thread(target=self._run, name="popesfm-viewer", daemon=True)
        self._thread.start()
        if verbose:
            self._print(f"popesfm viewer: {self.url}")
            self._warn_if_exposed()

    # ---------------------------------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = self.host if self.host not in ("0.0.0.0", "::", "") else "127.0.0.1"
        return f"http://{host}:{self.port}"

    def _warn_if_exposed(self) -> None:
        from .viewer_access import is_loopback, network_addresses

        if is_loopback(self.host):
            return
        if self.host in ("0.0.0.0", "::", ""):
            urls = ", ".join(f"http://{a if ':' not in a else f'[{a}]'}:{self.port}" for a in network_addresses())
            where = f"on every interface ({urls or 'no other address found'})"
        else:
            where = f"at {self.url}"
        self._print(f"warning: the viewer is reachable from the network {where}: anyone who can reach this "
                    f"machine can see the reconstruction and its images")

    # ----------------------------------------------------------------------------------------- observer API --
    def on_start(self, view_names: list[str], prompt_name: str) -> None:
        t0 = time.perf_counter()
        with self._lock:
            self._view_names_pending = list(view_names)
            self._prompt_pending = str(prompt_name)
        self._wake.set()
        self._account(t0, captured=False)

    def on_stage(self, view_name: str, stage: str, image: np.ndarray | None = None,
                 mask: np.ndarray | None = None) -> None:
        t0 = time.perf_counter()
        st = _Stage(str(view_name), str(stage), _subsample_view(image, self.config.panel_px),
                    _subsample_view(mask, self.config.panel_px))
        with self._lock:
            if st.image is None and self._pending_stage is not None and self._pending_stage.view_name == st.view_name:
                st.image, st.mask = self._pending_stage.image, self._pending_stage.mask
            self._pending_stage = st
        captured = self._maybe_capture(force=False)
        self._wake.set()
        self._account(t0, captured)

    def on_update(self, rec: Any, report: dict) -> None:
        t0 = time.perf_counter()
        with self._lock:
            self._rec_ref = rec
            self._rec_dirty = True
            self._report_ref = report
        captured = self._maybe_capture(force=False)
        if not captured:  # keep the progress / status list current even between model copies
            with self._lock:
                self._pending_report = _digest_report(report)
        self._wake.set()
        self._account(t0, captured)

    def on_finish(self, report: dict) -> None:
        t0 = time.perf_counter()
        with self._lock:
            self._report_ref = report
            self._finished = True
            if self._rec_ref is not None:
                self._rec_dirty = True
        captured = self._maybe_capture(force=True, with_attributes=True)
        if not captured:
            with self._lock:
                self._pending_report = _digest_report(report)
        self._wake.set()
        self._account(t0, captured)

    # ---------------------------------------------------------------------------------------- public extras --
    def show_snapshot(self, snapshot: SceneSnapshot, report: dict) -> None:
        """Show an already converted scene (used by :func:`view_output`; any thread)."""
        with self._lock:
            self._pending_snapshot = (snapshot, _digest_report(report))
        self._wake.set()

    def show_view(self, name: str, image: np.ndarray | None, mask: np.ndarray | None, stage: str = "") -> None:
        """Show ``image`` (RGB uint8) with ``mask`` (bool) overlaid in the current-view panel (any thread)."""
        with self._lock:
            self._pending_stage = _Stage(name, stage, _subsample_view(image, self.config.panel_px),
                                         _subsample_view(mask, self.config.panel_px))
        self._wake.set()

    def wait_until_idle(self, timeout: float = 10.0) -> bool:
        """Block until every queued update has been drawn (tests); True when idle in time."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                busy = (self._pending_capture is not None or self._pending_snapshot is not None
                        or self._pending_stage is not None or self._pending_report is not None
                        or self._view_names_pending is not None or self._busy)
            if not busy:
                return True
            time.sleep(0.02)
        return False

    def move_camera_to(self, name: str, client=None) -> bool:
        """Move the browser camera(s) (``client`` or every connected client) to the pose of view ``name``.

        The client camera is put at the view's centre, looking along its +z axis, with its -y axis up and its
        vertical field of view.  Returns False when the view is not registered.
        """
        cam = self._camera_by_name.get(name)
        if cam is None:
            return False
        z = cam.R_world_cam[:, 2]
        up = -cam.R_world_cam[:, 1]
        dist = (self._scale or {}).get("distance", 1.0)
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            with c.atomic():
                c.camera.up_direction = up
                c.camera.position = cam.center
                c.camera.look_at = cam.center + z * dist
                c.camera.fov = float(cam.fov_y)
        return True

    def wait_forever(self) -> None:
        """Keep serving until Ctrl-C (KeyboardInterrupt) or :meth:`close`, then stop the server."""
        try:
            while not self._stop.is_set():
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self) -> None:
        """Stop the viewer thread and the server (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5)
        try:
            self.server.stop()
        except Exception:  # pragma: no cover - already stopped
            pass

    def __enter__(self) -> "LiveViewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------- mapper-side work --
    def _account(self, t0: float, captured: bool) -> None:
        dt = time.perf_counter() - t0
        s = self.stats
        s.calls += 1
        s.total_s += dt
        s.max_s = max(s.max_s, dt)
        if captured:
            s.captures += 1
            s.capture_s.append(dt)

    def _update_interval(self) -> None:
        cost = self._capture_cost + self._convert_cost
        self._interval = max(self.config.update_interval_s, cost / max(self.config.max_overhead_fraction, 1e-6))

    def _maybe_capture(self, force: bool, with_attributes: bool | None = None) -> bool:
        """Copy the mapper's model if it changed and the interval has passed (mapper thread)."""
        now = time.monotonic()
        with self._lock:
            rec, dirty = self._rec_ref, self._rec_dirty
            report = self._report_ref
        if rec is None or not dirty or (not force and now - self._last_capture_t < self._interval):
            return False
        t0 = time.perf_counter()
        attrs = self._need_attributes if with_attributes is None else with_attributes
        cap = _Capture(cameras=camera_views_from_reconstruction(rec), report=_digest_report(report))
        if attrs:
            import pycolmap

            cap.rec_copy = pycolmap.Reconstruction(rec)
        else:
            cap.points = points_from_reconstruction(rec, with_attributes=False)
        cost = time.perf_counter() - t0
        self._capture_cost = cost
        self._update_interval()
        self._last_capture_t = time.monotonic()
        with self._lock:
            self._pending_capture = cap
            self._pending_report = None
            self._rec_dirty = False
        return True

    # ------------------------------------------------------------------------------------------------- GUI --
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="medium", dark_mode=False, show_logo=False, show_share_button=False)
        with gui.add_folder("Progress"):
            self._progress_md = gui.add_markdown("Waiting for the reconstruction ...")
            self._progress_bar = gui.add_progress_bar(0.0)
        with gui.add_folder("Current view"):
            self._stage_md = gui.add_markdown("_no view yet_")
            self._view_image = gui.add_image(np.full((3, 4, 3), 230, np.uint8), visible=False)
        with gui.add_folder("Display"):
            self._point_size = gui.add_slider("Point size (x auto)", min=0.1, max=5.0, step=0.1, initial_value=1.0)
            self._min_track = gui.add_slider("Min track length", min=0, max=20, step=1, initial_value=0)
            self._max_err = gui.add_number("Max reproj. error (px, 0 = off)", 0.0, min=0.0, step=0.1)
            self._show_frustums = gui.add_checkbox("Show cameras", True)
            self._show_thumbs = gui.add_checkbox("Show thumbnails", True)
            self._points_md = gui.add_markdown("0 points")
        self._views_folder = gui.add_folder("Views (click to fly there)")

        @self._point_size.on_update
        def _(_event) -> None:
            with self._lock:
                self._gui_dirty["points"] = True
            self._wake.set()

        def _filters_changed(_event) -> None:
            need = int(self._min_track.value) > 2 or float(self._max_err.value) > 0
            with self._lock:
                self._need_attributes = need
                self._gui_dirty["points"] = True
                if need and self._rec_ref is not None:
                    self._rec_dirty = True  # the next observer call copies the model with attributes
            self._wake.set()

        self._min_track.on_update(_filters_changed)
        self._max_err.on_update(_filters_changed)

        def _cams_changed(_event) -> None:
            with self._lock:
                self._gui_dirty["cameras"] = True
            self._wake.set()

        self._show_frustums.on_update(_cams_changed)
        self._show_thumbs.on_update(_cams_changed)

    # --------------------------------------------------------------------------------------- viewer thread --
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(timeout=0.5)
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                self._busy = True
                self._process()
            except Exception as e:  # never let a drawing problem kill the viewer (or the run)
                self._print(f"popesfm viewer: warning: {type(e).__name__}: {e}")
            finally:
                self._busy = False

    def _process(self) -> None:
        with self._lock:
            names, prompt = self._view_names_pending, self._prompt_pending
            self._view_names_pending = None
            cap, self._pending_capture = self._pending_capture, None
            snap, self._pending_snapshot = self._pending_snapshot, None
            stage, self._pending_stage = self._pending_stage, None
            rep, self._pending_report = self._pending_report, None
            dirty = dict(self._gui_dirty)
            self._gui_dirty = {"points": False, "cameras": False}
        if names is not None:
            self._view_names = names
            self._prompt_name = prompt
            self._update_views_list()
            self._update_progress()
        new_scene = False
        t_convert = time.perf_counter()
        if cap is not None:
            if cap.rec_copy is not None:
                pts = points_from_reconstruction(cap.rec_copy, with_attributes=True)
                del cap.rec_copy
            else:
                pts = cap.points or {}
            self._snapshot = SceneSnapshot(xyz=pts["xyz"], rgb=pts["rgb"], cameras=cap.cameras,
                                           track_length=pts.get("track_length"), error=pts.get("error"))
            self._report = cap.report
            new_scene = True
        if snap is not None:
            self._snapshot, self._report = snap
            new_scene = True
        if rep is not None and not new_scene:
            self._report = rep
            self._update_views_list()
            self._update_progress()
        if new_scene:
            if self._prompt_name is None and self._report["prompt"].get("name"):
                self._prompt_name = self._report["prompt"]["name"]
            self._ensure_scale()
            self._draw_points()
            self._draw_cameras()
            self._update_views_list()
            self._update_progress()
            self._frame_once()
            self.version += 1
            if cap is not None:  # the viewer thread's share counts against the mapper too (GIL, CPU)
                self._convert_cost = time.perf_counter() - t_convert
                self._update_interval()
        else:
            if dirty["points"]:
                self._draw_points()
            if dirty["cameras"]:
                self._draw_cameras()
        if stage is not None:
            self._current = stage
            self._draw_current(stage)
            self._update_progress()
            if self._snapshot is not None:
                self._draw_cameras()

    def _ensure_scale(self) -> None:
        snap = self._snapshot
        if self._scale is not None or snap is None or (snap.num_points == 0 and not snap.cameras):
            return
        if snap.num_points > 0:
            centre = np.median(snap.xyz, axis=0).astype(np.float64)
            radius = float(np.percentile(np.linalg.norm(snap.xyz - centre, axis=1), 90)) or 1.0
        else:
            centre = np.mean([c.center for c in snap.cameras], axis=0)
            radius = 1.0
        dists = [float(np.linalg.norm(c.center - centre)) for c in snap.cameras]
        distance = float(np.median(dists)) if dists else 3.0 * radius
        distance = max(distance, 1e-6)
        self._scale = {
            "centre": centre, "radius": radius, "distance": distance,
            "frustum": self.config.frustum_scale or 0.07 * distance,
            "point": self.config.point_size or radius / 80.0,
        }

    def _frame_once(self) -> None:
        """Point the initial (and, the first time, every connected client's) camera at the object."""
        if self._framed or self._scale is None or self._snapshot is None or not self._snapshot.cameras:
            return
        cams = self._snapshot.cameras
        ref = next((c for c in cams if c.name == self._prompt_name), cams[0])
        centre = self._scale["centre"]
        up = -np.mean([c.R_world_cam[:, 1] for c in cams], axis=0)
        if np.linalg.norm(up) < 1e-6:
            up = -ref.R_world_cam[:, 1]
        up = up / np.linalg.norm(up)
        back = ref.center - centre  # from the object towards the reference camera, made horizontal
        back = back - np.dot(back, up) * up
        if np.linalg.norm(back) < 1e-9 * max(1.0, self._scale["distance"]):
            back = -ref.R_world_cam[:, 2] - np.dot(-ref.R_world_cam[:, 2], up) * up
        back = back / (np.linalg.norm(back) or 1.0)
        from scipy.spatial.transform import Rotation

        back = Rotation.from_rotvec(up * math.radians(35.0)).apply(back)  # beside the prompt, not behind it
        d = max(self._scale["distance"], 2.5 * self._scale["radius"])
        pos = centre + back * d * 1.4 + up * d * 2.4  # high above the camera ring, looking down at the object
        self.server.scene.set_up_direction(tuple(float(v) for v in up))
        ic = self.server.initial_camera
        ic.up = up
        ic.position = pos
        ic.look_at = centre
        ic.fov = math.radians(45.0)
        for c in self.server.get_clients().values():
            with c.atomic():
                c.camera.up_direction = up
                c.camera.position = pos
                c.camera.look_at = centre
                c.camera.fov = math.radians(45.0)
        self._framed = True

    def _draw_points(self) -> None:
        snap = self._snapshot
        if snap is None or self._scale is None:
            return
        keep = filter_points(snap, int(self._min_track.value), float(self._max_err.value))
        xyz, rgb = snap.xyz[keep], snap.rgb[keep]
        if len(xyz) > self.config.max_points:
            idx = np.random.default_rng(0).choice(len(xyz), self.config.max_points, replace=False)
            xyz, rgb = xyz[np.sort(idx)], rgb[np.sort(idx)]
        size = float(self._scale["point"] * self._point_size.value)
        self._points_handle = self.server.scene.add_point_cloud(
            "/points", points=np.ascontiguousarray(xyz, np.float32), colors=np.ascontiguousarray(rgb, np.uint8),
            point_size=size, point_shape="rounded", precision="float32", point_shading="flat")
        note = ""
        if (int(self._min_track.value) > 2 or float(self._max_err.value) > 0) and not snap.has_attributes:
            note = " (filters apply from the next update)"
        self._points_md.content = f"{len(xyz):,} of {snap.num_points:,} points shown{note}"

    def _image_path(self, name: str) -> Path | None:
        """The image file of view ``name``, or ``None``: only an image file of the images folder (or the
        prompt image the run was given) is ever opened, whatever a report says."""
        from .io import IMAGE_EXTENSIONS

        rep = self._report
        if name == self._prompt_name and rep["prompt"].get("path"):
            path = Path(rep["prompt"]["path"])
        elif rep.get("images_dir") and name and Path(name).name == name and name not in (".", ".."):
            path = Path(rep["images_dir"]) / name
        else:
            return None
        if path.suffix.lower() not in IMAGE_EXTENSIONS:
            return None
        try:
            real = path.resolve(strict=True)
        except (OSError, RuntimeError):
            return None
        if name != self._prompt_name and not real.is_relative_to(Path(rep["images_dir"]).resolve()):
            return None  # a link in the images folder that leads elsewhere
        return real if real.is_file() else None

    def _thumbnail(self, name: str) -> np.ndarray | None:
        if name not in self._thumbs:
            path = self._image_path(name)
            self._thumbs[name] = _load_rgb(path, self.config.thumbnail_px) if path is not None else None
        return self._thumbs[name]

    def _draw_cameras(self) -> None:
        snap = self._snapshot
        if snap is None or self._scale is None:
            return
        show = bool(self._show_frustums.value)
        thumbs = bool(self._show_thumbs.value)
        current = self._current.view_name if self._current is not None else None
        seen = set()
        for cam in snap.cameras:
            seen.add(cam.name)
            self._camera_by_name[cam.name] = cam
            color = PROMPT_COLOR if cam.name == self._prompt_name else (
                CURRENT_COLOR if cam.name == current else CAMERA_COLOR)
            image = self._thumbnail(cam.name) if thumbs else None
            h = self._frustums.get(cam.name)
            key = (color, image is not None, show)
            if h is None or getattr(h, "_popesfm_key", None) != key:
                h = self.server.scene.add_camera_frustum(
                    f"/cameras/{_safe(cam.name)}", fov=float(cam.fov_y), aspect=float(cam.aspect),
                    scale=float(self._scale["frustum"]), thickness=2.0 if color != CAMERA_COLOR else 1.5,
                    thickness_units="screen", color=color, image=image, format="jpeg", jpeg_quality=80,
                    wxyz=cam.wxyz, position=cam.center, visible=show)
                h._popesfm_key = key
                h.on_click(lambda event, n=cam.name: self._on_view_clicked(n, event.client))
                self._frustums[cam.name] = h
            elif not (np.array_equal(h._popesfm_pose[0], cam.R_world_cam)
                      and np.array_equal(h._popesfm_pose[1], cam.center)):
                h.wxyz = cam.wxyz
                h.position = cam.center
            h._popesfm_pose = (cam.R_world_cam, cam.center)
        for name in list(self._frustums):
            if name not in seen:
                self._frustums.pop(name).remove()
                self._camera_by_name.pop(name, None)

    def _draw_current(self, stage: _Stage) -> None:
        parts = ([f"`{stage.view_name}`"] if stage.view_name else []) + ([stage.stage] if stage.stage else [])
        self._stage_md.content = " · ".join(parts) or "_no view yet_"
        if stage.image is not None:
            img = _downscale(overlay_mask(stage.image, stage.mask), self.config.panel_px)
            self._view_image.image = img
            self._view_image.visible = True

    def _update_progress(self) -> None:
        rep = self._report
        names = self._all_view_names()
        total = len(names)
        status = {v["name"]: v["status"] for v in rep["views"]}
        registered = sum(1 for n in names if status.get(n) == "registered")
        failed = sum(1 for n in names if status.get(n) == "failed")
        if self._snapshot is not None and not rep["views"]:
            registered = sum(1 for c in self._snapshot.cameras if c.name != self._prompt_name)
        npts = self._snapshot.num_points if self._snapshot is not None else 0
        stage = ""
        if self._current is not None and not rep.get("finished") and not self._finished:
            stage = f" · {self._current.stage}" + (f" `{self._current.view_name}`" if self._current.view_name else "")
        state = "finished" if (rep.get("finished") or self._finished) else "running"
        self._progress_md.content = (f"**{registered} / {total} views registered**, {failed} failed · "
                                     f"{npts:,} points · {state}{stage}")
        self._progress_bar.value = 100.0 * registered / total if total else 0.0

    def _all_view_names(self) -> list[str]:
        names = list(self._view_names)
        for v in self._report["views"]:
            if v["name"] not in names:
                names.append(v["name"])
        return [n for n in names if n != self._prompt_name]

    def _update_views_list(self) -> None:
        by_name = {v["name"]: v for v in self._report["views"]}
        registered_now = {c.name for c in self._snapshot.cameras} if self._snapshot is not None else set()
        rows = ([self._prompt_name] if self._prompt_name else []) + self._all_view_names()
        for name in rows:
            v = by_name.get(name, {})
            status = v.get("status") or ("registered" if name in registered_now else "pending")
            if name == self._prompt_name:
                status = "prompt"
            label, color = _view_label(name, status, v.get("reason", ""), v.get("num_inliers"))
            b = self._view_buttons.get(name)
            if b is None:
                with self._views_folder:
                    b = self.server.gui.add_button(label, color=color, hint=v.get("reason") or None)
                b.on_click(lambda event, n=name: self._on_view_clicked(n, event.client))
                self._view_buttons[name] = b
            else:
                if b.label != label:
                    b.label = label
                if b.color != color:
                    b.color = color
                hint = v.get("reason") or None
                if b.hint != hint:
                    b.hint = hint

    def _on_view_clicked(self, name: str, client=None) -> None:
        moved = self.move_camera_to(name, client)
        v = next((v for v in self._report["views"] if v["name"] == name), None)
        if not moved and client is not None:
            reason = (v or {}).get("reason") or (v or {}).get("status") or "not registered yet"
            client.add_notification(f"{name} is not registered", reason, auto_close_seconds=5.0)
        # show the view with its stored mask, when the files are known
        img_path = self._image_path(name)
        if img_path is not None:
            from .sfm.state import OutputLayout

            image = _load_rgb(img_path, 2 * self.config.panel_px)
            mask = None
            if self.out_dir is not None:
                mp = OutputLayout(self.out_dir).mask_path(name)
                mask = _load_mask(mp) if mp.is_file() else None
            status = (v or {}).get("status", "prompt" if name == self._prompt_name else "")
            self.show_view(name, image, mask, stage=status)


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in name)


def _view_label(name: str, status: str, reason: str, num_inliers) -> tuple[str, tuple[int, int, int]]:
    if status == "prompt":
        return f"{name} · prompt", PROMPT_COLOR
    if status == "registered":
        extra = f" · {int(num_inliers)} inliers" if isinstance(num_inliers, (int, float)) and num_inliers else ""
        return f"{name} · registered{extra}", (46, 160, 67)
    if status == "failed":
        short = (reason[:40] + "...") if len(reason) > 43 else reason
        return f"{name} · failed{': ' + short if short else ''}", (200, 50, 50)
    return f"{name} · {status}", (140, 140, 140)


# ---------------------------------------------------------------------------------------------------------------
# popesfm view OUT
# ---------------------------------------------------------------------------------------------------------------
def _output_signature(out_dir: Path) -> tuple:
    from .sfm.state import OutputLayout

    lay = OutputLayout(out_dir)
    sig = []
    for p in (lay.report, lay.sparse / "points3D.bin", lay.sparse / "images.bin"):
        try:
            st = p.stat()
            sig.append((st.st_mtime_ns, st.st_size))
        except FileNotFoundError:
            sig.append(None)
    return tuple(sig)


def _load_for_view(out_dir: Path) -> tuple[SceneSnapshot | None, dict]:
    """(snapshot or None when no model is written yet, report) of an output folder."""
    from .sfm.state import load_output, read_report

    report = read_report(out_dir)
    try:
        rec, report = load_output(out_dir)
    except FileNotFoundError:
        return None, report
    return snapshot_from_reconstruction(rec, with_attributes=True), report


def view_output(out_dir: str | Path, host: str = "127.0.0.1", port: int = 8080, config: ViewerConfig | None = None,
                block: bool = True, verbose: bool = True) -> LiveViewer:
    """Serve the output folder ``out_dir`` in the browser (``popesfm view``).

    Raises ``FileNotFoundError`` (one-line message) when ``out_dir`` is not a popesfm output.  While
    ``report["finished"]`` is false the folder is re-read whenever it changes (checked every ``config.poll_s``),
    so a reconstruction running in another process is shown growing.  ``block``: serve until Ctrl-C; otherwise
    return the running :class:`LiveViewer` (call ``close()``).
    """
    out_dir = Path(out_dir)
    config = config or ViewerConfig()
    snapshot, report = _load_for_view(out_dir)  # raises FileNotFoundError for a non-output folder
    viewer = LiveViewer(host=host, port=port, config=config, out_dir=out_dir, verbose=verbose)
    prompt = (report.get("prompt") or {}).get("name", "")
    viewer.on_start([v["name"] for v in report.get("views", [])], prompt)
    if snapshot is not None:
        viewer.show_snapshot(snapshot, report)
    else:
        with viewer._lock:
            viewer._pending_report = _digest_report(report)
        viewer._wake.set()
    viewer._finished = bool(report.get("finished"))

    def watch() -> None:
        sig = _output_signature(out_dir)
        finished = bool(report.get("finished")) and snapshot is not None
        while not finished and not viewer._stop.wait(config.poll_s):
            new = _output_signature(out_dir)
            if new == sig:
                continue
            try:
                snap, rep = _load_for_view(out_dir)
            except Exception:  # a file being replaced right now: try again at the next poll
                continue
            sig = new
            viewer._finished = bool(rep.get("finished"))
            if snap is not None:
                viewer.show_snapshot(snap, rep)
                finished = viewer._finished
            else:
                with viewer._lock:
                    viewer._pending_report = _digest_report(rep)
                viewer._wake.set()

    threading.Thread(target=watch, name="popesfm-view-watch", daemon=True).start()
    if block:
        viewer.wait_forever()
    return viewer
