"""The quadrotor cave app (issue #14, paper Sec. VII-D): cave SDF, ray-cast sensing, cascade vs velocity
model, backup law, performance filter, blending over a changing cloud, OctoMap, planner, a short flight."""

import numpy as np
import pytest

import safefilter as sf  # noqa: F401
from safefilter.apps.quadrotor import safety as S
from safefilter.apps.quadrotor.cave import generate, sdf_local
from safefilter.apps.quadrotor.lidar import Scanner, depth_camera, lidar
from safefilter.apps.quadrotor.mapping import FREE, OCCUPIED, UNKNOWN, OctoMapper, envelope_points, frontier_mask
from safefilter.apps.quadrotor.scenario import RunConfig, run
from safefilter.apps.quadrotor.vehicle import QuadParams, controller, hover, plant_step

CFG = S.FilterConfig()


@pytest.fixture(scope="module")
def cave():
    return generate(0, small=True)


@pytest.fixture(scope="module")
def scan(cave):
    sc = Scanner(cave, lidar())
    p = cave.start + np.array([3.0, 0.2, 0.0])
    pts, hit = sc(p)
    return p, pts, hit


@pytest.fixture(scope="module")
def filt(scan):
    return S.make_filter(CFG, len(scan[1]))


def test_cave_seeded_with_entrance_and_narrowings(cave):
    again = generate(0, small=True)
    assert np.array_equal(cave.a, again.a) and np.array_equal(cave.r, again.r)
    assert not np.array_equal(generate(1, small=True).a, cave.a)
    assert cave.sdf(cave.start[None])[0] > 0.5  # a free start at the entrance
    assert 2 * cave.r.min() <= 0.55  # pockets taper to ~0.5 m wide
    assert cave.height == 3.0


def test_every_seed_starts_in_free_space_at_the_entrance():
    """The start is 1 m into the box on the entrance's line, or on the route where its wiggle moves it (the full
    cave of seed 1 had its start 1.5 m into rock): free with 1 m clearance for every seed, seed 0 unchanged."""
    assert np.array_equal(generate(0).start, [1.0, 12.0, 1.5])
    for small, seeds in ((False, range(4)), (True, range(8))):
        for s in seeds:
            c = generate(s, small=small)
            assert c.sdf(c.start[None])[0] >= 1.0 and c.start[0] <= 6.0 + 1e-9, (small, s, c.start)


def test_sdf_is_a_lower_bound_on_the_distance_to_solid(cave):
    """sdf(p) > 0 in free space and no solid point lies within sdf(p) of p (sampled)."""
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(0, cave.size[0], 4000), rng.uniform(0, cave.size[1], 4000), rng.uniform(0, 3, 4000)]
    d = cave.sdf(P)
    free = P[d > 0.05][:200]
    for p, dp in zip(free, cave.sdf(free)):
        u = rng.normal(size=(64, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        inside_ball = p + 0.999 * dp * u * rng.uniform(0, 1, (64, 1)) ** (1 / 3)
        assert np.all(cave.sdf(inside_ball) > -1e-9)
    # the ray-sampled clearance is at least the bound and close to it on a plain wall (floor: exact)
    q = np.array([cave.start[0] + 3.0, cave.start[1], 0.3])
    assert abs(cave.clearance(q) - 0.3) < 2e-3
    for p in free[:3]:
        assert cave.clearance(p) >= cave.sdf(p[None])[0] - 1e-9
    # the local evaluation with all capsules agrees with the k-d tree selection
    assert np.allclose(sdf_local(P[:300], cave.a, cave.b, cave.r, cave.rocks, cave.height), d[:300])


@pytest.mark.parametrize("sensor", [lidar(), depth_camera()], ids=["lidar", "depth"])
def test_rays_end_on_the_surface_or_at_max_range_through_free_space(cave, sensor):
    sc = Scanner(cave, sensor)
    p = cave.start + np.array([3.0, 0.2, 0.0])
    pts, hit = sc(p, 0.4)
    assert pts.shape == (sensor.count, 3) and hit.any()
    r = np.linalg.norm(pts - p, axis=1)
    assert np.all(r <= sensor.max_range + 1e-9)
    assert np.allclose(r[~hit], sensor.max_range)
    assert np.all(np.abs(cave.sdf(pts[hit])) < 2e-3)  # on the surface
    seg = p + np.linspace(0, 1, 40)[:, None, None] * (pts - p)[None]
    assert cave.sdf(seg.reshape(-1, 3)).min() > -1e-6  # every segment to a point is free


def test_cascade_tracks_velocity_like_the_first_order_model():
    """The closed cascade (rigid body) follows a 2 m/s step close to v' = (V - v) / tau_v (the filter's model)."""
    q = QuadParams()
    s = hover(np.zeros(3))
    dt, V = 1 / 300, np.array([2.0, -1.0, 0.5])
    vs = []
    for _ in range(450):
        f, tau = controller(s, V, 0.0, dt, q)
        s = plant_step(s, f, tau, dt, q)
        vs.append(s.v.copy())
    vs = np.array(vs)
    t = dt * np.arange(1, 451)
    model = V * (1 - np.exp(-t / CFG.tau_v))[:, None]
    assert np.abs(vs[-1] - V).max() < 0.1  # the integral overshoots by ~3%
    assert np.abs(vs - model).max() < 0.6  # mismatch: attitude lag (measured in docs/quadrotor.md)
    assert np.linalg.norm(s.p - np.trapezoid(model, t, axis=0)) < 0.5


def test_backup_law_fig29():
    """Zero beyond the soft margin; between the margins pointed away from the points, below v_away."""
    wall = np.c_[np.full(50, 2.0), np.linspace(-2, 2, 50), np.full(50, 1.5)]
    far = np.asarray(S.backup_velocity(np.array([0.0, 0, 1.5, 0, 0, 0]), wall, CFG))
    assert np.allclose(far, 0.0)
    near = np.asarray(S.backup_velocity(np.array([1.5, 0, 1.5, 0, 0, 0]), wall, CFG))
    assert near[0] < -0.1 and abs(near[1]) < 1e-6 and np.linalg.norm(near) < CFG.v_away


def test_filter_new_cloud_every_call_and_stops_at_a_wall(filt, scan):
    """A changing cloud costs no recompile; heading at a close wall the output is (nearly) the backup law."""
    p, pts, _ = scan
    nn = S.NearestPoints(pts, CFG.near)
    x = np.r_[p, 1.0, 0.0, 0.0]
    u, info = filt(x, np.array([3.0, 0, 0]), params={"points": pts, "near": nn(p)})
    assert np.all(np.isfinite(u)) and not info.fell_back
    size = filt.step._cache_size() if hasattr(filt.step, "_cache_size") else None
    moved = pts + 0.05
    u2, _ = filt(x, np.array([3.0, 0, 0]), params={"points": moved, "near": nn(p)})
    if size is not None:
        assert filt.step._cache_size() == size
    # a wall of points 0.5 m ahead: approaching at 3 m/s is outside the SBI -> u = u_b exactly
    wall = np.c_[np.full(len(pts), p[0] + 0.5), p[1] + np.linspace(-3, 3, len(pts)), np.full(len(pts), p[2])]
    near = S.NearestPoints(wall, CFG.near)(p)
    u3, info3 = filt(np.r_[p, 3.0, 0, 0], np.array([4.0, 0, 0]), params={"points": wall, "near": near})
    assert float(info3.extra.weight) == 1.0
    assert np.allclose(u3, np.asarray(S.backup_velocity(np.r_[p, 3.0, 0, 0], near, CFG)))
    # far from the wall the command passes almost unchanged (weight exp(-3 h / delta) small)
    u4, info4 = filt(np.r_[p - [6, 0, 0], 0, 0, 0], np.array([1.0, 0, 0]), params={"points": wall, "near": near})
    assert float(info4.extra.weight) < 0.01 and np.allclose(u4, [1.0, 0, 0], atol=0.02)


def test_performance_filter_fig30():
    """Approach speed towards the closest point to the backup trajectory is cut; tangential motion kept."""
    wall = np.c_[np.full(80, 2.0), np.linspace(-4, 4, 80), np.full(80, 1.5)]
    x = np.array([0.5, 0.0, 1.5, 2.0, 0.0, 0.0])
    vp, d_star, _ = S.performance_filter(x, np.array([4.0, 3.0, 0.0]), wall, CFG)
    vp = np.asarray(vp)
    assert float(d_star) < 1.5 - 2.0 * CFG.tau_v * 0.9  # the closest point is seen along the backup trajectory
    assert vp[0] < 2.5 and abs(vp[1] - 3.0) < 0.2  # (the closest of the discrete points is slightly aside)
    vfar, _, _ = S.performance_filter(np.array([-10.0, 0, 1.5, 0, 0, 0]), np.array([4.0, 3.0, 0.0]), wall, CFG)
    assert np.allclose(vfar, [4.0, 3.0, 0.0])


def test_octomap_free_occupied_unknown_and_envelope(cave, scan):
    p, pts, hit = scan
    m = OctoMapper(0.25)
    m.insert(pts, p, 15.0)
    g, origin = m.grid(p - 4, p + 4)
    k = np.floor((p - origin) / 0.25).astype(int)
    assert g[tuple(k)] == FREE
    hits = pts[hit & (np.linalg.norm(pts - p, axis=1) < 3.5)]
    kk = np.floor((hits - origin) / 0.25).astype(int)
    assert np.mean(g[kk[:, 0], kk[:, 1], kk[:, 2]] == OCCUPIED) > 0.9
    assert (g == UNKNOWN).any()
    f = frontier_mask(g)
    assert f.any() and np.all(g[f] == FREE)
    env = envelope_points(m, p.copy(), np.array([4.0, 4.0, 2.0]), 500)
    assert env.shape == (500, 3) and np.min(np.linalg.norm(env - p, axis=1)) > 0.2


def test_small_flight_explores_without_collision(tmp_path):
    """`safefilter quadrotor --small` for 20 s of flight: no collision with the true surface, clearance to the
    cloud >= Delta_h, >= 35% of the free volume mapped, no fallback, commands inside the bounds."""
    import json

    from safefilter.cli import main

    rc = main(["quadrotor", "--small", "--only-main", "--max-time", "20", "--filter-rate", "100", "--quiet",
               "--out", str(tmp_path)])
    assert rc == 0
    m = json.loads((tmp_path / "lidar.json").read_text())
    assert m["min distance to cave surface m"] > 0.0
    assert m["min true clearance m"] >= m["min distance to cave surface m"]
    assert m["min distance to points m"] >= CFG.delta_h * 0.95
    assert m["explored fraction"] >= 0.35
    assert m["mean actual speed m/s"] > 1.0
    assert m["fallbacks"] == 0
    assert len(m["coverage"]) >= 4 and m["coverage"][-1][1] == m["explored fraction"]
    saved = np.load(tmp_path / "planner_map.npz")  # the checkpoint's planner map (where a long run stalls)
    assert saved["grid"].ndim == 2 and (saved["grid"] == FREE).sum() > 100 and float(saved["res"]) == 0.25


def test_run_logs_are_finite_and_bounded():
    """A 3 s flight's logs: finite, commands inside the input box, the model's speed bound respected."""
    r = run(RunConfig(small=True, max_time=3.0, filter_rate=100.0), progress=False)
    assert np.all(np.isfinite(r.v_safe)) and np.all(np.abs(r.v_safe[:, :2]) <= S.V_MAX + 1e-9)
    assert np.all(np.abs(r.v_safe[:, 2]) <= S.VZ_MAX + 1e-9)
    assert r.sdf.min() > 0 and len(r.t) == len(r.p)


def _narrowing_map(width: float = 1.2, angle: float = 0.3):
    """Planner on a constructed map: explored rooms A [0.5, 6] x [0.5, 5.5] and B [10, 16] x [0.5, 5.5] joined by
    a corridor ``width`` m wide (between the wall surfaces) at ``angle`` to the grid; B is unknown past x = 13
    (the frontier). A cell is OCCUPIED where the surface crosses it (the voxel that holds the lidar hits)."""
    from safefilter.apps.quadrotor.planner import Planner

    pl = Planner(None, np.array([20.0, 8.0]))
    ij = np.argwhere(np.ones(pl.grid.shape, bool))
    x, y = pl.centre(ij).T
    r = pl.cfg.res

    def box(x0, x1, y0, y1):
        return np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y])

    rooms = np.maximum(box(0.5, 6, 0.5, 5.5), box(10, 16, 0.5, 5.5))
    across = np.abs(y - 3 - np.tan(angle) * (x - 6)) * np.cos(angle)
    corr = np.minimum.reduce([x - 5, 11 - x, width / 2 - across])
    occ = ((np.abs(rooms) <= r / 2) & (corr < r)) | ((np.abs(corr) <= r / 2 * (np.cos(angle) + np.sin(angle)))
                                                      & (rooms < r))
    val = np.where(occ, OCCUPIED, np.where(np.maximum(rooms, corr) > 0, FREE, UNKNOWN)).astype(np.int8)
    val[x > 13] = UNKNOWN
    pl.grid[ij[:, 0], ij[:, 1]] = val
    return pl


@pytest.mark.parametrize("start", [(3.0, 3.0), (8.0, 3.25)], ids=["room", "in_narrowing_by_wall"])
def test_planner_passes_a_1_2_m_narrowing_to_the_frontier_behind_it(start):
    """Issue #14's full-cave stop: with a fixed 0.45 m clearance the inflated walls closed a 1.2 m narrowing and
    three failed plans ended the run. Now the path goes through it, over FREE cells, to the frontier in room B."""
    pl = _narrowing_map()
    p = np.array([start[0], start[1] + np.tan(0.3) * (start[0] - 6) * (start[0] > 6), 1.5])
    assert pl.plan(p) and not pl.done
    assert pl.goal[0] > 12.0  # the frontier behind the narrowing
    assert np.all(pl.grid[tuple(pl.cell(pl.path[1:]).T)] == FREE)  # the smoothed path crosses no wall cell


def test_planner_declares_explored_only_after_patience_and_retries_abandoned_goals():
    """No frontier: 'explored' after ``patience`` failed plans, not before; an abandoned goal is forgotten
    (planned again) once before a failure counts."""
    pl = _narrowing_map()
    p = np.array([3.0, 3.0, 1.5])
    pl.given_up.append(np.array([12.9, 3.0]))  # its 3 m cover the whole frontier
    assert pl.plan(p) and pl.goal[0] > 12.0 and not pl.given_up
    pl.given_up.append(np.array([12.9, 3.0]))  # abandoned again: for good
    assert not pl.plan(p) and pl.fails == 1 and not pl.done
    assert list(pl.rejected) == ["no goal cell (none walkable with goal clearance, or all near visited/given-up "
                                 "goals)"], pl.rejected  # the failed plan says why (the run reports it)
    pl.grid[pl.grid == UNKNOWN] = OCCUPIED  # all known: nothing left to explore
    for i in range(pl.cfg.patience - 1):
        assert not pl.done
        assert not pl.plan(p)
    assert pl.done and pl.rejected == {"no frontier": 3}  # the window, the whole map, its small narrow clusters


def test_small_frontier_clusters_are_goals_last_with_the_depth_camera():
    """A frontier of 2 cells (under min_cluster) is noise for the lidar's planner (nothing left: the plan fails)
    but the last goal of the depth camera's (``small_clusters_last``: its frontier comes in such pieces)."""
    from dataclasses import replace

    pl = _narrowing_map()
    pl.grid[pl.grid == UNKNOWN] = OCCUPIED
    i, j = pl.cell(np.array([3.0, 3.0]))
    pl.grid[i, j] = UNKNOWN
    pl.grid[i + 1, j] = pl.grid[i, j + 1] = OCCUPIED  # frontier: the two cells (i - 1, j), (i, j - 1)
    p = np.array([12.0, 3.0, 1.5])
    assert not pl.plan(p) and pl.rejected.get("cluster < min_cluster cells", 0) >= 1
    fov = type(pl)(None, pl.size, replace(pl.cfg, small_clusters_last=True))
    fov.grid[:] = pl.grid
    assert fov.plan(p) and np.linalg.norm(fov.goal - [3.0, 3.0]) < 1.0


def _bend_map(cfg, seen_bend: bool = False):
    """A room with a 3 m hall north (unknown past y = 16 m) and a 1.3 m passage east that bends north at
    x = 12 m (unknown past the corner: the full cave's bend at (14, 286.3) m; ``seen_bend``: known, and a
    0.8 m pocket from the room runs beside the passage behind a 1 m wall, unknown past x = 9 m)."""
    from safefilter.apps.quadrotor.planner import Planner

    from scipy import ndimage

    pl = Planner(None, np.array([20.0, 20.0]), cfg)
    ij = np.argwhere(np.ones(pl.grid.shape, bool))
    x, y = (v.reshape(pl.grid.shape) for v in pl.centre(ij).T)
    room = (x > 1) & (x < 6) & (y > 1) & (y < 6)
    hall = (x > 1) & (x < 4) & (y >= 6) & (y < 18)
    passage = (x >= 6) & (x < 12.65) & (np.abs(y - 3.0) < 0.65)
    leg = (np.abs(x - 12.0) < 0.65) & (y >= 3.0) & (y < 12)
    pocket = (x >= 6) & (x < 10) & (np.abs(y - 5.0) < 0.4) if seen_bend else np.zeros_like(room)
    free = room | hall | passage | leg | pocket
    wall = ndimage.binary_dilation(free) & ~free
    pl.grid[:] = np.where(free, FREE, np.where(wall, OCCUPIED, UNKNOWN))
    pl.grid[(hall & (y > 16)) | (ndimage.binary_dilation(pocket) & (x > 9))] = UNKNOWN
    if not seen_bend:
        pl.grid[ndimage.binary_dilation(leg) & (y > 3.9)] = UNKNOWN
    return pl


def test_a_last_resort_frontier_just_short_of_the_vehicle_is_looked_at_first_and_closely():
    """Run Q stopped 2 m short of the frontier at a 1.3 m bend (a last-resort cluster: 3 cells, clearance
    0.5 m), left for the larger clusters elsewhere and never came back. A last-resort goal within look_near
    comes first, and is reached only within reached_last (0.5 m), not reached (1.5 m)."""
    from dataclasses import replace

    from safefilter.apps.quadrotor.planner import PlannerConfig

    cfg = replace(PlannerConfig(), tiny_cluster=50, goal_pref=1.0)  # the bend's frontier is last-resort here
    p = np.array([10.0, 3.0, 1.5])
    pl = _bend_map(cfg)
    assert pl.plan(p) and pl.goal[0] > 11.0 and abs(pl.goal[1] - 3.0) < 0.65  # the corner, 1.9 m away
    assert pl.radius == cfg.reached_last
    assert not pl.reached(np.r_[pl.goal - [1.0, 0.0], 1.5]) and pl.reached(np.r_[pl.goal - [0.4, 0.0], 1.5])
    # held 1 m short (the filters' margins in a corner): given up there, it counts as reached, with no block
    n_visited = len(pl.visited)
    pl.give_up(np.r_[pl.goal - [1.0, 0.0], 1.5])
    assert len(pl.visited) == n_visited + 1 and not pl.given_up and not pl.blocked
    old = _bend_map(replace(cfg, look_near=-1.0))  # without: the hall's frontier 13 m away, as run Q did
    assert old.plan(p) and old.goal[1] > 14.0 and old.radius == cfg.reached
    far = _bend_map(cfg)  # 3.9 m short: not "just stopped short", the normal order holds
    assert far.plan(np.array([8.0, 3.0, 1.5])) and far.goal[1] > 14.0
    # a pocket tip 2 m away through the wall (~10 m by path) is not "right here": run 15 flip-flopped so
    wall = _bend_map(cfg, seen_bend=True)
    assert wall.plan(p) and wall.goal[1] > 14.0 and wall.radius == cfg.reached


def test_an_ordinary_goal_that_shrinks_near_the_vehicle_is_peeked_at_once_and_never_blocks():
    """The second cave's way north: an ordinary goal 5 m ahead shrank to a pocket tip's size one scan later
    (the corridor turns a corner there) and the plan turned back; the top third was lost. The current goal's
    cluster, within peek_near, is still approached (first, within reached_last) while it stays within
    peek_reach of where the peek started, for peek_plans plans at most; only in sight with the preferred
    clearance from every cell not known free, once per place, never after a last-resort goal, and a peek
    that gets stuck just ends (no give-up, no block). On by default (6 m); peek_near = 0 turns them off."""
    from dataclasses import replace

    from safefilter.apps.quadrotor.planner import PlannerConfig

    assert PlannerConfig().peek_near == 6.0  # the default
    cfg = replace(PlannerConfig(), tiny_cluster=50, goal_pref=1.0)  # the bend's frontier: last-resort
    corner_pl = _bend_map(cfg)
    assert corner_pl.plan(np.array([10.0, 3.0, 1.5]))
    corner = corner_pl.goal.copy()  # the bend's frontier (look_near: the vehicle 1.9 m short of it)
    cfg = replace(cfg, look_near=-1.0)
    p = np.array([8.0, 3.0, 1.5])  # 3.9 m short of the corner

    def heading_for_the_corner(radius=cfg.reached):
        pl = _bend_map(cfg)
        pl.goal, pl.radius = corner.copy(), radius  # the goal chosen when the cluster was larger
        return pl

    off = _bend_map(replace(cfg, peek_near=0.0))  # peeks off
    off.goal, off.radius = corner.copy(), cfg.reached
    assert off.plan(p) and off.goal[1] > 14.0 and off.peek is None
    fresh = _bend_map(cfg)
    assert fresh.plan(p) and fresh.goal[1] > 14.0 and fresh.peek is None  # no current goal: the hall
    pl = heading_for_the_corner()
    assert pl.plan(p) and np.linalg.norm(pl.goal - corner) < 0.5 and pl.radius == cfg.reached_last
    assert pl.peek is not None and len(pl.peeked) == 1
    assert pl.plan(p) and np.linalg.norm(pl.goal - corner) < 0.5 and len(pl.peeked) == 1  # goes on, one peek
    # stuck on the peek (2 m short, outside reached): the peek ends, nothing given up or blocked, the hall next
    pl.give_up(np.r_[corner - [2.0, 0.0], 1.5])
    assert pl.peek is None and not pl.blocked and not pl.given_up
    assert pl.plan(p) and pl.goal[1] > 14.0
    # a peek lasts peek_plans plans at most
    timed = heading_for_the_corner()
    for _ in range(cfg.peek_plans):
        assert timed.plan(p) and np.linalg.norm(timed.goal - corner) < 0.5
    assert timed.plan(p) and timed.goal[1] > 14.0 and timed.peek is None
    # once per place: heading for the corner again after a peek there, it is a pocket tip
    again = heading_for_the_corner()
    again.peeked = [corner.copy()]
    assert again.plan(p) and again.goal[1] > 14.0
    # not after a last-resort goal, nor from further than peek_near, nor past peek_reach from its start
    after_last = heading_for_the_corner(cfg.reached_last)
    assert after_last.plan(p) and after_last.goal[1] > 14.0 and after_last.peek is None
    far = heading_for_the_corner()
    assert far.plan(np.array([4.0, 3.0, 1.5])) and far.goal[1] > 14.0 and far.peek is None  # 7.9 m short
    narrow = _bend_map(replace(cfg, clearance=0.7))  # the passage (0.5-0.6 m of clearance) is too narrow now
    narrow.goal, narrow.radius = corner.copy(), cfg.reached
    assert narrow.plan(p) and narrow.goal[1] > 14.0 and narrow.peek is None
    unseen = heading_for_the_corner()  # the passage's south half not seen yet: it may be narrower than it looks
    cen = unseen.centre(np.argwhere(np.ones(unseen.grid.shape, bool))).reshape(unseen.grid.shape + (2,))
    unseen.grid[(cen[..., 0] > 8.7) & (cen[..., 0] < 10.0) & (cen[..., 1] < 3.0) & (cen[..., 1] > 1.5)] = UNKNOWN
    assert unseen.plan(p) and unseen.peek is None
    moved = heading_for_the_corner()
    moved.peek, moved.peek_left = corner + [0.0, -3.5], cfg.peek_plans  # started 3.5 m from the frontier now
    assert moved.plan(p) and moved.goal[1] > 14.0 and moved.peek is None


def test_a_narrow_frontier_where_the_lidar_ran_out_of_range_is_not_a_pocket_tip():
    """The third cave's 1.1 m stretch of main route looked like a pocket tip (a 3-4 cell frontier, clearance
    0.56 m) and was left for good. A frontier past which the sensor's last look saw free space go on (a ray
    ending there at max range, or leaving the plan-view band there and going on) is a goal before the
    last-resort ones (still reached within reached_last); once a longer ray in the band has passed through
    it, a last-resort one again."""
    from dataclasses import replace

    from safefilter.apps.quadrotor.planner import PlannerConfig

    cfg = replace(PlannerConfig(), tiny_cluster=50, goal_pref=1.0, look_near=-1.0, narrow_goal_cost=0.0)
    p = np.array([8.0, 3.0, 1.5])
    pl = _bend_map(cfg)
    assert pl.plan(p) and pl.goal[1] > 14.0  # the bend's frontier is last-resort: the hall's, 13 m away
    end = np.array([[12.0, 3.75, 2.0]])  # a max-range ray ends at the bend's frontier
    pl.observe(p, end, np.array([False]))
    assert pl.open.sum() == 1
    pl.goal = pl.path = None
    assert pl.plan(p) and pl.goal[0] > 11.0 and pl.goal[1] < 5.0
    assert pl.radius == cfg.reached_last  # still reached closely: a narrow bend's frontier (run Q)
    # a later ray through that cell hits the wall behind it: the cell was looked past, the tip rule again
    pl.observe(p, np.array([[14.0, 4.125, 1.5]]), np.array([True]))  # 1.5 times as far, same azimuth
    assert pl.open.sum() == 0
    pl.goal = pl.path = None
    assert pl.plan(p) and pl.goal[1] > 14.0
    # a flat ray that leaves the plan-view band (z_fly +- 0.5 m) at that frontier and goes on 4 m (hitting
    # a wall above the band): free space past it, open again (the lidar's +-5 degree rays leave at 5.7 m)
    r = np.array([12.0, 3.75]) - p[:2]
    d_exit = np.linalg.norm(r)
    far = p[:2] + r * (d_exit + 4.0) / d_exit
    pl.observe(p, np.array([[*far, 1.5 + 0.5 * (d_exit + 4.0) / d_exit]]), np.array([True]))
    assert pl.open.sum() == 1 and pl.open[tuple(pl.cell(np.array([12.0, 3.75])))]
    pl.goal = pl.path = None
    assert pl.plan(p) and pl.goal[0] > 11.0 and pl.goal[1] < 5.0


def test_planner_prefers_a_wide_frontier_to_a_closer_narrow_pocket_and_slows_in_narrow_passages():
    """The full-cave stall: goals in a narrow pocket cost up to ``narrow_goal_cost`` m more, so a wider frontier
    further away wins; the look-ahead speed is capped by the least clearance along the path."""
    from safefilter.apps.quadrotor.planner import Planner

    from scipy import ndimage

    pl = Planner(None, np.array([30.0, 10.0]))
    ij = np.argwhere(np.ones(pl.grid.shape, bool))
    x, y = (v.reshape(pl.grid.shape) for v in pl.centre(ij).T)
    room = (x > 2) & (x < 12) & (y > 2) & (y < 8)
    pocket = (x >= 12) & (x < 16) & (np.abs(y - 6.5) < 0.45)  # 0.9 m wide, unknown past x = 15
    hall = (x >= 12) & (x < 26) & (y > 2) & (y < 4.5)  # 2.5 m wide, unknown past x = 24
    free = room | pocket | hall
    wall = ndimage.binary_dilation(free) & ~free  # the voxels the surface crosses
    pl.grid[:] = np.where(free, FREE, np.where(wall, OCCUPIED, UNKNOWN))
    pl.grid[(pocket & (x > 15)) | (hall & (x > 24))] = UNKNOWN
    p = np.array([10.0, 6.0, 1.5])
    assert pl.plan(p)
    assert pl.goal[0] > 20.0  # the hall's frontier, ~14 m away, not the pocket's ~5 m away
    far = pl.velocity(p)
    from dataclasses import replace

    pl2 = Planner(None, np.array([30.0, 10.0]), replace(pl.cfg, narrow_goal_cost=0.0, tiny_cluster=0))
    pl2.grid[:] = pl.grid
    assert pl2.plan(p) and pl2.goal[0] < 16.0  # without the penalty: into the pocket
    # in the pocket the speed is capped (clearance ~0.35 m), in the room it is not
    pl2.path = np.c_[np.linspace(12.5, 15.0, 20), np.full(20, 6.5)]
    slow = pl2.velocity(np.array([12.5, 6.5, 1.5]))
    assert np.hypot(*slow[:2]) < 0.6 * S.V_MAX and np.hypot(*far[:2]) > 0.9 * S.V_MAX
    # with the hall explored, the pocket's small narrow frontier is the last one left: a goal then, not
    # "explored" (the frontier of a narrow passage on the main route looks just like a pocket's tip)
    pl.grid[hall & (x > 23)] = OCCUPIED
    pl.goal = pl.path = None
    assert pl.plan(p) and 12.0 < pl.goal[0] < 16.0 and abs(pl.goal[1] - 6.5) < 0.5



def test_look_ahead_stays_in_sight_around_a_hairpin():
    """The full cave's hairpin at (22, 71) m: pure pursuit 4 m ahead on the path aimed across the thin inner
    wall, the filter held the vehicle against it and it stopped for good. The look-ahead point (and the
    closest path point) must be in sight on the clearance grid: V_des then follows the leg the vehicle is on."""
    from scipy import ndimage

    from safefilter.apps.quadrotor.planner import Planner

    pl = Planner(None, np.array([20.0, 10.0]))
    ij = np.argwhere(np.ones(pl.grid.shape, bool))
    x, y = (v.reshape(pl.grid.shape) for v in pl.centre(ij).T)
    free = (x > 2) & (x < 12) & (y > 2) & (y < 6) & ~((x < 10.75) & (np.abs(y - 4) < 0.25))  # U round a 0.5 m wall
    pl.grid[:] = np.where(free, FREE, OCCUPIED)
    pl.clear = (ndimage.distance_transform_edt(pl.grid != OCCUPIED) * pl.cfg.res, np.zeros(2, int))
    leg = np.linspace(3.0, 11.4, 43)
    pl.path = np.r_[np.c_[leg, np.full(43, 5.1)], np.c_[np.full(5, 11.4), np.linspace(5.1, 2.9, 5)],
                    np.c_[leg[::-1], np.full(43, 2.9)]]  # out along y = 5.1, round the end, back along y = 2.9
    p = np.array([9.0, 5.1, 1.5])
    v = pl.velocity(p)
    assert v[0] > 0.5 and abs(v[1]) < 0.5 * v[0]  # on along its own leg, towards the bend
    blind = Planner(None, pl.size)
    blind.path = pl.path  # no clearance grid: the target 4 m on lies behind the wall, across it
    assert blind.velocity(p)[1] < -0.5
    assert not pl._in_sight(p[:2], np.array([9.0, 2.9])) and pl._in_sight(p[:2], np.array([11.4, 5.1]))


def test_campaign_vehicle_and_lidar_match_the_numpy_ones(cave):
    """The campaign's JAX cascade + rigid body follows vehicle.py; its JAX lidar returns Scanner's points (all
    capsules, enough march steps) and, with the campaign's capsule and step limits, points on the surface or in
    front of it, never behind a wall."""
    import jax
    import jax.numpy as jnp

    from safefilter.apps.quadrotor import campaign as C

    q = QuadParams()
    s = hover(np.zeros(3))
    Vs = np.array([2.0, -1.0, 0.5]) * np.where(np.arange(150) < 75, 1.0, -2.0)[:, None]
    for V in Vs:
        f, tau = controller(s, V, 0.0, 1 / 300, q)
        s = plant_step(s, f, tau, 1 / 300, q)
    st = (jnp.zeros(3), jnp.zeros(3), jnp.eye(3), jnp.zeros(3), jnp.zeros(3))
    st, _ = jax.lax.scan(lambda z, V: (C.controller_step(z, V, 1 / 300, q), None), st, jnp.asarray(Vs))
    assert np.abs(np.asarray(st[0]) - s.p).max() < 1e-4 and np.abs(np.asarray(st[2]) - s.R).max() < 1e-4
    cfg = C.CampaignConfig()
    sensor = C.pack_sensor(cfg)
    A, B, R, K = C.pack_caves([0])
    p = cave.start + np.array([3.0, 0.2, 0.0])
    exact = np.asarray(jax.jit(lambda p: C.scan(p, (A[0], B[0], R[0], K[0], 3.0), sensor,
                                                C.CampaignConfig(capsules=128, iterations=400)))(jnp.asarray(p)))
    ref, _ = Scanner(cave, lidar(cfg.azimuths, cfg.elevations))(p)
    assert np.abs(exact - ref).max() < 3e-3
    pts = np.asarray(jax.jit(lambda p: C.scan(p, (A[0], B[0], R[0], K[0], 3.0), sensor, cfg))(jnp.asarray(p)))
    assert cave.sdf(pts).min() > -1e-9
    assert np.all(np.linalg.norm(pts - p, axis=1) <= np.linalg.norm(ref - p, axis=1) + 3e-3)


def test_verify_quadrotor_flies_resumes_and_rejects_generic_options(tmp_path, capsys):
    """`safefilter verify quadrotor`: a tiny campaign (3 flights of 1 s, one per adversary) without collision,
    resumed from its flights.jsonl; options of the generic campaign are refused with a clear error."""
    import json

    from safefilter.cli import main

    args = ["verify", "quadrotor", "--trials", "4", "--duration", "1", "--chunk", "4", "--out", str(tmp_path)]
    assert main(args) == 0
    s = json.loads((tmp_path / "quadrotor" / "summary.json").read_text())
    assert s["all"]["flights"] == 4 and s["all"]["collisions (sdf <= 0)"] == 0
    assert s["all"]["min distance to the true surface m"] > 0 and s["all"]["fallbacks"] == 0
    assert {"wall", "bangbang", "random"} <= set(s)
    lines = (tmp_path / "quadrotor" / "flights.jsonl").read_text().splitlines()
    assert len(lines) == 4
    assert main(args) == 0  # resumed: nothing flown again
    assert len((tmp_path / "quadrotor" / "flights.jsonl").read_text().splitlines()) == 4
    with pytest.raises(SystemExit):
        main(["verify", "quadrotor", "--trials", "4", "--mismatch", "0.1", "--out", str(tmp_path)])
    assert "not supported" in capsys.readouterr().err


def test_planner_blocks_the_bottleneck_where_the_vehicle_got_stuck():
    """Giving a goal up blocks the narrowest path cell ahead (a passage too narrow for the filter's margins, the
    full cave's stall at two pocket tips). When that block cuts off every frontier (the full run that declared
    67 % "explored"), it is lifted once; stuck there again, the block stays and the plan fails."""
    pl = _narrowing_map()
    p = np.array([5.0, 3.0, 1.5])
    assert pl.plan(p) and pl.goal[0] > 12.0
    pl.give_up(p)
    assert len(pl.blocked) == 1 and 5.5 < pl.blocked[0][0] < 11.0  # in the corridor
    assert not pl.given_up  # the block stopped it, not the goal: the goal stays one, by another way if any
    assert pl._plan_window(p, pl.grid, np.zeros(2, int)) is None  # the only route to room B is closed
    assert pl.plan(p) and pl.goal[0] > 12.0 and not pl.blocked and len(pl.lifted) == 1  # lifted once
    pl.give_up(p)
    assert len(pl.blocked) == 1 and len(pl.given_up) == 1  # stuck at the same place again: the goal goes too
    assert not pl.plan(p) and len(pl.blocked) == 1  # the second block at the same place stays


def test_speed_factor_is_the_width_ramp_where_the_vehicle_is():
    """Planner.speed_factor: the v_narrow ramp at the vehicle's part of the path (1.2 m corridor: below 1, above
    its floor f0), 1 in a room and without a path."""
    pl = _narrowing_map()
    p = np.array([3.0, 3.0, 1.5])
    assert pl.speed_factor(p) == 1.0  # no path yet
    assert pl.plan(p) and pl.speed_factor(p) == 1.0  # in room A, 2 m from the walls
    q = np.array([8.0, 3.0 + np.tan(0.3) * 2.0, 1.5])
    assert pl.plan(q) and pl.cfg.v_narrow[2] <= pl.speed_factor(q) < 0.8  # in the corridor


def test_max_wall_ends_the_flight_with_metrics():
    """RunConfig.max_wall (`--max-wall`): past the wall-time limit the flight ends early and still reports."""
    r = run(RunConfig(small=True, max_time=30.0, max_wall=1e-9, filter_rate=100.0), progress=False)
    assert r.metrics["stopped at the wall-time limit"] and r.metrics["flight time s"] < 1.0
    assert r.metrics["min distance to cave surface m"] > 0


def test_runs_option_selects_runs_and_rejects_unknown_names():
    """`--runs` picks runs by name (e.g. only the no-performance-filter run) and refuses unknown names;
    `--peek 0` turns peeks off, a negative radius is refused."""
    import pytest

    from safefilter.apps.quadrotor.cli import run_labels
    from safefilter.cli import build_parser

    parse = build_parser().parse_args
    assert run_labels(parse(["quadrotor", "--runs", "lidar_noperf"])) == {"lidar_noperf"}
    assert run_labels(parse(["quadrotor", "--runs", "fov, lidar"])) == {"fov", "lidar"}
    assert run_labels(parse(["quadrotor", "--only-main"])) == {"lidar"}
    assert run_labels(parse(["quadrotor", "--fov"])) == {"lidar", "lidar_noperf", "fov"}
    with pytest.raises(SystemExit, match="expected a comma list"):
        run_labels(parse(["quadrotor", "--runs", "lidar,nope"]))
    assert parse(["quadrotor"]).peek is None and parse(["quadrotor", "--peek", "0"]).peek == 0.0  # 0: no peeks
    with pytest.raises(SystemExit):
        parse(["quadrotor", "--peek", "-1"])


def test_planner_leaves_the_start_of_a_full_cave_with_the_depth_camera():
    """The full cave's first depth-camera scan: every frontier cluster touches the vehicle (the cone's edges start
    there), so skipping clusters whose best cell is at the vehicle planned nothing and 5 failed plans ended the
    restricted-FOV run after 1 s; with ``frontier_at_vehicle`` (the FOV runs' setting) the planner goes through
    such a cluster's cells >= reached away (not already "reached")."""
    from safefilter.apps.quadrotor.cave import generate as gen
    from safefilter.apps.quadrotor.lidar import Scanner, depth_camera
    from safefilter.apps.quadrotor.mapping import OctoMapper
    from safefilter.apps.quadrotor.planner import Planner, PlannerConfig

    full = gen(0, small=False)
    cam = depth_camera()
    pts, hit = Scanner(full, cam)(full.start, 0.0)
    m = OctoMapper(0.25)
    m.free_bubble(full.start, 1.2)
    seen = hit | (np.linalg.norm(pts - full.start, axis=1) >= cam.max_range - 1e-6)
    m.insert(pts[seen], full.start, cam.max_range)
    lidar_rule = Planner(m, full.size)
    lidar_rule.refresh(full.start)
    assert not lidar_rule.plan(full.start)  # the 360-degree lidar's rule: nothing to plan
    pl = Planner(m, full.size, PlannerConfig(frontier_at_vehicle=True))
    pl.refresh(full.start)
    assert pl.plan(full.start) and not pl.done
    assert np.linalg.norm(pl.goal - full.start[:2]) >= pl.cfg.reached
    assert np.linalg.norm(pl.velocity(full.start)[:2]) > 0.3


def test_envelope_keeps_the_scan_points_of_occupied_voxels(cave, scan):
    """Figs. 34-35: the envelope's obstacle points are the scans' own points, one per occupied voxel (on the
    surface), not voxel centres; every kept point lies in its voxel; the rest are voxel centres (frontier)."""
    p, pts, hit = scan
    m = OctoMapper(0.25, keep_points=True)
    m.insert(pts, p, 15.0)
    assert 0 < len(m.surface) <= int(hit.sum())
    lidar_map = OctoMapper(0.25)
    lidar_map.insert(pts, p, 15.0)
    assert not lidar_map.surface  # the lidar mode keeps no points (its cloud is the scan itself)
    kept = np.array(list(m.surface.values()))
    assert np.array_equal(m.keys(kept), np.array(list(m.surface.keys())))  # each kept point lies in its voxel
    assert np.all(cave.sdf(kept) < 0.05)  # on the surface (the sdf is a lower bound: ~0 there)
    half = np.array([4.0, 4.0, 2.0])
    env = envelope_points(m, p.copy(), half, 100000)
    g, origin = m.grid(p - half, p + half)
    kk = np.floor((kept - origin) / 0.25).astype(int)
    inside = np.all((kk >= 0) & (kk < g.shape), axis=1)
    occ = inside.copy()
    occ[inside] = g[kk[inside, 0], kk[inside, 1], kk[inside, 2]] == OCCUPIED
    assert occ.sum() > 50
    d = np.min(np.linalg.norm(kept[occ][:, None] - env[None], axis=2), axis=1)
    assert np.all(d < 1e-12)  # every kept point of an occupied voxel in the box is an envelope point
    is_kept = np.min(np.linalg.norm(env[:, None] - kept[None], axis=2), axis=1) < 1e-12
    frac = (env[~is_kept] - origin) / 0.25 - 0.5
    assert np.allclose(frac, np.round(frac))  # the others are voxel centres


def test_progress_watch_gives_up_a_stall_and_a_hover_but_not_a_transit():
    """ProgressWatch: no new best distance for 8 s to one goal is a stall (given up); flying back and forth
    between two goals 6 m apart, each new goal restarting that timer (the full cave's 13-minute hover at
    (129.2, 52.4) m), is given up by the hover rule after 400 s within 2.5 m (not sooner: the stall at the full
    cave's two-pocket gap lasts 3-5 minutes and the timer's give-ups resolve it); a long transit, a receding
    frontier goal and one drifting by a cell are not. A crawl at 0.05 m/s is a stall in the open and progress
    where the planner's speed factor is 0.4 (a narrow passage)."""
    from safefilter.apps.quadrotor.planner import ProgressWatch

    A, B = np.array([0.0, 0.0]), np.array([6.0, 0.0])
    w = ProgressWatch()
    fired = [k for k in range(60) if w(float(k), np.array([2.0, 0.0, 1.5]), B)]
    assert fired and 8 <= fired[0] <= 10, fired  # a stall: the timeout
    crawl = [np.array([2.0 + 0.05 * k, 0.0, 1.5]) for k in range(60)]  # 0.05 m/s: 0.4 m per 8 s
    w = ProgressWatch()
    assert any(w(float(k), q, B) for k, q in enumerate(crawl))  # in the open: too slow, given up
    w = ProgressWatch()
    assert not any(w(float(k), q, B, 0.4) for k, q in enumerate(crawl))  # where the cap is 0.4: progress
    w = ProgressWatch()
    fired = []
    for k in range(420):  # 1 s checks; the goal flips every 2 s, the vehicle swings between x = 2 and x = 4
        goal = A if (k // 2) % 2 == 0 else B
        x = 2.0 + 2.0 * ((k // 2) % 2) + 0.3 * (k % 2)
        if w(float(k), np.array([x, 0.0, 1.5]), goal):
            fired.append(k)
    assert fired and 400 <= fired[0] <= 402, fired
    w = ProgressWatch()  # flying away from a goal that recedes by 3 m every 4 s (a frontier as the map grows): each
    # new goal restarts the timer, as in runs E0-F; a goal fixed behind a winding passage would be given up
    assert not any(w(float(k), np.array([2.0 * k, 0.0, 1.5]), np.array([0.0, 10.0 + 3.0 * (k // 4)]))
                   for k in range(60))
    w = ProgressWatch()
    assert not any(w(float(k), np.array([k * 3.0, 0.0, 1.5]), np.array([200.0 + 0.25 * (k % 3), 0.0]))
                   for k in range(60))
    w = ProgressWatch()  # without a goal there is nothing to give up
    assert not any(w(float(k), np.zeros(3), None) for k in range(60))

