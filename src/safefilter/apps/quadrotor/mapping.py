"""Mapping with OctoMap (the paper's library, PyPI ``octomap-python``), read back as NumPy voxel grids.

``OctoMapper`` inserts each scan with OctoMap's ray casting (free along every
beam, occupied at a hit; beams at max range only clear space) and rasterises
the leaves in a box into a (nx, ny, nz) int8 grid (UNKNOWN / FREE / OCCUPIED)
for the planner (a 2-D slice at flight height) and for the restricted-FOV
safety envelope (Figs. 33-35). As in the paper, the scans' points are kept,
down-sampled by the map to one point per voxel (the latest hit in it), and
the envelope is those points of the occupied voxels (the surface itself, not
a voxel centre up to 0.22 m behind it) plus the centres of the frontier
voxels (free with an unknown 6-neighbour), with a free bubble assumed
around the start.
"""

from __future__ import annotations

import numpy as np

UNKNOWN, FREE, OCCUPIED = 0, 1, 2


def _octomap():
    try:
        import octomap
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise ImportError("the quadrotor app maps with OctoMap: pip install 'safefilter[quadrotor]' "
                          "(PyPI octomap-python)") from e
    return octomap


class OctoMapper:
    """An OcTree of resolution ``res`` (m) with NumPy read-back."""

    def __init__(self, res: float = 0.25, keep_points: bool = False):
        self.res = float(res)
        self.tree = _octomap().OcTree(self.res)
        self.keep_points = keep_points  # the FOV envelope's surface points; the lidar mode does not need them
        self.surface: dict[int, tuple] = {}  # voxel key -> the latest scan point in it (one point per voxel)

    def keys(self, points: np.ndarray) -> np.ndarray:
        """One int64 per voxel (floor(x / res), the voxels of OctoMap's keys), for the surface-point table."""
        k = np.floor(np.asarray(points, float) / self.res).astype(np.int64) + (1 << 20)
        return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]

    def insert(self, points: np.ndarray, origin: np.ndarray, max_range: float) -> None:
        """Insert a scan with OctoMap's ray casting: free along every beam, occupied at its end unless the
        beam reached ``max_range`` (OctoMap's maxrange truncation: those ends stay unknown). With
        ``keep_points`` the hits are kept, one per voxel (the latest)."""
        points = np.ascontiguousarray(points, float)
        origin = np.asarray(origin, float)
        self.tree.insertPointCloud(points, origin, maxrange=float(max_range) - 1e-3)
        if not self.keep_points:
            return
        hits = points[np.linalg.norm(points - origin, axis=1) < float(max_range) - 1e-3]
        self.surface.update(zip(self.keys(hits).tolist(), map(tuple, hits.tolist())))

    def free_bubble(self, centre: np.ndarray, radius: float) -> None:
        """Assume the ball around ``centre`` free (Fig. 33: the start of restricted-FOV mapping)."""
        r = int(np.ceil(radius / self.res))
        g = np.arange(-r, r + 1)
        I, J, K = np.meshgrid(g, g, g, indexing="ij")
        offs = np.c_[I.ravel(), J.ravel(), K.ravel()]
        base = np.floor(np.asarray(centre) / self.res).astype(int)
        cells = (base + offs + 0.5) * self.res
        for c in cells[np.linalg.norm(cells - centre, axis=1) <= radius]:
            self.tree.updateNode(c, False, lazy_eval=True)
        self.tree.updateInnerOccupancy()

    def grid(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(grid (nx, ny, nz) int8 of UNKNOWN/FREE/OCCUPIED, origin (3,)) for the box [lo, hi] snapped to voxels."""
        res = self.res
        k0 = np.floor(np.asarray(lo) / res).astype(int)
        k1 = np.ceil(np.asarray(hi) / res).astype(int)
        shape = tuple(k1 - k0)
        out = np.zeros(shape, np.int8)
        origin = k0 * res
        tree = self.tree
        cs, ss, occ = [], [], []  # the leaves, gathered first: the per-leaf Python work is the cost
        for it in tree.begin_leafs_bbx(origin + 1e-6, k1 * res - 1e-6):
            cs.append(it.getCoordinate())
            ss.append(it.getSize())
            occ.append(tree.isNodeOccupied(it))
        if not cs:
            return out, origin
        c, s, val = np.array(cs), np.array(ss), np.where(occ, OCCUPIED, FREE).astype(np.int8)
        n = np.maximum(np.round(s / res).astype(int), 1)
        a = np.floor((c - 0.5 * s[:, None] - origin) / res + 1e-6).astype(int)
        one = (n == 1) & np.all((a >= 0) & (a < shape), axis=1)  # finest voxels: one fancy-indexed write
        out[a[one, 0], a[one, 1], a[one, 2]] = val[one]
        for ai, ni, vi in zip(a[~one], n[~one], val[~one]):  # pruned (larger) leaves: boxes
            lo_, hi_ = np.maximum(ai, 0), np.minimum(ai + ni, shape)
            if np.all(hi_ > lo_):
                out[lo_[0]:hi_[0], lo_[1]:hi_[1], lo_[2]:hi_[2]] = vi
        return out, origin


def frontier_mask(grid: np.ndarray) -> np.ndarray:
    """FREE voxels with an UNKNOWN 6-neighbour (the box's own border is not a frontier)."""
    unk = grid == UNKNOWN
    nb = np.zeros_like(unk)
    for ax in range(grid.ndim):
        for sh in (1, -1):
            r = np.roll(unk, sh, axis=ax)
            idx = [slice(None)] * grid.ndim
            idx[ax] = 0 if sh == 1 else -1
            r[tuple(idx)] = False
            nb |= r
    return (grid == FREE) & nb


def envelope_points(mapper: OctoMapper, centre: np.ndarray, half: np.ndarray, count: int,
                    z_range: tuple[float, float] | None = None) -> np.ndarray:
    """The restricted-FOV safety envelope (Figs. 33-35) in the box centre +- half: the kept scan point of each
    occupied voxel (its centre if none was kept) and the centres of the frontier voxels and of the free voxels
    on the box's faces; the ``count`` nearest to ``centre`` (padded by repetition). ``z_range`` clips the box."""
    lo, hi = centre - half, centre + half
    if z_range is not None:
        lo[2], hi[2] = max(lo[2], z_range[0]), min(hi[2], z_range[1])
    g, origin = mapper.grid(lo, hi)
    occ = g == OCCUPIED
    mask = frontier_mask(g)
    # the box's faces bound what was looked at: unknown beyond them, so free voxels on the faces count too
    face = np.zeros_like(mask)
    face[[0, -1], :, :] = True
    face[:, [0, -1], :] = True
    mask |= face & (g == FREE)
    surf = (np.argwhere(occ) + 0.5) * mapper.res + origin  # occupied voxels: their kept scan point if any
    kept = [mapper.surface.get(k) for k in mapper.keys(surf).tolist()]
    surf = np.array([c if q is None else q for c, q in zip(surf.tolist(), kept)]).reshape(-1, 3)
    pts = np.r_[surf, (np.argwhere(mask) + 0.5) * mapper.res + origin]
    if len(pts) == 0:
        pts = centre[None] + np.array([[half[0], 0, 0]])
    d = np.linalg.norm(pts - centre, axis=1)
    order = np.argsort(d)[:count]
    pts = pts[order]
    if len(pts) < count:
        pts = np.r_[pts, np.repeat(pts[:1], count - len(pts), axis=0)]
    return pts
