"""Ray-cast range sensors on the cave's distance field: a 360-degree lidar and a restricted-FOV depth camera.

Sphere tracing (march each ray by the distance-field value, a lower bound on
the distance to the surface, so a ray never crosses a wall): every segment
from the sensor to a returned point is free space, and a point is either on
the surface (a hit) or at the maximum range (the boundary of what was seen;
the paper's points "between free space and either obstacles or unknown
space"). Vectorised in JAX over all rays and the capsules near the sensor
(selected with a k-d tree, padded to a power of two so that only a few shapes
ever compile).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .cave import SEGMENT, Cave, sdf_local

HIT_TOL = 1e-3  # m: a ray stops when the distance bound falls below this


@dataclass(frozen=True)
class RangeSensor:
    """A range sensor: unit ray directions in the body's yaw frame, its range and rate.

    ``directions``: (N, 3) unit vectors (x forward, z up; only the vehicle's
    yaw rotates them: the paper's lidar is gimballed level); ``max_range`` in
    m; ``rate`` in Hz.
    """

    directions: np.ndarray
    max_range: float
    rate: float

    @property
    def count(self) -> int:
        return len(self.directions)


def lidar(azimuths: int = 360, elevations: int = 16, fov_deg: float = 150.0, max_range: float = 15.0,
          rate: float = 10.0) -> RangeSensor:
    """360-degree spinning lidar: ``azimuths`` x ``elevations`` rays (elevations spread over ``fov_deg``),
    plus one ray straight up and one straight down (the floor and ceiling next to the vehicle)."""
    az = np.linspace(0, 2 * np.pi, azimuths, endpoint=False)
    el = np.deg2rad(np.linspace(-fov_deg / 2, fov_deg / 2, elevations))
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    return RangeSensor(np.r_[d, [[0, 0, 1.0], [0, 0, -1.0]]], float(max_range), float(rate))


def depth_camera(width: int = 96, height: int = 64, hfov_deg: float = 87.0, vfov_deg: float = 58.0,
                 max_range: float = 10.0, rate: float = 10.0) -> RangeSensor:
    """Restricted field of view (Intel RealSense D435-like: 87 x 58 degrees, 10 m), looking forward."""
    u = np.tan(np.deg2rad(hfov_deg / 2)) * np.linspace(-1, 1, width)
    v = np.tan(np.deg2rad(vfov_deg / 2)) * np.linspace(-1, 1, height)
    U, V = np.meshgrid(u, v, indexing="ij")
    d = np.stack([np.ones_like(U), -U, V], -1).reshape(-1, 3)
    return RangeSensor(d / np.linalg.norm(d, axis=1, keepdims=True), float(max_range), float(rate))


@partial(jax.jit, static_argnames=("iterations",))
def _march2d(origin, dirs, a, b, r, rocks, max_range, iterations: int = 2048):
    """(2-D ray lengths (M,), converged (M,)) in the cave's plan view: march on the plan-view distance (the
    capsule and rock terms of the sdf) until within HIT_TOL of a wall or at max_range (grazing rays may stop
    short after ``iterations``: not converged)."""
    P0 = jnp.r_[origin, 0.0]

    def body(carry):
        i, t, _ = carry
        q = P0 + jnp.c_[t[:, None] * dirs, jnp.full((dirs.shape[0], 1), 1.0)]
        d = sdf_local(q, a, b, r, rocks, jnp.inf, xp=jnp)
        active = (d > HIT_TOL) & (t < max_range)
        return i + 1, jnp.where(active, jnp.minimum(t + d, max_range), t), jnp.any(active)

    _, t, _ = jax.lax.while_loop(lambda c: (c[0] < iterations) & c[2], body,
                                 (0, jnp.zeros(dirs.shape[0]), jnp.array(True)))
    q = P0 + jnp.c_[t[:, None] * dirs, jnp.full((dirs.shape[0], 1), 1.0)]
    return t, (sdf_local(q, a, b, r, rocks, jnp.inf, xp=jnp) <= HIT_TOL) | (t >= max_range)


def _pad(n: int) -> int:
    return max(16, 1 << int(np.ceil(np.log2(max(n, 1)))))


class Scanner:
    """Scans ``cave`` with ``sensor``: ``points, hit = scanner(position, yaw)``.

    The walls are vertical, so a 3-D ray's hit is where its plan-view ray leaves the plan-view free region
    (length t2 / |d_xy|), unless it meets the floor or ceiling first: rays that share a horizontal direction
    (a lidar's channels, a camera's column) share one 2-D march.
    """

    def __init__(self, cave: Cave, sensor: RangeSensor):
        self.cave, self.sensor = cave, sensor
        self._tree = cave.tree()
        self._reach = sensor.max_range + 0.5 * SEGMENT + cave.r_max
        d = sensor.directions
        c = np.hypot(d[:, 0], d[:, 1])
        self._c, self._dz = c, d[:, 2]
        az = np.round(np.arctan2(d[:, 1], d[:, 0]), 9)
        az[c < 1e-9] = 0.0
        self._az, self._inv = np.unique(az, return_inverse=True)

    def __call__(self, position: np.ndarray, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3) in the world frame, hit (N,) bool: True on the surface, False at max range or where
        the march stopped short of the surface (``last_converged`` False: a free point, not an obstacle)."""
        position = np.asarray(position, float)
        cave, R = self.cave, self.sensor.max_range
        idx = np.asarray(self._tree.query_ball_point(position[:2], self._reach), int)
        if len(idx) == 0:
            idx = np.array([int(self._tree.query(position[:2])[1])])
        sel = np.r_[idx, np.full(_pad(len(idx)) - len(idx), idx[0])]
        rocks = cave.rocks
        near = np.linalg.norm(rocks[:, :2] - position[:2], axis=1) < R + rocks[:, 2] + 1 if len(rocks) else []
        rk = rocks[near] if len(rocks) and np.any(near) else np.array([[1e6, 1e6, 0.0]])
        rk = np.r_[rk, np.repeat(rk[:1], _pad(len(rk)) - len(rk), axis=0)]
        az = self._az + yaw
        dirs2 = np.c_[np.cos(az), np.sin(az)]
        args = (position[:2], dirs2, cave.a[sel], cave.b[sel], cave.r[sel], rk)
        t2, ok2 = (np.asarray(v) for v in _march2d(*(jnp.asarray(v) for v in args), R))
        c, dz = self._c, self._dz
        ok = ok2[self._inv] | (c <= 1e-9)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_wall = np.where(c > 1e-9, t2[self._inv] / c, np.inf)
            t_wall = np.where((c > 1e-9) & (t2[self._inv] >= R), np.inf, t_wall)  # the plan-view ray saw nothing
            t_slab = np.where(dz > 1e-12, (cave.height - position[2]) / dz,
                              np.where(dz < -1e-12, position[2] / -dz, np.inf))
        t = np.minimum(np.minimum(t_wall, t_slab), R)
        ok = ok | (t_slab <= t_wall)  # ended on the floor or ceiling (exact)
        ca, sa = np.cos(yaw), np.sin(yaw)
        d = self.sensor.directions @ np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1.0]]).T
        self.last_converged = ok
        return position + t[:, None] * d, (t < R - 1e-9) & ok
