"""Synthetic textured scenes rendered from known cameras (tests and the built-in demo).

The scene (world frame: metres, z up, the ground is z = 0) is a bounded ground plane, a back
wall at y = +4 facing the cameras (towards -y), and a few boxes (rotated about z) and spheres
standing on the ground (``scene='front'``, the default, made for an arc in front of it). The
'ring' scene instead spreads the objects around the origin inside four inward-facing walls, so
that a closed 360-degree orbit (``arc_deg=360``) sees textured structure from every azimuth and
loop closure can be measured with exact ground truth. Every surface carries its own texture, defined on the surface itself
(multi-scale value noise plus random colour blobs, looked up from the 3-D hit point), so a
surface point has the same colour in every view. Shading is Lambertian under one fixed
directional light, which is view-independent, so brightness constancy holds exactly. Rays that
miss everything see a smooth, textureless sky and get depth 0 (invalid).

Rendering ray-casts the analytic primitives in numpy (vectorised over all samples), with
``supersample`` x ``supersample`` samples per pixel averaged for anti-aliasing. Depth maps are
exact z-depths (camera z of the surface point) of the ray through each pixel centre, and
``SyntheticScene.world_points`` casts exact rays for any sub-pixel location (ground truth for
keypoints). Boxes and spheres are only tested against the rays of their screen window (found
from their bounding spheres); ``_cast(..., cull=False)`` is the plain reference that tests every
ray and that the tests compare against, ray for ray.

Conventions: poses are cam_from_world with OpenCV camera axes (``types``); pixel centres are
at +0.5 (the centre of pixel (col, row) is (col + 0.5, row + 0.5)); the camera is
SIMPLE_RADIAL, ``[f, f, W/2, H/2, k1, 0, 0, 0]``, and the distortion is applied in rendering:
pixel (u, v) sees the ray through ``undistort((u - cx) / f, (v - cy) / f)``.

Names: ordered trajectories (all but 'random') are named ``frame_00000.png, ...`` and the
unordered 'random' set ``view_0.png, ...``, which ``image_io.detect_ordered`` classifies as a
sequence and as a set respectively.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from .geometry import distort, pixels_to_rays, undistort
from .types import CameraModel, Cameras, Poses

__all__ = ["SyntheticConfig", "SyntheticScene", "look_at", "render_scene", "sparse_tracks", "write_scene"]


@dataclass(frozen=True)
class SyntheticConfig:
    """How to build and film the synthetic scene."""

    num_images: int = 20
    """Number of views."""
    width: int = 320
    """Image width in pixels."""
    height: int = 240
    """Image height in pixels."""
    focal: float | None = None
    """Focal length in pixels (fx = fy); None uses 0.875 * width (about 60 degrees horizontal field of view)."""
    k1: float = 0.0
    """Radial distortion applied in rendering (OpenCV k1); it must stay invertible over the image (at
    the default focal: -0.25 <= k1 <= 0.3), else render_scene raises ValueError."""
    trajectory: Literal["orbit", "walk", "forward", "random", "rotation"] = "orbit"
    """'orbit': ordered arc around the objects; 'walk': ordered forward walk towards the wall;
    'forward': ordered straight drive towards the wall, looking along the direction of travel
    (the epipoles sit at the image centre: self-calibration from pairs is degenerate);
    'random': unordered views scattered in front of the scene, looking at it; 'rotation': an
    ordered pan from one fixed centre (pure rotation, a degenerate case for SfM)."""
    arc_deg: float = 100.0
    """Angle spanned by the 'orbit' arc, centred on the front of the scene. At 360 the orbit is
    closed: the views are spaced 360 / num_images apart and the last one is followed by the
    first (no duplicate view)."""
    scene: Literal["front", "ring"] = "front"
    """'front': objects before a back wall, made to be filmed from the front (the default demo);
    'ring': objects around the centre inside four textured walls, so that a closed 360-degree
    orbit (``arc_deg=360``) sees textured structure all around (loop closure with exact ground
    truth)."""
    seed: int = 0
    """Seeds object layout, textures, 'random' camera placement and pixel noise."""
    noise: float = 0.0
    """Standard deviation of Gaussian pixel noise, in grey levels (0..255)."""
    supersample: int = 2
    """Samples per pixel along each axis (anti-aliasing)."""


@dataclass(frozen=True)
class SyntheticScene:
    """Rendered views with their exact cameras.

    images: N arrays (H, W, 3) uint8 RGB. depths: N arrays (H, W) float32 z-depth in metres
    (0 where the ray sees the sky). names: N file names (``frame_00000.png`` / ``view_0.png``).
    poses: cam_from_world, OpenCV axes. cameras: one SIMPLE_RADIAL camera shared by all views.
    ordered: whether the views form a sequence (every trajectory but 'random').
    primitives: the analytic surfaces (internal types), used by ``world_points``.
    """

    images: list[np.ndarray]
    depths: list[np.ndarray]
    names: list[str]
    poses: Poses
    cameras: Cameras
    ordered: bool
    config: SyntheticConfig
    primitives: tuple = field(default=(), repr=False, compare=False)

    def world_points(self, i: int, uv: np.ndarray) -> np.ndarray:
        """Exact world points (M, 3) seen at pixels uv (M, 2) of view i (+0.5 convention,
        sub-pixel allowed), by casting the distorted pixel's ray; NaN rows where it sees the sky."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        rays = pixels_to_rays(uv, self.cameras.params[0])
        d = self.poses.R[i].T @ (rays / rays[:, 2:3]).T  # (3, M) world directions, camera z = 1
        centre = -self.poses.R[i].T @ self.poses.t[i]
        t = np.full(uv.shape[0], np.inf)
        for prim in self.primitives:
            t = np.minimum(t, prim.intersect(centre, d))
        X = centre + t[:, None] * d.T
        X[~np.isfinite(t)] = np.nan
        return X


# --------------------------------------------------------------------------------------------
# Textures: an (h, w, 3) float32 image in [0, 1] over a rectangle of the surface, `texel` metres
# per texel. Coordinates passed to `_lookup` are in metres of that rectangle.


@dataclass(frozen=True)
class _Texture:
    """image: (h, w, 3) float32 in [0, 1]; texel: metres per texel; texel k covers [k - 2, k - 1)
    * texel metres of the surface rectangle (a 2-texel margin on every side)."""

    image: np.ndarray
    texel: float


def _noise_texture(
    rng: np.random.Generator, size_m: tuple[float, float], base: np.ndarray, texel: float = 0.01
) -> _Texture:
    """Multi-octave value noise around colour ``base`` plus random colour blobs, covering a
    ``size_m`` = (across, down) metre rectangle."""
    h = max(8, int(np.ceil(size_m[1] / texel)) + 4)
    w = max(8, int(np.ceil(size_m[0] / texel)) + 4)
    lum = np.zeros((h, w), np.float32)
    chroma = np.zeros((h, w, 3), np.float32)
    for period in (1.6, 0.8, 0.4, 0.2, 0.1, 0.05):  # metres
        gh, gw = max(2, round(h * texel / period) + 1), max(2, round(w * texel / period) + 1)
        amp = period**0.35
        lum += amp * cv2.resize(rng.random((gh, gw), np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        if period >= 0.4:
            chroma += amp * cv2.resize(
                rng.random((gh, gw, 3), np.float32), (w, h), interpolation=cv2.INTER_CUBIC
            )
    sub_l, sub_c = lum[::4, ::4], chroma[::4, ::4]  # statistics from a subsample are plenty
    lum = (lum - sub_l.mean()) / (sub_l.std() + 1e-6)
    chroma = (chroma - sub_c.mean((0, 1))) / (sub_c.std((0, 1)) + 1e-6)
    tex = base[None, None, :] * (1.0 + 0.45 * lum[..., None]) + 0.08 * chroma
    canvas = np.clip(tex * 255.0, 0, 255).astype(np.uint8)
    # blobs: discs of 1.5-8 cm radius, one per ~0.05 m^2, in random colours (sub-pixel AA drawing)
    n_blobs = int(size_m[0] * size_m[1] / 0.05) + 1
    xs, ys = rng.random(n_blobs) * w, rng.random(n_blobs) * h
    radii = rng.uniform(0.015, 0.08, n_blobs) / texel
    colours = rng.integers(0, 256, (n_blobs, 3))
    for x, y, r, c in zip(xs, ys, radii, colours):
        cv2.circle(
            canvas, (int(x * 16), int(y * 16)), int(r * 16), tuple(int(v) for v in c), -1, cv2.LINE_AA, 4
        )
    return _Texture(canvas.astype(np.float32) / 255.0, texel)


_REMAP_COLS = 1024  # cv2.remap maps must be smaller than 32767 on each side


def _lookup(tex: _Texture, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear texture colours (M, 3) at surface coordinates a (across), b (down) in metres."""
    m = a.shape[0]
    rows = -(-m // _REMAP_COLS)
    mx = np.zeros(rows * _REMAP_COLS, np.float32)
    my = np.zeros(rows * _REMAP_COLS, np.float32)
    # cv2 puts texel centres at integer coordinates: metre a is at a / texel + margin - 0.5
    mx[:m] = a / tex.texel + 1.5
    my[:m] = b / tex.texel + 1.5
    out = cv2.remap(
        tex.image,
        mx.reshape(rows, _REMAP_COLS),
        my.reshape(rows, _REMAP_COLS),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT_101,
    )
    return out.reshape(-1, 3)[:m]


# --------------------------------------------------------------------------------------------
# Primitives: intersect(o (3,), d (3, M)) -> (M,) ray parameter (inf on a miss; d is not
# normalised, so t is the camera z-depth when d has camera z = 1; rays are stored as (3, M) so
# every component is contiguous); shade(p (M, 3)) -> normals (M, 3) and colours (M, 3).

_EPS = 1e-6


class _Rect:
    """A bounded plane: origin + a * u + b * v for a in [0, size_u], b in [0, size_v]."""

    def __init__(self, origin, u, v, size_u, size_v, texture: _Texture) -> None:
        self.origin = np.asarray(origin, np.float64)
        self.u, self.v = np.asarray(u, np.float64), np.asarray(v, np.float64)
        self.size = (size_u, size_v)
        self.normal = np.cross(self.u, self.v)
        self.texture = texture
        self.bound = None  # unbounded for culling purposes: test every ray

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        n, u, v = (x.astype(d.dtype) for x in (self.normal, self.u, self.v))  # keep d's precision
        rel = o - self.origin
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-(rel @ self.normal)) / (n @ d)
        a = rel @ self.u + t * (u @ d)
        b = rel @ self.v + t * (v @ d)
        ok = (t > _EPS) & (a >= 0) & (a <= self.size[0]) & (b >= 0) & (b <= self.size[1])
        return np.where(ok, t, np.inf)

    def shade(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, b = (p - self.origin) @ self.u, (p - self.origin) @ self.v
        return np.broadcast_to(self.normal, p.shape), _lookup(self.texture, a, b)


class _Box:
    """A box with half-extents ``half`` centred at ``centre``, rotated by ``yaw`` about z."""

    def __init__(self, centre, half, yaw: float, texture: _Texture) -> None:
        self.centre = np.asarray(centre, np.float64)
        self.half = np.asarray(half, np.float64)
        c, s = np.cos(yaw), np.sin(yaw)
        self.R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # world_from_box
        self.texture = texture
        self.face_w = 2.0 * self.half.max() + 0.05  # metres per face slot in the texture atlas
        self.bound = (self.centre, float(np.linalg.norm(self.half)))  # bounding sphere

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        # slab test in box coordinates
        ol = self.R.T @ (o - self.centre)
        dl = self.R.T.astype(d.dtype) @ d
        tmin = np.full(d.shape[1], -np.inf)
        tmax = np.full(d.shape[1], np.inf)
        for k in range(3):
            dk = np.where(dl[k] == 0.0, 1e-30, dl[k])  # a huge t keeps the slab logic right
            t1 = (-self.half[k] - ol[k]) / dk
            t2 = (self.half[k] - ol[k]) / dk
            np.maximum(tmin, np.minimum(t1, t2), out=tmin)
            np.minimum(tmax, np.maximum(t1, t2), out=tmax)
        ok = (tmax >= tmin) & (tmin > _EPS)
        return np.where(ok, tmin, np.inf)

    def shade(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pl = (p - self.centre) @ self.R
        rel = pl / self.half
        idx = np.arange(len(p))
        axis = np.argmax(np.abs(rel), axis=1)
        sign = np.sign(rel[idx, axis])
        normal_l = np.zeros_like(pl)
        normal_l[idx, axis] = sign
        face = 2 * axis + (sign > 0)  # 0..5, its slot in the atlas
        other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        a = pl[idx, other[:, 0]] + self.half[other[:, 0]] + face * self.face_w
        b = pl[idx, other[:, 1]] + self.half[other[:, 1]]
        return normal_l @ self.R.T, _lookup(self.texture, a, b)


class _Sphere:
    """A sphere; textured by triplanar projection of one texture (seamless on the surface)."""

    def __init__(self, centre, radius: float, texture: _Texture) -> None:
        self.centre = np.asarray(centre, np.float64)
        self.radius = float(radius)
        self.texture = texture
        self.bound = (self.centre, self.radius)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        oc = o - self.centre
        a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        half_b = oc.astype(d.dtype) @ d
        c = oc @ oc - self.radius**2
        disc = half_b * half_b - a * c
        with np.errstate(invalid="ignore"):
            t = (-half_b - np.sqrt(disc)) / a
        ok = (disc >= 0) & (t > _EPS)
        return np.where(ok, t, np.inf)

    def shade(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = (p - self.centre) / self.radius
        q = p - self.centre + self.radius  # in [0, 2r]^3
        w = np.abs(n) ** 4
        w /= w.sum(1, keepdims=True)
        col = (
            w[:, 0:1] * _lookup(self.texture, q[:, 1], q[:, 2])
            + w[:, 1:2] * _lookup(self.texture, q[:, 0], q[:, 2])
            + w[:, 2:3] * _lookup(self.texture, q[:, 0], q[:, 1])
        )
        return n, col


def _build_scene(rng: np.random.Generator) -> list:
    """Ground, back wall, three boxes and two spheres, jittered by ``rng``."""
    prims: list = []
    ground_base = np.array([0.55, 0.50, 0.42], np.float32)
    wall_base = np.array([0.62, 0.58, 0.60], np.float32)
    # ground: x in [-10, 10], y in [-12, 4]; wall: x in [-10, 10], z in [0, 6] at y = 4
    prims.append(
        _Rect(
            (-10, -12, 0), (1, 0, 0), (0, 1, 0), 20.0, 16.0, _noise_texture(rng, (20, 16), ground_base, 0.02)
        )
    )
    prims.append(
        _Rect((-10, 4, 6), (1, 0, 0), (0, 0, -1), 20.0, 6.0, _noise_texture(rng, (20, 6), wall_base, 0.02))
    )
    box_slots = [(-2.0, 0.6), (0.1, 1.7), (2.1, 0.2)]
    for x, y in box_slots:
        half = rng.uniform(0.3, 0.7, 3)
        centre = (x + rng.uniform(-0.3, 0.3), y + rng.uniform(-0.3, 0.3), half[2])
        base = rng.uniform(0.3, 0.8, 3).astype(np.float32)
        fw = 2.0 * half.max() + 0.05
        prims.append(_Box(centre, half, rng.uniform(0, np.pi), _noise_texture(rng, (6 * fw, fw), base)))
    for x, y in [(-0.9, -0.9), (1.1, -1.0)]:
        r = rng.uniform(0.35, 0.6)
        base = rng.uniform(0.3, 0.8, 3).astype(np.float32)
        centre = (x + rng.uniform(-0.2, 0.2), y + rng.uniform(-0.2, 0.2), r)
        prims.append(_Sphere(centre, r, _noise_texture(rng, (2 * r, 2 * r), base)))
    return prims


def _build_ring_scene(rng: np.random.Generator) -> list:
    """Ground, four walls facing inwards (a 20 m square around the origin), and boxes and spheres
    spread around the centre, jittered by ``rng``: textured from every azimuth."""
    prims: list = []
    ground_base = np.array([0.55, 0.50, 0.42], np.float32)
    prims.append(
        _Rect(
            (-10, -10, 0), (1, 0, 0), (0, 1, 0), 20.0, 20.0, _noise_texture(rng, (20, 20), ground_base, 0.02)
        )
    )
    # origin, u, v with normal u x v pointing to the centre; each wall 20 m wide, 6 m high
    walls = [
        ((-10, 10, 6), (1, 0, 0), (0, 0, -1)),  # y = +10, normal -y
        ((10, -10, 6), (-1, 0, 0), (0, 0, -1)),  # y = -10, normal +y
        ((10, 10, 6), (0, -1, 0), (0, 0, -1)),  # x = +10, normal -x
        ((-10, -10, 6), (0, 1, 0), (0, 0, -1)),  # x = -10, normal +x
    ]
    for origin, u, v in walls:
        base = (np.array([0.62, 0.58, 0.60]) + rng.uniform(-0.1, 0.1, 3)).astype(np.float32)
        prims.append(_Rect(origin, u, v, 20.0, 6.0, _noise_texture(rng, (20, 6), base, 0.02)))
    for k in range(6):
        a = 2.0 * np.pi * k / 6 + rng.uniform(-0.3, 0.3)
        r = rng.uniform(1.2, 2.6)
        half = rng.uniform(0.3, 0.6, 3)
        centre = (r * np.cos(a), r * np.sin(a), half[2])
        base = rng.uniform(0.3, 0.8, 3).astype(np.float32)
        fw = 2.0 * half.max() + 0.05
        prims.append(_Box(centre, half, rng.uniform(0, np.pi), _noise_texture(rng, (6 * fw, fw), base)))
    for k in range(3):
        a = 2.0 * np.pi * (k + 0.5) / 3 + rng.uniform(-0.3, 0.3)
        rad = rng.uniform(0.35, 0.55)
        r = rng.uniform(0.6, 2.2)
        base = rng.uniform(0.3, 0.8, 3).astype(np.float32)
        prims.append(
            _Sphere((r * np.cos(a), r * np.sin(a), rad), rad, _noise_texture(rng, (2 * rad, 2 * rad), base))
        )
    return prims


_LIGHT = np.array([0.35, -0.55, 0.76]) / np.linalg.norm([0.35, -0.55, 0.76])
_TARGET = np.array([0.0, 0.3, 0.6])  # what the cameras look at
_RING_TARGET = np.array([0.0, 0.0, 0.6])  # the orbit's centre in the 'ring' scene


@dataclass(frozen=True)
class _RayGrid:
    """Camera-frame rays of one sampling pattern, shared by every view.

    dirs: (3, rows, cols) directions with z = 1 (so a hit's t is its camera z-depth).
    coarse: (3, rows // step + 1, cols // step + 1) unit directions at every ``step``-th sample.
    spacing: largest angle (radians) between neighbouring samples anywhere in the grid.
    """

    dirs: np.ndarray
    coarse: np.ndarray
    step: int
    spacing: float


def _ray_grid(dirs: np.ndarray, step: int = 8) -> _RayGrid:
    unit = dirs / np.linalg.norm(dirs, axis=0, keepdims=True)
    cos_x = np.sum(unit[:, :, 1:] * unit[:, :, :-1], axis=0)
    cos_y = np.sum(unit[:, 1:, :] * unit[:, :-1, :], axis=0)
    spacing = float(np.arccos(np.clip(min(cos_x.min(), cos_y.min()), -1.0, 1.0)))
    return _RayGrid(dirs, np.ascontiguousarray(unit[:, ::step, ::step]), step, spacing)


def _window(grid: _RayGrid, R: np.ndarray, centre: np.ndarray, bound: tuple[np.ndarray, float]):
    """Rows/cols slice of ``grid`` holding every ray that can meet the bounding sphere, or None.

    The sphere subtends a cone of half-angle asin(r / D); a coarse sample within that angle plus
    the coarse spacing marks its neighbourhood (+- step samples), which contains every fine
    sample whose ray enters the cone (a fine sample is at most step * spacing * sqrt(2) / 2 from
    its nearest coarse sample; the margin is step * spacing).
    """
    rows, cols = grid.dirs.shape[1:]
    c = R @ (bound[0] - centre)
    dist = float(np.linalg.norm(c))
    if dist <= bound[1] * 1.001:
        return slice(0, rows), slice(0, cols)
    half = np.arcsin(bound[1] / dist) + 1.0 * grid.step * grid.spacing
    if half >= np.pi:
        return slice(0, rows), slice(0, cols)
    mask = np.tensordot(c / dist, grid.coarse, axes=1) >= np.cos(half)
    r_any, c_any = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if r_any.size == 0:
        return None
    st = grid.step
    return (
        slice(max(0, (r_any[0] - 1) * st), min(rows, (r_any[-1] + 1) * st + 1)),
        slice(max(0, (c_any[0] - 1) * st), min(cols, (c_any[-1] + 1) * st + 1)),
    )


def _cast(
    prims: list,
    grid: _RayGrid,
    R: np.ndarray,
    centre: np.ndarray,
    colour: bool,
    dtype=np.float64,
    cull: bool = True,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Closest hits of the rays of ``grid`` from a camera with rotation R (cam_from_world) at
    ``centre``: t (rows, cols) z-depth (inf = sky) and, if ``colour``, RGB (rows, cols, 3) in
    [0, 1]. ``cull`` tests each bounded primitive only on its screen window (``_window``);
    ``cull=False`` is the plain reference that tests every ray against every primitive."""
    rows, cols = grid.dirs.shape[1:]
    d = np.tensordot(R.T, grid.dirs, axes=1).astype(dtype)  # (3, rows, cols) world directions
    o = centre.astype(dtype)
    t = np.full((rows, cols), np.inf, dtype=dtype)
    which = np.full((rows, cols), -1)
    for k, prim in enumerate(prims):
        win = (slice(0, rows), slice(0, cols))
        if cull and prim.bound is not None:
            win = _window(grid, R, centre, prim.bound)
            if win is None:
                continue
        d_win = d[:, win[0], win[1]]
        tk = prim.intersect(o, d_win.reshape(3, -1)).reshape(d_win.shape[1:])
        t_win, which_win = t[win], which[win]
        np.copyto(which_win, k, where=tk < t_win)
        np.minimum(t_win, tk, out=t_win)
    if not colour:
        return t, None
    d, t, which = d.reshape(3, -1).T, t.ravel(), which.ravel()
    hit = np.isfinite(t)
    # sky: brighter towards the horizon, no texture
    rgb = np.empty(d.shape, np.float32)
    miss = ~hit
    elev = d[miss, 2] / np.linalg.norm(d[miss], axis=1)
    rgb[miss] = np.array([0.55, 0.70, 0.92]) + (0.35 * (1.0 - np.clip(elev, 0, 1)))[:, None] * [
        0.3,
        0.2,
        0.05,
    ]
    for k, prim in enumerate(prims):
        sel = np.flatnonzero(which == k)
        if sel.size == 0:
            continue
        p = (o + t[sel, None] * d[sel]).astype(np.float64)
        normal, col = prim.shade(p)
        lambert = np.clip(normal @ _LIGHT, 0.0, 1.0)
        rgb[sel] = col * (0.45 + 0.55 * lambert)[:, None].astype(np.float32)
    return t.reshape(rows, cols), rgb.reshape(rows, cols, 3)


# --------------------------------------------------------------------------------------------
# Cameras


def look_at(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R (3, 3), t (3,)) of an OpenCV camera at ``centre`` looking at ``target``,
    world z up (image rows point down the world z axis), rotated by ``roll`` radians about the
    optical axis."""
    f = np.asarray(target, np.float64) - np.asarray(centre, np.float64)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    R = np.stack([right, down, f])  # rows: camera axes in world coordinates
    return R, -R @ np.asarray(centre, np.float64)


def _trajectory(config: SyntheticConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3, 3) R and (N, 3) t of the configured camera path."""
    n = config.num_images
    Rs, ts = [], []
    if config.trajectory == "orbit":
        closed = config.arc_deg >= 360.0
        az = np.radians(np.linspace(-config.arc_deg / 2, config.arc_deg / 2, n, endpoint=not closed))
        target = _RING_TARGET if config.scene == "ring" else _TARGET
        for a in az:
            c = target + np.array([6.0 * np.sin(a), -6.0 * np.cos(a), 2.2])
            R, t = look_at(c, target)
            Rs.append(R), ts.append(t)
    elif config.trajectory == "walk":
        s = np.linspace(0.0, 1.0, n)
        for u in s:
            c = np.array([0.6 * np.sin(2.0 * np.pi * u), -9.0 + 4.0 * u, 1.6 + 0.05 * np.sin(6 * np.pi * u)])
            target = np.array([0.4 * np.sin(2.0 * np.pi * u + 1.0), 3.0, 0.9])
            R, t = look_at(c, target)
            Rs.append(R), ts.append(t)
    elif config.trajectory == "forward":
        for u in np.linspace(0.0, 1.0, n):
            c = np.array([0.3, -9.0 + 4.0 * u, 1.4])
            R, t = look_at(c, c + np.array([0.0, 1.0, -0.08]))
            Rs.append(R), ts.append(t)
    elif config.trajectory == "random":
        for _ in range(n):
            az = np.radians(rng.uniform(-70.0, 70.0))
            el = np.radians(rng.uniform(15.0, 40.0))
            r = rng.uniform(5.0, 7.5)
            c = _TARGET + r * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
            R, t = look_at(c, _TARGET + rng.uniform(-0.3, 0.3, 3), roll=np.radians(rng.uniform(-5, 5)))
            Rs.append(R), ts.append(t)
    elif config.trajectory == "rotation":
        centre = np.array([0.0, -7.0, 1.6])
        for a in np.radians(np.linspace(-20.0, 20.0, n)):
            target = centre + np.array([np.sin(a), np.cos(a), -0.12])
            R, t = look_at(centre, target)
            Rs.append(R), ts.append(t)
    else:
        raise ValueError(
            f"trajectory must be 'orbit', 'walk', 'forward', 'random' or 'rotation', got {config.trajectory!r}"
        )
    return np.stack(Rs), np.stack(ts)


def _camera_rays(params: np.ndarray, width: int, height: int, ss: int) -> np.ndarray:
    """(height*ss, width*ss, 3) camera-frame ray directions with z = 1 of each sample.

    Samples of pixel (col, row) sit at col + (k + 0.5) / ss (pixel centres at +0.5 when ss = 1).
    """
    offs = (np.arange(ss) + 0.5) / ss
    u = (np.arange(width)[:, None] + offs[None, :]).ravel()
    v = (np.arange(height)[:, None] + offs[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    xy_d = np.stack([(uu - params[2]) / params[0], (vv - params[3]) / params[1]], -1)
    with np.errstate(all="ignore"):
        xy = undistort(xy_d, params[4:8], iterations=50)
        converged = np.all(np.abs(distort(xy, params[4:8]) - xy_d) <= 1e-9)  # False on nan too
    if not converged:
        raise ValueError(
            f"distortion k1={params[4]} cannot be inverted at the image corners with focal {params[0]} px "
            "(the radial map is not monotonic there); use a smaller |k1| or a longer focal"
        )
    return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1)


def render_scene(config: SyntheticConfig = SyntheticConfig()) -> SyntheticScene:
    """Build the scene from ``config.seed`` and render every view (about 0.1 s per 320x240 view)."""
    if config.trajectory not in ("orbit", "walk", "forward", "random", "rotation"):
        raise ValueError(
            f"trajectory must be 'orbit', 'walk', 'forward', 'random' or 'rotation', got {config.trajectory!r}"
        )
    if config.num_images < 1 or config.width < 8 or config.height < 8 or config.supersample < 1:
        raise ValueError(
            f"SyntheticConfig needs num_images >= 1, width and height >= 8 and supersample >= 1; got {config}"
        )
    if config.scene not in ("front", "ring"):
        raise ValueError(f"scene must be 'front' or 'ring', got {config.scene!r}")
    rng = np.random.default_rng(config.seed)
    prims = _build_ring_scene(rng) if config.scene == "ring" else _build_scene(rng)
    R, t = _trajectory(config, rng)
    w, h, ss = config.width, config.height, config.supersample
    f = 0.875 * w if config.focal is None else float(config.focal)
    params = np.array([f, f, w / 2.0, h / 2.0, config.k1, 0.0, 0.0, 0.0])
    grid_ss = _ray_grid(np.ascontiguousarray(np.moveaxis(_camera_rays(params, w, h, ss), -1, 0)))
    grid_px = _ray_grid(np.ascontiguousarray(np.moveaxis(_camera_rays(params, w, h, 1), -1, 0)))
    images, depths = [], []
    for i in range(config.num_images):
        centre = -R[i].T @ t[i]
        # colour in float32 (fast), depth in float64 (exact)
        _, rgb = _cast(prims, grid_ss, R[i], centre, colour=True, dtype=np.float32)
        img = rgb.reshape(h, ss, w, ss, 3).mean(axis=(1, 3)) * 255.0
        if config.noise > 0:
            noise_rng = np.random.default_rng([config.seed, i])
            img = img + noise_rng.normal(0.0, config.noise, img.shape)
        images.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
        depth, _ = _cast(prims, grid_px, R[i], centre, colour=False)
        depths.append(np.where(np.isfinite(depth), depth, 0.0).astype(np.float32))
    ordered = config.trajectory != "random"
    names = [f"frame_{i:05d}.png" if ordered else f"view_{i}.png" for i in range(config.num_images)]
    cameras = Cameras(
        params=params[None].copy(), sizes=np.array([[w, h]], dtype=np.int64), model=CameraModel.SIMPLE_RADIAL
    )
    poses = Poses(R=R, t=t, registered=np.ones(config.num_images, dtype=bool))
    return SyntheticScene(images, depths, names, poses, cameras, ordered, config, tuple(prims))


# --------------------------------------------------------------------------------------------
# Writing


# camera axes OpenCV (x right, y down, z forward) -> OpenGL (x right, y up, z backward)
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def write_scene(scene: SyntheticScene, folder: Path, write_depths: bool = False) -> Path:
    """Write ``folder/images/<name>`` PNGs and the ground truth ``folder/transforms.json``.

    transforms.json is in nerfstudio form: ``camera_model`` "OPENCV", ``fl_x, fl_y, cx, cy, w, h,
    k1, k2, p1, p2`` at the top level and ``frames[].transform_matrix`` camera-to-world with OpenGL
    camera axes (the cam_from_world OpenCV pose inverted, then camera y and z flipped), like the
    sets in ../shared/data. With ``write_depths`` the exact depths also go to
    ``folder/depths/<stem>.png`` as 16-bit millimetres (``depth_file_path``, nerfstudio's default
    ``depth_unit_scale_factor`` 1e-3; 0 = invalid).

    Returns the images folder (the input a pipeline reads).
    """
    folder = Path(folder)
    img_dir = folder / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    if write_depths:
        (folder / "depths").mkdir(exist_ok=True)
    fx, fy, cx, cy, k1, k2, p1, p2 = (float(v) for v in scene.cameras.params[0])
    w, h = (int(v) for v in scene.cameras.sizes[0])
    frames = []
    for i, name in enumerate(scene.names):
        cv2.imwrite(str(img_dir / name), cv2.cvtColor(scene.images[i], cv2.COLOR_RGB2BGR))
        c2w = np.eye(4)
        c2w[:3, :3] = scene.poses.R[i].T
        c2w[:3, 3] = -scene.poses.R[i].T @ scene.poses.t[i]
        frame = {"file_path": f"images/{name}", "transform_matrix": (c2w @ _CV_TO_GL).tolist()}
        if write_depths:
            stem = Path(name).stem
            mm = np.clip(np.round(scene.depths[i].astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(folder / "depths" / f"{stem}.png"), mm)
            frame["depth_file_path"] = f"depths/{stem}.png"
        frames.append(frame)
    meta = {
        "camera_model": "OPENCV",
        "fl_x": fx,
        "fl_y": fy,
        "cx": cx,
        "cy": cy,
        "w": w,
        "h": h,
        "k1": k1,
        "k2": k2,
        "p1": p1,
        "p2": p2,
        "frames": frames,
    }
    (folder / "transforms.json").write_text(json.dumps(meta, indent=2))
    return img_dir


def sparse_tracks(scene: SyntheticScene, per_image: int = 200, seed: int = 0):
    """Exact sparse structure for tests of the stages after BA: ``(points (P, 3), Tracks)``.

    ``per_image`` random surface pixels of each view are lifted with the exact depth; each point
    is observed in every view where it projects inside the image and is not occluded (the view's
    exact depth at the nearest pixel agrees within 1 %), at its exact (distorted) projection.
    """
    from .geometry import project
    from .types import Tracks

    rng = np.random.default_rng(seed)
    params = scene.cameras.params[0]
    h, w = scene.depths[0].shape
    pts = []
    for i, d in enumerate(scene.depths):
        ys, xs = np.nonzero(d > 0)
        pick = rng.choice(ys.shape[0], min(per_image, ys.shape[0]), replace=False)
        uv = np.stack([xs[pick] + 0.5, ys[pick] + 0.5], 1)
        X = scene.world_points(i, uv)
        pts.append(X[np.all(np.isfinite(X), 1)])
    P = np.concatenate(pts)
    image_ids, point_ids, uvs = [], [], []
    for i in range(len(scene.images)):
        Xc = P @ scene.poses.R[i].T + scene.poses.t[i]
        uv = project(Xc, params)
        col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (Xc[:, 2] > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        z = np.zeros(P.shape[0])
        z[inside] = scene.depths[i][row[inside], col[inside]]
        seen = inside & (np.abs(z - Xc[:, 2]) < 0.01 * Xc[:, 2])
        image_ids.append(np.full(int(seen.sum()), i))
        point_ids.append(np.flatnonzero(seen))
        uvs.append(uv[seen])
    tracks = Tracks(
        np.concatenate(image_ids).astype(np.int64),
        np.concatenate(point_ids).astype(np.int64),
        np.concatenate(uvs),
        np.ones(sum(len(a) for a in image_ids)),
        P.shape[0],
    )
    tracks, kept = tracks.subset_with_index(np.ones(tracks.num_observations, dtype=bool))
    return P[kept], tracks
