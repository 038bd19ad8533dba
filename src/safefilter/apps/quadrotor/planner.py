"""Exploration planner (Sec. VII-D, Fig. 27): frontier clusters, graph search on the map, spline look-ahead.

* The map is read from OctoMap as a 2-D grid at flight height (cave height is
  constant, ~3 m): OCCUPIED where any voxel of the band around the flight
  height is occupied, FREE where the flight-height voxel is free. A persistent
  grid over the cave's box is refreshed in a window around the vehicle.
* Frontier cells: FREE cells inside the box with an UNKNOWN 4-neighbour,
  clustered (8-connected, scipy.ndimage.label); clusters under
  ``min_cluster`` cells are noise.
* Global plan: shortest paths on the FREE cells with clearance (8-connected,
  cost = length x (1 + wall penalty)) from the vehicle to every cluster at
  once (scipy.sparse.csgraph.dijkstra: A* towards many goals at once is
  Dijkstra); the goal minimises path length - ``w_size`` sqrt(cluster area),
  which favours large close clusters (the paper's heuristic). The clearance
  adapts: cells with at least ``clearance`` are preferred, cells down to the
  vehicle's need ``clearance_min`` (the filter keeps Delta_h from the points
  itself) are walkable at a high cost, so a 1.2 m narrowing (diagonal to the
  grid, wall voxels inflated) stays open; a goal cell needs
  ``goal_clearance``. A start cell inside the inflated walls is replaced by
  the nearest walkable cell. Small frontier clusters in narrow places (a
  tapering pocket's tip, seen from its mouth) are goals only when nothing
  else is left. A failed plan first retries the abandoned goals
  (each once), then lifts the blocked bottlenecks (each once); the cave
  counts as explored only after ``patience`` failed plans in a row.
* Open frontiers: a frontier cell past which the sensor's last look saw free
  space go on (``observe``: rays that left the plan-view band there and went
  ``open_beyond`` m further, or ended at max range) is not the unseen tip of
  a tapering pocket: its cluster is a goal before the last-resort ones,
  however small and narrow (a 1.1 m stretch of the main route looked like a
  pocket tip from 6 m: the third cave's top fifth was never reached), and
  like them is reached within ``reached_last`` and looked at first when just
  short of it (a narrow bend's frontier: run Q's fix).
* Peeks (``peek_near`` > 0, 6 m by default): an ordinary goal near the vehicle whose
  cluster shrinks to a pocket tip's size is still approached for a few plans,
  once per place, without blocks (``Planner._peek``): a passage turning a
  corner and a tapering pocket look alike from 5 m.
* Local plan: a smoothing spline through the path; the look-ahead point
  ``lookahead`` m ahead of the vehicle's closest point on it gives
  V_des = (target - p) / t_lookahead, capped at V_MAX (5 m/s, the paper's cap),
  plus an altitude hold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.interpolate import splev, splprep
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from .mapping import FREE, OCCUPIED, UNKNOWN, OctoMapper
from .safety import V_MAX


@dataclass(frozen=True)
class PlannerConfig:
    """Grid resolution (m), window half-size (m), preferred and least clearance (m) with the extra cost factor
    of path below the preferred one, a goal's least clearance (m), the clearance a goal should have
    (``goal_pref``; below it a goal costs up to ``narrow_goal_cost`` m more, and a cluster of fewer than
    ``tiny_cluster`` cells with no cell that wide is skipped: the frontier at the end of a tapering pocket),
    the speed cap by passage width ``v_narrow = (c0, c1, f0)`` (V_MAX x a ramp from f0 at clearance c0 to 1
    at c1 along the look-ahead), the bottleneck blocked when a goal is given up (the narrowest path cell
    within ``block_ahead`` m, cells within ``block_radius`` m of it), least frontier cluster (cells), failed plans before "explored", goal weights
    and hysteresis (m), look-ahead."""

    res: float = 0.25
    window: float = 45.0
    clearance: float = 0.45
    clearance_min: float = 0.25
    narrow_cost: float = 6.0
    goal_clearance: float = 0.35
    goal_pref: float = 0.6
    narrow_goal_cost: float = 30.0
    tiny_cluster: int = 8
    v_narrow: tuple = (0.2, 1.0, 0.25)
    block_ahead: float = 4.0
    block_radius: float = 0.75
    min_cluster: int = 3
    patience: int = 5
    w_size: float = 3.0
    lookahead: float = 4.0
    t_lookahead: float = 0.8
    z_fly: float = 1.5
    k_z: float = 1.5
    reached: float = 1.5
    reached_last: float = 0.5  # a last-resort goal is reached nearer: 2 m short of a bend's corner sees nothing past it
    look_near: float = 3.0  # a last-resort goal this near (m) comes first: the vehicle just stopped short of it
    visits: int = 2  # a frontier goal reached this often (within 1 m) is not chosen again
    hysteresis: float = 8.0
    frontier_at_vehicle: bool = False  # depth camera: a cluster touching the vehicle is a goal through its far cells
    small_clusters_last: bool = False  # depth camera: clusters under min_cluster are goals when nothing else is left
    open_beyond: float = 3.0  # rays went on this far (m) past a frontier: open, a goal before the last-resort ones
    peek_near: float = 6.0  # an ordinary goal this near (m) that shrinks to a pocket tip's size is looked at (a
    # peek); 0: no peeks (they took the second cave from 66 to 96 %; docs/quadrotor.md)
    peek_reach: float = 3.0  # a peek follows its frontier this far (m) from where it started, no further
    peek_plans: int = 6  # a peek lasts this many plans at most (plan_period 1 s: about 6 s)


class Planner:
    """Frontier exploration on a 2-D projection of the OctoMap of the box [0, size]."""

    def __init__(self, mapper: OctoMapper, size: np.ndarray, cfg: PlannerConfig = PlannerConfig()):
        self.mapper, self.cfg = mapper, cfg
        self.size = np.asarray(size, float)
        self.pad = 8.0  # the map extends a little past the box (entrance, exit)
        n = np.ceil((self.size + 2 * self.pad) / cfg.res).astype(int)
        self.grid = np.zeros(tuple(n), np.int8)
        self.origin = -self.pad * np.ones(2)
        self.path = None  # (M, 2) smoothed path
        self.goal = None
        self.radius = cfg.reached  # the current goal's reached radius (``reached_last`` for a last-resort goal)
        self.done = False
        self.visited: list = []  # goals reached so far
        self.fails = 0
        self.given_up: list = []  # goals abandoned without progress (their surroundings are not chosen again)
        self.retried: list = []  # abandoned goals tried once more (abandoned again: for good)
        self.clear = None  # (clearance grid (m), its first cell) of the last plan's window: the speed cap
        self.blocked: list = []  # bottlenecks where the vehicle got stuck: not walkable any more
        self.lifted: list = []  # blocks lifted once because nothing else could be planned
        self.open = np.zeros(self.grid.shape, bool)  # cells past which the last look saw free space go on (observe)
        self.peek = None  # where the peek in progress started (the goal then), or None
        self.peek_left = 0  # plans the peek in progress may still take
        self.peeked: list = []  # where peeks started: one per place
        self.rejected: dict = {}  # the last failed plan: why its frontier clusters were not goals (reason: count)
        self._why: dict = {}  # the same, counted during the plan in progress

    # ------------------------------------------------------------------ map

    def refresh(self, p: np.ndarray) -> None:
        """Re-read the window around p from OctoMap into the 2-D grid."""
        c = self.cfg
        lo = np.r_[np.maximum(p[:2] - c.window, self.origin), c.z_fly - 0.5]
        hi = np.r_[np.minimum(p[:2] + c.window, self.origin + np.array(self.grid.shape) * c.res), c.z_fly + 0.5]
        g3, o3 = self.mapper.grid(lo, hi)
        occ = (g3 == OCCUPIED).any(axis=2)
        free = (g3 == FREE).any(axis=2) & ~occ
        g2 = np.where(occ, OCCUPIED, np.where(free, FREE, UNKNOWN)).astype(np.int8)
        i0 = np.round((o3[:2] - self.origin) / c.res).astype(int)
        i1 = np.minimum(i0 + g2.shape, self.grid.shape)
        i0c = np.maximum(i0, 0)
        self.grid[i0c[0]:i1[0], i0c[1]:i1[1]] = g2[i0c[0] - i0[0]:i1[0] - i0[0], i0c[1] - i0[1]:i1[1] - i0[1]]

    def observe(self, p: np.ndarray, points: np.ndarray, hit: np.ndarray) -> None:
        """Record a scan from p (points (N, 3), hit (N,): False at max range) in plan view.

        The map's plan view is the band z_fly +- 0.5 m: a ray leaves it (above or below) at the plan
        distance d_exit, and the lidar's flattest rays (+-5 degrees) do so 5.7 m out, where the frontier of
        a straight corridor then lies. Per azimuth, the cells to 0.5 m short of the farthest d_exit are not
        open any more; the cell at d_exit is open when that azimuth's rays reached ``open_beyond`` m further
        in plan, or ended at max range inside the band: free space goes on past that frontier."""
        c = self.cfg
        p = np.asarray(p, float)
        q = np.asarray(points, float)
        d = q[:, :2] - p[:2]
        L = np.linalg.norm(d, axis=1)
        keep = L > 1e-6
        d, L, dz, hit = d[keep], L[keep], q[keep, 2] - p[2], np.asarray(hit, bool)[keep]
        if len(L) == 0:
            return
        band = c.z_fly + np.where(dz >= 0, 0.5, -0.5) - p[2]  # height to the band's edge along each ray
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(np.abs(dz) > 1e-12, band / dz, np.inf)
        d_exit = L * np.clip(frac, 0.0, 1.0)
        az = np.round(np.arctan2(d[:, 1], d[:, 0]) / np.deg2rad(0.25)).astype(int)
        bins, inv = np.unique(az, return_inverse=True)
        D = np.zeros(len(bins))
        np.maximum.at(D, inv, d_exit)
        reach = np.zeros(len(bins))
        np.maximum.at(reach, inv, L)
        at_max = np.zeros(len(bins), bool)
        np.logical_or.at(at_max, inv, ~hit & (d_exit >= L - 1e-9))  # max range inside the band
        u = np.zeros((len(bins), 2))
        u[inv] = d / L[:, None]
        n = int(np.ceil(D.max() / (0.5 * c.res))) + 1
        s = np.arange(n) * 0.5 * c.res
        xy = p[:2] + u[:, None, :] * s[None, :, None]
        cleared = self._flat(xy[s[None, :] < (D - 0.5)[:, None]])
        goes_on = at_max | (reach >= D + c.open_beyond)
        opened = self._flat(p[:2] + u[goes_on] * D[goes_on, None])
        self.open.flat[cleared] = False
        self.open.flat[np.setdiff1d(opened, cleared)] = True

    def _flat(self, xy: np.ndarray) -> np.ndarray:
        """Flat indices of the grid cells of the points xy (those inside the grid)."""
        ij = self.cell(xy)
        ok = np.all((ij >= 0) & (ij < self.grid.shape), axis=1)
        return np.ravel_multi_index((ij[ok, 0], ij[ok, 1]), self.grid.shape)

    def cell(self, xy: np.ndarray) -> np.ndarray:
        return np.floor((np.asarray(xy) - self.origin) / self.cfg.res).astype(int)

    def centre(self, ij: np.ndarray) -> np.ndarray:
        return (np.asarray(ij) + 0.5) * self.cfg.res + self.origin

    def frontiers(self) -> np.ndarray:
        """Boolean grid of frontier cells inside the box."""
        g = self.grid
        unk = g == UNKNOWN
        nb = np.zeros_like(unk)
        nb[1:] |= unk[:-1]
        nb[:-1] |= unk[1:]
        nb[:, 1:] |= unk[:, :-1]
        nb[:, :-1] |= unk[:, 1:]
        f = (g == FREE) & nb
        lo, hi = self.cell(np.zeros(2)), self.cell(self.size)
        inside = np.zeros_like(f)
        inside[max(lo[0], 0):hi[0], max(lo[1], 0):hi[1]] = True
        return f & inside

    # ------------------------------------------------------------------ global plan

    def plan(self, p: np.ndarray) -> bool:
        """Choose a frontier cluster and the path to it; False when none is reachable (exploration done)."""
        c = self.cfg
        g = self.grid
        w0 = np.maximum(self.cell(p[:2] - c.window), 0)
        w1 = np.minimum(self.cell(p[:2] + c.window) + 1, g.shape)
        # the window, then the whole map; with a depth camera last clusters whose best cell is at the vehicle,
        # through their cells >= reached away (the camera cone's edges start at the vehicle: that frontier does
        # not vanish by itself; with a 360-degree lidar such a frontier is one the sensor cannot see: skipped)
        # Last, the small narrow clusters (what a tapering pocket's tip looks like, skipped until then): the
        # frontier of a narrow passage of the main route looks the same (the full cave's 1.3 m passage north
        # at (215-222, 55-74) m; skipped for good, the run declared the cave explored at 12.7 %).
        # With ``small_clusters_last`` (depth camera: its frontier at flight height comes in 1-2 cell pieces,
        # 130 of them when the full cave's FOV run declared 12.7 % explored) the clusters under min_cluster too.
        # A last-resort goal within ``look_near`` m (in the window) comes before all others: the full
        # run's lidar stopped 2 m short of the frontier at the 1.3 m main route's 95-degree bend at (14, 286.3)
        # m, left for larger clusters elsewhere, and never came back (one of ~40 last-resort clusters).
        whole = (np.zeros(2, int), np.array(g.shape))
        tries = [(w0, w1, False, 0, c.look_near), (*whole, False, 0, -1.0)]
        if c.frontier_at_vehicle:
            tries.append((*whole, True, 0, -1.0))
        tries.append((*whole, c.frontier_at_vehicle, 1, -1.0))
        if c.small_clusters_last:
            tries.append((*whole, c.frontier_at_vehicle, 2, -1.0))
        self._why = {}
        for w0, w1, near_ok, tier, near in tries:
            sub = g[w0[0]:w1[0], w0[1]:w1[1]]
            res = self._plan_window(p, sub, w0, near_ok, tier, near)
            if res is not None:
                self.path, self.goal, last, peek = res
                self.radius = c.reached_last if last else c.reached
                if peek and self.peek is None:
                    self.peek, self.peek_left = self.goal.copy(), c.peek_plans - 1  # (this plan is the first)
                    self.peeked.append(self.goal.copy())
                elif peek:
                    self.peek_left -= 1
                else:
                    self.peek = None
                self.fails = 0
                return True
        self.path, self.goal, self.peek = None, None, None
        # abandoned goals may be reachable now (map grown, vehicle elsewhere): try each of them once more
        again = [q for q in self.given_up if not any(np.linalg.norm(q - r) < 3.0 for r in self.retried)]
        if again:
            self.retried += again
            self.given_up = [q for q in self.given_up if not any(q is a for a in again)]
            return self.plan(p)
        # a blocked bottleneck may cut off the rest of the cave (the full run declared 67 % "explored" so): lift
        # each block once before a failure counts; one set again at the same place stays for good
        lift = [q for q in self.blocked if not any(np.linalg.norm(q - r) < 1.5 for r in self.lifted)]
        if lift:
            self.lifted += lift
            self.blocked = [q for q in self.blocked if not any(q is a for a in lift)]
            return self.plan(p)
        self.rejected = dict(self._why)
        self.fails += 1
        self.done = self.fails >= c.patience  # nothing reachable, repeatedly: explored
        return False

    def give_up(self, p: np.ndarray) -> None:
        """The vehicle at p made no progress towards the goal: abandon it, and block the bottleneck that stopped
        it (the least-clearance cell of the path within ``block_ahead`` m of p, if narrower than
        ``clearance``): a passage too narrow for the filter's margins is not planned through again. The goal
        is given up (its frontier not chosen again until nothing else is left) only without such a block, or
        with one where a block was set before. A last-resort goal (reached within ``reached_last``) the
        vehicle got within ``reached`` of counts as reached instead: no block, nothing given up."""
        c = self.cfg
        if self.goal is not None and self.radius < c.reached and np.linalg.norm(p[:2] - self.goal) < c.reached:
            # a last-resort goal approached within the usual radius, as near as the filters let the vehicle:
            # arrived (as before reached_last), not stuck; a give-up would also block the passage on its way
            self.visited.append(self.goal.copy())
            self.peek = None
            return
        if self.peek is not None:  # stuck on a peek (a pocket's taper): the peek ends, nothing given up or blocked
            self.peek = None
            return
        block = self._bottleneck(p)
        # the block is what stopped the vehicle: its goal stays a goal, by another way if there is one (runs
        # 16-17 gave up the goal where the main route turns north at (6.4, 95.1) m, after stalling in a 1 m
        # connector towards it: its frontier, the only way on, was then excluded); a block where one was
        # set before did not stop the stalls: then the goal is given up too
        again = block is not None and any(np.linalg.norm(block - q) < 1.5 for q in self.blocked + self.lifted)
        if block is not None:
            self.blocked.append(block)
        if self.goal is not None and (block is None or again):
            self.given_up.append(self.goal.copy())

    def _bottleneck(self, p: np.ndarray):
        """The least-clearance cell of the path within ``block_ahead`` m of p if narrower than ``clearance``, or None."""
        c = self.cfg
        if self.path is None or self.clear is None:
            return None
        clear, w0 = self.clear
        d = np.linalg.norm(self.path - p[:2], axis=1)
        near = self.path[d < c.block_ahead]
        if len(near) == 0:
            return None
        ij = self.cell(near) - w0
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < clear.shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < clear.shape[1])
        if not ok.any():
            return None
        cl = clear[ij[ok, 0], ij[ok, 1]]
        k = int(np.argmin(cl))
        return near[ok][k].copy() if cl[k] < c.clearance else None

    def _plan_window(self, p, sub, w0, near_ok: bool = False, tier: int = 0, near: float = -1.0):
        """The best goal in the window ``sub`` (first cell w0), the path to it and whether it is a last-resort
        goal, or None. ``tier`` 1 also takes small narrow clusters (pocket tips), 2 also clusters under
        ``min_cluster`` cells; a last-resort goal within ``near`` m of p (-1: none) comes first, at any tier."""
        c = self.cfg
        clear = ndimage.distance_transform_edt(sub != OCCUPIED) * c.res
        self.clear = (clear, w0)
        walk = (sub == FREE) & (clear >= c.clearance_min)
        if self.blocked:  # bottlenecks that stopped the vehicle before
            cen = self.centre(np.argwhere(np.ones(sub.shape, bool)) + w0).reshape(sub.shape + (2,))
            for q in self.blocked:
                if np.all(np.abs(q - cen[0, 0]) < 2 * c.window + 2):
                    walk &= np.sum((cen - q) ** 2, axis=-1) > c.block_radius ** 2
        start = self.cell(p[:2]) - w0
        if not (0 <= start[0] < sub.shape[0] and 0 <= start[1] < sub.shape[1]):
            return self._reject("start outside the window")
        # the vehicle's own cell may be too close to a wall: let it leave through free cells
        walk[max(start[0] - 2, 0):start[0] + 3, max(start[1] - 2, 0):start[1] + 3] |= \
            sub[max(start[0] - 2, 0):start[0] + 3, max(start[1] - 2, 0):start[1] + 3] == FREE
        if not walk[start[0], start[1]]:  # inside the inflated walls: start from the nearest walkable cell
            if not walk.any():
                return self._reject("no walkable cell")
            dw, near = ndimage.distance_transform_edt(~walk, return_indices=True)
            if dw[start[0], start[1]] * c.res > 2.0:
                return self._reject("start > 2 m from a walkable cell")
            start = near[:, start[0], start[1]]
            snapped = True
        else:
            snapped = False
        fr = self.frontiers()[w0[0]:w0[0] + sub.shape[0], w0[1]:w0[1] + sub.shape[1]]
        # frontier cells are next to unknown space; reach them through their walkable free neighbours
        # goals need room (a pocket tapering below ~0.7 m is seen from its mouth, not entered)
        fr_reach = ndimage.binary_dilation(fr, iterations=2) & walk & (clear >= c.goal_clearance)
        labels, k = ndimage.label(fr, structure=np.ones((3, 3)))
        if k == 0 or not walk[start[0], start[1]]:
            return self._reject("no frontier" if k == 0 else "start not walkable")
        idx = -np.ones(sub.shape, int)
        nodes = np.argwhere(walk)
        idx[walk] = np.arange(len(nodes))
        rows, cols, wts = [], [], []
        penalty = 1.0 + 2.0 * np.exp(-(clear - c.clearance) / 0.5) + c.narrow_cost * (clear < c.clearance)
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = nodes
            b = a + (di, dj)
            ok = (b[:, 0] >= 0) & (b[:, 0] < sub.shape[0]) & (b[:, 1] >= 0) & (b[:, 1] < sub.shape[1])
            a, b = a[ok], b[ok]
            ok = walk[b[:, 0], b[:, 1]]
            a, b = a[ok], b[ok]
            L = c.res * np.hypot(di, dj) * 0.5 * (penalty[a[:, 0], a[:, 1]] + penalty[b[:, 0], b[:, 1]])
            rows += [idx[a[:, 0], a[:, 1]]]
            cols += [idx[b[:, 0], b[:, 1]]]
            wts += [L]
        A = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(len(nodes), len(nodes))).tocsr()
        s = idx[start[0], start[1]]
        dist, pred = dijkstra(A, directed=False, indices=s, return_predecessors=True)
        best, best_key, best_last, best_peek = None, (True, np.inf), False, False
        lab_reach = ndimage.grey_dilation(labels, size=(5, 5)) * fr_reach
        opened = self.open[w0[0]:w0[0] + sub.shape[0], w0[1]:w0[1] + sub.shape[1]]
        open_labels = set(np.unique(ndimage.grey_dilation(labels, size=(3, 3))[opened]).tolist()) - {0}
        for lab in range(1, k + 1):
            size = int((labels == lab).sum())
            small = size < c.min_cluster
            if small and tier < 2:
                self._reject("cluster < min_cluster cells")
                continue
            cells = np.argwhere(lab_reach == lab)
            if (self.visited or self.given_up) and len(cells):  # goals reached before that stayed frontier: not again
                near_visited = np.zeros(len(cells), bool)
                if self.visited:  # reached ``visits`` times (a pass through the goal's radius between two
                    # map insertions may not have seen past it: the full cave's 1.3 m passage north was so)
                    near_visited |= np.sum(np.linalg.norm(self.centre(cells + w0)[:, None] -
                                                          np.array(self.visited)[None], axis=2) < 1.0,
                                           axis=1) >= c.visits
                if self.given_up:
                    near_visited |= np.min(np.linalg.norm(self.centre(cells + w0)[:, None] -
                                                          np.array(self.given_up)[None], axis=2), axis=1) < 3.0
                cells = cells[~near_visited]
            if near_ok and len(cells):
                cells = cells[np.linalg.norm(self.centre(cells + w0) - p[:2], axis=1) >= c.reached]
            if len(cells) == 0:
                self._reject("no goal cell (none walkable with goal clearance, or all near visited/given-up goals)")
                continue
            cl = clear[cells[:, 0], cells[:, 1]]
            # narrow goals cost more: the filter's soft margin (1 m) makes a vehicle crawl there
            narrow = c.narrow_goal_cost * np.clip((c.goal_pref - cl) / (c.goal_pref - c.goal_clearance), 0, 1)
            d = dist[idx[cells[:, 0], cells[:, 1]]] + narrow
            j = int(np.argmin(d))
            last = small or (size < c.tiny_cluster and cl.max() < c.goal_pref)
            goal = self.centre(cells[j] + w0)
            # a last-resort goal right here comes first: within ``near`` m, and not behind a wall (path cost, its
            # length times the clearance penalty >= 1, at most 3 near; run 15 flip-flopped for ~20 minutes between
            # a frontier ahead and a pocket tip 3 m away through the wall, 52 m by path)
            first = last and np.linalg.norm(goal - p[:2]) <= near and d[j] - narrow[j] <= 3.0 * near
            current = self.goal is not None and \
                np.min(np.linalg.norm(self.centre(cells + w0) - self.goal, axis=1)) < 2.0
            peek = last and tier < 1 and current and self._peek(p, goal, sub, w0)
            first = first or peek
            if last and tier < 1 and not first and lab not in open_labels:  # (open: a goal now, reached closely)
                self._reject("tiny and narrow (pocket tip)")
                continue  # a small frontier in a narrow place: the tip of a pocket, seen from its mouth
            if not np.isfinite(d[j]):
                self._reject("unreachable")
                continue
            cost = d[j] - c.w_size * np.sqrt(size * c.res ** 2)
            if current:
                cost -= c.hysteresis  # keep the current goal unless another is clearly better
            if np.linalg.norm(goal - p[:2]) < 0.5 * (c.reached_last if last else c.reached):
                self._reject("at the vehicle")
                continue  # already there: the cluster is about to vanish
            if (not first, cost) < best_key:
                best, best_key, best_last, best_peek = cells[j], (not first, cost), last, peek
        if best is None:
            return None
        node = idx[best[0], best[1]]
        chain = []
        while node >= 0 and node != s:
            chain.append(nodes[node])
            node = pred[node]
        chain.append(nodes[s])
        pts = self.centre(np.array(chain[::-1]) + w0)
        if snapped:
            pts = np.vstack([p[:2], pts])
        else:
            pts[0] = p[:2]
        return _smooth(pts), pts[-1], best_last, best_peek

    def _peek(self, p: np.ndarray, goal: np.ndarray, sub: np.ndarray, w0: np.ndarray) -> bool:
        """Whether the current goal's cluster, now a pocket tip's size, is looked at closely (a peek).

        A frontier shrinks as the vehicle comes near both where a passage turns a corner and where a pocket
        tapers: at a 0.25 m grid the two look the same (the second cave's way north, 8 cells of clearance
        0.79 m, was 4 of 0.5 m one scan later, 5 m short of it; left for a side branch, it lost the top third).
        A look from close by tells them apart. So an ordinary goal within ``peek_near`` m whose cluster
        shrinks is still approached (first, within ``reached_last``) while its frontier stays within
        ``peek_reach`` m of where the peek started, for at most ``peek_plans`` plans. Only in sight with the
        preferred ``clearance`` on the map and, up to 1 m short of the goal, from every cell not known free
        (a passage seen on both sides; not a taper, nor the first cave's 0.96 m gap between two pockets' tips,
        where a look past lured the vehicle into 300 s of stalls). Once per place and never chained (a goal
        that keeps receding into a pocket was the first cave's stall at 21 % with rule 2, docs/quadrotor.md).
        A peek that gets stuck just ends (``give_up``): nothing is given up or blocked, so a pocket peeked at
        is a last-resort cluster again, as before the peek. ``peek_near`` = 0 turns peeks off. (Opt-in at
        first: the third cave then stalled at 31 % in a 0.9 m connector that peeks led it to, until a slow way
        out of it no longer counted as a stall, ``ProgressWatch``.)
        """
        c = self.cfg
        if c.peek_near <= 0:
            return False
        if self.peek is not None:  # a peek in progress
            return self.peek_left > 0 and bool(np.linalg.norm(goal - self.peek) <= c.peek_reach)
        if self.radius < c.reached:  # the current goal is itself a last-resort one
            return False
        L = float(np.linalg.norm(goal - p[:2]))
        if L > c.peek_near or not self._in_sight(p[:2], goal, c.clearance) or \
                any(np.linalg.norm(goal - q) < c.peek_reach for q in self.peeked):
            return False
        if L <= 1.0:
            return True
        known = ndimage.distance_transform_edt(sub == FREE) * c.res  # distance to the nearest cell not known free
        return self._in_sight(p[:2], p[:2] + (1.0 - 1.0 / L) * (goal - p[:2]), c.clearance, (known, w0))

    def _reject(self, why: str) -> None:
        """Count a reason a plan found no goal (``rejected``: what a run reports when it declares the map explored)."""
        self._why[why] = self._why.get(why, 0) + 1

    # ------------------------------------------------------------------ local plan

    def velocity(self, p: np.ndarray) -> np.ndarray:
        """V_des from the look-ahead point on the spline (zero horizontal speed without a path)."""
        c = self.cfg
        vz = np.clip(c.k_z * (c.z_fly - p[2]), -1.0, 1.0)
        if self.path is None:
            return np.array([0.0, 0.0, vz])
        d = np.linalg.norm(self.path - p[:2], axis=1)
        # the closest point among those in sight (in a hairpin the other leg, behind a thin wall, can be closer)
        near = np.flatnonzero(d < 2.0)
        near = near[np.argsort(d[near])]  # nearest first: usually the first one is in sight
        i = next((int(k) for k in near if self._in_sight(p[:2], self.path[k])), int(np.argmin(d)))
        seg = np.linalg.norm(np.diff(self.path[i:], axis=0), axis=1)
        j = min(i + int(np.searchsorted(np.cumsum(seg), c.lookahead)), len(self.path) - 1)
        # the look-ahead point must be in sight: pure pursuit across a hairpin's inner wall pushes the vehicle
        # into it, and the filter holds it there (the full cave's hairpin at (22, 71) m stopped it so)
        while j > i + 1 and not self._in_sight(p[:2], self.path[j]):
            j -= 1
        target = self.path[j]
        v = (target - p[:2]) / c.t_lookahead
        n = np.linalg.norm(v)
        cap = V_MAX * self._width_factor(self.path[i:j + 1])
        if n > cap:
            v *= cap / n
        return np.r_[v, vz]

    def _in_sight(self, a: np.ndarray, b: np.ndarray, least: float | None = None, grid=None) -> bool:
        """Whether the segment a-b crosses no wall cell and keeps ``least`` (default ``clearance_min``) from the
        walls (or, from a start closer than that, the start's clearance) on ``grid`` = (clearance grid, its
        first cell), by default the last plan's (True without a grid; the part outside it is not checked)."""
        grid = self.clear if grid is None else grid
        if grid is None:
            return True
        clear, w0 = grid
        n = max(int(np.ceil(np.linalg.norm(b - a) / (0.5 * self.cfg.res))), 1)
        ij = self.cell(a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)) - w0
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < clear.shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < clear.shape[1])
        if not ok.any():
            return True
        cl = clear[ij[ok, 0], ij[ok, 1]]
        least = self.cfg.clearance_min if least is None else least
        return bool(np.all(cl > 0) and np.all(cl >= min(least, cl[0])))

    def _width_factor(self, pts: np.ndarray) -> float:
        """Speed factor by passage width: a ramp from f0 at clearance c0 to 1 at c1 of the least map clearance
        along ``pts`` (the path to the look-ahead point); 1 without a clearance grid."""
        if self.clear is None or len(pts) == 0:
            return 1.0
        clear, w0 = self.clear
        ij = self.cell(pts) - w0
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < clear.shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < clear.shape[1])
        if not ok.any():
            return 1.0
        cmin = float(clear[ij[ok, 0], ij[ok, 1]].min())
        c0, c1, f0 = self.cfg.v_narrow
        return float(f0 + (1.0 - f0) * np.clip((cmin - c0) / (c1 - c0), 0.0, 1.0))

    def speed_factor(self, p: np.ndarray) -> float:
        """How fast the vehicle at p is expected to progress, relative to the open (``ProgressWatch``): the speed
        cap's width factor (``v_narrow``) over the path within 1 m of p; 1 without a path. (Kept for every goal:
        for distant goals only, the first cave lost no time in a taper, but the third stalled at 73 %.)"""
        if self.path is None:
            return 1.0
        near = self.path[np.linalg.norm(self.path - p[:2], axis=1) <= 1.0]
        return self._width_factor(near if len(near) else np.asarray(p, float)[None, :2])

    def reached(self, p: np.ndarray) -> bool:
        """Whether p is at the goal (then remembered: a frontier still there later is not chosen again)."""
        if self.goal is None:
            return True
        at = bool(np.linalg.norm(p[:2] - self.goal) < self.radius)
        if at and (not self.visited or np.linalg.norm(self.visited[-1] - self.goal) > 1e-9):
            self.visited.append(self.goal.copy())
        return at


def _smooth(pts: np.ndarray) -> np.ndarray:
    """A smoothing spline through the path, resampled every 0.25 m."""
    if len(pts) < 4:
        return pts
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]
    pts = pts[keep][::2] if len(pts) > 8 else pts[keep]
    if len(pts) < 4:
        return pts
    try:
        tck, _ = splprep([pts[:, 0], pts[:, 1]], s=len(pts) * 0.02, k=3)
    except Exception:  # degenerate (collinear duplicates): the polyline itself
        return pts
    L = np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))
    u = np.linspace(0, 1, max(int(L / 0.25), 4))
    return np.stack(splev(u, tck), axis=1)


class ProgressWatch:
    """When to give a goal up: after ``timeout`` s without progress towards it, or after ``hover_time`` s
    within ``hover_radius`` m of one spot.

    Progress: a new best straight-line distance to the goal, by ``step`` m times the planner's speed factor
    where the vehicle is (``Planner.speed_factor``: 1 in the open, down to ``v_narrow``'s f0 = 0.25 in a
    narrow passage, where the filter's soft margin on both sides slows the vehicle: the third cave's
    vehicle, leaving a 0.85 m connector at 0.05 m/s, gave up the main route's frontier it was heading for
    and stalled at 30 %), or a new goal (more than ``same`` m from the last one; a frontier goal drifts by a
    cell or two as the map grows). That rule alone (then without the factor) got the full cave to 67 %
    (runs E0-F) and then let the vehicle hover at (129.2, 52.4) m for 13 minutes: it restarts with every new
    goal, and goals > 2 m apart alternated. The hover rule catches that; its 400 s are longer than the 3-5
    minute stall at the full cave's two-pocket gap, which the timer's give-ups resolve. Two stricter rules (a best distance kept per goal, by straight line or along the path)
    stopped the full cave at 25 % and 18 % (docs/quadrotor.md, runs H and K).
    """

    def __init__(self, timeout: float = 8.0, step: float = 0.5, same: float = 2.0, hover_time: float = 400.0,
                 hover_radius: float = 2.5):
        self.timeout, self.step, self.same = timeout, step, same
        self.hover_time, self.hover_radius = hover_time, hover_radius
        self.reset()

    def reset(self) -> None:
        self.ref = None  # (t, distance, goal) of the last progress
        self.anchor = None  # (t, p) where the vehicle was when it last left a hover_radius disc

    def __call__(self, t: float, p: np.ndarray, goal: np.ndarray | None, slow: float = 1.0) -> bool:
        """True when the current goal should be given up now (the watch then starts over). ``slow`` in (0, 1]:
        the planner's speed factor where the vehicle is (``Planner.speed_factor``); progress is ``slow * step``."""
        xy = np.asarray(p, float)[:2]
        if goal is None:
            self.anchor = None
            return False
        if self.anchor is None or np.linalg.norm(xy - self.anchor[1]) > self.hover_radius:
            self.anchor = (t, xy)
        elif t - self.anchor[0] > self.hover_time:
            self.reset()
            return True
        d = float(np.linalg.norm(xy - goal))
        if self.ref is None or d < self.ref[1] - slow * self.step or np.linalg.norm(goal - self.ref[2]) > self.same:
            self.ref = (t, d, np.array(goal, float))
        elif t - self.ref[0] > self.timeout:
            self.reset()
            return True
        return False
