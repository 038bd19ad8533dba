"""The manipulator filter call (issue #13): IRB 6640, T = 1.5 s, dt = 0.01 (151 constraint times), 13 states,
6 inputs. Reports the median call and its split: dynamics (f, g at x0 and the exact backup rollout),
rows (every component at every constraint time along the m + 1 = 7 directions f_cl and Q g: Set.rates
over the stored rollout, what the reduced path evaluates once), and the rest (row selection, QP,
verification), with the row count, at one state with the human far and close; then over --states
random states and commands (human 1.5-4 m away) the median call, the fallback rate and the mean
|u - u_des| (sum over joints, N m), so a speed-up that changes the answers shows. Run pinned to one
core, on two checkouts to compare (the same script; old = a worktree of the baseline commit):

    PYTHONPATH=src taskset -c 0 python benchmarks/manipulator.py --label new
    PYTHONPATH=/tmp/wt-manip2-old/src taskset -c 0 python benchmarks/manipulator.py --label old

On a machine shared with other jobs the median is inflated; the minimum over the random states is
printed beside it (a lower bound of the unloaded call).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)


def median_ms(fn, reps: int = 50) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--stride", type=int, default=1, help="constraint times every stride rollout steps")
    ap.add_argument("--rounds", type=int, default=3, help="working-set growth rounds of the reduced path")
    ap.add_argument("--states", type=int, default=60, help="random states for the rates and intervention")
    ap.add_argument("--label", default="this checkout")
    args = ap.parse_args()
    from safefilter.apps.manipulator.model import irb6640
    from safefilter.apps.manipulator.safety import N_Q, ManipulatorFilter
    from safefilter.flow import rollout_observe

    mf = ManipulatorFilter(irb6640())
    t0 = time.perf_counter()
    filt = mf.make(1.5, 0.01, epsilon=0.02, check_backup_set=False, stride=args.stride,
                   working_set_rounds=args.rounds)
    build = time.perf_counter() - t0
    x = np.concatenate([mf.arm.home, np.zeros(N_Q), [0.0]])
    x[1], x[2], x[7] = 0.5, -0.9, 0.3
    push = np.array([0.0, 4000.0, 2000.0, 0.0, 0.0, 0.0])
    t0 = time.perf_counter()
    filt(x, push, params={"human": np.array([6.0, 0.0])})
    first = time.perf_counter() - t0
    safety = mf.safety_set()

    @jax.jit
    def dynamics(x0):  # f(x0), g(x0), u_b(x0) and the stored rollout of the exact closed loop with 6 directions
        g = mf.system.g(x0)
        stored, _ = rollout_observe(mf.closed_loop, x0, g, 0.01, 150, lambda x, V, dx: (x, V, dx), args.stride, "rk4",
                                    None, 1)
        return mf.system.f(x0), mf.backup(x0), stored

    @jax.jit
    def rows(stored, c):  # every component at every constraint time along the 7 directions f_cl, Q g (Set.rates)
        X, V, DX = stored
        dirs = jnp.concatenate([DX[None], jnp.moveaxis(V, -1, 0)])
        return jax.vmap(lambda W: safety.bind({"human": c}).rates(X, W))(dirs)

    print(f"{args.label}: stride {args.stride}, working_set_rounds {args.rounds}")
    print(f"jax {jax.__version__}; build {build:.1f} s, first call (compile) {first:.1f} s; "
          f"rows of (21): {filt.num_constraint_rows} (components x constraint times + backup set), "
          f"{filt.rows_per_step} kept per part and time")
    st = dynamics(jnp.asarray(x))
    print("| human | call (ms) | rate (Hz) | dynamics + rollout (ms) | all rows, 7 directions (ms) "
          "| rest: selection, QP, checks (ms) | status | kept rows | rounds | QP iterations (last solve) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, c in (("far (6, 0) m", np.array([6.0, 0.0])), ("close (2.6, 0) m", np.array([2.6, 0.0]))):
        call = median_ms(lambda: filt(x, push, params={"human": c}))
        dyn = median_ms(lambda: jax.block_until_ready(dynamics(jnp.asarray(x))))
        rw = median_ms(lambda: jax.block_until_ready(rows(st[2], jnp.asarray(c))))
        _, info = filt(x, push, params={"human": c})
        print(f"| {name} | {call:.2f} | {1e3 / call:.0f} | {dyn:.2f} | {rw:.2f} | {max(call - dyn - rw, 0):.2f} "
              f"| {int(info.status)} | {int(info.extra.working_set)} | {int(info.extra.rounds)} "
              f"| {int(info.qp_iterations)} |")
    # random states near the leaning pose, random commands, the human 1.5-4 m in front
    rng = np.random.default_rng(0)
    tau = mf.arm.tau_max
    ts, fell, dev, acted, status = [], [], [], [], {}
    for _ in range(args.states):
        xs = x.copy()
        xs[:N_Q] += rng.uniform(-0.3, 0.3, N_Q)
        xs[N_Q:2 * N_Q] = rng.uniform(-0.3, 0.3, N_Q)
        ud = rng.uniform(-0.6, 0.6, N_Q) * tau
        c = np.array([rng.uniform(1.5, 4.0), rng.uniform(-1.0, 1.0)])
        filt(xs, ud, params={"human": c})
        t0 = time.perf_counter()
        u, info = filt(xs, ud, params={"human": c})
        ts.append(time.perf_counter() - t0)
        fell.append(bool(info.fell_back))
        dev.append(np.abs(u - ud).sum())
        acted.append(int(info.status) == 0 and np.abs(u - ud).max() > 1e-6 * tau.max())
        status[int(info.status)] = status.get(int(info.status), 0) + 1
    med = 1e3 * float(np.median(ts))
    print(f"\n{args.label}: {args.states} random states: median call {med:.2f} ms ({1e3 / med:.0f} Hz), "
          f"min {1e3 * min(ts):.2f} ms, max {1e3 * max(ts):.2f} ms; fallback {100 * np.mean(fell):.1f} %, QP acted (OK, u != u_des) "
          f"{100 * np.mean(acted):.1f} %, mean |u - u_des| {np.mean(dev):.1f} N m; status counts {status}")


if __name__ == "__main__":
    main()
