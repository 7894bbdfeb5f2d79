"""The viewer's side panel: progress, the current view, display settings and the list of views (a click flies
to the view and shows it with its stored mask).  A part of :class:`~popesfm.viewer.live.LiveViewer`, which
owns the state these methods read; they run in viser's callback threads and the viewer's thread."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np

from .scene import SceneSnapshot, ViewerConfig, load_mask, load_rgb, view_label


class ViewerPanel:
    """The GUI panel of :class:`~popesfm.viewer.live.LiveViewer` (its state is the viewer's)."""

    server: Any
    config: ViewerConfig
    out_dir: Path | None
    _lock: threading.Lock
    _wake: threading.Event
    _report: dict
    _snapshot: SceneSnapshot | None
    _current: Any
    _finished: bool
    _prompt_name: str | None
    _view_names: list[str]
    _view_buttons: dict[str, Any]
    _gui_dirty: dict[str, bool]
    _need_attributes: bool
    _rec_dirty: bool
    _rec_ref: Any

    def move_camera_to(self, name: str, client: Any = None) -> bool:
        raise NotImplementedError

    def show_view(self, name: str, image: np.ndarray | None, mask: np.ndarray | None, stage: str = "") -> None:
        raise NotImplementedError

    def _image_path(self, name: str) -> Path | None:
        raise NotImplementedError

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
        self._progress_md.content = (
            f"**{registered} / {total} views registered**, {failed} failed · {npts:,} points · {state}{stage}"
        )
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
            label, color = view_label(name, status, v.get("reason", ""), v.get("num_inliers"))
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
            from ..sfm.state import OutputLayout

            image = load_rgb(img_path, 2 * self.config.panel_px)
            mask = None
            if self.out_dir is not None:
                mp = OutputLayout(self.out_dir).mask_path(name)
                mask = load_mask(mp) if mp.is_file() else None
            status = (v or {}).get("status", "prompt" if name == self._prompt_name else "")
            self.show_view(name, image, mask, stage=status)
