"""A pinhole camera for the synthetic street scenes: an RGB image and a stereo-like depth map of the voxel world.

The synthetic benchmark (:mod:`voxdet_jax.data.synthetic`) gains the left colour camera of KITTI: camera 2 of the
calibration the synthetic tree writes (``P2`` of KITTI odometry sequence 00, the ideal velodyne -> cam0 ``Tr``),
looking down the street from the sensor position. :func:`render_camera` ray-casts every pixel through the scene
with the same vectorised DDA as the LiDAR (:func:`voxdet_jax.data.synthetic.cast_rays`), so the depth it returns
is the geometric truth the camera model learns to lift from: a pixel with depth ``d > 0`` back-projects onto the
face of the occupied voxel its ray entered.

The frame it returns is the *raw camera frame* of the camera readers (before the input transform of spec §2.1):

* ``image``: ``(H, W, 3) uint8`` RGB, the rendered picture (``H, W`` = ``image_size[::-1]``, KITTI's 376 x 1241
  by default; 1226 x 370 is the size of sequences 04 onwards);
* ``depth``: ``(H, W) float32`` the true depth (camera z, metres: ``(P2 @ Tr @ p)[2]`` of the surface point, the
  quantity ``CreateDepthFromLiDAR`` projects), ``0`` where the ray leaves the grid without a hit;
* ``stereo_depth_raw``: ``(H, W) float32`` a stereo-like estimate of it, the stand-in for the MobileStereoNet maps
  the official camera model reads (``depth/sequences/SS/FFFFFF.npy``), ``0`` = no depth;
* ``semantics``: ``(H, W) uint8`` learning id of the voxel each pixel sees, ``255`` where none;
* ``P2``, ``Tr``: ``(4, 4) float64`` the calibration it was rendered with, padded with ``[0, 0, 0, 1]``.

Camera model. ``P2 = K [I | t]`` (rectified: camera 2 is cam0 translated), so its centre is ``-K^-1 P2[:, 3]`` in
cam0 and ``inv(Tr)`` of that in the velodyne frame. Pixel ``(u, v)`` (integer coordinates are pixel centres, the
convention of the LiDAR projection and of the LSS frustum, ``linspace(0, W - 1, ...)``) looks along
``K^-1 [u, v, 1]``, whose camera z is 1, so the ray parameter in metres along it *is* the depth. The pixels are
cast at full resolution (one ray each), first on a coarser occupancy grid (blocks of 4 x 4 x 2 voxels) to skip the
free space in front of the first occupied block (exact: the fine traversal starts half a voxel before that block).

Appearance, so that classes are distinguishable but not trivially by colour: a per-class base albedo (similar
greys for road / parking / sidewalk / other-ground, two greens for vegetation and terrain, ...) that varies by
+-12 % from scene to scene, per-instance colours for things (car paints, clothes, sign plates;
``SyntheticScene.instances``), per-building facade colours with window rows, car windows and tyres, fence slats;
Lambertian shading from the normal of the voxel face the ray entered (the slab the ray entered last) with a sun
that varies per scene plus ambient light; per-voxel and per-pixel texture noise; a sky gradient where rays escape
upwards and a hazy distant ground where they escape downwards; mild distance haze, a per-scene exposure and a
slight optical blur.

Stereo-like depth: the true depth (and the ground plane beyond the grid) perturbed in *disparity*, ``disp = f B /
d`` with KITTI's focal length and the P2-P3 baseline (0.53 m), by a smooth field plus per-pixel noise (together
``STEREO_SIGMA_DISP`` px at the KITTI resolution), so the depth error grows like ``d^2 sigma_disp / (f B)`` as a
stereo matcher's does, plus a small floor; disparities are smoothed across depth edges (flying pixels and
foreground fattening, as in MobileStereoNet maps); holes (0) in the sky, beyond ``STEREO_MAX_DEPTH`` and in a few
random blobs. Everything is deterministic from the ``rng`` it is given.

Deliberately hand-written (no library renders voxel scenes this way); PIL, scipy.ndimage and NumPy do the image
operations. NumPy only, no JAX (spec: ``shared/spec/official_voxdet.md`` §2.1 for the inputs it stands in for).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from voxdet_jax.data import synthetic as _syn
from voxdet_jax.data.labels import IGNORE, SEMANTIC_KITTI

KITTI_IMAGE_SIZE: tuple[int, int] = (1241, 376)
"""``(W, H)`` of the left colour images of KITTI odometry sequences 00-02 (the calibration's native size)."""
CAMERA_SEED_SALT: int = 0xCA3E
"""Mixed with a scene's seed for the camera of that frame (:func:`camera_rng`)."""
STEREO_SIGMA_DISP: float = 0.35
"""Std of the stereo disparity error in pixels at the KITTI resolution (smooth part and per-pixel part)."""
STEREO_DEPTH_FLOOR: float = 0.03
"""Std (m) of the distance-independent part of the stereo depth error."""
STEREO_MAX_DEPTH: float = 80.0
"""Stereo depths beyond this (m) are holes (0), like the far field of a real disparity map."""
DEFAULT_BASELINE: float = 0.54
"""Stereo baseline (m) when the calibration has no P3 (KITTI: 0.54)."""
COARSE: tuple[int, int, int] = (4, 4, 2)
"""Block size (voxels along x, y, z) of the coarse grid of the free-space skip (2 along z: the ground is thin)."""

_C = {name: i for i, name in enumerate(SEMANTIC_KITTI.class_names)}

# Per-class base albedo (RGB in [0, 1]) and per-voxel texture strength; things get per-instance colours below.
_ALBEDO = np.full((256, 3), 0.5, np.float32)
_TEXTURE = np.full(256, 0.05, np.float32)
for _name, _rgb, _tex in (
    ("car", (0.5, 0.5, 0.5), 0.03),
    ("bicycle", (0.2, 0.2, 0.22), 0.05),
    ("motorcycle", (0.2, 0.2, 0.22), 0.05),
    ("truck", (0.7, 0.7, 0.68), 0.03),
    ("other-vehicle", (0.7, 0.65, 0.3), 0.03),
    ("person", (0.3, 0.3, 0.35), 0.06),
    ("bicyclist", (0.3, 0.3, 0.35), 0.06),
    ("motorcyclist", (0.2, 0.2, 0.22), 0.06),
    ("road", (0.33, 0.33, 0.34), 0.09),
    ("parking", (0.38, 0.37, 0.36), 0.1),
    ("sidewalk", (0.46, 0.45, 0.43), 0.1),
    ("other-ground", (0.42, 0.4, 0.36), 0.12),
    ("building", (0.65, 0.6, 0.52), 0.05),
    ("fence", (0.5, 0.45, 0.36), 0.08),
    ("vegetation", (0.2, 0.36, 0.14), 0.28),
    ("trunk", (0.33, 0.24, 0.16), 0.1),
    ("terrain", (0.46, 0.47, 0.27), 0.14),
    ("pole", (0.55, 0.56, 0.58), 0.04),
    ("traffic-sign", (0.75, 0.15, 0.12), 0.03),
):
    _ALBEDO[_C[_name]] = _rgb
    _TEXTURE[_C[_name]] = _tex

_PALETTES: dict[str, np.ndarray] = {
    "car": np.array(
        [
            (0.82, 0.82, 0.82),
            (0.08, 0.08, 0.09),
            (0.62, 0.63, 0.65),
            (0.4, 0.41, 0.43),
            (0.1, 0.15, 0.35),
            (0.6, 0.08, 0.08),
            (0.12, 0.25, 0.15),
            (0.65, 0.58, 0.45),
            (0.2, 0.35, 0.65),
            (0.85, 0.85, 0.88),
        ],
        np.float32,
    ),
    "truck": np.array(
        [(0.85, 0.85, 0.82), (0.6, 0.1, 0.08), (0.15, 0.25, 0.55), (0.8, 0.65, 0.15), (0.45, 0.46, 0.48)], np.float32
    ),
    "bus": np.array([(0.85, 0.7, 0.15), (0.85, 0.85, 0.82), (0.65, 0.12, 0.1), (0.2, 0.4, 0.6)], np.float32),
    "two_wheel": np.array([(0.1, 0.1, 0.11), (0.5, 0.1, 0.1), (0.15, 0.2, 0.45), (0.6, 0.6, 0.62)], np.float32),
    "clothes": np.array(
        [
            (0.12, 0.14, 0.25),
            (0.08, 0.08, 0.08),
            (0.45, 0.45, 0.47),
            (0.6, 0.15, 0.12),
            (0.65, 0.58, 0.45),
            (0.2, 0.35, 0.2),
            (0.8, 0.8, 0.78),
        ],
        np.float32,
    ),
    "sign": np.array([(0.75, 0.12, 0.1), (0.1, 0.25, 0.65), (0.85, 0.7, 0.1), (0.85, 0.85, 0.85)], np.float32),
    "facade": np.array(
        [
            (0.72, 0.65, 0.52),
            (0.78, 0.76, 0.72),
            (0.55, 0.3, 0.22),
            (0.55, 0.55, 0.55),
            (0.75, 0.68, 0.45),
            (0.72, 0.55, 0.5),
        ],
        np.float32,
    ),
}
_GLASS = np.array((0.12, 0.14, 0.18), np.float32)
_TYRE = np.array((0.06, 0.06, 0.06), np.float32)
_SKIN = np.array((0.75, 0.56, 0.46), np.float32)
_TROUSERS = np.array((0.13, 0.14, 0.2), np.float32)
_WINDOW = np.array((0.17, 0.21, 0.27), np.float32)
_SKY_HORIZON = np.array((0.8, 0.85, 0.9), np.float32)
_SKY_ZENITH = np.array((0.42, 0.6, 0.85), np.float32)
_HAZE = np.array((0.78, 0.81, 0.85), np.float32)
_FAR_GROUND = np.array((0.44, 0.45, 0.4), np.float32)


# ----------------------------------------------------------------------------------------------------------------
# Geometry


def grid_origin(grid_shape: tuple[int, int, int]) -> np.ndarray:
    """``(3,) float64`` velodyne coordinates of the grid's corner ``(0, -Y/2, -10)`` voxels (the synthetic world's
    convention: sensor at voxel ``(0, Y/2, 10)``, 0.2 m voxels)."""
    return np.array([0.0, -grid_shape[1] * _syn.VOXEL_SIZE / 2, -_syn.SENSOR_Z_INDEX * _syn.VOXEL_SIZE])


def camera_calib(image_size: tuple[int, int] = KITTI_IMAGE_SIZE) -> dict[str, np.ndarray]:
    """The calibration of a synthetic camera frame of ``image_size = (W, H)``: ``{"P0".."P3", "Tr": (3, 4)}``.

    ``(1241, 376)`` is exactly :func:`voxdet_jax.data.synthetic.calib_matrices` (KITTI sequence 00). Another size
    scales the image plane: every ``P`` becomes ``S @ P`` with ``S = [[s, 0, (s - 1) / 2], [0, s, c], [0, 0, 1]]``,
    ``s = W / 1241`` (square pixels, the same horizontal field of view) and ``c`` keeping the principal point at
    the same relative height; for 1226 x 370 this gives f = 710.2, (cx, cy) = (599.6, 182.2), close to KITTI's own
    707.1, (601.9, 183.1) of sequences 04 onwards. ``Tr`` is unchanged.
    """
    W, H = _check_image_size(image_size)
    calib = _syn.calib_matrices()
    if (W, H) == KITTI_IMAGE_SIZE:
        return calib
    W0, H0 = KITTI_IMAGE_SIZE
    s = W / W0
    cy = calib["P2"][1, 2]
    S = np.array([[s, 0.0, (s - 1) / 2], [0.0, s, (cy + 0.5) * H / H0 - 0.5 - s * cy], [0.0, 0.0, 1.0]])
    return {k: (v if k == "Tr" else S @ v) for k, v in calib.items()}


def _check_image_size(image_size) -> tuple[int, int]:
    try:
        W, H = (int(x) for x in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size: expected (W, H) positive ints, got {image_size!r}") from None
    if W < 8 or H < 8:
        raise ValueError(f"image_size: expected (W, H) of at least 8 x 8 pixels, got {image_size!r}")
    return W, H


def _pad44(m: np.ndarray, name: str) -> np.ndarray:
    m = np.asarray(m, np.float64)
    if m.shape == (4, 4):
        return m.copy()
    if m.shape != (3, 4):
        raise ValueError(f"calib[{name!r}]: expected a (3, 4) or (4, 4) matrix, got shape {m.shape}")
    out = np.eye(4)
    out[:3] = m
    return out


def camera_rays(P2: np.ndarray, Tr: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixel rays of camera 2 in the velodyne frame.

    Args:
      P2: ``(3, 4)`` or ``(4, 4)`` rectified projection ``K [I | t]``.
      Tr: ``(3, 4)`` or ``(4, 4)`` velodyne -> cam0.
      image_size: ``(W, H)``.

    Returns:
      ``(centre (3,) float64, dirs (H * W, 3) float64)``: the camera centre and, row-major over pixels ``(v, u)``,
      the direction ``inv(Tr) K^-1 [u, v, 1]`` (not unit: its camera z is 1, so ``centre + d * dirs[i]`` is the
      point at depth ``d`` of pixel ``i``, i.e. ``(P2 @ Tr @ p)[2] == d``).
    """
    W, H = _check_image_size(image_size)
    P2, Tr = _pad44(P2, "P2"), _pad44(Tr, "Tr")
    K = P2[:3, :3]
    Ti = np.linalg.inv(Tr)
    centre = Ti[:3, :3] @ (-np.linalg.solve(K, P2[:3, 3])) + Ti[:3, 3]
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(W * H)], axis=0)
    dirs = (Ti[:3, :3] @ np.linalg.solve(K, pix)).T
    return centre, dirs


def _coarse(occupied: np.ndarray, f: tuple[int, int, int]) -> np.ndarray:
    """``occupied`` max-pooled over blocks of ``f`` voxels (zero-padded to whole blocks)."""
    pads = [(0, (-s) % g) for s, g in zip(occupied.shape, f, strict=True)]
    occ = np.pad(occupied, pads) if any(p for _, p in pads) else occupied
    X, Y, Z = occ.shape
    return occ.reshape(X // f[0], f[0], Y // f[1], f[1], Z // f[2], f[2]).any(axis=(1, 3, 5))


def trace_pixels(occupied: np.ndarray, centre: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    """First occupied voxel along every ray, with the exact entry point and the entered face.

    Args:
      occupied: ``(X, Y, Z) bool`` on the synthetic grid (:func:`grid_origin`).
      centre: ``(3,)`` ray origin, velodyne metres (inside or outside the grid).
      dirs: ``(R, 3)`` directions (any length), velodyne frame.

    Returns:
      ``{"ray": (M,) int64`` indices of the rays that hit, ``"voxel": (M,) int64`` flat index (C order) of the hit
      voxel, ``"t": (M,) float64`` the ray parameter (in units of ``dirs``) where the ray enters it, ``"axis": (M,)
      int64`` the axis (0 x, 1 y, 2 z) of the entered face, whose outward normal is ``-sign(dirs[ray, axis])``}.
      The entry is recomputed in float64 from the slabs of the hit voxel, so ``centre + t * dirs`` lies on its
      face (the DDA itself accumulates in float32).
    """
    shape = occupied.shape
    vs = _syn.VOXEL_SIZE
    norm = np.linalg.norm(dirs, axis=1)
    unit = dirs / norm[:, None]
    o = (np.asarray(centre, np.float64) - grid_origin(shape)) / vs
    # free-space skip: the first occupied COARSE block (cast with directions scaled per axis, so its ray parameter
    # stays in fine voxels along ``unit``), then the fine DDA from half a voxel before that block
    f = np.array(COARSE, np.float64)
    rc, _, tc, _ = _syn.cast_rays(_coarse(occupied, COARSE), o / f, unit / f)
    r, vox, t_dda, _ = _syn.cast_rays(occupied, o, unit[rc], t_begin=np.maximum(tc - 0.5, 0.0))
    r = rc[r]
    d = unit[r]
    vi = np.stack(np.unravel_index(vox, shape), axis=1).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axes = np.where(d != 0, (vi + (d < 0) - o) / np.where(d != 0, d, 1.0), -np.inf)
    axis = np.argmax(t_axes, axis=1)
    t = t_axes[np.arange(r.size), axis]
    t = np.where(np.isfinite(t) & (t > 0), t, np.maximum(t_dda, 0.0))  # the origin inside the hit voxel
    return {"ray": r.astype(np.int64), "voxel": vox.astype(np.int64), "t": t * vs / norm[r], "axis": axis}


# ----------------------------------------------------------------------------------------------------------------
# Appearance


def _hash01(x: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic uniform [0, 1) per integer (splitmix64 finaliser), float32."""
    z = np.asarray(x, np.uint64) + np.uint64(salt & 0xFFFFFFFFFFFFFFFF)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(40)).astype(np.float32)) / np.float32(1 << 24)


def _pick(palette: str, key: np.ndarray, salt: int) -> np.ndarray:
    p = _PALETTES[palette]
    return p[(_hash01(key, salt) * len(p)).astype(np.int64) % len(p)]


def _instance_extent(instances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest z index of every instance id, ``(max_id + 1,) int64`` each (0 for absent ids)."""
    ii, jj, kk = np.nonzero(instances)
    inst = instances[ii, jj, kk].astype(np.int64)
    n = int(inst.max()) + 1 if inst.size else 1
    kmin = np.full(n, np.iinfo(np.int64).max, np.int64)
    kmax = np.zeros(n, np.int64)
    np.minimum.at(kmin, inst, kk)
    np.maximum.at(kmax, inst, kk)
    kmin[kmin == np.iinfo(np.int64).max] = 0
    return kmin, kmax


def _albedo(labels, instances, vox, axis, salt):
    """Albedo ``(M, 3) float32`` of voxel faces (flat voxel index, entered axis): class base colour, instance /
    building colours and their details (car glass and tyres, bus windows, heads, trousers, facade windows)."""
    shape = labels.shape
    cls = labels.ravel()[vox].astype(np.int64)
    inst = instances.ravel()[vox].astype(np.int64)
    ii, jj, kk = np.unravel_index(vox, shape)
    # every class's base colour varies from scene to scene (+-12 %), so no fixed colour identifies it
    col = _ALBEDO[cls] * (1.0 + 0.12 * (2.0 * _hash01(np.arange(256), salt + 8) - 1.0))[cls, None]
    kmin, kmax = _instance_extent(instances)
    rel = np.where(inst > 0, (kk - kmin[inst]) / np.maximum(kmax[inst] - kmin[inst], 1), 0.0)
    m = cls == _C["car"]
    col[m] = _pick("car", inst[m], salt)
    glass = m & (rel >= 0.62) & (axis != 2)
    col[glass] = _GLASS
    col[m & (kk <= kmin[inst])] = _TYRE
    for name, pal in (("truck", "truck"), ("other-vehicle", "bus"), ("traffic-sign", "sign")):
        m = cls == _C[name]
        col[m] = _pick(pal, inst[m], salt + 1)
    m = (cls == _C["other-vehicle"]) & (rel > 0.45) & (rel < 0.8) & (axis != 2)
    col[m] = _GLASS  # bus window band
    m = (cls == _C["bicycle"]) | (cls == _C["motorcycle"])
    col[m] = _pick("two_wheel", inst[m], salt + 2)
    people = (cls == _C["person"]) | (cls == _C["bicyclist"]) | (cls == _C["motorcyclist"])
    col[people] = _pick("clothes", inst[people], salt + 3)
    col[people & (cls == _C["person"]) & (rel < 0.45)] = _TROUSERS
    col[people & (kk >= kmax[inst] - 1)] = _SKIN
    # buildings: one facade colour per connected footprint, window rows on the walls
    m = cls == _C["building"]
    if m.any():
        from scipy import ndimage

        comp, _ = ndimage.label((labels == _C["building"]).any(axis=2))
        bid = comp[ii[m], jj[m]].astype(np.int64)
        col[m] = _pick("facade", bid, salt + 4)
        h = np.where(axis[m] == 0, jj[m], ii[m])
        phase = (_hash01(bid, salt + 5) * 20).astype(np.int64)
        win = (axis[m] != 2) & ((kk[m] + phase) % 5 >= 3) & ((h + phase) % 4 >= 2) & (kk[m] > 12)
        c = col[m]
        c[win] = _WINDOW
        col[m] = c
    m = cls == _C["fence"]
    col[m] *= np.where((ii[m] + jj[m]) % 2 == 0, 1.0, 0.8)[:, None]
    # per-voxel texture: luminance and a little hue noise
    lum = 1.0 + _TEXTURE[cls] * (2.0 * _hash01(vox, salt + 6) - 1.0) * 1.7
    hue = 0.04 * (2.0 * np.stack([_hash01(vox, salt + 7 + c) for c in range(3)], axis=1) - 1.0)
    return np.clip(col * lum[:, None] + hue * _TEXTURE[cls][:, None] * 4, 0.0, 1.0)


def _resize_f(field: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(field.astype(np.float32), mode="F").resize(size, Image.BICUBIC))


def _smooth_noise(rng: np.random.Generator, H: int, W: int, cell: int) -> np.ndarray:
    """A smooth unit-std noise field ``(H, W)``: white noise on a ``cell``-pixel lattice, bicubic upsampled."""
    f = _resize_f(rng.standard_normal((H // cell + 3, W // cell + 3)), ((W // cell + 3) * cell, (H // cell + 3) * cell))
    f = f[cell : cell + H, cell : cell + W]
    return (f - f.mean()) / max(float(f.std()), 1e-6)


# ----------------------------------------------------------------------------------------------------------------
# Rendering


def camera_rng(seed: int) -> np.random.Generator:
    """The camera rig's generator for the frame of scene ``seed`` (its own stream, independent of the scene's)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), CAMERA_SEED_SALT]))


def render_camera(
    scene,
    instances: np.ndarray | None = None,
    *,
    calib: Mapping[str, np.ndarray] | None = None,
    image_size: tuple[int, int] = KITTI_IMAGE_SIZE,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """Render the left colour camera and a stereo-like depth map of a synthetic scene.

    Args:
      scene: a :class:`voxdet_jax.data.synthetic.SyntheticScene` (its ``labels_clean`` and ``instances`` are
        used) or an ``(X, Y, Z)`` integer label volume (learning ids; 0 and 255 are free) on the synthetic grid.
      instances: ``(X, Y, Z)`` object ids when ``scene`` is a volume (default: none, every thing gets one colour).
      calib: ``{"P2", "Tr"}`` (3x4 or 4x4; ``"P3"`` optional, for the stereo baseline); default
        :func:`camera_calib` of ``image_size``.
      image_size: ``(W, H)`` of the image (default KITTI's 1241 x 376).
      rng: ``numpy.random.Generator``; the frame is a deterministic function of the scene and its state
        (:func:`camera_rng` gives a frame's own).

    Returns:
      ``{"image": (H, W, 3) uint8, "depth": (H, W) float32, "stereo_depth_raw": (H, W) float32,
      "semantics": (H, W) uint8, "P2": (4, 4) float64, "Tr": (4, 4) float64}`` (module docstring).
    """
    if isinstance(scene, _syn.SyntheticScene):
        labels, instances = scene.labels_clean, scene.instances
    else:
        labels = np.asarray(scene)
        if labels.ndim != 3 or not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(f"scene: expected a SyntheticScene or an (X, Y, Z) integer label volume, got "
                             f"{labels.dtype} {labels.shape}")  # fmt: skip
        instances = np.zeros(labels.shape, np.int32) if instances is None else np.asarray(instances)
        if instances.shape != labels.shape:
            raise ValueError(f"instances: expected shape {labels.shape}, got {instances.shape}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    W, H = _check_image_size(image_size)
    calib = camera_calib((W, H)) if calib is None else calib
    for key in ("P2", "Tr"):
        if key not in calib:
            raise ValueError(f"calib: expected the keys 'P2' and 'Tr', got {sorted(calib)}")
    P2, Tr = _pad44(calib["P2"], "P2"), _pad44(calib["Tr"], "Tr")
    f = float(P2[0, 0])
    baseline = float(P2[0, 3] - _pad44(calib["P3"], "P3")[0, 3]) / f if "P3" in calib else DEFAULT_BASELINE
    salt = int(rng.integers(0, 2**62))
    sun_az = math.radians(rng.uniform(100.0, 260.0))  # behind or beside the camera (looking along +x)
    sun_el = math.radians(rng.uniform(30.0, 65.0))
    sun = np.array([math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)])
    exposure = rng.uniform(0.85, 1.15)

    labels = labels.astype(np.uint8, copy=False)
    occupied = (labels != 0) & (labels != IGNORE)
    centre, dirs = camera_rays(P2, Tr, (W, H))
    hit = trace_pixels(occupied, centre, dirs)
    r, vox, axis = hit["ray"], hit["voxel"], hit["axis"]
    n_pix = W * H
    depth = np.zeros(n_pix, np.float64)
    depth[r] = hit["t"]
    semantics = np.full(n_pix, IGNORE, np.uint8)
    semantics[r] = labels.ravel()[vox]
    norm = np.linalg.norm(dirs, axis=1)
    unit = dirs / norm[:, None]

    # --- colour of the hits: albedo x (ambient + Lambert), haze with distance
    normal = np.zeros((r.size, 3))
    normal[np.arange(r.size), axis] = -np.sign(unit[r, axis])
    shade = 0.48 + 0.62 * np.maximum(normal @ sun, 0.0)
    rgb = np.empty((n_pix, 3), np.float32)
    faces, inverse = np.unique(vox * 3 + axis, return_inverse=True)  # a near face covers many pixels
    col = _albedo(labels, instances, faces // 3, faces % 3, salt)[inverse] * shade[:, None].astype(np.float32)
    haze = (1.0 - np.exp(-depth[r] * norm[r] / 180.0)).astype(np.float32)[:, None]
    rgb[r] = col * (1 - haze) + _HAZE * haze
    # --- rays that escape: sky above the horizon, a hazy ground plane below it
    miss = np.ones(n_pix, bool)
    miss[r] = False
    mi = np.flatnonzero(miss)
    up = unit[mi, 2]
    w = np.clip(up / 0.35, 0.0, 1.0)[:, None] ** 0.7
    sky = (_SKY_HORIZON * (1 - w) + _SKY_ZENITH * w).astype(np.float32)
    ground_z = -_syn.SENSOR_HEIGHT
    below = up < -1e-3
    s_ground = np.where(below, (ground_z - centre[2]) / np.where(below, up, -1.0), np.inf)  # metres along the ray
    g = np.clip(np.exp(-s_ground / 90.0), 0.0, 1.0)[:, None].astype(np.float32)
    far = _FAR_GROUND * g + _HAZE * (1 - g)
    rgb[mi] = np.where(below[:, None], far, sky)
    far_depth = np.zeros(n_pix)
    far_depth[mi] = np.where(below, s_ground / norm[mi], 0.0)

    # --- camera: exposure, sensor noise, slight optical blur, 8 bits
    img = rgb.reshape(H, W, 3) * np.float32(exposure)
    img += rng.normal(0.0, 0.012, img.shape).astype(np.float32)
    from scipy import ndimage

    img = ndimage.gaussian_filter(img, sigma=(0.6, 0.6, 0.0))
    image = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)

    stereo = stereo_like_depth(
        depth.reshape(H, W), far_depth.reshape(H, W), focal=f, baseline=baseline, rng=rng, scale=W / KITTI_IMAGE_SIZE[0]
    )
    return {
        "image": image,
        "depth": depth.reshape(H, W).astype(np.float32),
        "stereo_depth_raw": stereo,
        "semantics": semantics.reshape(H, W),
        "P2": P2,
        "Tr": Tr,
    }


def stereo_like_depth(
    depth: np.ndarray,
    far_depth: np.ndarray | None = None,
    *,
    focal: float,
    baseline: float = DEFAULT_BASELINE,
    rng: np.random.Generator,
    scale: float = 1.0,
    sigma_disp: float = STEREO_SIGMA_DISP,
    floor: float = STEREO_DEPTH_FLOOR,
    max_depth: float = STEREO_MAX_DEPTH,
) -> np.ndarray:
    """A stereo matcher's estimate of a true depth map, ``(H, W) float32`` metres, 0 = hole.

    Args:
      depth: ``(H, W)`` true depth (m), 0 = nothing (sky).
      far_depth: optional ``(H, W)`` depth of what lies beyond the scene (0 = sky), used where ``depth`` is 0.
      focal, baseline: the stereo rig (pixels, metres): disparity ``= focal * baseline / depth``.
      rng: the noise source. scale: image scale relative to KITTI (the disparity noise is ``sigma_disp * scale``
        pixels, so the depth error does not depend on the resolution).
      sigma_disp: total disparity noise std at the KITTI resolution (smooth part 0.85, per-pixel part 0.5 of it).
      floor: std (m) of an additional distance-independent error. max_depth: farther estimates are holes.

    The depth error std is ``~ d^2 sigma_disp / (focal * baseline)`` plus ``floor``; depth edges are smoothed
    (the disparity is box-blurred where it jumps by more than 1.5 px within 5 px) and a few random blobs are
    holes, like MobileStereoNet maps.
    """
    from scipy import ndimage

    H, W = depth.shape
    d = np.where(depth > 0, depth, 0.0 if far_depth is None else far_depth).astype(np.float64)
    fb = focal * baseline
    valid = d > 0
    disp = np.where(valid, fb / np.where(valid, d, 1.0), 0.0)
    sd = sigma_disp * scale
    cell = max(4, int(round(24 * scale)))
    noise = 0.85 * sd * _smooth_noise(rng, H, W, cell) + 0.5 * sd * rng.standard_normal((H, W))
    disp = np.where(valid, np.maximum(disp + noise, 1e-3), 0.0)
    # smoothing across depth edges (flying pixels, foreground fattening)
    k = max(3, int(round(5 * scale)) | 1)
    jump = ndimage.maximum_filter(disp, k) - ndimage.minimum_filter(disp, k)
    edge = jump > 1.5 * scale
    disp = np.where(edge, ndimage.uniform_filter(disp, k), disp)
    out = np.where(disp > fb / max_depth, fb / np.maximum(disp, 1e-6), 0.0)
    out = np.where(out > 0, out + floor * rng.standard_normal((H, W)), 0.0)
    # holes: blobs where matching fails (textureless surfaces), centred on pixels that have a depth
    has = np.flatnonzero(out > 0)
    for _ in range(int(rng.integers(2, 7)) if has.size else 0):
        cy, cx = np.unravel_index(has[rng.integers(0, has.size)], (H, W))
        ry, rx = rng.uniform(0.015, 0.06) * W * np.array([0.6, 1.0])
        y0, y1 = max(0, int(cy - ry)), min(H, int(cy + ry) + 2)
        x0, x1 = max(0, int(cx - rx)), min(W, int(cx + rx) + 2)
        yy, xx = np.ogrid[y0:y1, x0:x1]
        out[y0:y1, x0:x1][((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0] = 0.0
    return np.maximum(out, 0.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------------
# Files


def point_instances(scene: _syn.SyntheticScene) -> np.ndarray:
    """``(N,) int32`` object id (``scene.instances``) of the voxel each LiDAR point of ``scene`` lies in."""
    shape = scene.grid_shape
    idx = np.floor((scene.points[:, :3].astype(np.float64) - grid_origin(shape)) / _syn.VOXEL_SIZE).astype(np.int64)
    idx = np.clip(idx, 0, np.array(shape) - 1)
    return scene.instances[idx[:, 0], idx[:, 1], idx[:, 2]]


def stereo_depth_file(root, seq: str, frame: str):
    """``ROOT/depth/sequences/SS/FFFFFF.npy``: where a synthetic tree keeps its stereo depth (the official layout
    keeps the MobileStereoNet maps under a separate ``stereo_depth_root``; ours defaults to ``ROOT/depth``)."""
    from pathlib import Path

    return Path(root) / "depth" / "sequences" / seq / f"{frame}.npy"


def save_camera_frame(layout, seq: str, frame: str, scene: _syn.SyntheticScene, frame_camera: Mapping[str, np.ndarray],
                      *, ground_truth: bool = True) -> None:  # fmt: skip
    """Write a frame's camera files (each atomically): ``sequences/SS/image_2/FFFFFF.png`` (RGB, PIL),
    ``depth/sequences/SS/FFFFFF.npy`` (``stereo_depth_raw``, float32 metres) and, with ``ground_truth``,
    ``sequences/SS/labels/FFFFFF.label`` (per-point uint32: raw semantic id of ``scene.point_labels`` through
    the inverse learning map in the lower 16 bits, the instance id in the upper 16, SemanticKITTI's format).

    Args:
      layout: the tree's :class:`voxdet_jax.data.semantickitti.SemanticKittiLayout`.
      seq, frame: ``"SS"``, ``"FFFFFF"``. scene: the frame's scene. frame_camera: its :func:`render_camera` output.
    """
    import io

    from PIL import Image

    from voxdet_jax.data.labels import learning_to_raw
    from voxdet_jax.data.semantickitti import write_point_labels
    from voxdet_jax.io_utils import atomic_save_npy, atomic_write_bytes

    buf = io.BytesIO()
    Image.fromarray(np.asarray(frame_camera["image"], np.uint8), mode="RGB").save(buf, format="PNG")
    atomic_write_bytes(layout.sequence_dir(seq) / "image_2" / f"{frame}.png", buf.getvalue())
    atomic_save_npy(
        stereo_depth_file(layout.root, seq, frame), np.asarray(frame_camera["stereo_depth_raw"], np.float32)
    )
    if ground_truth:
        write_point_labels(layout.point_label_path(seq, frame), learning_to_raw(scene.point_labels),
                           point_instances(scene))  # fmt: skip
