"""Per-call latency of the robust implicit filter (issue #18) against the nominal one, same process.

    taskset -c 0 .venv/bin/python benchmarks/robust.py [--calls 2000]

Pendulum (Sec. III-C), T = 5 s, dt = 0.01, RK4 steps of 0.1 s with Hermite dense output (interpolate = 10,
the campaigns' configuration): the nominal ImplicitFilter; the robust filter for +-10 % mismatch on
(gravity, input gain) (4 parameter-corner rollouts, safefilter.robust.robust_filter); the robust filter
for |d| <= 0.05 on theta'' (2 additive vertices); the same three for the BlendingFilter (ramp6, the pendulum app's normalisation;
safefilter.robust.robust_blending_filter). Medians over ``--calls`` calls on random states of the
safety set after warm-up, the jitted ``filt.step`` and the NumPy call; ratios against the nominal filter of
the same kind. Prints a Markdown table.

    taskset -c 0 .venv/bin/python benchmarks/robust.py --app segway [--calls 1000]

Segway (Sec. VII-A), the campaigns' filters (``as_setup("segway", interpolate=10, ...)``: T = 1 s, dt = 0.01,
class-K gains alpha = 3, alpha_b = 0.25): nominal; robust for +-10 % mismatch on (mb, Jw, K, mu_v) (16 corners);
robust for |d| <= 0.05 on v', psi'' (4 additive vertices); states uniform in the campaign's sampling box
(|v|, |psi_dot| <= 1), commands uniform in U. Also the build time of each filter.
"""

from __future__ import annotations

import argparse
import time

import safefilter  # noqa: F401  (XLA CPU option before JAX initialises)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from safefilter.apps import pendulum  # noqa: E402
from safefilter.apps.pendulum.campaign import robust_parts  # noqa: E402
from safefilter.apps.pendulum.blending import SCALE, SCALE_B_FRACTION, blending_filter  # noqa: E402
from safefilter.robust import robust_blending_filter, robust_filter  # noqa: E402


def median_us(fn, X, U, warmup: int = 100) -> float:
    for i in range(warmup):
        jax.block_until_ready(fn(X[i % len(X)], U[i % len(U)]))
    ts = np.empty(len(X))
    for i in range(len(X)):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(X[i], U[i]))
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--app", choices=("pendulum", "segway"), default="pendulum")
    args = ap.parse_args()
    if args.app == "segway":
        return segway(args.calls)
    p = pendulum.make()
    kw = {"interpolate": 10}
    filters = {"nominal": p.filter(5.0, 0.01, **kw), "blending nominal": blending_filter(p, 5.0, 0.01, **kw)}
    bkw = {"scale": SCALE, "scale_b": SCALE_B_FRACTION * p.backup_set.level, **kw}
    for name, decl in (("mismatch 0.1", {"mismatch": 0.1}), ("|d| <= 0.05", {"disturbance": 0.05})):
        bound, ro = robust_parts(p, **decl)
        filters[f"robust, {name}"] = robust_filter(p.system, p.safety, p.backup, p.backup_set, bound, 5.0, 0.01,
                                                   rollout=ro, **kw)
        filters[f"blending robust, {name}"] = robust_blending_filter(p.system, p.safety, p.backup, p.backup_set,
                                                                     bound, 5.0, 0.01, rollout=ro, **bkw)
    rng = np.random.default_rng(0)
    X = rng.uniform(-np.pi, np.pi, (args.calls, 2))
    U = rng.uniform(-1.5, 1.5, (args.calls, 1))
    table(filters, X, U, ("", "blending "))
    print(f"\njax {jax.__version__}, numpy {np.__version__}, {args.calls} calls each")


def table(filters: dict, X, U, kinds, extra: dict | None = None) -> None:
    """Time every filter (jitted step, NumPy call) and print the Markdown table, ratios against the nominal
    filter of the same kind (a name prefix in ``kinds``); ``extra``: one more column per filter (name: text)."""
    rows = []
    for name, f in filters.items():
        step = jax.jit(f.step)
        us_step = median_us(lambda x, u: step(jnp.asarray(x), jnp.asarray(u))[0], X, U)
        us_call = median_us(lambda x, u: f(x, u)[0], X, U)
        rows.append((name, us_step, us_call))
    base = {kind: next(r for r in rows if r[0] == f"{kind}nominal") for kind in kinds}
    head = " build [s] |" if extra else ""
    print(f"| filter | jitted step [us] | ratio | NumPy call [us] | ratio |{head}")
    print("|---|---|---|---|---|" + ("---|" if extra else ""))
    for name, a, b in rows:
        ref = base[max((k for k in kinds if name.startswith(k)), key=len)]
        more = f" {extra[name]} |" if extra else ""
        print(f"| {name} | {a:.0f} | {a / ref[1]:.2f} | {b:.0f} | {b / ref[2]:.2f} |{more}")


def segway(calls: int) -> None:
    """The Segway's three campaign filters (nominal, 16 mismatch corners, 4 additive vertices), same process."""
    from safefilter.apps.segway.model import sampling_domain
    from safefilter.verify.campaign import as_setup

    filters, build = {}, {}
    for name, robust in (("nominal", None), ("robust, mismatch 0.1 (16 corners)", {"mismatch": 0.1}),
                         ("robust, |d| <= 0.05 (4 vertices)", {"disturbance": 0.05})):
        t0 = time.perf_counter()
        filt = as_setup("segway", interpolate=10, **({"robust": robust} if robust else {})).filt
        build[name] = f"{time.perf_counter() - t0:.0f}"
        filters[name] = filt
        print(f"built {name} in {build[name]} s", flush=True)
    f = filters["nominal"]
    lo, hi = sampling_domain(f.safety, 1.0, 1.0)
    rng = np.random.default_rng(0)
    X = rng.uniform(lo, hi, (calls, len(lo)))
    U = rng.uniform(f.system.u_min, f.system.u_max, (calls, len(f.system.u_min)))
    table(filters, X, U, ("",), build)
    print(f"\njax {jax.__version__}, numpy {np.__version__}, {calls} calls each")


if __name__ == "__main__":
    main()
