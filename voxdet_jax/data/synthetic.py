"""Procedural street scenes on the SemanticKITTI SSC grid, ray-cast by a simulated 64-beam LiDAR.

A synthetic stand-in for SemanticKITTI that CI and newcomers can generate in about a second per scene, written
in the official layout (``write_sequences``) so the real readers load it. Everything is NumPy on the host and
deterministic by seed.

Grid (``shared/spec/semantickitti_format.md`` §1.2): ``(X, Y, Z) = (256, 256, 32)`` voxels of 0.2 m covering
``x in [0, 51.2)`` forward, ``y in [-25.6, 25.6)`` left, ``z in [-2, 4.4)`` up, in the velodyne frame of the
current scan; the sensor is at voxel ``(0, 128, 10)``, i.e. velodyne ``(0, 0, 0)``, 1.73 m above the road. A
smaller ``grid_shape`` keeps the 0.2 m voxel, the sensor at ``(0, Y/2, 10)`` and simply crops the same world.

Scene model (all sizes in metres, "road frame" = ``u`` along the road, ``v`` to its left):

* ground: a straight road (2-4 lanes of 3.3 m, heading within +-6 deg of x, the ego in a right-hand lane),
  optional parking strips, kerbs (sidewalks one voxel higher), terrain / other-ground verges with a gently
  undulating surface, an optional cross street;
* buildings (facade rows with gaps), fences, trees (trunk + lumpy crown), bushes and hedges, poles, traffic signs
  (pole + plate facing the road);
* things with real-world sizes: cars ~4.4 x 1.8 x 1.5 (body, cabin, wheels), trucks, other vehicles (buses),
  bicycles, motorcycles, persons, bicyclists and motorcyclists (rider class above a bicycle / motorcycle).
  Vehicles sit on road lanes or parking strips aligned with the lane (yaw noise, some parked at random yaw on
  other-ground lots), people stand on sidewalks.

LiDAR (HDL-64E-like): 64 beams, 32 from +2 to -8.33 deg and 32 from -8.83 to -24.8 deg, azimuth step 0.18 deg
over the grid's half plane for the current scan. Rays are traversed voxel by voxel with a vectorised 3-D DDA
(Amanatides & Woo) over the label volume, so every point lies inside the occupied voxel it hit (entry point plus
a small clipped range noise) and the free-space traversal is exact. Remission is a per-class mean plus noise;
3 % of rays return nothing. The ego then drives along its lane (``num_scan_positions`` positions, 0..50 m); each
position casts a coarser full 360-deg scan. ``.invalid`` = voxels neither traversed nor hit from any position;
``.occluded`` = voxels not traversed as free space from the first position (occupied voxels count as occluded,
spec §1.3); ``.bin`` occupancy = voxels containing a point of the current scan.

Label faults (``faults=True``), the errors VoxDet's appendix finds in SemanticKITTI, each with its own mask:

* ``"smear"``: the trace of a moving car, its cross-section swept 6-22 m along its lane and labelled car (what
  aggregating 70 scans of a moving car produces); it is observed, so the ``.invalid`` bit is cleared there;
* ``"isolated"``: single voxels of a random wrong class with no same-class 26-neighbour, half floating in
  observed free space, half replacing an observed surface voxel.

Deliberately hand-written (no library does procedural SSC scenes); the DDA is hand-vectorised for speed.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Iterable

import numpy as np

from voxdet_jax.data.labels import IGNORE, SEMANTIC_KITTI, learning_to_raw

VOXEL_SIZE: float = 0.2
"""Voxel edge in metres (SemanticKITTI SSC grid)."""
GRID_SHAPE: tuple[int, int, int] = (256, 256, 32)
"""Full SemanticKITTI grid ``(X, Y, Z)``."""
SENSOR_Z_INDEX: int = 10
"""The sensor sits at voxel z index 10 (velodyne z = 0 with the grid starting at z = -2 m)."""
SENSOR_HEIGHT: float = 1.73
"""Sensor height above the road in metres (KITTI)."""
BEAM_ELEVATIONS_DEG: np.ndarray = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])
"""The 64 beam elevations (HDL-64E-like, upper and lower laser blocks)."""
FAULT_NAMES: tuple[str, ...] = ("smear", "isolated")

_C = {name: i for i, name in enumerate(SEMANTIC_KITTI.class_names)}
CAR, BICYCLE, MOTORCYCLE, TRUCK, OTHER_VEHICLE = (
    _C["car"],
    _C["bicycle"],
    _C["motorcycle"],
    _C["truck"],
    _C["other-vehicle"],
)
PERSON, BICYCLIST, MOTORCYCLIST = _C["person"], _C["bicyclist"], _C["motorcyclist"]
ROAD, PARKING, SIDEWALK, OTHER_GROUND = _C["road"], _C["parking"], _C["sidewalk"], _C["other-ground"]
BUILDING, FENCE, VEGETATION, TRUNK, TERRAIN = (
    _C["building"],
    _C["fence"],
    _C["vegetation"],
    _C["trunk"],
    _C["terrain"],
)
POLE, TRAFFIC_SIGN = _C["pole"], _C["traffic-sign"]

# Per-class mean remission (learning id -> [0, 1]); traffic signs are retro-reflective.
_REMISSION = np.full(256, 0.3, np.float32)
for _name, _r in {
    "car": 0.22,
    "bicycle": 0.2,
    "motorcycle": 0.2,
    "truck": 0.3,
    "other-vehicle": 0.32,
    "person": 0.25,
    "bicyclist": 0.25,
    "motorcyclist": 0.25,
    "road": 0.2,
    "parking": 0.24,
    "sidewalk": 0.3,
    "other-ground": 0.27,
    "building": 0.36,
    "fence": 0.3,
    "vegetation": 0.42,
    "trunk": 0.3,
    "terrain": 0.38,
    "pole": 0.34,
    "traffic-sign": 0.85,
}.items():
    _REMISSION[_C[_name]] = _r


@dataclasses.dataclass
class SyntheticScene:
    """One synthetic SSC frame.

    Attributes:
      labels: ``(X, Y, Z) uint8`` training target as the dataset ships it after preprocessing: the annotation
        (truth plus injected faults) with ``invalid`` voxels set to 255 (``tools/preprocess.py`` rule).
      labels_clean: ``(X, Y, Z) uint8`` semantic truth, learning ids 0..19, no faults, no 255.
      labels_annotated: ``(X, Y, Z) uint8`` what the ``.label`` file holds (in learning ids): truth plus faults,
        invalid not applied.
      invalid: ``(X, Y, Z) bool``, never observed from any scan position (faults cleared: they were observed).
      occluded: ``(X, Y, Z) bool``, not seen as free space from the first (current) position.
      occupancy: ``(X, Y, Z) bool``, the input ``.bin``: voxels containing a point of the current scan.
      points: ``(N, 4) float32`` ``(x, y, z, remission)`` in the velodyne frame of the current scan.
      point_labels: ``(N,) uint8`` learning id of the voxel each point hit (from ``labels_clean``: the per-scan
        annotation, which the voxel faults do not touch); what ``labels/NNNNNN.label`` holds for the camera
        tree's depth pretraining (spec §7, ``CreateDepthFromLiDAR`` with ``load_seg=True``).
      fault_masks: ``{"smear", "isolated"}`` -> ``(X, Y, Z) bool`` voxels whose annotation is wrong (all False
        when ``faults=False``).
      instances: ``(X, Y, Z) int32`` object id per voxel of things (vehicles, people, poles, signs, trunks),
        0 elsewhere; the truth, for tests and instance-level experiments. One id per placed object, which may
        span classes: a bicyclist / motorcyclist and its bicycle / motorcycle share one, a traffic sign's pole and
        plate share one; a tree's id covers its trunk only (the crown is vegetation, without an id). What the
        ``.inst`` files hold, one class per id, is :func:`frame_instances`.
      scan_positions: ``(P, 3) float64`` sensor positions (velodyne frame of the current scan) used for invalid.
      seed: the seed the scene was generated from.
    """

    labels: np.ndarray
    labels_clean: np.ndarray
    labels_annotated: np.ndarray
    invalid: np.ndarray
    occluded: np.ndarray
    occupancy: np.ndarray
    points: np.ndarray
    point_labels: np.ndarray
    fault_masks: dict[str, np.ndarray]
    instances: np.ndarray
    scan_positions: np.ndarray
    seed: int

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        return tuple(self.labels.shape)


# ----------------------------------------------------------------------------------------------------------------
# Scene construction


class _Builder:
    """Mutable state while composing one scene: label volume, instance ids, footprint map, road frame."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int, int]):
        self.rng = rng
        self.shape = shape
        X, Y, Z = shape
        self.origin = np.array([0.0, -Y * VOXEL_SIZE / 2, -SENSOR_Z_INDEX * VOXEL_SIZE])
        self.labels = np.zeros(shape, np.uint8)
        self.instances = np.zeros(shape, np.int32)
        self.taken = np.zeros((X, Y), bool)  # footprints of placed objects (no overlaps)
        self.next_instance = 1
        # column centres in the velodyne frame
        self.cx = self.origin[0] + (np.arange(X) + 0.5) * VOXEL_SIZE
        self.cy = self.origin[1] + (np.arange(Y) + 0.5) * VOXEL_SIZE
        # road frame: passes through (0, yc) with heading theta
        self.theta = math.radians(rng.uniform(-6.0, 6.0))
        self.n_lanes = int(rng.choice([2, 2, 3, 4]))
        self.lane_w = 3.3
        self.half = self.n_lanes * self.lane_w / 2
        ego_lane = int(rng.integers(0, max(1, self.n_lanes // 2)))  # right-hand lanes (v < 0)
        self.v_ego = -self.half + self.lane_w * (ego_lane + 0.5)
        self.yc = -self.v_ego / math.cos(self.theta)
        c, s = math.cos(self.theta), math.sin(self.theta)
        gx, gy = np.meshgrid(self.cx, self.cy, indexing="ij")
        self.U = gx * c + (gy - self.yc) * s
        self.V = -gx * s + (gy - self.yc) * c
        self.surf_k = np.zeros((X, Y), np.int32)  # top ground voxel per column

    # --- coordinate helpers ----------------------------------------------------------------------------------
    def to_world(self, u: float, v: float) -> tuple[float, float]:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return u * c - v * s, u * s + v * c + self.yc

    def k_of(self, z: float) -> int:
        return int(math.floor((z - self.origin[2]) / VOXEL_SIZE))

    def column_box(self, x: float, y: float, r: float):
        """Index ranges of columns within radius ``r`` of ``(x, y)``, clipped to the grid (or None)."""
        X, Y, _ = self.shape
        i0 = max(0, int(math.floor((x - r - self.origin[0]) / VOXEL_SIZE)))
        i1 = min(X, int(math.ceil((x + r - self.origin[0]) / VOXEL_SIZE)) + 1)
        j0 = max(0, int(math.floor((y - r - self.origin[1]) / VOXEL_SIZE)))
        j1 = min(Y, int(math.ceil((y + r - self.origin[1]) / VOXEL_SIZE)) + 1)
        if i0 >= i1 or j0 >= j1:
            return None
        return i0, i1, j0, j1

    def footprint(self, x, y, yaw, hl, hw, shape="box", margin=0.0):
        """Columns (ii, jj) inside an oriented rectangle/ellipse of half sizes ``hl`` x ``hw`` at yaw."""
        hl, hw = hl + margin, hw + margin
        box = self.column_box(x, y, math.hypot(hl, hw) + VOXEL_SIZE)
        if box is None:
            return np.zeros(0, np.intp), np.zeros(0, np.intp)
        i0, i1, j0, j1 = box
        dx = self.cx[i0:i1, None] - x
        dy = self.cy[None, j0:j1] - y
        c, s = math.cos(yaw), math.sin(yaw)
        lx = dx * c + dy * s
        ly = -dx * s + dy * c
        if shape == "box":
            m = (np.abs(lx) <= hl) & (np.abs(ly) <= hw)
        else:
            m = (lx / max(hl, 1e-6)) ** 2 + (ly / max(hw, 1e-6)) ** 2 <= 1.0
        ii, jj = np.nonzero(m)
        return ii + i0, jj + j0

    def free(self, ii, jj) -> bool:
        return ii.size > 0 and not self.taken[ii, jj].any()

    def fill(self, ii, jj, k0, k1, cls, inst=0, only_empty=True):
        """Set voxels of columns (ii, jj), z indices [k0, k1) per column (arrays or ints), to ``cls``."""
        Z = self.shape[2]
        if ii.size == 0:
            return
        k0 = np.broadcast_to(np.asarray(k0), ii.shape)
        k1 = np.broadcast_to(np.asarray(k1), ii.shape)
        kk = np.arange(Z)
        m = (kk[None, :] >= np.clip(k0, 0, Z)[:, None]) & (kk[None, :] < np.clip(k1, 0, Z)[:, None])
        sub = self.labels[ii, jj]
        if only_empty:
            m &= sub == 0
        sub[m] = cls
        self.labels[ii, jj] = sub
        if inst:
            si = self.instances[ii, jj]
            si[m] = inst
            self.instances[ii, jj] = si

    def base_k(self, ii, jj) -> int:
        """First voxel above the ground under the footprint (max surface index + 1)."""
        return int(self.surf_k[ii, jj].max()) + 1 if ii.size else 0

    def new_instance(self) -> int:
        self.next_instance += 1
        return self.next_instance - 1

    # --- ground -------------------------------------------------------------------------------------------
    def build_ground(self):
        rng = self.rng
        U, V = self.U, self.V
        av = np.abs(V)
        side = np.where(V >= 0, 1, 0)  # 1 = left, 0 = right
        k_road = self.k_of(-SENSOR_HEIGHT)
        self.k_road = k_road
        self.park_w = [rng.uniform(2.2, 2.6) if rng.random() < 0.55 else 0.0 for _ in range(2)]
        self.walk_w = [rng.uniform(1.8, 4.0) if rng.random() < 0.9 else 0.0 for _ in range(2)]
        self.verge_w = [rng.uniform(0.0, 7.0) for _ in range(2)]
        self.has_buildings = [rng.random() < 0.75 for _ in range(2)]
        self.verge_cls = [int(rng.choice([TERRAIN, TERRAIN, TERRAIN, OTHER_GROUND])) for _ in range(2)]
        pw = np.where(side == 1, self.park_w[1], self.park_w[0])
        ww = np.where(side == 1, self.walk_w[1], self.walk_w[0])
        vc = np.where(side == 1, self.verge_cls[1], self.verge_cls[0])
        a = av - self.half  # distance beyond the road edge
        cls = np.where(a < 0, ROAD, np.where(a < pw, PARKING, np.where(a < pw + ww, SIDEWALK, vc)))
        # patches of the other verge class, so both terrain and other-ground occur
        patch = np.sin(U / rng.uniform(6, 14) + rng.uniform(0, 6.3)) + np.sin(V / rng.uniform(3, 8)) > 1.2
        beyond = a >= pw + ww
        cls = np.where(beyond & patch, np.where(vc == TERRAIN, OTHER_GROUND, TERRAIN), cls)
        # optional cross street
        self.cross = None
        if rng.random() < 0.35:
            uc = rng.uniform(14.0, 40.0)
            hc = rng.uniform(3.3, 5.0)
            wc = rng.uniform(1.8, 3.0)
            du = np.abs(U - uc)
            cls = np.where((a >= 0) & (du < hc), ROAD, cls)
            cls = np.where((a >= pw + ww) & (du >= hc) & (du < hc + wc), SIDEWALK, cls)
            self.cross = (uc, hc, wc)
        # surface heights: road/parking at the road voxel, sidewalk one up, verges undulating
        undul = 0.18 + 0.22 * (
            np.sin(U / rng.uniform(5, 11) + rng.uniform(0, 6.3)) * np.cos(V / rng.uniform(4, 9) + rng.uniform(0, 6.3))
        )
        z_surf = np.where(
            (cls == ROAD) | (cls == PARKING),
            -SENSOR_HEIGHT,
            np.where(cls == SIDEWALK, -SENSOR_HEIGHT + 0.2, -SENSOR_HEIGHT + 0.2 + undul * (cls == TERRAIN)),
        )
        self.surf_k = np.clip(np.floor((z_surf - self.origin[2]) / VOXEL_SIZE).astype(np.int32), 1, None)
        self.ground_cls = cls.astype(np.uint8)
        X, Y, _ = self.shape
        ii, jj = np.meshgrid(np.arange(X), np.arange(Y), indexing="ij")
        ii, jj = ii.ravel(), jj.ravel()
        # two voxel layers of ground (surface and the one below)
        ks = self.surf_k.ravel()
        self.labels[ii, jj, ks] = self.ground_cls.ravel()
        self.labels[ii, jj, ks - 1] = self.ground_cls.ravel()

    def edge(self, s: int) -> float:
        """|v| of the outer sidewalk edge on side s (0 right, 1 left)."""
        return self.half + self.park_w[s] + self.walk_w[s]

    def in_cross(self, u: float, pad: float = 0.0) -> bool:
        if self.cross is None:
            return False
        uc, hc, wc = self.cross
        return abs(u - uc) < hc + wc + pad

    # --- static structures --------------------------------------------------------------------------------
    def build_buildings(self):
        rng = self.rng
        for s in (0, 1):
            if not self.has_buildings[s]:
                continue
            sign = 1 if s == 1 else -1
            u = rng.uniform(-12, -2)
            while u < 62:
                length = rng.uniform(7, 22)
                u0, u1 = u, u + length
                if self.cross is not None:
                    uc, hc, wc = self.cross
                    if u1 > uc - hc - wc and u0 < uc + hc + wc:
                        u0c, u1c = u0, min(u1, uc - hc - wc - 0.5)
                        if u1c - u0c > 3:
                            self._building(s, sign, u0c, u1c)
                        u = uc + hc + wc + rng.uniform(0.5, 3)
                        continue
                self._building(s, sign, u0, u1)
                u = u1 + (rng.uniform(1.5, 8) if rng.random() < 0.5 else 0.0)

    def _building(self, s, sign, u0, u1):
        rng = self.rng
        v0 = self.edge(s) + self.verge_w[s] + rng.uniform(0, 1.5)
        depth = rng.uniform(6, 16)
        height = rng.uniform(5, 18)
        m = (self.U >= u0) & (self.U < u1) & (sign * self.V >= v0) & (sign * self.V < v0 + depth)
        ii, jj = np.nonzero(m)
        if ii.size == 0:
            return
        k0 = self.surf_k[ii, jj] - 1
        k1 = self.surf_k[ii, jj] + 1 + int(round(height / VOXEL_SIZE))
        self.fill(ii, jj, k0, k1, BUILDING, only_empty=False)
        self.taken[ii, jj] = True
        # occasional low annex / porch towards the street
        if rng.random() < 0.3:
            a0 = rng.uniform(u0, max(u0, u1 - 4))
            m2 = (
                (self.U >= a0)
                & (self.U < a0 + rng.uniform(2.5, 5))
                & (sign * self.V >= v0 - rng.uniform(1, 2.5))
                & (sign * self.V < v0)
            )
            ii, jj = np.nonzero(m2 & ~self.taken)
            if ii.size:
                self.fill(ii, jj, self.surf_k[ii, jj] - 1, self.surf_k[ii, jj] + 1 + rng.integers(12, 18), BUILDING)
                self.taken[ii, jj] = True

    def build_fences(self):
        rng = self.rng
        for s in (0, 1):
            sign = 1 if s == 1 else -1
            if rng.random() < 0.6:
                vf = self.edge(s) + rng.uniform(0.2, max(0.3, self.verge_w[s] - 0.2))
                u = rng.uniform(-5, 10)
                while u < 55:
                    seg = rng.uniform(5, 20)
                    if not self.in_cross(u, 1) and not self.in_cross(u + seg, 1):
                        m = (np.abs(sign * self.V - vf) < 0.11) & (self.U >= u) & (self.U < u + seg)
                        ii, jj = np.nonzero(m & ~self.taken)
                        h = int(round(rng.uniform(1.0, 2.0) / VOXEL_SIZE))
                        if ii.size:
                            self.fill(ii, jj, self.surf_k[ii, jj] + 1, self.surf_k[ii, jj] + 1 + h, FENCE)
                            self.taken[ii, jj] = True
                    u += seg + rng.uniform(2, 10)

    def tree(self, x, y, trunk_h=None, crown_r=None):
        rng = self.rng
        r_t = rng.uniform(0.12, 0.3)
        ii, jj = self.footprint(x, y, 0.0, r_t, r_t, shape="ellipse")
        if ii.size == 0:
            ii, jj = self.footprint(x, y, 0.0, 0.11, 0.11)
        if not self.free(ii, jj):
            return False
        k0 = self.base_k(ii, jj)
        th = trunk_h if trunk_h is not None else rng.uniform(1.6, 3.2)
        kt = k0 + int(round(th / VOXEL_SIZE))
        inst = self.new_instance()
        self.fill(ii, jj, k0, kt + 2, TRUNK, inst)
        self.taken[ii, jj] = True
        cr = crown_r if crown_r is not None else rng.uniform(1.3, 3.0)
        zc = self.origin[2] + kt * VOXEL_SIZE + cr * 0.6
        for _ in range(int(rng.integers(2, 5))):
            ox, oy = rng.normal(0, cr * 0.35, 2)
            oz = rng.normal(0, cr * 0.2)
            self.ellipsoid(
                x + ox, y + oy, zc + oz, cr * rng.uniform(0.6, 1.0), cr * rng.uniform(0.45, 0.75), VEGETATION
            )
        return True

    def ellipsoid(self, x, y, z, rh, rv, cls):
        box = self.column_box(x, y, rh)
        if box is None:
            return
        i0, i1, j0, j1 = box
        Z = self.shape[2]
        k0 = max(0, self.k_of(z - rv))
        k1 = min(Z, self.k_of(z + rv) + 1)
        if k0 >= k1:
            return
        dx = self.cx[i0:i1, None, None] - x
        dy = self.cy[None, j0:j1, None] - y
        dz = self.origin[2] + (np.arange(k0, k1)[None, None, :] + 0.5) * VOXEL_SIZE - z
        m = (dx * dx + dy * dy) / (rh * rh) + (dz * dz) / (rv * rv) <= 1.0
        sub = self.labels[i0:i1, j0:j1, k0:k1]
        # stay above ground
        above = np.arange(k0, k1)[None, None, :] > self.surf_k[i0:i1, j0:j1, None]
        sub[m & (sub == 0) & above] = cls

    def build_vegetation(self):
        rng = self.rng
        for s in (0, 1):
            sign = 1 if s == 1 else -1
            # street trees in the outer part of the sidewalk (or just beyond the road edge)
            if rng.random() < 0.7:
                v = self.edge(s) - min(0.7, self.walk_w[s] / 2) if self.walk_w[s] else self.half + 1.5
                u = rng.uniform(-4, 6)
                spacing = rng.uniform(6, 12)
                while u < 56:
                    if not self.in_cross(u, 2):
                        self.tree(*self.to_world(u, sign * v))
                    u += spacing * rng.uniform(0.8, 1.25)
            # verge: bushes, hedges, more trees; open land when there are no buildings
            far = self.edge(s) + self.verge_w[s]
            n_bush = int(rng.integers(2, 7)) + (8 if not self.has_buildings[s] else 0)
            for _ in range(n_bush):
                u = rng.uniform(-5, 55)
                vmax = far if self.has_buildings[s] else far + 15
                if vmax - self.edge(s) < 1.0:
                    continue
                v = rng.uniform(self.edge(s) + 0.6, vmax)
                x, y = self.to_world(u, sign * v)
                if rng.random() < 0.35:
                    self.tree(x, y)
                else:
                    ii, jj = self.footprint(x, y, 0, 0.5, 0.5)
                    if ii.size and not self.taken[ii, jj].any():
                        kz = self.origin[2] + (self.base_k(ii, jj)) * VOXEL_SIZE
                        rh = rng.uniform(0.6, 1.8)
                        self.ellipsoid(x, y, kz + 0.2, rh, rng.uniform(0.5, 1.2), VEGETATION)
            if rng.random() < 0.4 and self.verge_w[s] > 1.2:
                vh = self.edge(s) + rng.uniform(0.5, self.verge_w[s] - 0.5)
                u0 = rng.uniform(-5, 30)
                m = (
                    (np.abs(sign * self.V - vh) < rng.uniform(0.3, 0.6))
                    & (self.U >= u0)
                    & (self.U < u0 + rng.uniform(5, 20))
                )
                ii, jj = np.nonzero(m & ~self.taken)
                if ii.size:
                    h = int(round(rng.uniform(0.8, 1.8) / VOXEL_SIZE))
                    self.fill(ii, jj, self.surf_k[ii, jj] + 1, self.surf_k[ii, jj] + 1 + h, VEGETATION)
                    self.taken[ii, jj] = True

    def pole(self, x, y, height, cls=POLE, inst=None):
        ii, jj = self.footprint(x, y, 0.0, 0.11, 0.11)
        if not self.free(ii, jj):
            return None
        inst = inst or self.new_instance()
        k0 = self.base_k(ii, jj)
        self.fill(ii, jj, k0, k0 + int(round(height / VOXEL_SIZE)), cls, inst)
        self.taken[ii, jj] = True
        return k0

    def build_poles_signs(self):
        rng = self.rng
        for s in (0, 1):
            sign = 1 if s == 1 else -1
            v = self.half + self.park_w[s] + 0.5
            u = rng.uniform(-2, 12)
            while u < 55:
                x, y = self.to_world(u, sign * v)
                if rng.random() < 0.45:
                    self._sign(x, y, sign)
                else:
                    self.pole(x, y, rng.uniform(4, 9))
                u += rng.uniform(8, 22)
        if self.cross is not None:  # signs at the corners of the crossing
            uc, hc, wc = self.cross
            for s in (0, 1):
                sign = 1 if s == 1 else -1
                x, y = self.to_world(uc - hc - 0.6, sign * (self.half + self.park_w[s] + 0.6))
                self._sign(x, y, sign)

    def _sign(self, x, y, sign):
        rng = self.rng
        inst = self.new_instance()
        h = rng.uniform(2.2, 3.2)
        k0 = self.pole(x, y, h, POLE, inst)
        if k0 is None:
            return
        w = rng.uniform(0.3, 0.45)
        # plate facing along the road (normal along u): thin across u, wide across v, slightly offset to the road
        ox, oy = self.to_world(0, -sign * 0.25)
        ox -= self.to_world(0, 0)[0]
        oy -= self.to_world(0, 0)[1]
        ii, jj = self.footprint(x + ox, y + oy, self.theta, 0.1, w)
        kc = k0 + int(round(h / VOXEL_SIZE))
        kh = int(round(w / VOXEL_SIZE))
        self.fill(ii, jj, kc - kh, kc + kh, TRAFFIC_SIGN, inst, only_empty=False)

    # --- things -------------------------------------------------------------------------------------------
    def vehicle(self, x, y, yaw, kind, check=True):
        """Place one vehicle (``kind`` a class id); returns the instance id or 0 when blocked."""
        rng = self.rng
        if kind == CAR:
            L, W, H = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.65)
        elif kind == TRUCK:
            L, W, H = rng.uniform(6.0, 9.0), rng.uniform(2.3, 2.55), rng.uniform(2.8, 3.6)
        elif kind == OTHER_VEHICLE:
            L, W, H = rng.uniform(8.0, 12.0), rng.uniform(2.4, 2.55), rng.uniform(3.0, 3.4)
        elif kind == MOTORCYCLE:
            L, W, H = rng.uniform(1.9, 2.2), rng.uniform(0.6, 0.85), rng.uniform(1.1, 1.3)
        else:  # bicycle
            L, W, H = rng.uniform(1.6, 1.8), rng.uniform(0.4, 0.55), rng.uniform(0.95, 1.1)
        ii, jj = self.footprint(x, y, yaw, L / 2, W / 2, margin=0.35)
        if check and not self.free(ii, jj):
            return 0
        self.taken[ii, jj] = True
        inst = self.new_instance()
        k0 = self.base_k(*self.footprint(x, y, yaw, L / 2, W / 2))
        q = lambda m: int(round(m / VOXEL_SIZE))  # noqa: E731
        c, s = math.cos(yaw), math.sin(yaw)

        def part(du, dv, hl, hw, z0, z1, cls=kind):
            pi, pj = self.footprint(x + du * c - dv * s, y + du * s + dv * c, yaw, hl, hw)
            self.fill(pi, pj, k0 + q(z0), k0 + q(z1), cls, inst)

        if kind == CAR:
            for du in (L / 2 - 0.85, -L / 2 + 0.85):
                for dv in (W / 2 - 0.2, -W / 2 + 0.2):
                    part(du, dv, 0.32, 0.12, 0.0, 0.3)
            zb = rng.uniform(0.85, 1.0)
            part(0, 0, L / 2, W / 2, 0.2, zb)
            part(-0.05 * L, 0, L * rng.uniform(0.24, 0.3), W * 0.43, zb, H)
        elif kind == TRUCK:
            part(L / 2 - 0.9, 0, 0.9, W / 2, 0.3, H * 0.8)
            part(-0.95, 0, L / 2 - 0.95, W / 2, 0.5, H)
            part(0, 0, L / 2, W / 2 - 0.2, 0.0, 0.5)
        elif kind == OTHER_VEHICLE:
            part(0, 0, L / 2, W / 2, 0.3, H)
            part(0, 0, L / 2 - 0.5, W / 2 - 0.1, 0.0, 0.3)
        elif kind == MOTORCYCLE:
            part(0, 0, L / 2, 0.12, 0.0, 0.6)
            part(0, 0, L * 0.3, W / 2, 0.3, 0.9)
            part(L * 0.3, 0, 0.15, W / 2, 0.6, H)
        else:  # bicycle: wheels and frame
            part(L / 2 - 0.35, 0, 0.35, W / 2, 0.0, 0.7)
            part(-L / 2 + 0.35, 0, 0.35, W / 2, 0.0, 0.7)
            part(0, 0, L / 2 - 0.3, W / 2, 0.5, H)
        return inst

    def person(self, x, y, cls=PERSON, z_off=0.0, check=True, inst=None):
        rng = self.rng
        r = rng.uniform(0.22, 0.32)
        ii, jj = self.footprint(x, y, 0, r, r, shape="ellipse")
        if ii.size == 0:
            ii, jj = self.footprint(x, y, 0, 0.11, 0.11)
        if check and not self.free(ii, jj):
            return 0
        if ii.size == 0:
            return 0
        self.taken[ii, jj] = True
        inst = inst or self.new_instance()
        k0 = self.base_k(ii, jj) + int(round(z_off / VOXEL_SIZE))
        h = rng.uniform(1.6, 1.9) - z_off * 0.55
        self.fill(ii, jj, k0, k0 + int(round(h / VOXEL_SIZE)), cls, inst)
        return inst

    def rider(self, x, y, yaw, kind):
        """Bicyclist / motorcyclist: the vehicle (its own class) with the rider's class above it."""
        inst = self.vehicle(x, y, yaw, BICYCLE if kind == BICYCLIST else MOTORCYCLE)
        if not inst:
            return 0
        ri, rj = self.footprint(x, y, yaw, 0.3, 0.25)
        k0 = self.base_k(ri, rj) + int(round((0.8 if kind == BICYCLIST else 0.7) / VOXEL_SIZE))
        self.fill(ri, rj, k0, k0 + int(round(0.9 / VOXEL_SIZE)), kind, inst)
        # legs beside the frame
        self.fill(ri, rj, k0 - 3, k0, kind, inst)
        return inst

    def lane_v(self, lane: int) -> float:
        return -self.half + self.lane_w * (lane + 0.5)

    def build_things(self):
        rng = self.rng
        self.road_cars: list[tuple[float, float, float]] = []  # (u, v, yaw) of cars in driving lanes
        ego_lane = int(round((self.v_ego + self.half) / self.lane_w - 0.5))
        # driving lanes (not the ego lane, which the scan positions drive along)
        for lane in range(self.n_lanes):
            if lane == ego_lane:
                continue
            u = rng.uniform(-3, 12)
            while u < 58:
                v = self.lane_v(lane) + rng.normal(0, 0.25)
                yaw = self.theta + (math.pi if lane >= self.n_lanes / 2 else 0.0) + rng.normal(0, 0.03)
                kind = int(rng.choice([CAR] * 7 + [TRUCK, OTHER_VEHICLE, MOTORCYCLE]))
                x, y = self.to_world(u, v)
                if kind == MOTORCYCLE:
                    ok = self.rider(x, y, yaw, MOTORCYCLIST)
                else:
                    ok = self.vehicle(x, y, yaw, kind)
                if ok and kind == CAR:
                    self.road_cars.append((u, v, yaw))
                u += rng.uniform(9, 25)
        # parked vehicles (parking strips, or the road edge when there is none)
        for s in (0, 1):
            sign = 1 if s == 1 else -1
            if self.park_w[s]:
                v = self.half + self.park_w[s] / 2
            elif rng.random() < 0.5:
                v = self.half - 1.1
            else:
                continue
            u = rng.uniform(-3, 5)
            while u < 58:
                kind = int(rng.choice([CAR] * 10 + [TRUCK, OTHER_VEHICLE]))
                if rng.random() < 0.72 and not self.in_cross(u, 3):
                    yaw = self.theta + rng.normal(0, 0.04) + (math.pi if rng.random() < 0.5 else 0)
                    self.vehicle(*self.to_world(u, sign * v + rng.normal(0, 0.1)), yaw, kind)
                u += rng.uniform(5.6, 7.5) if kind == CAR else rng.uniform(9, 13)
        # cars at random yaw on other-ground lots
        for _ in range(int(rng.integers(0, 4))):
            m = (self.ground_cls == OTHER_GROUND) & ~self.taken
            cand = np.flatnonzero(m)
            if cand.size:
                i, j = np.unravel_index(rng.choice(cand), m.shape)
                self.vehicle(self.cx[i], self.cy[j], rng.uniform(0, 2 * math.pi), CAR)
        # two-wheelers parked on the sidewalk (bicycle racks, motorcycles)
        for _ in range(int(rng.integers(1, 4))):
            s = int(rng.integers(0, 2))
            if not self.walk_w[s]:
                continue
            sign = 1 if s == 1 else -1
            u0 = rng.uniform(0, 45)
            v = self.half + self.park_w[s] + min(1.2, self.walk_w[s] / 2)
            kind = BICYCLE if rng.random() < 0.7 else MOTORCYCLE
            for n in range(int(rng.integers(1, 4))):
                self.vehicle(
                    *self.to_world(u0 + 0.8 * n, sign * v), self.theta + math.pi / 2 + rng.normal(0, 0.1), kind
                )
        # pedestrians on sidewalks (and a few on the verges)
        for _ in range(int(rng.integers(2, 9))):
            s = int(rng.integers(0, 2))
            sign = 1 if s == 1 else -1
            if self.walk_w[s] and rng.random() < 0.8:
                v = rng.uniform(self.half + self.park_w[s] + 0.4, self.edge(s) - 0.3)
            else:
                v = rng.uniform(self.edge(s) + 0.3, self.edge(s) + max(0.5, self.verge_w[s]))
            u = rng.uniform(1, 50)
            if rng.random() < 0.4:  # small groups
                for d in range(int(rng.integers(2, 4))):
                    self.person(*self.to_world(u + 0.7 * d, sign * v + rng.normal(0, 0.2)))
            else:
                self.person(*self.to_world(u, sign * v))
        # bicyclists near the right road edge or on a sidewalk
        for _ in range(int(rng.integers(0, 3))):
            s = int(rng.integers(0, 2))
            sign = 1 if s == 1 else -1
            v = self.half - 0.7 if rng.random() < 0.6 else self.half + self.park_w[s] + 0.8
            yaw = self.theta + (0 if s == 0 else math.pi) + rng.normal(0, 0.08)
            self.rider(*self.to_world(rng.uniform(3, 50), sign * v), yaw, BICYCLIST)
        if rng.random() < 0.35:
            lane = int(rng.integers(0, self.n_lanes))
            if lane != ego_lane:
                yaw = self.theta + (math.pi if lane >= self.n_lanes / 2 else 0.0)
                self.rider(*self.to_world(rng.uniform(5, 50), self.lane_v(lane)), yaw, MOTORCYCLIST)


# ----------------------------------------------------------------------------------------------------------------
# LiDAR: vectorised 3-D DDA


def _ray_dirs(azimuth_deg: np.ndarray, elevation_deg: np.ndarray) -> np.ndarray:
    az = np.radians(azimuth_deg)[None, :]
    el = np.radians(elevation_deg)[:, None]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) + 0 * az), axis=-1)
    return d.reshape(-1, 3)


def cast_rays(
    occupied: np.ndarray,
    origin_grid: np.ndarray,
    dirs: np.ndarray,
    *,
    max_range_vox: float = 400.0,
    seen: np.ndarray | None = None,
    free: np.ndarray | None = None,
    t_begin: np.ndarray | None = None,
):
    """Traverse rays through a voxel grid with a vectorised Amanatides-Woo DDA; stop at the first occupied voxel.

    All rays advance one voxel per iteration; finished rays are parked on a sentinel voxel and compacted away
    in batches (hand-written for speed: ~10 NumPy passes per voxel step).

    Args:
      occupied: ``(X, Y, Z) bool``.
      origin_grid: ``(3,)`` ray origin in voxel units (voxel (i, j, k) spans ``[i, i+1) x ...``).
      dirs: ``(R, 3)`` unit directions (any non-zero length works: the ray parameters ``t`` below and
        ``max_range_vox`` are then in units of ``|dirs|`` voxels).
      max_range_vox: maximum range in voxels.
      seen: optional flat ``(X*Y*Z,) bool`` updated in place with every voxel traversed or hit.
      free: optional flat ``(X*Y*Z,) bool`` updated in place with every voxel traversed before the hit.
      t_begin: optional ``(R,)`` ray parameters (voxel units) where each ray starts; the voxels before it are
        skipped (the camera renderer passes the entry into the first occupied block of a coarse grid).

    Returns:
      ``(ray_idx, flat_voxel, t_enter, t_exit)`` for the rays that hit: indices into ``dirs``, flat voxel index
      (C order), and the ray parameters (voxel units) where the ray enters and leaves the hit voxel.
    """
    X, Y, Z = occupied.shape
    n = X * Y * Z
    occ = np.zeros(n + 1, bool)  # index n: sentinel for finished rays
    occ[:n] = occupied.ravel()
    seen_ = np.zeros(n + 1, bool) if seen is not None else None
    free_ = np.zeros(n + 1, bool) if free is not None else None
    dims = np.array([X, Y, Z], np.float64)
    o = np.asarray(origin_grid, np.float64)
    d = np.asarray(dirs, np.float64)
    dsafe = np.where(d != 0, d, 1e-300)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t0 = (0.0 - o) / dsafe
        t1 = (dims - o) / dsafe
    tmin = np.maximum(np.minimum(t0, t1).max(axis=1), 0.0)
    if t_begin is not None:
        tmin = np.maximum(tmin, np.asarray(t_begin, np.float64))
    tmax = np.minimum(np.maximum(t0, t1).min(axis=1), max_range_vox)
    rid = np.flatnonzero(tmin < tmax)
    d, dsafe = d[rid], dsafe[rid]
    t_start = tmin[rid]
    p = o[None, :] + d * (t_start + 1e-7)[:, None]
    idx = np.clip(np.floor(p).astype(np.int64), 0, np.array([X - 1, Y - 1, Z - 1]))
    pos = d >= 0
    with np.errstate(divide="ignore", over="ignore"):
        tnext = np.where(d != 0, (idx + pos - o[None, :]) / dsafe, np.inf)
        tdelta = np.where(d != 0, np.abs(1.0 / dsafe), np.inf)
    # float32 / int32 state: half the memory traffic; float32 drift over <= 600 steps is ~1e-2 voxel, hence
    # the exit margin (and the flat index is clipped so a drifting ray can never index outside the volume)
    f32 = np.float32
    t_in = t_start.astype(f32)
    tend = (tmax[rid] - 2e-2).astype(f32)
    sgn = np.where(pos, 1, -1).astype(np.int32)
    strides = np.array([Y * Z, Z, 1], np.int32)
    flat = (idx @ strides.astype(np.int64)).astype(np.int32)
    SX, SY, SZ = (sgn * strides[None, :]).T.copy()
    tx, ty, tz = tnext.T.astype(f32)
    dx, dy, dz = tdelta.T.astype(f32)
    hits_r, hits_v, hits_t0, hits_t1 = [], [], [], []
    live = rid.size
    while live:
        h = occ[flat]
        if seen_ is not None:
            seen_[flat] = True
        if h.any():
            hw = np.flatnonzero(h)
            hits_r.append(rid[hw])
            hits_v.append(flat[hw])
            hits_t0.append(t_in[hw])
            hits_t1.append(np.minimum(np.minimum(tx[hw], ty[hw]), tz[hw]))
        if free_ is not None:
            free_[flat[~h]] = True
        mx = (tx <= ty) & (tx <= tz)
        my = ~mx & (ty <= tz)
        t_in = np.where(mx, tx, np.where(my, ty, tz))
        flat += np.where(mx, SX, np.where(my, SY, SZ))
        np.clip(flat, 0, n, out=flat)
        tx += dx * mx
        ty += dy * my
        tz += dz * ~(mx | my)
        done = h | (t_in >= tend)
        flat[done] = n
        SX[done] = 0
        SY[done] = 0
        SZ[done] = 0
        tend[done] = np.inf
        live -= int(done.sum())
        if live and live < 0.7 * flat.size:
            keep = flat != n
            rid, flat, SX, SY, SZ = rid[keep], flat[keep], SX[keep], SY[keep], SZ[keep]
            tx, ty, tz, dx, dy, dz = tx[keep], ty[keep], tz[keep], dx[keep], dy[keep], dz[keep]
            t_in, tend = t_in[keep], tend[keep]
    if seen is not None:
        seen |= seen_[:n]
    if free is not None:
        free |= free_[:n]
    if hits_r:
        return np.concatenate(hits_r), np.concatenate(hits_v), np.concatenate(hits_t0), np.concatenate(hits_t1)
    e = np.zeros(0, np.int64)
    return e, e, np.zeros(0), np.zeros(0)


# ----------------------------------------------------------------------------------------------------------------
# Faults


def _has_same_class_neighbour(labels: np.ndarray, i: int, j: int, k: int, c: int) -> bool:
    X, Y, Z = labels.shape
    sub = labels[max(0, i - 1) : i + 2, max(0, j - 1) : j + 2, max(0, k - 1) : k + 2]
    return int((sub == c).sum()) - int(labels[i, j, k] == c) > 0


def _inject_faults(b: _Builder, annotated: np.ndarray, observed: np.ndarray, hit: np.ndarray):
    """Add smears and isolated voxels to ``annotated`` in place; returns the two masks."""
    rng = b.rng
    shape = annotated.shape
    smear = np.zeros(shape, bool)
    iso = np.zeros(shape, bool)
    clean = b.labels
    # --- smears: sweep cars of the driving lanes along their lane
    cars = list(b.road_cars)
    rng.shuffle(cars)
    n_smear = min(len(cars), int(rng.integers(1, 3)))
    for u, v, _yaw in cars[:n_smear]:
        length = rng.uniform(6.0, 22.0)
        direction = 1.0 if rng.random() < 0.5 else -1.0
        uc = u + direction * (length / 2)
        x, y = b.to_world(uc, v)
        ii, jj = b.footprint(x, y, b.theta, length / 2 + 2.2, 0.9)
        if ii.size == 0:
            continue
        k0 = b.surf_k[ii, jj] + 2
        k1 = b.surf_k[ii, jj] + 1 + int(round(rng.uniform(1.3, 1.6) / VOXEL_SIZE))
        Z = shape[2]
        kk = np.arange(Z)
        m = (kk[None, :] >= k0[:, None]) & (kk[None, :] < k1[:, None]) & (clean[ii, jj] == 0)
        sub = annotated[ii, jj]
        sub[m] = CAR
        annotated[ii, jj] = sub
        sm = smear[ii, jj]
        sm[m] = True
        smear[ii, jj] = sm
    # --- isolated voxels: half floating in observed free space, half replacing observed surface voxels
    n_iso = int(rng.integers(40, 120))
    X, Y, Z = shape
    near = np.zeros(shape, bool)
    near[: min(X, 200)] = True
    free_cand = np.flatnonzero((observed & (annotated == 0) & near).ravel())
    surf_cand = np.flatnonzero((hit & (annotated != 0) & ~smear).ravel())
    picks = []
    if free_cand.size:
        picks += [(f, True) for f in rng.choice(free_cand, size=min(n_iso // 2, free_cand.size), replace=False)]
    if surf_cand.size:
        picks += [
            (f, False) for f in rng.choice(surf_cand, size=min(n_iso - n_iso // 2, surf_cand.size), replace=False)
        ]
    for f, _ in picks:
        i, j, k = np.unravel_index(f, shape)
        old = int(annotated[i, j, k])
        for _ in range(6):
            c = int(rng.integers(1, SEMANTIC_KITTI.num_classes))
            if c == old:
                continue
            # no same-class 26-neighbour, and keep existing isolated voxels isolated too
            if _has_same_class_neighbour(annotated, i, j, k, c):
                continue
            sub_iso = iso[max(0, i - 1) : i + 2, max(0, j - 1) : j + 2, max(0, k - 1) : k + 2]
            if sub_iso.any():
                continue
            annotated[i, j, k] = c
            iso[i, j, k] = True
            break
    return {"smear": smear, "isolated": iso}


# ----------------------------------------------------------------------------------------------------------------
# Public API


def generate_scene(
    seed: int,
    *,
    grid_shape: tuple[int, int, int] = GRID_SHAPE,
    faults: bool = False,
    num_scan_positions: int = 16,
    scan_span: float = 50.0,
    azimuth_step_deg: float = 0.18,
    aux_azimuth_step_deg: float = 0.6,
    aux_max_range: float = 35.0,
    dropout: float = 0.03,
    range_noise: float = 0.02,
) -> SyntheticScene:
    """Generate one synthetic SemanticKITTI-like SSC frame, deterministically from ``seed``.

    Args:
      seed: any non-negative int; the same seed (and arguments) gives bit-identical output.
      grid_shape: ``(X, Y, Z)``; default the full ``(256, 256, 32)``. Smaller grids crop the same world (0.2 m
        voxels, sensor at voxel ``(0, Y/2, 10)``); ``Z`` must be at least 16.
      faults: inject label faults (``"smear"``, ``"isolated"``); masks are all False otherwise.
      num_scan_positions: sensor positions along the ego lane used for ``invalid`` (the first is the current
        scan); at least 1.
      scan_span: metres along the lane covered by the positions.
      azimuth_step_deg: horizontal resolution of the current scan (HDL-64E at 10 Hz: ~0.17 deg).
      aux_azimuth_step_deg: horizontal resolution of the other positions' 360-deg scans.
      aux_max_range: their maximum range in metres (the positions are close together, so far returns add
        little but cost time).
      dropout: fraction of rays of the current scan without a return.
      range_noise: std (m) of the range noise, clipped so each point stays inside the voxel it hit.

    Returns:
      :class:`SyntheticScene` (see its attributes for shapes and dtypes).
    """
    if len(grid_shape) != 3 or min(grid_shape) <= 0 or grid_shape[2] < 16:
        raise ValueError(f"grid_shape: expected (X, Y, Z) with Z >= 16, got {grid_shape}")
    if num_scan_positions < 1:
        raise ValueError(f"num_scan_positions: expected >= 1, got {num_scan_positions}")
    if seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed}")
    shape = tuple(int(s) for s in grid_shape)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5C3E]))
    b = _Builder(rng, shape)
    b.build_ground()
    b.build_buildings()
    b.build_fences()
    b.build_poles_signs()
    b.build_things()
    b.build_vegetation()
    clean = b.labels
    occupied = clean != 0

    # --- LiDAR, current scan
    sensor = np.array([0.0, 0.0, 0.0])
    o_grid = (sensor - b.origin) / VOXEL_SIZE
    n = int(np.prod(shape))
    seen = np.zeros(n, bool)
    free0 = np.zeros(n, bool)
    el = BEAM_ELEVATIONS_DEG + rng.normal(0, 0.02, BEAM_ELEVATIONS_DEG.shape)
    az = np.arange(-90.0, 90.0, azimuth_step_deg) + rng.uniform(0, azimuth_step_deg)
    dirs = _ray_dirs(az, el)
    keep = rng.random(dirs.shape[0]) >= dropout
    dirs = dirs[keep]
    r_idx, vox, t_in, t_out = cast_rays(occupied, o_grid, dirs, seen=seen, free=free0)
    # points: entry into the hit voxel plus clipped range noise, clamped inside that voxel
    span = np.maximum(t_out - t_in, 0.0)
    noise = np.abs(rng.normal(0, range_noise / VOXEL_SIZE, t_in.shape)) + 1e-3
    t = t_in + np.minimum(noise, 0.98 * span)
    pg = o_grid[None, :] + dirs[r_idx] * t[:, None]
    vi = np.stack(np.unravel_index(vox, shape), axis=1).astype(np.float64)
    pg = np.clip(pg, vi + 1e-3, vi + 1 - 1e-3)
    xyz = (b.origin[None, :] + pg * VOXEL_SIZE).astype(np.float32)
    cls = clean.ravel()[vox]
    rem = np.clip(_REMISSION[cls] + rng.normal(0, 0.05, cls.shape), 0.0, 1.0).astype(np.float32)
    points = np.concatenate([xyz, rem[:, None]], axis=1).astype(np.float32)
    occupancy = np.zeros(n, bool)
    occupancy[vox] = True
    hit = occupancy.copy()

    # --- other positions along the ego lane (future scans of the aggregation window)
    positions = [sensor]
    az360 = np.arange(-180.0, 180.0, aux_azimuth_step_deg)
    for p in range(1, num_scan_positions):
        u = scan_span * p / max(1, num_scan_positions - 1)
        x, y = b.to_world(u, b.v_ego)
        pos = np.array([x, y, 0.0])
        positions.append(pos)
        # per-position pitch (vehicle motion) shifts the beam rings, so positions fill each other's gaps
        d = _ray_dirs(az360 + rng.uniform(0, aux_azimuth_step_deg), el + rng.uniform(-0.3, 0.3))
        _, v2, _, _ = cast_rays(
            occupied, (pos - b.origin) / VOXEL_SIZE, d, seen=seen, max_range_vox=aux_max_range / VOXEL_SIZE
        )
        hit[v2] = True
    invalid = ~seen.reshape(shape)
    occluded = ~free0.reshape(shape)
    occupancy = occupancy.reshape(shape)
    hit = hit.reshape(shape)

    annotated = clean.copy()
    if faults:
        masks = _inject_faults(b, annotated, ~invalid, hit)
        invalid &= ~(masks["smear"] | masks["isolated"])
    else:
        masks = {k: np.zeros(shape, bool) for k in FAULT_NAMES}
    labels = annotated.copy()
    labels[invalid] = IGNORE
    return SyntheticScene(
        labels=labels,
        labels_clean=clean,
        labels_annotated=annotated,
        invalid=invalid,
        occluded=occluded,
        occupancy=occupancy,
        points=points,
        point_labels=cls.astype(np.uint8),
        fault_masks=masks,
        instances=b.instances,
        scan_positions=np.stack(positions),
        seed=int(seed),
    )


# ----------------------------------------------------------------------------------------------------------------
# Writing a SemanticKITTI-layout tree

# KITTI odometry sequence 00 calibration (P0..P3 rectified projections); Tr is the ideal velodyne -> cam0 axis
# permutation (x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo) with KITTI's lever arm.
_CALIB_P = {
    "P0": [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P2": [718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0, 0.003779761],
    "P3": [718.856, 0.0, 607.1928, -337.2877, 0.0, 718.856, 185.2157, 2.369057, 0.0, 0.0, 1.0, 0.004915215],
}
_CALIB_TR = np.array([[0.0, -1.0, 0.0, -0.012], [0.0, 0.0, -1.0, -0.054], [1.0, 0.0, 0.0, -0.292]])


def parse_sequence_spec(spec: str) -> list[tuple[str, int]]:
    """``"00:8,08:2"`` -> ``[("00", 8), ("08", 2)]`` (sequence name, number of labelled frames)."""
    out = []
    for part in str(spec).split(","):
        part = part.strip()
        if not part:
            continue
        name, sep, count = part.partition(":")
        if not sep or not name.strip().isdigit() or not count.strip().isdigit() or int(count) < 1:
            raise ValueError(f"sequences: expected 'SS:N[,SS:N...]' like '00:8,08:2', got {spec!r}")
        out.append((f"{int(name):02d}", int(count)))
    if not out:
        raise ValueError(f"sequences: expected 'SS:N[,SS:N...]' like '00:8,08:2', got {spec!r}")
    if len({n for n, _ in out}) != len(out):
        raise ValueError(f"sequences: a sequence is listed twice in {spec!r}")
    return out


def frame_seed(seed: int, sequence: str, frame: int) -> int:
    """The scene seed of frame index ``frame`` (0, 1, ...) of ``sequence`` in a tree generated with ``seed``."""
    ss = np.random.SeedSequence([int(seed), int(sequence), int(frame), 0xF7A3])
    return int(ss.generate_state(1, np.uint32)[0])


def calib_matrices() -> dict[str, np.ndarray]:
    """The calibration written for every synthetic sequence: ``{"P0".."P3", "Tr": (3, 4) float64}``."""
    out = {k: np.asarray(v, np.float64).reshape(3, 4) for k, v in _CALIB_P.items()}
    out["Tr"] = _CALIB_TR.copy()
    return out


def nominal_poses(num_scans: int, step: float = 1.0) -> np.ndarray:
    """``(num_scans, 3, 4)`` cam0 poses moving ``step`` m forward (cam z) per scan. The synthetic frames are
    independent scenes, so these poses are nominal (single-frame SSC never reads them)."""
    poses = np.tile(np.eye(4)[:3], (num_scans, 1, 1))
    poses[:, 2, 3] = step * np.arange(num_scans)
    return poses


def frame_instances(scene: SyntheticScene, labelset=SEMANTIC_KITTI) -> np.ndarray:
    """The ground-truth instance ids of a frame as ``voxels/NNNNNN.inst`` stores them: one id per object and class.

    A voxel keeps an id when its annotation (``scene.labels_annotated``, what ``.label`` holds) is a thing class of
    ``labelset.thing_ids(optional=True)`` (the eight panoptic things plus pole, traffic-sign, trunk), equals the
    truth (``labels_clean``: a voxel a label fault changed, ``"isolated"``, and the smear of a moving car, which
    no object owns, get 0) and belongs to an object of :attr:`SyntheticScene.instances`. Each ``(object, class)``
    pair becomes its own id, so an id is one class: a bicyclist and its bicycle are two instances (bicyclist,
    bicycle), a traffic sign's plate and pole two (traffic-sign, pole), a tree's trunk one (trunk; its crown is
    stuff). Ids are ``1 .. N`` in the order of ``(scene object id, class)``; invalid voxels keep theirs (like
    ``.label``; the target sets them to 255 and the pipeline drops their ids).

    Returns:
      int32 ``(X, Y, Z)``, 0 = no instance. ``ValueError`` if a frame had more than 65535 instances (uint16).
    """
    lab = np.asarray(scene.labels_annotated)
    keep = (scene.instances > 0) & np.isin(lab, labelset.thing_ids(optional=True)) & (lab == scene.labels_clean)
    key = scene.instances[keep].astype(np.int64) * 256 + lab[keep]
    uniq, dense = np.unique(key, return_inverse=True)
    if uniq.size > 0xFFFF:
        raise ValueError(f"scene (seed {scene.seed}): {uniq.size} instances do not fit a uint16 .inst file")
    out = np.zeros(lab.shape, np.int32)
    out[keep] = dense.reshape(-1) + 1
    return out


def save_frame(layout, seq: str, frame: str, scene: SyntheticScene, faults: bool, *, ground_truth: bool = True) -> None:
    """Write one frame through the official writers (``semantickitti.SemanticKittiLayout.write_frame``):
    ``voxels/FRAME.{bin,label,invalid,occluded,inst}``, ``velodyne/FRAME.bin``, and with ``faults`` the side file
    ``voxels/FRAME.faults.npz`` (bool ``smear``, ``isolated`` of shape ``(X, Y, Z)``). ``.label`` holds raw ids
    (learning_map_inv) of ``scene.labels_annotated``, ``.inst`` the instance ids of :func:`frame_instances`
    (uint16, :func:`voxdet_jax.data.semantickitti.write_instances`). Without ``ground_truth`` only
    ``voxels/FRAME.bin`` and the velodyne scan are written (what a test sequence of the public dataset holds)."""
    if not ground_truth:
        layout.write_frame(seq, frame, occupancy=scene.occupancy, points=scene.points)
        return
    layout.write_frame(
        seq,
        frame,
        raw_label=learning_to_raw(scene.labels_annotated),
        invalid=scene.invalid,
        occupancy=scene.occupancy,
        occluded=scene.occluded,
        points=scene.points,
        instances=frame_instances(scene),
    )
    if faults:
        path = layout.voxel_path(seq, frame, "faults.npz")
        with open(path, "wb") as f:
            np.savez_compressed(f, **{k: scene.fault_masks[k] for k in FAULT_NAMES})


def write_sequences(
    out_dir: str | os.PathLike,
    spec: str = "00:8,08:2",
    seed: int = 0,
    faults: bool = False,
    progress: bool = True,
    *,
    overwrite: bool = False,
    camera: bool = False,
    image_size: tuple[int, int] = (1241, 376),
    **scene_kwargs,
) -> dict:
    """Write a complete SemanticKITTI-layout tree of synthetic frames, atomically.

    Layout: ``OUT/sequences/SS/{calib.txt, poses.txt, voxels/NNNNNN.{bin,label,invalid,occluded,inst},
    velodyne/NNNNNN.bin}`` with labelled frames every 5th scan id (000000, 000005, ...). ``.inst`` (not in the
    SemanticKITTI release) is the frame's ground-truth instance ids, uint16 little-endian per voxel in ``.label``'s
    order, 0 = none, one id per object and class (:func:`frame_instances`; read with
    :func:`voxdet_jax.data.semantickitti.read_instances`). With ``faults``
    also ``voxels/NNNNNN.faults.npz`` holding bool arrays ``smear`` and ``isolated`` of shape ``(X, Y, Z)``
    (read them with :func:`load_fault_masks`). ``.label`` is uint16 raw ids (through the inverse learning map)
    of the annotation (truth + faults, invalid not applied, like the real files); ``.bin``/``.invalid``/
    ``.occluded`` are bit-packed, first voxel in the MSB (spec §1.3); ``velodyne`` exists only for the labelled
    scans; ``poses.txt`` has one nominal line per scan ``0 .. 5*(N-1)``. Frame ``f`` of sequence ``SS`` is
    ``generate_scene(frame_seed(seed, SS, f))``, so trees are reproducible frame by frame. The test sequences
    11..21 (``semantickitti.SPLITS["test"]``) get what the public test set holds: ``voxels/NNNNNN.bin``,
    ``velodyne``, ``calib.txt`` and ``poses.txt``, no ground truth (no ``.label``/``.invalid``/``.occluded``/
    ``.faults.npz``), so ``predict --submission`` on them writes a zip the official validator accepts.

    With ``camera`` every frame also gets the left colour camera of
    :func:`voxdet_jax.data.synthetic_camera.render_camera` (its rig seeded by the scene's own seed,
    :func:`~voxdet_jax.data.synthetic_camera.camera_rng`): ``sequences/SS/image_2/NNNNNN.png`` (RGB uint8,
    ``image_size``), the stereo-like depth ``depth/sequences/SS/NNNNNN.npy`` (float32 metres, 0 = none; the
    official layout's ``stereo_depth_root`` is ``OUT/depth``) and, for labelled sequences, the per-point labels
    ``sequences/SS/labels/NNNNNN.label`` (uint32 raw semantic id | instance << 16, the depth pretraining's
    segmentation targets); ``calib.txt`` holds :func:`~voxdet_jax.data.synthetic_camera.camera_calib` of
    ``image_size`` (for 1241 x 376 exactly the LiDAR tree's). The LiDAR files are the same as without ``camera``.

    Args:
      out_dir: output root (built in a temporary sibling and renamed, ``io_utils.atomic_directory``).
      spec: ``"SS:N,..."`` sequences and their number of labelled frames.
      seed: base seed. faults: inject label faults. progress: tqdm progress bar.
      overwrite: replace an existing non-empty ``out_dir`` (else ``FileExistsError``).
      camera: also write the camera files (above). image_size: their ``(W, H)``.
      **scene_kwargs: forwarded to :func:`generate_scene` (e.g. ``grid_shape``).

    Returns:
      ``{"frames": int, "seconds_per_scene": float (generation only), "out": str}``; with ``camera`` also
      ``"seconds_per_render"`` (camera rendering only).
    """
    from tqdm.auto import tqdm

    from voxdet_jax.data.semantickitti import SPLITS, SemanticKittiLayout, write_calib, write_poses
    from voxdet_jax.io_utils import atomic_directory

    seqs = parse_sequence_spec(spec)
    total = sum(n for _, n in seqs)
    gen_time = 0.0
    shape = tuple(scene_kwargs.get("grid_shape", GRID_SHAPE))
    if camera:
        from voxdet_jax.data import synthetic_camera as cam

        calib = cam.camera_calib(image_size)  # checks image_size before anything is written
    else:
        calib = calib_matrices()
    render_time = 0.0
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        layout = SemanticKittiLayout(tmp, grid_shape=shape)
        bar = tqdm(total=total, desc="synth", unit="frame", disable=not progress)
        for name, count in seqs:
            write_calib(layout.calib_path(name), calib)
            write_poses(layout.poses_path(name), nominal_poses(5 * (count - 1) + 1))
            for f in range(count):
                t0 = time.perf_counter()
                scene = generate_scene(frame_seed(seed, name, f), faults=faults, **scene_kwargs)
                gen_time += time.perf_counter() - t0
                ground_truth = name not in SPLITS["test"]
                save_frame(layout, name, f"{5 * f:06d}", scene, faults, ground_truth=ground_truth)
                if camera:
                    t0 = time.perf_counter()
                    frame_camera = cam.render_camera(scene, calib=calib, image_size=image_size,
                                                     rng=cam.camera_rng(scene.seed))  # fmt: skip
                    render_time += time.perf_counter() - t0
                    cam.save_camera_frame(layout, name, f"{5 * f:06d}", scene, frame_camera, ground_truth=ground_truth)
                bar.update(1)
        bar.close()
    info = {"frames": total, "seconds_per_scene": gen_time / max(1, total), "out": str(out_dir)}
    if camera:
        info["seconds_per_render"] = render_time / max(1, total)
    return info


def load_fault_masks(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a ``voxels/NNNNNN.faults.npz`` side file -> ``{"smear": bool (X,Y,Z), "isolated": ...}``.

    A missing mask, an unreadable archive or one holding Python objects (refused for safety) raise ``ValueError``
    naming the file (:func:`voxdet_jax.data.npfile.load_npz`)."""
    from voxdet_jax.data.npfile import load_npz

    masks = load_npz(path, "fault mask", keys=FAULT_NAMES)
    return {k: v.astype(bool) for k, v in masks.items()}


def iter_scenes(seeds: Iterable[int], **kwargs):
    """Yield :func:`generate_scene` for each seed (an in-memory source for notebooks / pipelines)."""
    for s in seeds:
        yield generate_scene(int(s), **kwargs)
