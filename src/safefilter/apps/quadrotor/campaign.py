"""`safefilter verify quadrotor`: many short flights in random caves against adversarial commands, one
compiled, batched closed loop (lidar -> blending filter -> cascade PID -> rigid body), counting collisions
with the **true** cave surface.

The safety claim of Sec. VII-D is the filter's, not the planner's, so the planner (a Python loop with
OctoMap, ~1 sim/wall) is replaced by adversarial velocity commands; everything below the planner is the
app's real code path, in JAX and batched over flights (``jax.vmap``) in one ``jax.jit``:

* world: ``generate(seed, small=True)`` caves (a new seed per flight), capsules and rocks padded to fixed
  sizes so all caves share one compiled loop;
* sensor: the 360-degree lidar of lidar.py (same ray pattern, sphere tracing on the same distance field,
  walls vertical, floor and ceiling exact), at 10 Hz. Per scan the ``capsules`` capsules nearest the
  vehicle are marched (dropping capsules only lowers the union's sdf, so rays stop at or before the true
  surface: every returned point is on the surface or in free space, never behind a wall), and a ray that
  has not converged after ``iterations`` steps returns the point it reached (a free point, treated as an
  obstacle point like a max-range end);
* filter: the app's ``make_filter`` (blending (66)-(67) over all cloud points, exact along the rollout)
  through its pure ``step``, with the 64 nearest cloud points for the backup law (``jax.lax.top_k``
  instead of a k-d tree: exact nearest points), at ``filter_rate`` (zero-order hold);
* plant: the cascade PID and rigid body of vehicle.py (a JAX transcription, tested against it), 300 Hz;
* adversaries (per flight, one of): ``wall`` (5 m/s straight at the nearest cloud point, re-aimed every
  scan, vertical included), ``bangbang`` (random corners of the command box held 0.2-2 s), ``random``
  (uniform random commands in the box held 0.1-1 s);
* start: hovering at a random free point (sdf >= 0.5 m, height 0.6-2.4 m).

Measured per flight: the least cave sdf over every plant step (a lower bound on the distance to the true
surface: > 0 means no collision, sound), the least distance to the current cloud, filter calls with h <= 0
(outside the SBI after a scan: the filter outputs V_bak, Fig. 31) and fallbacks. Not simulated: mapping,
planner, performance filter, the restricted-FOV envelope, sensor noise, state-estimation error.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .cave import generate, sdf_local
from .lidar import HIT_TOL, lidar
from .safety import V_MAX, VZ_MAX, FilterConfig, make_filter
from .vehicle import G, QuadParams

ADVERSARIES = ("wall", "bangbang", "random")  # the default campaign; "corners" (outside the planner's set) on request


@dataclass(frozen=True)
class CampaignConfig:
    """Flights (count, seconds), lidar pattern (azimuths x elevations + up/down, range), marching limits,
    rates, batch size and seed."""

    flights: int = 1000
    duration: float = 60.0
    azimuths: int = 60
    elevations: int = 6
    max_range: float = 15.0
    capsules: int = 16
    iterations: int = 24
    control_rate: float = 300.0
    filter_rate: float = 50.0
    scan_rate: float = 10.0
    chunk: int = 16
    seed: int = 0
    caves: int = 50  # distinct cave seeds (seed + 0 .. caves - 1), cycled over the flights
    adversaries: tuple = ADVERSARIES  # cycled over the flights
    filter: FilterConfig = FilterConfig()


# ---------------------------------------------------------------- the vehicle (vehicle.py in JAX)

def controller_step(state, V, dt, q: QuadParams):
    """One cascade + rigid-body step (vehicle.controller then vehicle.plant_step, yaw_d = 0), pure JAX.
    ``state`` = (p, v, R (3, 3), w, integral)."""
    p, v, R, w, integral = state
    J = jnp.asarray(q.inertia)
    e = V - v
    integral = jnp.clip(integral + e * dt, -2.0, 2.0)
    a = q.k_v * e + q.k_i * integral
    F = q.mass * (a + jnp.array([0.0, 0.0, G])) + q.drag * v
    F = F.at[2].set(jnp.maximum(F[2], 0.2 * q.mass * G))
    horiz = jnp.hypot(F[0], F[1])
    lim = F[2] * np.tan(q.tilt_max)
    F = jnp.concatenate([F[:2] * jnp.where(horiz > lim, lim / jnp.maximum(horiz, 1e-12), 1.0), F[2:]])
    fmax = q.twr * q.mass * G
    nF = jnp.linalg.norm(F)
    F = jnp.where(nF > fmax, F * fmax / nF, F)
    nF = jnp.minimum(nF, fmax)
    b3 = F / nF
    c = jnp.array([1.0, 0.0, 0.0])
    b2 = jnp.cross(b3, c)
    b2 = b2 / jnp.linalg.norm(b2)
    Rd = jnp.stack([jnp.cross(b2, b3), b2, b3], axis=1)
    E = Rd.T @ R - R.T @ Rd
    eR = 0.5 * jnp.array([E[2, 1], E[0, 2], E[1, 0]])
    wd = -q.k_R * eR
    tau = jnp.clip(J * (q.k_w * (wd - w)) + jnp.cross(w, J * w), -q.tau_max, q.tau_max)
    f = jnp.clip(F @ R[:, 2], 0.0, fmax)
    h = dt / 2
    for _ in range(2):  # plant_step's two semi-implicit Euler substeps
        acc = f / q.mass * R[:, 2] - jnp.array([0.0, 0.0, G]) - q.drag / q.mass * v
        v = v + h * acc
        p = p + h * v
        w = w + h * (tau - jnp.cross(w, J * w)) / J
        R = R @ _expm_so3(w * h)
    return p, v, R, w, integral


def _expm_so3(wh):
    """exp([wh]_x) by Rodrigues (the small-angle branch of vehicle._expm_so3 as a where)."""
    th = jnp.linalg.norm(wh)
    K = jnp.array([[0.0, -wh[2], wh[1]], [wh[2], 0.0, -wh[0]], [-wh[1], wh[0], 0.0]])
    ths = jnp.maximum(th, 1e-9)
    big = jnp.eye(3) + jnp.sin(ths) / ths * K + (1 - jnp.cos(ths)) / ths ** 2 * (K @ K)
    return jnp.where(th < 1e-9, jnp.eye(3) + K, big)


# ---------------------------------------------------------------- the lidar (lidar.Scanner in JAX)

def scan(p, cave, sensor, cfg: CampaignConfig):
    """Cloud (N, 3) of a scan from p: lidar.Scanner's geometry (2-D march per azimuth, walls vertical, floor and
    ceiling exact) on the ``cfg.capsules`` capsules nearest p and all rocks, ``cfg.iterations`` march steps."""
    a, b, r, rocks, height = (jnp.asarray(v) for v in cave)
    dirs, inv, c, dz, d3 = sensor
    az2 = jnp.asarray(dirs)
    # nearest capsules by the distance from p to the capsule's surface (dropping others is conservative)
    ab = b - a
    t = jnp.clip(jnp.sum((p[:2] - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    gap = jnp.linalg.norm(p[:2] - a - t[:, None] * ab, axis=1) - r
    _, sel = jax.lax.top_k(-gap, cfg.capsules)
    a, b, r = a[sel], b[sel], r[sel]
    R = cfg.max_range

    def body(_, t2):
        q = jnp.concatenate([p[:2] + t2[:, None] * az2, jnp.full((az2.shape[0], 1), 1e6)], axis=1)  # no slab cap
        d = sdf_local(q, a, b, r, rocks, jnp.inf, xp=jnp)
        return jnp.where((d > HIT_TOL) & (t2 < R), jnp.minimum(t2 + jnp.maximum(d, 0.0), R), t2)

    t2 = jax.lax.fori_loop(0, cfg.iterations, body, jnp.zeros(az2.shape[0]))[inv]
    cs = jnp.asarray(c)
    t_wall = jnp.where(cs > 1e-9, t2 / jnp.maximum(cs, 1e-9), jnp.inf)
    t_wall = jnp.where((cs > 1e-9) & (t2 >= R), jnp.inf, t_wall)
    dzs = jnp.asarray(dz)
    t_slab = jnp.where(dzs > 1e-12, (height - p[2]) / jnp.where(dzs > 1e-12, dzs, 1.0),
                       jnp.where(dzs < -1e-12, p[2] / jnp.where(dzs < -1e-12, -dzs, 1.0), jnp.inf))
    tt = jnp.minimum(jnp.minimum(t_wall, t_slab), R)
    return p + tt[:, None] * jnp.asarray(d3)


def pack_sensor(cfg: CampaignConfig):
    """(unique plan-view directions (A, 2), ray -> azimuth index, |d_xy|, d_z, 3-D directions) of the lidar."""
    s = lidar(cfg.azimuths, cfg.elevations, max_range=cfg.max_range, rate=cfg.scan_rate)
    d = s.directions
    c = np.hypot(d[:, 0], d[:, 1])
    az = np.round(np.arctan2(d[:, 1], d[:, 0]), 9)
    az[c < 1e-9] = 0.0
    uaz, inv = np.unique(az, return_inverse=True)
    return np.c_[np.cos(uaz), np.sin(uaz)], inv, c, d[:, 2], d


def pack_caves(seeds, pad_capsules: int = 128, pad_rocks: int = 8):
    """Capsules (B, S, 2), (B, S, 2), (B, S) and rocks (B, K, 3) of the caves ``seeds``, padded to fixed sizes
    (padding capsules far away with radius -1: never the max; padding rocks far away with radius 0)."""
    A, Bs, Rr, K = [], [], [], []
    for s in seeds:
        cv = generate(int(s), small=True)
        n, m = len(cv.a), len(cv.rocks)
        if n > pad_capsules or m > pad_rocks:
            raise ValueError(f"cave {s}: {n} capsules / {m} rocks exceed the padding {pad_capsules} / {pad_rocks}")
        far = np.full((pad_capsules - n, 2), 1e6)
        A.append(np.r_[cv.a, far])
        Bs.append(np.r_[cv.b, far + 1.0])
        Rr.append(np.r_[cv.r, -np.ones(pad_capsules - n)])
        K.append(np.r_[cv.rocks, np.tile([[1e6, 1e6, 0.0]], (pad_rocks - m, 1))])
    return np.array(A), np.array(Bs), np.array(Rr), np.array(K)


def start_points(seeds, rng: np.random.Generator) -> np.ndarray:
    """A random free hover point per cave (sdf >= 0.5 m, height 0.6-2.4 m), by rejection."""
    out = []
    for s in seeds:
        cv = generate(int(s), small=True)
        while True:
            P = np.c_[rng.uniform(0, cv.size[0], 256), rng.uniform(0, cv.size[1], 256), rng.uniform(0.6, 2.4, 256)]
            ok = P[cv.sdf(P) >= 0.5]
            if len(ok):
                out.append(ok[0])
                break
    return np.array(out)


def commands(rng: np.random.Generator, kind: str, scans: int) -> np.ndarray:
    """(scans, 4) per-scan command rows: (Vx, Vy, Vz, at-wall flag), inside the planner's command set
    (|V_xy| <= V_MAX, |V_z| <= VZ_MAX). ``wall``: flag 1 (aimed in the loop); ``bangbang``: full speed in a
    random horizontal direction and full up or down, held 0.2-2 s; ``random``: uniform in that set, held
    0.1-1 s. ``corners``: the corners of the filter's input box (|V_x| = |V_y| = 5, |V_xy| = 7.1 m/s, beyond the
    planner's cap), held 0.2-2 s."""
    if kind not in ADVERSARIES + ("corners",):
        raise ValueError(f"unknown adversary {kind!r}: choose from {ADVERSARIES + ('corners',)}")
    out = np.zeros((scans, 4))
    if kind == "wall":
        out[:, 3] = 1.0
        return out
    lo, hi = (1, 10) if kind == "random" else (2, 20)
    i = 0
    while i < scans:
        n = int(rng.integers(lo, hi + 1))
        ang = rng.uniform(0, 2 * np.pi)
        if kind == "corners":
            v = np.array([V_MAX, V_MAX, VZ_MAX]) * rng.choice([-1.0, 1.0], 3)
        elif kind == "bangbang":
            v = np.r_[V_MAX * np.cos(ang), V_MAX * np.sin(ang), VZ_MAX * rng.choice([-1.0, 1.0])]
        else:
            v = np.r_[V_MAX * np.sqrt(rng.uniform()) * np.array([np.cos(ang), np.sin(ang)]), VZ_MAX * rng.uniform(-1, 1)]
        out[i:i + n, :3] = v
        i += n
    return out


def make_flights(cfg: CampaignConfig, fc: FilterConfig = FilterConfig(), q: QuadParams = QuadParams()):
    """The compiled batched flight: ``fly(x0 (B, 3), cmds (B, scans, 4), caves) -> metrics dict of (B,)``."""
    sensor = pack_sensor(cfg)
    n_pts = len(sensor[4])
    filt = make_filter(fc, n_pts)
    step = filt.step
    dt = 1.0 / cfg.control_rate
    per_filter = int(round(cfg.control_rate / cfg.filter_rate))
    per_scan = int(round(cfg.filter_rate / cfg.scan_rate))
    scans = int(round(cfg.duration * cfg.scan_rate))
    if per_filter * cfg.filter_rate != cfg.control_rate or per_scan * cfg.scan_rate != cfg.filter_rate:
        raise ValueError("control_rate / filter_rate / scan_rate must be whole multiples of each other")

    def one(x0, cmds, a, b, r, rocks):
        cave = (a, b, r, rocks, 3.0)
        true_sdf = partial(sdf_local, a=a, b=b, r=r, rocks=rocks, height=3.0, xp=jnp)
        state = (x0, jnp.zeros(3), jnp.eye(3), jnp.zeros(3), jnp.zeros(3))

        def scan_body(carry, cmd):
            state, m = carry
            cloud = scan(state[0], cave, sensor, cfg)
            d2 = jnp.sum((cloud - state[0]) ** 2, axis=1)
            aim = cloud[jnp.argmin(d2)] - state[0]
            aim = aim / jnp.maximum(jnp.linalg.norm(aim), 1e-9) * V_MAX
            aim = jnp.concatenate([aim[:2], jnp.clip(aim[2:], -VZ_MAX, VZ_MAX)])
            v_des = jnp.where(cmd[3] > 0.5, aim, cmd[:3])

            def filter_body(carry, _):
                state, m = carry
                x = jnp.concatenate([state[0], state[1]])
                dd = jnp.sum((cloud - state[0]) ** 2, axis=1)
                _, idx = jax.lax.top_k(-dd, fc.near)
                u, info = step(x, v_des, {"points": cloud, "near": cloud[idx]})
                bad = ~jnp.all(jnp.isfinite(u))
                u = jnp.where(bad, jnp.zeros(3), u)

                def ctrl(s, _):
                    s = controller_step(s, u, dt, q)
                    return s, true_sdf(s[0][None])[0]

                state, sd = jax.lax.scan(ctrl, state, None, length=per_filter)
                m = dict(m, sdf=jnp.minimum(m["sdf"], jnp.min(sd)),
                         d_cloud=jnp.minimum(m["d_cloud"], jnp.sqrt(jnp.min(dd))),
                         infeasible=m["infeasible"] + (info.extra.h <= 0),
                         fallbacks=m["fallbacks"] + (info.status != 0) + bad,
                         weight=m["weight"] + info.extra.weight, speed=m["speed"] + jnp.linalg.norm(state[1]),
                         intervene=m["intervene"] + (jnp.linalg.norm(u - jnp.clip(v_des, filt.system.u_min,
                                                                                    filt.system.u_max)) > 0.05))
                return (state, m), None

            (state, m), _ = jax.lax.scan(filter_body, (state, m), None, length=per_scan)
            return (state, m), None

        zero = jnp.zeros((), jnp.int32)
        m0 = dict(sdf=jnp.inf, d_cloud=jnp.inf, infeasible=zero, fallbacks=zero, weight=0.0, speed=0.0,
                  intervene=zero)
        (state, m), _ = jax.lax.scan(scan_body, (state, m0), cmds)
        calls = scans * per_scan
        return dict(m, weight=m["weight"] / calls, speed=m["speed"] / calls,
                    intervene=m["intervene"] / calls, finite=jnp.all(jnp.isfinite(state[0])))

    return jax.jit(jax.vmap(one)), scans


def run_campaign(cfg: CampaignConfig = CampaignConfig(), out: str | Path | None = None, progress: bool = True) -> dict:
    """Fly ``cfg.flights`` flights in chunks of ``cfg.chunk``; returns (and writes to ``out``/summary) the summary.
    With ``out``, each finished chunk is appended to ``out``/flights.jsonl and a rerun resumes after it."""
    rng = np.random.default_rng(cfg.seed)
    seeds = cfg.seed * 100_003 + np.arange(cfg.flights) % cfg.caves
    kinds = [cfg.adversaries[i % len(cfg.adversaries)] for i in range(cfg.flights)]
    fly, scans = make_flights(cfg, cfg.filter)
    caves = {int(s): pack_caves([s]) for s in np.unique(seeds)}
    x0 = start_points(seeds, rng)
    cmds = np.stack([commands(rng, k, scans) for k in kinds])
    rows = []
    log = None
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        log = out / "flights.jsonl"
        if log.exists():
            rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
            if rows and rows[0].get("config") != json.loads(json.dumps(asdict(cfg))):
                raise ValueError(f"{log} holds flights of another configuration: remove it or use another --out")
    done = len(rows)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.flights, initial=done, unit="flight", desc="verify quadrotor")
    wall0 = time.perf_counter()
    for c0 in range(done - done % cfg.chunk, cfg.flights, cfg.chunk):
        idx = np.arange(c0, min(c0 + cfg.chunk, cfg.flights))
        full = np.r_[idx, np.full(cfg.chunk - len(idx), idx[-1])]  # pad the last chunk: one compiled shape
        cv = [np.concatenate([caves[int(seeds[i])][j] for i in full]) for j in range(4)]
        t0 = time.perf_counter()
        res = jax.device_get(fly(jnp.asarray(x0[full]), jnp.asarray(cmds[full]), *map(jnp.asarray, cv)))
        wall = time.perf_counter() - t0
        for k, i in enumerate(idx):
            if i < done:
                continue
            row = {"flight": int(i), "cave seed": int(seeds[i]), "adversary": kinds[i], "start": x0[i].tolist(),
                   **{key: (float(v[k]) if np.ndim(v[k]) == 0 else v[k].tolist()) for key, v in res.items()},
                   "chunk wall s": wall}
            if not rows:
                row["config"] = asdict(cfg)
            rows.append(row)
            if log is not None:
                with log.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
        if bar is not None:
            bar.update(len(idx) - max(0, done - c0))
    if bar is not None:
        bar.close()
    summary = summarise(rows, cfg)
    summary["wall s (this process)"] = time.perf_counter() - wall0
    if out is not None:
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def summarise(rows: list, cfg: CampaignConfig) -> dict:
    """Collisions (least sdf <= 0), least true distance, least cloud distance, per adversary and overall."""
    def part(rs):
        sdf = np.array([r["sdf"] for r in rs])
        return {"flights": len(rs), "collisions (sdf <= 0)": int(np.sum(sdf <= 0)),
                "min distance to the true surface m": float(sdf.min()),
                "flights with sdf < delta_h": int(np.sum(sdf < FilterConfig().delta_h)),
                "min distance to the cloud m": float(min(r["d_cloud"] for r in rs)),
                "filter calls with h <= 0": int(sum(r["infeasible"] for r in rs)),
                "fallbacks": int(sum(r["fallbacks"] for r in rs)),
                "non-finite states": int(sum(not r["finite"] for r in rs)),
                "mean speed m/s": float(np.mean([r["speed"] for r in rs])),
                "mean backup weight": float(np.mean([r["weight"] for r in rs])),
                "intervention rate": float(np.mean([r["intervene"] for r in rs]))}

    out = {"config": asdict(cfg), "all": part(rows),
           "chunk wall s (median)": float(np.median([r["chunk wall s"] for r in rows])),
           "simulated s": len(rows) * cfg.duration}
    for k in ADVERSARIES + ("corners",):
        rs = [r for r in rows if r["adversary"] == k]
        if rs:
            out[k] = part(rs)
    worst = min(rows, key=lambda r: r["sdf"])
    out["worst flight"] = {k: worst[k] for k in ("flight", "cave seed", "adversary", "start", "sdf")}
    return out


def figure(rows: list, path: str | Path) -> Path:
    """Histogram of each flight's least distance to the true surface (sdf) per adversary, with Delta_h."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    kinds = [k for k in ADVERSARIES + ("corners",) if any(r["adversary"] == k for r in rows)]
    vals = [[r["sdf"] for r in rows if r["adversary"] == k] for k in kinds]
    ax.hist(vals, bins=30, label=[f"{k} ({len(v)})" for k, v in zip(kinds, vals)], stacked=True)
    ax.axvline(FilterConfig().delta_h, color="k", ls="--", label="Delta_h")
    ax.axvline(0.0, color="r", label="surface")
    ax.set_xlabel("least distance to the true cave surface over a flight (sdf lower bound) [m]")
    ax.set_ylabel("flights")
    ax.set_title(f"verify quadrotor: {len(rows)} flights of {rows[0]['config']['duration']:g} s")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


_GENERIC = {"mismatch": 0.0, "disturbance": 0.0, "robust": False, "noise": 0.0, "delay": False, "interpolate": 1,
            "horizon": None, "dt": None, "backend": "local"}


def cmd_verify(args) -> int:
    """`safefilter verify quadrotor` (App.verify): --trials flights of --duration s (use 60) in chunks of
    min(--chunk, 32), seed --seed, results and resume in --out; exit 1 on a collision or a non-finite state.
    The generic campaign's options that have no meaning here must stay at their defaults."""
    import sys

    bad = [k for k, v in _GENERIC.items() if getattr(args, k, v) != v]
    if bad:  # like argparse's parser.error: message on stderr, exit status 2, before any work
        print(f"safefilter verify: error: verify quadrotor: {', '.join('--' + k for k in bad)} not supported (its "
              "campaign replaces the planner by adversarial commands on the real loop)", file=sys.stderr)
        raise SystemExit(2)
    cfg = CampaignConfig(flights=args.trials, duration=args.duration, chunk=min(args.chunk, 32), seed=args.seed)
    out = Path(args.out) / "quadrotor"
    s = run_campaign(cfg, out=out, progress=True)
    text = json.dumps(s, indent=1)
    (out / "summary_quadrotor.txt").write_text(text + "\n")
    rows = [json.loads(line) for line in (out / "flights.jsonl").read_text().splitlines() if line.strip()]
    figure(rows, out / "quadrotor_verify.png")
    print(text)
    return 1 if s["all"]["collisions (sdf <= 0)"] or s["all"]["non-finite states"] else 0


__all__ = ["cmd_verify", "figure", "CampaignConfig", "ADVERSARIES", "run_campaign", "make_flights", "controller_step", "scan",
           "summarise", "commands", "pack_caves", "pack_sensor", "start_points"]
