"""A procedural, seeded cave as a signed distance field (the world of Sec. VII-D, Figs. 26, 32).

The cave is a 2-D network of tunnels extruded between a flat floor (z = 0) and
ceiling (z = ``height``): a winding main route from the entrance (x = 0) to
the exit (x = ``size[0]``), side pockets that taper to dead ends of width
``2 * r_pocket_end``, and rock protrusions (vertical cylinders) on the walls.
Each tunnel is a chain of short capsules (segments with a radius each), so
the free space is

    F = (union_j C_j  minus  union_k R_k)  cap  {0 < z < height}

and its distance field

    sdf(p) = min( max_j (r_j - |xy - seg_j|),  min_k (|xy - c_k| - rr_k),  z,  height - z )

(> 0 in free space). Every term is exact for its piece and max/min of
distances to the complements bound the distance to the complement of the
union/intersection from below, so ``sdf`` is a 1-Lipschitz lower bound on the
true distance to the surface (exact away from capsule joints): sphere
tracing on it never passes through a wall, and a positive minimum of it
along a flight is a conservative clearance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

SEGMENT = 2.0  # capsule length along a tunnel, m


@dataclass(frozen=True)
class Cave:
    """Capsules (a, b, r), rocks (c, rr), height, box size, the start pose and the exit.

    ``a``, ``b``: (S, 2) segment ends; ``r``: (S,) radii; ``rocks``: (K, 3)
    rows (cx, cy, radius); ``size``: (2,) the explored box [0, Lx] x [0, Ly];
    ``start``: (3,) a free point at the entrance; ``exit``: (2,) the exit's
    centre; ``seed``: the generator's seed.
    """

    a: np.ndarray
    b: np.ndarray
    r: np.ndarray
    rocks: np.ndarray
    height: float
    size: np.ndarray
    start: np.ndarray
    exit: np.ndarray
    seed: int

    @property
    def r_max(self) -> float:
        return float(self.r.max())

    def tree(self) -> cKDTree:
        """k-d tree of the capsule midpoints (selecting the capsules near a sensor)."""
        return cKDTree(0.5 * (self.a + self.b))

    def sdf(self, P: np.ndarray) -> np.ndarray:
        """Signed distance (lower bound, > 0 inside) at points P (..., 3), exact per piece; NumPy, chunked."""
        P = np.asarray(P, float)
        flat = P.reshape(-1, 3)
        out = np.empty(len(flat))
        tree, reach = self.tree(), 0.5 * SEGMENT + self.r_max
        for s in range(0, len(flat), 4096):
            q = flat[s:s + 4096]
            idx = np.unique(np.concatenate([np.asarray(i, int) for i in
                                            tree.query_ball_point(q[:, :2], reach + 1e-9)] + [np.zeros(0, int)]))
            out[s:s + 4096] = sdf_local(q, self.a[idx], self.b[idx], self.r[idx], self.rocks, self.height)
        return out.reshape(P.shape[:-1])

    def clearance(self, p: np.ndarray, directions: int = 2000, reach: float = 1.0, tol: float = 1e-3) -> float:
        """The distance from free point p to the solid, up to ``reach``: along ``directions`` rays (a Fibonacci
        sphere), the first solid point by bisection on the sign of sdf (the sign is exact even where the
        value is only a lower bound). Accurate to ``tol`` plus the angular gap; an upper bound on the true
        distance where the rays miss the nearest solid point, so it is taken together with sdf(p) <= it."""
        i = np.arange(directions) + 0.5
        phi = np.arccos(1 - 2 * i / directions)
        th = np.pi * (1 + 5 ** 0.5) * i
        u = np.c_[np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)]
        lo = np.full(directions, max(float(self.sdf(np.asarray(p)[None])[0]), 0.0))
        hi = np.full(directions, reach)
        solid_far = self.sdf(p + hi[:, None] * u) <= 0
        hi = np.where(solid_far, hi, np.inf)
        steps = np.linspace(0, 1, 41)[1:]
        for r in steps * reach:  # coarse scan for the first solid sample on each ray
            hit = np.isfinite(hi) & (hi > r) & (self.sdf(p + r * u) <= 0)
            hi = np.where(hit, r, hi)
        fin = np.isfinite(hi)
        lo_f, hi_f = np.maximum(hi[fin] - reach / 40, lo[fin]), hi[fin]
        while np.any(hi_f - lo_f > tol):
            mid = 0.5 * (lo_f + hi_f)
            solid = self.sdf(p + mid[:, None] * u[fin]) <= 0
            hi_f, lo_f = np.where(solid, mid, hi_f), np.where(solid, lo_f, mid)
        return float(hi_f.min()) if fin.any() else max(reach, float(lo[0]))

    def free_mask(self, res: float = 0.5, z: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mask, xs, ys): which cells of a grid over the box (centres xs, ys) are free at height z
        (default mid-height); the denominator of the explored fraction."""
        xs = np.arange(res / 2, self.size[0], res)
        ys = np.arange(res / 2, self.size[1], res)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        zz = self.height / 2 if z is None else z
        return self.sdf(np.stack([X, Y, np.full_like(X, zz)], -1)) > 0, xs, ys


def sdf_local(P, a, b, r, rocks, height, xp=np):
    """sdf (module docstring) at P (B, 3) against the capsules (a, b, r) and rocks given; ``xp`` NumPy or
    jax.numpy. No capsule: -1 (solid)."""
    q = P[:, None, :2]
    ab = b - a
    t = xp.clip(xp.sum((q - a) * ab, -1) / xp.maximum(xp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    d = xp.sqrt(xp.sum((q - a - t[..., None] * ab) ** 2, -1))
    inside = xp.max(r - d, axis=1) if a.shape[0] else -xp.ones(P.shape[0])
    if rocks.shape[0]:
        rock = xp.min(xp.sqrt(xp.sum((q - rocks[:, :2]) ** 2, -1)) - rocks[:, 2], axis=1)
        inside = xp.minimum(inside, rock)
    return xp.minimum(inside, xp.minimum(P[:, 2], height - P[:, 2]))


def _smooth_noise(rng, n: int, scale: int) -> np.ndarray:
    """A smooth random signal of n samples in [-1, 1] (cubic interpolation of knots every ``scale``)."""
    from scipy.interpolate import CubicSpline

    k = max(2, n // scale + 2)
    knots = rng.uniform(-1, 1, k)
    return np.clip(CubicSpline(np.linspace(0, n, k), knots)(np.arange(n)), -1, 1)


def _route(rng, start, end, lanes: int, lx: float, ly: float, margin: float) -> np.ndarray:
    """A winding polyline from start to end: a serpentine over ``lanes`` lanes across y, with noise."""
    ys = np.linspace(margin, ly - margin, lanes)
    pts = [start]
    for i, y in enumerate(ys):
        xa, xb = (margin, lx - margin) if i % 2 == 0 else (lx - margin, margin)
        if i == 0:
            xa = start[0] + margin
        pts += [np.array([xa, y]), np.array([xb, y])]
    pts.append(end)
    pts = np.array(pts)
    # resample to SEGMENT and add a smooth lateral wiggle
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    ss = np.arange(0, s[-1], SEGMENT)
    path = np.c_[np.interp(ss, s, pts[:, 0]), np.interp(ss, s, pts[:, 1])]
    tangent = np.gradient(path, axis=0)
    normal = np.c_[-tangent[:, 1], tangent[:, 0]] / np.maximum(np.linalg.norm(tangent, axis=1), 1e-9)[:, None]
    wiggle = 0.35 * (ly - 2 * margin) / max(lanes - 1, 1) * _smooth_noise(rng, len(path), 12)
    wiggle[:3] = 0.0
    wiggle[-3:] = 0.0
    out = path + normal * wiggle[:, None]
    lo, hi = np.array([0.5 * margin, 0.5 * margin]), np.array([lx - 0.5 * margin, ly - 0.5 * margin])
    out[3:-3] = np.clip(out[3:-3], lo, hi)  # keep the turns inside the box (entrance and exit excepted)
    return out


def generate(seed: int = 0, small: bool = False) -> Cave:
    """The full cave (240 m x 460 m x 3 m, seeded) or its small CI variant (40 m x 60 m).

    Main route: entrance at x = 0, exit at x = Lx, radius varying smoothly in
    [r_min, r_max] (narrowest 0.6 m radius on the route); side pockets every
    ~40 m of route (~25 m on the small cave), tapering to width 0.5 m at their dead ends; rocks
    on the walls leave at least 1.2 m of passage. The start: 1 m into the box on
    the entrance's line, or, where the route's wiggle already moves it there
    (seed 1 of the full cave: 1.5 m into rock), the route's first point 1 m in.
    """
    rng = np.random.default_rng(seed)
    if small:
        lx, ly, lanes, margin, r_lo, r_hi, pocket_every, pocket_len = 40.0, 60.0, 3, 8.0, 0.9, 4.0, 25.0, (8, 14)
    else:
        lx, ly, lanes, margin, r_lo, r_hi, pocket_every, pocket_len = 240.0, 460.0, 9, 12.0, 0.6, 6.0, 40.0, (10, 30)
    start, end = np.array([0.0, margin]), np.array([lx, ly - margin if lanes % 2 else margin])
    path = _route(rng, start - np.array([6.0, 0.0]), end + np.array([6.0, 0.0]), lanes, lx, ly, margin)
    n = len(path)
    radius = r_lo + (r_hi - r_lo) * (0.5 + 0.5 * _smooth_noise(rng, n, 10)) ** 2
    radius[:6] = 1.5
    radius[-6:] = 1.5  # entrance and exit
    A, B, R = [path[:-1]], [path[1:]], [0.5 * (radius[:-1] + radius[1:])]
    rocks = []
    # side pockets
    for i in np.arange(int(pocket_every / SEGMENT), n - 8, int(pocket_every / SEGMENT)):
        i = int(i + rng.integers(-3, 4))
        t = path[i + 1] - path[i - 1]
        t /= np.linalg.norm(t)
        side = rng.choice([-1.0, 1.0])
        ang = np.arctan2(t[1], t[0]) + side * rng.uniform(0.6, 1.3)
        length = rng.uniform(*pocket_len)
        m = int(length / SEGMENT) + 1
        bend = rng.uniform(-0.05, 0.05)
        pts = [path[i]]
        for _ in range(m):
            pts.append(pts[-1] + SEGMENT * np.array([np.cos(ang), np.sin(ang)]))
            ang += bend
        pts = np.array(pts)
        r0 = min(radius[i], 2.5)
        rr = np.linspace(r0, 0.25, len(pts))
        keep = np.all((pts > 1.0) & (pts < [lx - 1.0, ly - 1.0]), axis=1)
        keep = np.cumprod(keep).astype(bool)
        if keep.sum() >= 3:
            A.append(pts[:-1][keep[1:]])
            B.append(pts[1:][keep[1:]])
            R.append(rr[1:][keep[1:]])  # each capsule takes its far end's radius: the tip is 0.5 m wide
    # rock protrusions on the main route's walls where it is wide
    for i in range(8, n - 8, 7):
        if radius[i] < 1.6 or rng.uniform() < 0.4:
            continue
        t = path[i + 1] - path[i - 1]
        nrm = np.array([-t[1], t[0]]) / np.linalg.norm(t)
        rock_r = rng.uniform(0.5, min(1.5, radius[i] - 0.6))
        intrude = min(rng.uniform(0.4, 0.9) * 2 * rock_r, 2 * radius[i] - 1.2)  # >= 1.2 m left
        c = path[i] + rng.choice([-1.0, 1.0]) * nrm * (radius[i] + rock_r - intrude)
        rocks.append([c[0], c[1], rock_r])
    a, b, r = np.concatenate(A), np.concatenate(B), np.concatenate(R)
    rocks_arr = np.array(rocks).reshape(-1, 3)
    cave = Cave(a, b, r, rocks_arr, 3.0, np.array([lx, ly]), np.array([1.0, margin, 1.5]),
                np.array([lx, end[1]]), seed)
    # drop rocks that would block the route's centreline (keep the route passable)
    if len(rocks_arr):
        d = np.linalg.norm(path[None, :, :] - rocks_arr[:, None, :2], axis=-1).min(axis=1)
        cave = Cave(a, b, r, rocks_arr[d > rocks_arr[:, 2] + 0.6], 3.0, cave.size, cave.start, cave.exit, seed)
    if cave.sdf(cave.start[None])[0] < 1.0:  # the route already wiggles at the entrance: start on its centreline
        i = int(np.argmax(path[:, 0] >= 1.0))
        cave = Cave(a, b, r, cave.rocks, 3.0, cave.size, np.array([path[i, 0], path[i, 1], 1.5]), cave.exit, seed)
    return cave
