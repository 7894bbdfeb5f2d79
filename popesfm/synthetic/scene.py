"""The synthetic scene: a textured target box on a ground plane with distractor objects, and its exact,
vectorised numpy ray-casting renderer.

Frames: the world frame is the target's object frame (origin at the box centre, axes along its edges,
``+z`` up; the ground plane is ``z = bbox_min[2]``).  Poses are ``cam_from_object``
(``X_cam = R @ X_object + t``, OpenCV axes); pixels and ``K`` in the COLMAP convention.  The renderer casts
the ray of pixel (row i, column j) through (j + 0.5, i + 0.5), so projecting a 3-D point with ``K`` gives
exactly its continuous position in the rendered image.  Object ids in id maps: ``ID_SKY = -1``,
``ID_GROUND = 0``, ``ID_TARGET = 1``, distractors ``2, 3, ...``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np

from .textures import (
    DISTRACTOR_PHOTOS,
    MIP_LEVELS,
    TARGET_PHOTOS,
    bilinear_lookup,
    face_texture,
    ground_texture,
    mip_pyramid,
    sky_texture,
)

ID_SKY = -1
ID_GROUND = 0
ID_TARGET = 1

_MIP_BIAS = 0.5  # sharper than the nominal trilinear level (less blur, still no visible aliasing)
_LIGHT = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])


# ------------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------------
@dataclass
class SceneConfig:
    """Parameters of a synthetic scene.  Everything random is drawn from ``seed``.

    Angles in degrees, lengths in object units (the target box is about one unit long).
    """

    views: int = 12
    seed: int = 0
    width: int = 640
    height: int = 480
    focal_factor: float = 1.1  # fx = fy = focal_factor * width, principal point at the image centre
    n_distractors: int = 4
    elevation_deg: tuple[float, float] = (15.0, 60.0)  # camera elevation range above the ground plane
    radius: float = 4.0  # camera distance from the look-at point
    radius_jitter: float = 0.1  # relative: radius * U(1 - j, 1 + j)
    lookat_jitter: float = 0.1  # look-at point uniform in a ball of this radius around the target centre
    azimuth_jitter_deg: float = 8.0
    roll_jitter_deg: float = 3.0
    prompt_elevation_deg: float = 35.0
    prompt_radius: float | None = None  # None: 0.85 * radius
    prompt_margin: float = 0.06  # crop margin, fraction of the visible box's longer side (+2 px)
    min_visible_fraction: float = 0.35  # every image view shows at least this fraction of the target
    prompt_min_visible_fraction: float = 0.98
    distractor_distance: tuple[float, float] = (1.1, 2.0)  # distractor centre distance from the target
    target_size: tuple[float, float, float] | None = None  # None: drawn from the seed
    antialias: bool = True  # 2x2 supersampling of pixels at geometric edges (ids stay per pixel centre)
    texture_density: float = 320.0  # texels per object unit on object faces

    def __post_init__(self) -> None:
        self.elevation_deg = tuple(float(v) for v in self.elevation_deg)  # type: ignore[assignment]
        self.distractor_distance = tuple(float(v) for v in self.distractor_distance)  # type: ignore
        if self.target_size is not None:
            self.target_size = tuple(float(v) for v in self.target_size)  # type: ignore[assignment]
        if self.views < 1:
            raise ValueError("SceneConfig.views must be >= 1")
        if self.width < 16 or self.height < 16:
            raise ValueError("SceneConfig: width and height must be >= 16")
        if not 0 <= self.n_distractors <= 8:
            raise ValueError("SceneConfig.n_distractors must be in 0..8")
        lo, hi = self.elevation_deg
        if not (0.0 < lo <= hi < 90.0):
            raise ValueError("SceneConfig.elevation_deg must satisfy 0 < min <= max < 90")
        if self.radius <= 0 or not 0 <= self.radius_jitter < 0.5:
            raise ValueError("SceneConfig: radius must be > 0 and radius_jitter in [0, 0.5)")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SceneConfig:
        """Rebuild a config from ``asdict(config)`` / ``gt["config"]`` (unknown keys are ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


# ------------------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------------------
class Solid:
    """A convex polyhedron with one texture frame per face.

    ``vertices`` (V, 3) in the object frame; ``faces`` lists vertex indices per face.  Faces are stored as
    outward half-spaces ``normals @ x <= offsets``.
    """

    def __init__(self, kind: str, vertices: np.ndarray, faces: list[list[int]]):
        self.kind = kind
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = [list(f) for f in faces]
        c = self.vertices.mean(axis=0)
        normals, offsets = [], []
        for f in self.faces:
            p = self.vertices[f]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            n /= np.linalg.norm(n)
            if n @ (p[0] - c) < 0:
                n = -n
            normals.append(n)
            offsets.append(float(n @ p[0]))
        self.normals = np.array(normals)
        self.offsets = np.array(offsets)
        self.center = c
        self.footprint_radius = float(np.max(np.linalg.norm(self.vertices[:, :2] - c[:2], axis=1)))

    def face_frame(self, k: int, density: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
        """Texture frame of face k: origin O, scaled axes U, V (texel coords = (X - O) @ U, (X - O) @ V)
        and texture size (w, h) in texels (multiples of 2**MIP_LEVELS)."""
        n = self.normals[k]
        p = self.vertices[self.faces[k]]
        down = np.array([0.0, 0.0, -1.0])
        v = down - n * (n @ down)
        if np.linalg.norm(v) < 0.3:
            ref = np.array([-1.0, 0.0, 0.0])
            v = ref - n * (n @ ref)
        v /= np.linalg.norm(v)
        u = np.cross(n, v)
        a = (p - p[0]) @ u
        b = (p - p[0]) @ v
        wu, hv = a.max() - a.min(), b.max() - b.min()
        q = 2**MIP_LEVELS
        tw = max(q, int(math.ceil(density * wu / q)) * q)
        th = max(q, int(math.ceil(density * hv / q)) * q)
        O = p[0] + a.min() * u + b.min() * v
        return O, u * (tw / wu), v * (th / hv), tw, th


def _box(size: Sequence[float] | np.ndarray, center: Sequence[float] = (0, 0, 0), yaw: float = 0.0) -> Solid:
    sx, sy, sz = (float(s) / 2 for s in size)
    V = np.array([[x, y, z] for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)])
    F = [[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]]
    return Solid("box", _place(V, center, yaw), F)


def _place(V: np.ndarray, center: Sequence[float], yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return V @ Rz.T + np.asarray(center, dtype=np.float64)


def _random_distractor(rng: np.random.Generator) -> tuple[str, np.ndarray, list[list[int]]]:
    """Vertices (centred in x-y, bottom at z = 0) and faces of a random box or triangular prism."""
    kind = str(rng.choice(["box", "box", "prism_lying", "prism_standing"]))
    if kind == "box":
        sx, sy, sz = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.9), rng.uniform(0.5, 1.0)
        V = np.array([[x, y, z] for z in (0, sz) for y in (-sy / 2, sy / 2) for x in (-sx / 2, sx / 2)])
        F = [[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]]
    elif kind == "prism_lying":
        w, length, h = rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.95)
        a = rng.uniform(-0.3, 0.3) * w
        tri = [(-w / 2, 0.0), (w / 2, 0.0), (a, h)]
        V = np.array([[x, y, z] for y in (-length / 2, length / 2) for (x, z) in tri])
        F = [[0, 1, 2], [3, 4, 5], [0, 1, 4, 3], [1, 2, 5, 4], [2, 0, 3, 5]]
    else:
        r = rng.uniform(0.3, 0.5)
        ang = rng.uniform(0, 2 * np.pi) + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.3, 0.3, 3)
        h = rng.uniform(0.5, 1.0)
        base = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
        base -= base.mean(axis=0)
        V = np.array([[x, y, z] for z in (0.0, h) for (x, y) in base])
        F = [[0, 1, 2], [3, 4, 5], [0, 1, 4, 3], [1, 2, 5, 4], [2, 0, 3, 5]]
    return kind, V, F


# ------------------------------------------------------------------------------------------------------
# Scene and renderer
# ------------------------------------------------------------------------------------------------------
class Scene:
    """Target box + distractors + ground + sky, with a vectorised ray-casting renderer.

    Build with :func:`make_scene`.  ``solids[0]`` is the target (id ``ID_TARGET``), ``solids[k]`` has id
    ``k + 1``.
    """

    def __init__(self, config: SceneConfig):
        self.config = config
        ss = np.random.SeedSequence([int(config.seed), 0x5EED])
        rng_geo, rng_tex = (np.random.default_rng(s) for s in ss.spawn(2))
        # target
        if config.target_size is not None:
            size = np.asarray(config.target_size, dtype=np.float64)
        else:
            size = np.array([rng_geo.uniform(0.8, 1.1), rng_geo.uniform(0.55, 0.85), rng_geo.uniform(0.5, 0.8)])
        self.target_size = size
        self.bbox_min = -size / 2
        self.bbox_max = size / 2
        self.ground_z = float(self.bbox_min[2])
        self.solids: list[Solid] = [_box(size)]
        # distractors around the target, stratified in azimuth
        n = config.n_distractors
        phase = rng_geo.uniform(0, 2 * np.pi)
        r_target = float(np.hypot(size[0], size[1]) / 2)
        dlo, dhi = config.distractor_distance
        for k in range(n):
            for _attempt in range(200):
                kind, V, F = _random_distractor(rng_geo)
                az = phase + 2 * np.pi * k / n + rng_geo.uniform(-0.35, 0.35)
                dist = rng_geo.uniform(dlo, dhi)
                yaw = rng_geo.uniform(0, 2 * np.pi)
                ctr = (dist * math.cos(az), dist * math.sin(az), self.ground_z)
                s = Solid(kind, _place(V, ctr, yaw), F)
                ok = dist >= r_target + s.footprint_radius + 0.12 and all(
                    np.linalg.norm(s.center[:2] - o.center[:2]) >= s.footprint_radius + o.footprint_radius + 0.1
                    for o in self.solids[1:]
                )
                if ok:
                    self.solids.append(s)
                    break
            else:  # pragma: no cover - only with extreme configs
                raise RuntimeError(
                    "could not place the distractor objects without overlap; "
                    "widen distractor_distance or use fewer distractors"
                )
        self._build_textures(rng_tex)

    # -------------------------------------------------------------------------------------- textures
    def _build_textures(self, rng: np.random.Generator) -> None:
        cfg = self.config
        target_photos = list(rng.permutation(TARGET_PHOTOS))
        faces = []  # (solid index, face index, O, U, V, tw, th, texture uint8)
        for si, s in enumerate(self.solids):
            for fk in range(len(s.faces)):
                O, U, V, tw, th = s.face_frame(fk, cfg.texture_density)
                photo = target_photos[fk % len(target_photos)] if si == 0 else str(rng.choice(DISTRACTOR_PHOTOS))
                faces.append((si, fk, O, U, V, tw, th, face_texture(rng, photo, th, tw)))
        # shelf-pack the face textures into one atlas (offsets multiples of 2**MIP_LEVELS)
        q = 2**MIP_LEVELS
        atlas_w = 4096
        order = sorted(range(len(faces)), key=lambda i: -faces[i][6])
        offs: list[tuple[int, int]] = [(0, 0)] * len(faces)  # every entry is set below
        x = y = shelf_h = 0
        for i in order:
            tw, th = faces[i][5], faces[i][6]
            if x + tw > atlas_w:
                x, y, shelf_h = 0, y + shelf_h, 0
            offs[i] = (x, y)
            x += tw
            shelf_h = max(shelf_h, th)
        atlas_h = -(-(y + shelf_h) // q) * q
        atlas = np.zeros((atlas_h, atlas_w, 3), np.uint8)
        for i, f in enumerate(faces):
            ox, oy = offs[i]
            atlas[oy : oy + f[6], ox : ox + f[5]] = f[7]
        self.atlas = mip_pyramid(atlas, MIP_LEVELS)
        # per-face table
        self.face_base = np.cumsum([0] + [len(s.faces) for s in self.solids])[:-1]
        nf = len(faces)
        tab = np.zeros((nf, 16))
        for i, (si, fk, O, U, V, tw, th, _) in enumerate(faces):
            n = self.solids[si].normals[fk]
            shade = 0.42 + 0.58 * max(0.0, float(n @ _LIGHT))
            rho = math.sqrt(np.linalg.norm(U) * np.linalg.norm(V))
            tab[i] = [*O, *U, *V, offs[i][0], offs[i][1], tw, th, shade, rho, 0.0]
        self._faces = tab
        self._normals = np.concatenate([s.normals for s in self.solids], 0)
        self.face_textures = [f[7] for f in faces]
        # ground and sky
        self.ground_size = 1024
        self.ground_period = 4.0  # object units per ground tile
        self.ground = mip_pyramid(ground_texture(rng, self.ground_size), 8)
        self.sky = sky_texture(rng)

    # ---------------------------------------------------------------------------------------- tracing
    @staticmethod
    def _rays(K: np.ndarray, R: np.ndarray, width: int, height: int) -> np.ndarray:
        """World ray directions through the pixel centres (j + 0.5, i + 0.5), camera-z component 1."""
        M = R.T @ np.linalg.inv(K)
        u = np.arange(width, dtype=np.float64) + 0.5
        v = np.arange(height, dtype=np.float64) + 0.5
        return u[None, :, None] * M[:, 0] + (v[:, None, None] * M[:, 1] + M[:, 2])

    @staticmethod
    def _intersect(s: Solid, C: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray / convex solid (Cyrus-Beck slabs): (hit bool, entry parameter, entry face) per ray.

        Rays ``C + s * D`` (D: (n, 3)); the camera is outside every solid."""
        den = D @ s.normals.T
        num = s.offsets - s.normals @ C
        with np.errstate(divide="ignore", invalid="ignore"):
            sv = num / den
        s_in = np.where(den < 0, sv, -np.inf)
        fk = np.argmax(s_in, axis=1)
        s_enter = np.take_along_axis(s_in, fk[:, None], 1)[:, 0]
        s_exit = np.where(den > 0, sv, np.inf).min(axis=1)
        hit = (s_enter <= s_exit) & (s_enter > 0)
        if np.any(num < 0):  # a ray parallel to a face plane it is outside of never enters
            hit &= ~((den == 0) & (num < 0)).any(axis=1)
        return hit, s_enter, fk

    def _trace(
        self,
        K: np.ndarray,
        R: np.ndarray,
        t: np.ndarray,
        width: int,
        height: int,
        objects: Sequence[int] | None,
        ground: bool = True,
    ):
        """Nearest hit at every pixel centre: (D rays (h, w, 3), C, depth, object id, face index).

        Each solid is only intersected with the rays of the bounding rectangle of its projected
        vertices (exact culling: a convex solid projects inside the hull of its vertices)."""
        K = np.asarray(K, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(3)
        C = -R.T @ t
        D = self._rays(K, R, width, height)  # world directions with camera-z component 1
        depth = np.full((height, width), np.inf)
        oid = np.full((height, width), ID_SKY, np.int16)
        fid = np.zeros((height, width), np.int16)
        if ground and C[2] > self.ground_z:
            dz = D[..., 2]
            hit = dz < 0
            depth[hit] = (self.ground_z - C[2]) / dz[hit]
            oid[hit] = ID_GROUND
        for si in range(len(self.solids)) if objects is None else objects:
            s = self.solids[si]
            Xc = s.vertices @ R.T + t
            if np.all(Xc[:, 2] > 1e-6):
                p = Xc @ K.T
                px, py = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
                x0 = max(0, int(math.floor(px.min() - 0.5)) - 1)
                x1 = min(width, int(math.ceil(px.max() - 0.5)) + 2)
                y0 = max(0, int(math.floor(py.min() - 0.5)) - 1)
                y1 = min(height, int(math.ceil(py.max() - 0.5)) + 2)
            elif np.all(Xc[:, 2] <= 0):
                continue
            else:
                x0, x1, y0, y1 = 0, width, 0, height
            if x1 <= x0 or y1 <= y0:
                continue
            hit, s_enter, fk = self._intersect(s, C, D[y0:y1, x0:x1].reshape(-1, 3))
            shape = (y1 - y0, x1 - x0)
            sub_d = depth[y0:y1, x0:x1]
            better = (hit & (s_enter < sub_d.reshape(-1))).reshape(shape)
            if not better.any():
                continue
            sub_d[better] = s_enter.reshape(shape)[better]
            oid[y0:y1, x0:x1][better] = si + 1
            fid[y0:y1, x0:x1][better] = fk.reshape(shape)[better]
        return D, C, depth, oid, fid

    def _trace_list(self, C: np.ndarray, D: np.ndarray, objects: Sequence[int] | None, ground: bool):
        """Nearest hit of arbitrary rays ``C + s * D`` (D: (n, 3)): (depth, object id, face index)."""
        n = D.shape[0]
        depth = np.full(n, np.inf)
        oid = np.full(n, ID_SKY, np.int16)
        fid = np.zeros(n, np.int16)
        if ground and C[2] > self.ground_z:
            hit = D[:, 2] < 0
            depth[hit] = (self.ground_z - C[2]) / D[hit, 2]
            oid[hit] = ID_GROUND
        for si in range(len(self.solids)) if objects is None else objects:
            hit, s_enter, fk = self._intersect(self.solids[si], C, D)
            better = hit & (s_enter < depth)
            depth[better] = s_enter[better]
            oid[better] = si + 1
            fid[better] = fk[better]
        return depth, oid, fid

    # ---------------------------------------------------------------------------------------- shading
    def _shade(
        self, D: np.ndarray, C: np.ndarray, depth: np.ndarray, oid: np.ndarray, fid: np.ndarray, focal: float
    ) -> np.ndarray:
        """Colours (n, 3) float32 in [0, 255] of rays D (n, 3) with their hits (depth, oid, fid).

        ``focal`` (pixels) sets the mip level from each sample's footprint."""
        out = np.empty((D.shape[0], 3), np.float32)
        # objects: trilinear (mip-mapped) lookup in the face atlas, Lambertian shade per face
        idx = np.flatnonzero(oid > 0)
        if idx.size:
            d = D[idx]
            s = depth[idx]
            g = self.face_base[oid[idx] - 1] + fid[idx]
            tab = self._faces[g]
            rel = C + s[:, None] * d - tab[:, 0:3]
            tu = np.einsum("ij,ij->i", rel, tab[:, 3:6])
            tv = np.einsum("ij,ij->i", rel, tab[:, 6:9])
            cos = np.abs(np.einsum("ij,ij->i", self._normals[g], d)) / np.linalg.norm(d, axis=1)
            lam = np.log2(np.maximum(tab[:, 14] * s / (focal * np.sqrt(np.maximum(cos, 0.05))), 1e-9)) - _MIP_BIAS
            col = self._trilinear(self.atlas, lam, tu, tv, tab[:, 9:13], cv2.BORDER_REPLICATE)
            out[idx] = col * tab[:, 13:14].astype(np.float32)
        # ground: tiled texture (wrap), trilinear
        idx = np.flatnonzero(oid == ID_GROUND)
        if idx.size:
            d = D[idx]
            s = depth[idx]
            rho = self.ground_size / self.ground_period
            tu = np.mod((C[0] + s * d[:, 0]) * rho, self.ground_size)
            tv = np.mod((C[1] + s * d[:, 1]) * rho, self.ground_size)
            cos = np.abs(d[:, 2]) / np.linalg.norm(d, axis=1)
            lam = np.log2(np.maximum(rho * s / (focal * np.sqrt(np.maximum(cos, 0.05))), 1e-9)) - _MIP_BIAS
            col = self._trilinear(self.ground, lam, tu, tv, None, cv2.BORDER_WRAP)
            out[idx] = col * np.float32(0.42 + 0.58 * _LIGHT[2])
        # sky: direction lookup (points at infinity)
        idx = np.flatnonzero(oid == ID_SKY)
        if idx.size:
            d = D[idx]
            az = np.arctan2(d[:, 1], d[:, 0])
            el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
            sh, sw = self.sky.shape[:2]
            x = (az / (2 * np.pi) % 1.0) * sw - 0.5
            y = (1.0 - np.clip(el, 0, np.pi / 2) / (np.pi / 2)) * (sh - 1)
            out[idx] = bilinear_lookup(self.sky, x, y, cv2.BORDER_WRAP) * 255.0
        return out

    @staticmethod
    def _trilinear(
        levels: list[np.ndarray], lam: np.ndarray, tu: np.ndarray, tv: np.ndarray, rect: np.ndarray | None, border: int
    ) -> np.ndarray:
        """Mip-mapped bilinear lookup.  (tu, tv): corner-based texel coords at level 0, inside the face
        rectangle ``rect`` (offset x, offset y, width, height in the atlas) or tiled (rect None)."""
        top = len(levels) - 1
        lam = np.clip(lam, 0.0, top).astype(np.float32)
        l0 = np.minimum(lam.astype(np.int8), top - 1) if top > 0 else np.zeros(lam.shape, np.int8)
        fr = lam - l0  # in [0, 1]; weight of level l0 + 1
        out = np.empty((lam.shape[0], 3), np.float32)
        for lv in range(max(top, 1)):
            idx = np.flatnonzero(l0 == lv)
            if idx.size == 0:
                continue
            f = fr[idx][:, None]
            acc = None
            for lev, wgt in ((lv, 1.0 - f), (lv + 1, f)):
                if lev > top:
                    continue
                sc = 0.5**lev
                if rect is None:
                    size = levels[lev].shape[0]
                    x = np.mod(tu[idx] * sc - 0.5, size)
                    y = np.mod(tv[idx] * sc - 0.5, size)
                else:
                    r = rect[idx] * sc
                    x = np.clip(tu[idx] * sc, 0.5, r[:, 2] - 0.5) + (r[:, 0] - 0.5)
                    y = np.clip(tv[idx] * sc, 0.5, r[:, 3] - 0.5) + (r[:, 1] - 0.5)
                val = wgt * bilinear_lookup(levels[lev], x, y, border)
                acc = val if acc is None else acc + val
            out[idx] = acc
        return out

    # ----------------------------------------------------------------------------------------- public
    def render(
        self,
        K: np.ndarray,
        R: np.ndarray,
        t: np.ndarray,
        width: int,
        height: int,
        *,
        antialias: bool | None = None,
        objects: Sequence[int] | None = None,
        ground: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render a view of the scene.

        ``K`` (3x3, COLMAP pixel convention), ``(R, t)`` = ``cam_from_object`` (``X_cam = R @ X + t``,
        OpenCV axes).  ``objects``: indices into ``solids`` to include (default all; 0 = the target);
        ``ground=False`` drops the ground plane.  Returns ``(rgb uint8 (H, W, 3), ids int32 (H, W),
        depth float32 (H, W))``: ids and depth (camera z, ``inf`` for sky) are exact at each pixel centre.
        Colours are one mip-mapped (trilinear) sample per pixel centre; with ``antialias`` (default: the
        config's) the pixels next to a geometric edge (a change of face or object) are the mean of a
        2x2 grid of samples at (±0.25, ±0.25) px instead.
        """
        aa = self.config.antialias if antialias is None else antialias
        D, C, depth, oid, fid = self._trace(K, R, t, width, height, objects, ground)
        focal = float(math.sqrt(abs(K[0][0] * K[1][1])))
        key = np.where(oid > 0, self.face_base[np.maximum(oid, 1) - 1] + fid + 2, oid + 1)
        col = self._shade(D.reshape(-1, 3), C, depth.reshape(-1), oid.reshape(-1), fid.reshape(-1), focal)
        if aa:
            edge = np.zeros((height, width), np.uint8)
            dx = key[:, 1:] != key[:, :-1]
            dy = key[1:] != key[:-1]
            edge[:, 1:] |= dx
            edge[:, :-1] |= dx
            edge[1:] |= dy
            edge[:-1] |= dy
            idx = np.flatnonzero(edge.reshape(-1))
            if idx.size:
                M = np.asarray(R, dtype=np.float64).T @ np.linalg.inv(np.asarray(K, dtype=np.float64))
                base = D.reshape(-1, 3)[idx]
                acc = np.zeros((idx.size, 3), np.float32)
                for ox, oy in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
                    Ds = base + ox * M[:, 0] + oy * M[:, 1]
                    ds, os_, fs = self._trace_list(C, Ds, objects, ground)
                    acc += self._shade(Ds, C, ds, os_, fs, 2 * focal)
                col[idx] = acc * 0.25
        rgb = np.clip(col.reshape(height, width, 3) + 0.5, 0, 255).astype(np.uint8)
        return rgb, oid.astype(np.int32), depth.astype(np.float32)

    def render_ids(
        self,
        K: np.ndarray,
        R: np.ndarray,
        t: np.ndarray,
        width: int,
        height: int,
        *,
        objects: Sequence[int] | None = None,
        ground: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Only the geometry of :meth:`render`: ``(ids int32, depth float32)`` at pixel centres."""
        _, _, depth, oid, _ = self._trace(K, R, t, width, height, objects, ground)
        return oid.astype(np.int32), depth.astype(np.float32)

    def visibility(
        self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """(visible target mask, unoccluded target silhouette, visible fraction) for a view
        (``cam_from_object`` R, t)."""
        ids, _ = self.render_ids(K, R, t, width, height)
        full, _ = self.render_ids(K, R, t, width, height, objects=[0], ground=False)
        vis = ids == ID_TARGET
        sil = full == ID_TARGET
        n = int(sil.sum())
        return vis, sil, (float(vis.sum()) / n if n else 0.0)

    @property
    def corners(self) -> np.ndarray:
        """(8, 3) target box corners; bit 0 / 1 / 2 of the index selects bbox_max for x / y / z."""
        lo, hi = self.bbox_min, self.bbox_max
        return np.array(
            [[hi[0] if k & 1 else lo[0], hi[1] if k & 2 else lo[1], hi[2] if k & 4 else lo[2]] for k in range(8)]
        )

    @property
    def diameter(self) -> float:
        return float(np.linalg.norm(self.bbox_max - self.bbox_min))

    def object_info(self) -> dict[str, Any]:
        return {
            "kind": "box",
            "bbox_min": self.bbox_min.tolist(),
            "bbox_max": self.bbox_max.tolist(),
            "size": self.target_size.tolist(),
            "corners": self.corners.tolist(),
            "diameter": self.diameter,
        }


def make_scene(config: SceneConfig | None = None) -> Scene:
    """Build the scene (objects and textures) of ``config`` without rendering or writing anything."""
    return Scene(config or SceneConfig())
