"""The live viewer: a viser server in its own thread that draws a reconstruction as it grows.

:class:`LiveViewer` is the mapper's observer behind ``popesfm reconstruct --viewer`` (protocol:
:mod:`popesfm.sfm.observer`) and the server behind ``popesfm view`` (:mod:`popesfm.viewer.serve`).  It shows
the point cloud, the registered cameras (frustums with thumbnails, the prompt camera highlighted), the view
being processed with its retrieved mask, and the progress.

Cost to the mapper.  Observer calls return in well under a millisecond, except the throttled ones that copy
the model: ``on_update`` takes the camera poses and a C++ copy of the model (:class:`~.scene.ModelCopy`),
whose points the viewer's thread then reads, and only when the last copy is older than the update interval
(default 0.5 s; it grows so that copying plus the viewer thread's conversion never take more than
``max_overhead_fraction`` of the wall time).  Calls in
between only keep a reference; the newest state is copied at the next observer call after the interval, and
at ``on_finish``.  Everything else (filtering, thumbnails, mask overlays, sending to browsers) happens in the
viewer's thread.  No browser attached costs nothing more: viser only keeps the scene state for clients that
connect later.

Poses: pycolmap ``cam_from_world`` (OpenCV axes), drawn as :mod:`popesfm.viewer.scene` converts them.
"""

from __future__ import annotations

import contextlib
import io
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..sfm.observer import ReconstructionObserver
from .access import guarded_serve, is_loopback, network_addresses, view_image_path
from .panel import ViewerPanel
from .scene import (
    CAMERA_COLOR,
    CURRENT_COLOR,
    PROMPT_COLOR,
    CameraView,
    ModelCopy,
    SceneSnapshot,
    ViewerConfig,
    digest_report,
    downscale,
    filter_points,
    initial_camera,
    load_rgb,
    overlay_mask,
    safe_name,
    scene_scale,
    subsample_view,
)

__all__ = ["LiveViewer"]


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


class LiveViewer(ViewerPanel, ReconstructionObserver):
    """viser viewer of a reconstruction; also the mapper's observer for ``reconstruct --viewer``.

    Starts a viser server on ``host:port`` (localhost by default; the next free port when ``port`` is taken,
    ``port=0``: any free port) with its own threads, prints the URL and returns.  ``out_dir`` (optional) lets the
    view list show a view's stored mask (``OUT/masks``) when it is clicked.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        config: ViewerConfig | None = None,
        out_dir: str | Path | None = None,
        verbose: bool = True,
        print_fn: Callable[[str], None] | None = None,
    ):
        import viser

        self.config = config or ViewerConfig()
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self._print = print_fn or (lambda s: print(s, flush=True))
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
        self._pending_capture: ModelCopy | None = None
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
        self._report: dict = digest_report(None)
        self._view_names: list[str] = []
        self._prompt_name: str | None = None
        self._current: _Stage | None = None
        self._frustums: dict[str, Any] = {}
        self._frustum_keys: dict[str, tuple] = {}  # (colour, has thumbnail, visible) each frustum was drawn with
        self._frustum_poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # (R_world_cam, centre) drawn
        self._camera_by_name: dict[str, CameraView] = {}
        self._thumbs: dict[str, np.ndarray | None] = {}
        self._view_buttons: dict[str, Any] = {}
        self._points_handle: Any = None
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
        if is_loopback(self.host):
            return
        if self.host in ("0.0.0.0", "::", ""):
            urls = ", ".join(f"http://{a if ':' not in a else f'[{a}]'}:{self.port}" for a in network_addresses())
            where = f"on every interface ({urls or 'no other address found'})"
        else:
            where = f"at {self.url}"
        self._print(
            f"warning: the viewer is reachable from the network {where}: anyone who can reach this "
            f"machine can see the reconstruction and its images"
        )

    # ----------------------------------------------------------------------------------------- observer API --
    def on_start(self, view_names: list[str], prompt_name: str) -> None:
        t0 = time.perf_counter()
        with self._lock:
            self._view_names_pending = list(view_names)
            self._prompt_pending = str(prompt_name)
        self._wake.set()
        self._account(t0, captured=False)

    def on_stage(
        self, view_name: str, stage: str, image: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> None:
        t0 = time.perf_counter()
        st = _Stage(
            str(view_name),
            str(stage),
            subsample_view(image, self.config.panel_px),
            subsample_view(mask, self.config.panel_px),
        )
        with self._lock:
            # a stage without an image keeps the newest image not drawn yet (of this view or the one before),
            # so a view's mask is shown even when the mapper moves on before the viewer's thread draws it
            if st.image is None and self._pending_stage is not None:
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
                self._pending_report = digest_report(report)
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
                self._pending_report = digest_report(report)
        self._wake.set()
        self._account(t0, captured)

    # ---------------------------------------------------------------------------------------- public extras --
    def show_snapshot(self, snapshot: SceneSnapshot, report: dict, finished: bool | None = None) -> None:
        """Show an already converted scene (used by ``popesfm view``; any thread); ``finished``: the run is."""
        with self._lock:
            self._pending_snapshot = (snapshot, digest_report(report))
            if finished is not None:
                self._finished = finished
        self._wake.set()

    def show_report(self, report: dict, finished: bool | None = None) -> None:
        """Show ``report``'s progress and view list without a new model (any thread); ``finished``: the run is."""
        with self._lock:
            self._pending_report = digest_report(report)
            if finished is not None:
                self._finished = finished
        self._wake.set()

    def show_view(self, name: str, image: np.ndarray | None, mask: np.ndarray | None, stage: str = "") -> None:
        """Show ``image`` (RGB uint8) with ``mask`` (bool) overlaid in the current-view panel (any thread)."""
        with self._lock:
            self._pending_stage = _Stage(
                name, stage, subsample_view(image, self.config.panel_px), subsample_view(mask, self.config.panel_px)
            )
        self._wake.set()

    def wait_until_idle(self, timeout: float = 10.0) -> bool:
        """Block until every queued update has been drawn (tests); True when idle in time."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                busy = (
                    self._pending_capture is not None
                    or self._pending_snapshot is not None
                    or self._pending_stage is not None
                    or self._pending_report is not None
                    or self._view_names_pending is not None
                    or self._busy
                )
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

    def wait_closed(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for :meth:`close`; True when the viewer is closed."""
        return self._stop.wait(timeout)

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

    def __enter__(self) -> LiveViewer:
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
        cap = ModelCopy.of(rec, report, with_attributes=attrs)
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
            self._snapshot = cap.to_snapshot()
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
        if self._scale is None and self._snapshot is not None:
            self._scale = scene_scale(self._snapshot, self.config)

    def _frame_once(self) -> None:
        """Point the initial (and, the first time, every connected client's) camera at the object."""
        if self._framed or self._scale is None or self._snapshot is None or not self._snapshot.cameras:
            return
        up, pos = initial_camera(self._snapshot.cameras, self._prompt_name, self._scale)
        centre = self._scale["centre"]
        self.server.scene.set_up_direction((float(up[0]), float(up[1]), float(up[2])))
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
            "/points",
            points=np.ascontiguousarray(xyz, np.float32),
            colors=np.ascontiguousarray(rgb, np.uint8),
            point_size=size,
            point_shape="rounded",
            precision="float32",
            point_shading="flat",
        )
        note = ""
        if (int(self._min_track.value) > 2 or float(self._max_err.value) > 0) and not snap.has_attributes:
            note = " (filters apply from the next update)"
        self._points_md.content = f"{len(xyz):,} of {snap.num_points:,} points shown{note}"

    def _image_path(self, name: str) -> Path | None:
        """The image file of view ``name``, or ``None`` (:func:`popesfm.viewer.access.view_image_path`)."""
        return view_image_path(self._report, name, self._prompt_name)

    def _thumbnail(self, name: str) -> np.ndarray | None:
        if name not in self._thumbs:
            path = self._image_path(name)
            self._thumbs[name] = load_rgb(path, self.config.thumbnail_px) if path is not None else None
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
            color = (
                PROMPT_COLOR
                if cam.name == self._prompt_name
                else (CURRENT_COLOR if cam.name == current else CAMERA_COLOR)
            )
            image = self._thumbnail(cam.name) if thumbs else None
            h = self._frustums.get(cam.name)
            key = (color, image is not None, show)
            if h is None or self._frustum_keys.get(cam.name) != key:
                h = self.server.scene.add_camera_frustum(
                    f"/cameras/{safe_name(cam.name)}",
                    fov=float(cam.fov_y),
                    aspect=float(cam.aspect),
                    scale=float(self._scale["frustum"]),
                    thickness=2.0 if color != CAMERA_COLOR else 1.5,
                    thickness_units="screen",
                    color=color,
                    image=image,
                    format="jpeg",
                    jpeg_quality=80,
                    wxyz=cam.wxyz,
                    position=cam.center,
                    visible=show,
                )
                self._frustum_keys[cam.name] = key
                h.on_click(lambda event, n=cam.name: self._on_view_clicked(n, event.client))
                self._frustums[cam.name] = h
            elif not (
                np.array_equal(self._frustum_poses[cam.name][0], cam.R_world_cam)
                and np.array_equal(self._frustum_poses[cam.name][1], cam.center)
            ):
                h.wxyz = cam.wxyz
                h.position = cam.center
            self._frustum_poses[cam.name] = (cam.R_world_cam, cam.center)
        for name in list(self._frustums):
            if name not in seen:
                self._frustums.pop(name).remove()
                self._frustum_keys.pop(name, None)
                self._frustum_poses.pop(name, None)
                self._camera_by_name.pop(name, None)

    def _draw_current(self, stage: _Stage) -> None:
        parts = ([f"`{stage.view_name}`"] if stage.view_name else []) + ([stage.stage] if stage.stage else [])
        self._stage_md.content = " · ".join(parts) or "_no view yet_"
        if stage.image is not None:
            img = downscale(overlay_mask(stage.image, stage.mask), self.config.panel_px)
            self._view_image.image = img
            self._view_image.visible = True
