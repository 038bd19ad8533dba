"""The cave exploration run (Sec. VII-D, Figs. 26-35): sensor -> map -> planner -> performance filter ->
blending safety filter -> cascade PID -> rigid body, and its metrics.

Rates: rigid body and cascade at ``control_rate`` (300 Hz, the paper's),
the safety filter at ``filter_rate`` (zero-order hold in between), the sensor
at 10 Hz (a new cloud and a new k-d tree of it each scan), OctoMap insertion
every ``map_every`` scans, a new global plan every ``plan_period`` s or when
the goal is reached. Perfect state estimation (as in the paper).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .cave import Cave, generate
from .lidar import Scanner, depth_camera, lidar
from .mapping import FREE, OCCUPIED, OctoMapper, envelope_points
from .planner import Planner, PlannerConfig, ProgressWatch
from .safety import FilterConfig, NearestPoints, make_filter, performance_filter
from .vehicle import QuadParams, controller, hover, plant_step


@dataclass(frozen=True)
class RunConfig:
    """One flight: cave (seed, small), sensing mode, filter switches, rates and limits."""

    small: bool = True
    seed: int = 0
    fov: bool = False  # restricted-FOV depth camera + map envelope (Figs. 33-35) instead of the 360-degree lidar
    performance: bool = True  # the performance filter of Fig. 30
    safety: bool = True  # the blending safety filter (False: V_perf straight to the cascade, for comparison)
    max_time: float | None = None  # s of flight; default 90 (small) / 2400 (full)
    control_rate: float = 300.0
    filter_rate: float = 300.0
    map_every: int = 1
    plan_period: float = 1.0
    envelope_points: int = 4000
    envelope_reach: float = 6.0  # m: horizontal half-size of the map box the FOV envelope is read from (its free
    # faces count as points, so it must exceed a backup rollout's reach, ~1.3 m from 5 m/s, plus Delta_h)
    bubble: float = 1.2
    log_every: int = 3
    coverage_every: float | None = None  # s between explored-fraction evaluations; default 5 (small) / 60 (full)
    checkpoint: str | None = None  # a JSON file rewritten at every coverage evaluation (progress of long runs)
    max_wall: float | None = None  # s of wall time: the flight ends early (metrics as usual) past it
    filter: FilterConfig = field(default_factory=FilterConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    quad: QuadParams = field(default_factory=QuadParams)

    @property
    def duration(self) -> float:
        return self.max_time if self.max_time is not None else (90.0 if self.small else 2400.0)


@dataclass
class RunResult:
    """Logs (arrays over logged control steps) and summary metrics of one flight."""

    config: RunConfig
    cave: Cave
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    v_des: np.ndarray
    v_perf: np.ndarray
    v_safe: np.ndarray
    weight: np.ndarray
    h: np.ndarray
    d_points: np.ndarray
    sdf: np.ndarray
    metrics: dict
    coverage: list = field(default_factory=list)
    map_grid: np.ndarray | None = None
    map_origin: np.ndarray | None = None
    snapshots: list = field(default_factory=list)


def planner_state(planner: Planner, v_des: np.ndarray, v_safe: np.ndarray) -> dict:
    """The planner's state for a checkpoint (where a long run stalls, and why)."""
    as_list = lambda a: None if a is None else np.round(np.asarray(a, float), 2).tolist()  # noqa: E731
    return {"goal": as_list(planner.goal), "path m": None if planner.path is None else
            float(np.sum(np.linalg.norm(np.diff(planner.path, axis=0), axis=1))),
            "v_des": as_list(v_des), "v_safe": as_list(v_safe), "fails": planner.fails,
            "given up": [as_list(q) for q in planner.given_up], "blocked": [as_list(q) for q in planner.blocked],
            "lifted": len(planner.lifted), "visited": len(planner.visited), "peeks": len(planner.peeked),
            "last failed plan": planner.rejected}


def save_planner_map(planner: Planner, path) -> None:
    """The planner's 2-D grid (FREE / OCCUPIED / UNKNOWN at flight height), its origin and resolution, path,
    goal, blocks, given-up and visited goals, as a compressed .npz (where a long run stalled, and why)."""
    pts = lambda a: np.asarray(a, float).reshape(-1, 2)  # noqa: E731
    np.savez_compressed(path, grid=planner.grid, origin=planner.origin, res=planner.cfg.res,
                        path=pts(planner.path if planner.path is not None else []),
                        goal=pts(planner.goal if planner.goal is not None else []), blocked=pts(planner.blocked),
                        given_up=pts(planner.given_up), visited=pts(planner.visited))


def free_points(cave: Cave, res: float = 0.5) -> np.ndarray:
    """Centres of a res-grid over the box at 4 heights that lie in the cave's free space (the volume measure)."""
    xs = np.arange(res / 2, cave.size[0], res)
    ys = np.arange(res / 2, cave.size[1], res)
    zs = (np.arange(4) + 0.5) * cave.height / 4
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    P = np.stack([X, Y, Z], -1).reshape(-1, 3)
    return P[cave.sdf(P) > 0]


def explored_fraction(mapper: OctoMapper, cave: Cave, free: np.ndarray | None = None) -> float:
    """Fraction of the cave's free volume (``free``: free_points(cave)) that the map holds as FREE or
    OCCUPIED (known)."""
    free = free_points(cave) if free is None else free
    if len(free) == 0:
        return 0.0
    g, origin = mapper.grid(np.array([0.0, 0.0, 0.0]), np.r_[cave.size, cave.height])
    k = np.clip(np.floor((free - origin) / mapper.res).astype(int), 0, np.array(g.shape) - 1)
    return float(np.isin(g[k[:, 0], k[:, 1], k[:, 2]], (FREE, OCCUPIED)).mean())


def run(cfg: RunConfig = RunConfig(), progress: bool = True, snapshot_times=()) -> RunResult:
    """Fly one exploration; returns logs and metrics (see RunResult and summary())."""
    cave = generate(cfg.seed, cfg.small)
    sensor = depth_camera() if cfg.fov else lidar()
    scanner = Scanner(cave, sensor)
    fc = cfg.filter
    n_cloud = cfg.envelope_points if cfg.fov else sensor.count
    filt = make_filter(fc, n_cloud)
    mapper = OctoMapper(0.25, keep_points=cfg.fov)
    if cfg.fov:
        mapper.free_bubble(cave.start, cfg.bubble)
    fov_planner = replace(cfg.planner, frontier_at_vehicle=True, small_clusters_last=True)
    planner = Planner(mapper, cave.size, fov_planner if cfg.fov else cfg.planner)
    q = cfg.quad
    s = hover(cave.start)
    dt = 1.0 / cfg.control_rate
    steps = int(round(cfg.duration / dt))
    scan_every = int(round(cfg.control_rate / sensor.rate))
    filt_every = max(int(round(cfg.control_rate / cfg.filter_rate)), 1)
    plan_every = int(round(cfg.plan_period / dt))
    n_log = steps // cfg.log_every + 1
    L = {k: np.full((n_log, 3), np.nan) for k in ("p", "v", "v_des", "v_perf", "v_safe")}
    L1 = {k: np.full(n_log, np.nan) for k in ("t", "weight", "h", "d_points")}
    near_fn = None
    v_safe = np.zeros(3)
    v_des = np.zeros(3)
    v_perf = np.zeros(3)
    weight, hval = 1.0, 0.0
    yaw_d = 0.0
    counts = dict(filter_calls=0, interventions=0, fallback=0, infeasible_calls=0, infeasible_after_scan=0,
                  scans=0, plans=0)
    done_time = None
    cloud = None
    snaps = []
    snap_times = sorted(snapshot_times)
    wall0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(cfg.duration), unit="sim s", desc=f"quadrotor {'small' if cfg.small else 'full'}"
                   f"{' fov' if cfg.fov else ''}")
    li = 0
    k = 0
    cov_every = int(round((cfg.coverage_every or (5.0 if cfg.small else 60.0)) / dt))
    coverage = []
    free = free_points(cave)
    last_plan = -10 ** 9
    watch = ProgressWatch()
    sdf_done = np.zeros(0)
    for k in range(steps):
        t = k * dt
        x = np.r_[s.p, s.v]
        if k % scan_every == 0:
            pts, hit = scanner(s.p, s.yaw if cfg.fov else 0.0)
            counts["scans"] += 1
            if counts["scans"] % cfg.map_every == 0 or cfg.fov:
                seen = hit | (np.linalg.norm(pts - s.p, axis=1) >= sensor.max_range - 1e-6)
                mapper.insert(pts[seen], s.p, sensor.max_range)  # rays that stopped short are left out
                planner.observe(s.p, pts[seen], hit[seen])
            if cfg.fov:
                reach = min(cfg.envelope_reach, sensor.max_range)
                half = np.array([reach, reach, 3.0])
                cloud = envelope_points(mapper, s.p.copy(), half, n_cloud, z_range=(-0.5, cave.height + 0.5))
                # the envelope keeps the n_cloud points nearest the vehicle: it must reach past the rollout
                counts["envelope_radius_min"] = min(counts.get("envelope_radius_min", np.inf),
                                                    float(np.max(np.linalg.norm(cloud - s.p, axis=1))))
            else:
                cloud = pts
            near_fn = NearestPoints(cloud, fc.near)
            counts["new_scan"] = 1
            if snap_times and t >= snap_times[0]:
                snap_times.pop(0)
                snaps.append(dict(t=t, p=s.p.copy(), yaw=s.yaw, cloud=cloud.copy(), scan=pts.copy(), hit=hit.copy()))
        # no progress for 8 s (slower in narrow passages), or hovering: give up
        if k % plan_every == 0 and watch(t, s.p, planner.goal, planner.speed_factor(s.p)):
            planner.give_up(s.p)
            counts["goals given up"] = counts.get("goals given up", 0) + 1
            last_plan = -10 ** 9
        due = k - last_plan >= plan_every or (planner.reached(s.p) and k - last_plan >= plan_every // 4)
        if due and not planner.done:
            last_plan = k
            planner.refresh(s.p)
            planner.plan(s.p)
            counts["plans"] += 1
            counts["peeks"] = len(planner.peeked)
            if planner.done and done_time is None:
                done_time = t
                counts["declared explored at"] = f"({s.p[0]:.1f}, {s.p[1]:.1f}) m"
                counts["why no goal"] = "; ".join(f"{why}: {n}" for why, n in planner.rejected.items()) or "-"
        if k % filt_every == 0:
            v_des = planner.velocity(s.p)
            near = near_fn(s.p)
            if cfg.performance:
                vp, _, _ = performance_filter(x, v_des, near, fc)
                v_perf = np.asarray(vp)
            else:
                v_perf = v_des
            if cfg.safety:
                u, info = filt(x, v_perf, params={"points": cloud, "near": near})
                v_safe = np.asarray(u)
                weight, hval = float(info.extra.weight), float(info.extra.h)
                counts["filter_calls"] += 1
                counts["interventions"] += int(np.linalg.norm(v_safe - np.clip(v_perf, filt.system.u_min,
                                                                                filt.system.u_max)) > 0.05)
                counts["fallback"] += int(info.fell_back)
                if hval <= 0:
                    counts["infeasible_calls"] += 1
                    counts["infeasible_after_scan"] += counts.pop("new_scan", 0)
                counts.pop("new_scan", None)
            else:
                v_safe = np.clip(v_perf, filt.system.u_min, filt.system.u_max)
            if cfg.fov and np.hypot(*v_des[:2]) > 0.3:  # the camera looks where the planner goes
                err = np.angle(np.exp(1j * (np.arctan2(v_des[1], v_des[0]) - yaw_d)))
                yaw_d += np.clip(err, -2.0 * dt * filt_every, 2.0 * dt * filt_every)
        f, tau = controller(s, v_safe, yaw_d, dt, q)
        s = plant_step(s, f, tau, dt, q)
        if not np.all(np.isfinite(s.p)):
            raise FloatingPointError(f"vehicle state not finite at t = {t:.2f} s")
        if k % cfg.log_every == 0:
            for key, val in (("p", s.p), ("v", s.v), ("v_des", v_des), ("v_perf", v_perf), ("v_safe", v_safe)):
                L[key][li] = val
            L1["t"][li], L1["weight"][li], L1["h"][li] = t, weight, hval
            L1["d_points"][li] = float(np.min(np.linalg.norm(cloud - s.p, axis=1)))
            li += 1
        if bar is not None and k % int(cfg.control_rate) == 0:
            bar.update(1)
        if k % cov_every == cov_every - 1:
            coverage.append((t, explored_fraction(mapper, cave, free)))
            if cfg.checkpoint:
                import json

                from pathlib import Path

                part = {key: val[:li] for key, val in {**L, **L1}.items()}
                sdf_done = np.r_[sdf_done, cave.sdf(part["p"][len(sdf_done):])]
                wall_now = time.perf_counter() - wall0
                now = _metrics(cfg, cave, part, sdf_done, counts, t, wall_now, done_time, coverage, rays=False)
                Path(cfg.checkpoint).write_text(json.dumps(
                    {"t": t, "wall s": wall_now, "p": s.p.tolist(), "coverage": coverage, **counts,
                     "planner": planner_state(planner, v_des, v_safe), "metrics so far": now}, indent=1))
                save_planner_map(planner, Path(cfg.checkpoint).with_name("planner_map.npz"))
        if planner.done and np.linalg.norm(s.v) < 0.2:
            break
        if cfg.max_wall is not None and k % int(cfg.control_rate) == 0 and time.perf_counter() - wall0 > cfg.max_wall:
            counts["stopped at the wall-time limit"] = 1
            break
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - wall0
    flight = (k + 1) * dt
    logs = {key: val[:li] for key, val in {**L, **L1}.items()}
    sdf = cave.sdf(logs["p"])
    g, origin = mapper.grid(np.r_[-2.0, -2.0, 0.0], np.r_[cave.size + 2.0, cave.height])
    coverage.append((flight, explored_fraction(mapper, cave, free)))
    metrics = _metrics(cfg, cave, logs, sdf, counts, flight, wall, done_time, coverage)
    return RunResult(cfg, cave, logs["t"], logs["p"], logs["v"], logs["v_des"], logs["v_perf"], logs["v_safe"],
                     logs["weight"], logs["h"], logs["d_points"], sdf, metrics, coverage, g, origin, snaps)


def _metrics(cfg, cave, logs, sdf, counts, flight, wall, done_time, coverage, rays: bool = True) -> dict:
    """The run's numbers. "min distance to cave surface" is the least sdf along the flight (a lower bound);
    "min true clearance" the ray-sampled distance to the solid at the 5 positions of least sdf (``rays``
    False: not evaluated, None)."""
    explored = coverage[-1][1]
    t90 = next((tc for tc, f in coverage if f >= 0.9), None)
    t = logs["t"]
    dts = np.diff(t)
    vs = logs["v_safe"]
    tv = np.sum(np.linalg.norm(np.diff(vs, axis=0), axis=1)) / max(t[-1] - t[0], 1e-9)
    wt = np.sum(np.abs(np.diff(logs["weight"]))) / max(t[-1] - t[0], 1e-9)
    calls = max(counts["filter_calls"], 1)
    return {
        "mode": "restricted FOV" if cfg.fov else "360 lidar",
        "performance filter": cfg.performance,
        "safety filter": cfg.safety,
        "flight time s": float(flight),
        "exploration done at s": None if done_time is None else float(done_time),
        "explored fraction": float(explored),
        "time to 90% explored s": None if t90 is None else float(t90),
        "mean commanded speed m/s": float(np.mean(np.linalg.norm(logs["v_des"], axis=1))),
        "mean actual speed m/s": float(np.mean(np.linalg.norm(logs["v"], axis=1))),
        "min distance to cave surface m": float(np.min(sdf)),
        "min true clearance m": float(min(cave.clearance(q) for q in logs["p"][np.argsort(sdf)[:5]])) if rays
        else None,
        "min distance to points m": float(np.min(logs["d_points"])),
        "delta_h m": cfg.filter.delta_h,
        "intervention rate": counts["interventions"] / calls,
        "mean backup weight": float(np.mean(logs["weight"])),
        "command variation m/s^2": float(tv),
        "weight variation 1/s": float(wt),
        "infeasible calls": counts["infeasible_calls"],
        "infeasible after a scan": counts["infeasible_after_scan"],
        "fallbacks": counts["fallback"],
        "stopped at the wall-time limit": bool(counts.get("stopped at the wall-time limit", 0)),
        "envelope radius min m": counts.get("envelope_radius_min"),
        "scans": counts["scans"],
        "plans": counts["plans"],
        "goals given up": counts.get("goals given up", 0),
        "peeks": counts.get("peeks", 0),
        "declared explored at": counts.get("declared explored at"),
        "why no goal (clusters of the last plan)": counts.get("why no goal"),
        "wall s": float(wall),
        "sim/wall": float(flight / wall),
        "log dt s": float(np.median(dts)) if len(dts) else 0.0,
    }


def summary_text(results: list[RunResult]) -> str:
    """A markdown table of the runs' metrics."""
    keys = [k for k in results[0].metrics]
    lines = ["| metric | " + " | ".join(f"run {i + 1}" for i in range(len(results))) + " |",
             "|---" * (len(results) + 1) + "|"]
    for k in keys:
        vals = []
        for r in results:
            v = r.metrics[k]
            vals.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        lines.append(f"| {k} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def config_dict(cfg: RunConfig) -> dict:
    """The configuration as plain data (for JSON summaries)."""
    return asdict(cfg)


__all__ = ["RunConfig", "RunResult", "run", "summary_text", "explored_fraction", "free_points", "config_dict",
           "save_planner_map"]
