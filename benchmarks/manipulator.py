"""The manipulator filter call (issue #13): IRB 6640, T = 1.5 s, dt = 0.01 (151 constraint times), 13 states,
6 inputs. Reports the median call and its split: dynamics (f, g at x0 and the exact backup rollout),
rows (every component at every constraint time: Set.rates over the stored rollout), and the rest (row
selection, QP, verification), with the row count. Two human placements: far (the target passes, no QP)
and close (the QP acts). Run pinned to one core:

    taskset -c 0 python benchmarks/manipulator.py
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
        stored, _ = rollout_observe(mf.closed_loop, x0, g, 0.01, 150, lambda x, V, dx: (x, V, dx), 1, "rk4", None, 1)
        return mf.system.f(x0), mf.backup(x0), stored

    @jax.jit
    def rows(stored, c):  # every component at every constraint time, along one direction (Set.rates)
        X, V, DX = stored
        return safety.bind({"human": c}).rates(X, DX + V[:, :, 0])

    print(f"stride {args.stride}, working_set_rounds {args.rounds}")
    print(f"jax {jax.__version__}; build {build:.1f} s, first call (compile) {first:.1f} s; "
          f"rows of (21): {filt.num_constraint_rows} (components x constraint times + backup set), "
          f"{filt.rows_per_step} kept per part and time")
    st = dynamics(jnp.asarray(x))
    print("| human | call (ms) | rate (Hz) | dynamics + rollout (ms) | all rows (ms) | rest: selection, QP, checks (ms) "
          "| status | kept rows | rounds |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, c in (("far (6, 0) m", np.array([6.0, 0.0])), ("close (2.6, 0) m", np.array([2.6, 0.0]))):
        call = median_ms(lambda: filt(x, push, params={"human": c}))
        dyn = median_ms(lambda: jax.block_until_ready(dynamics(jnp.asarray(x))))
        rw = median_ms(lambda: jax.block_until_ready(rows(st[2], jnp.asarray(c))))
        _, info = filt(x, push, params={"human": c})
        print(f"  qp iterations {int(info.qp_iterations)}")
        print(f"| {name} | {call:.2f} | {1e3 / call:.0f} | {dyn:.2f} | {rw:.2f} | {max(call - dyn - rw, 0):.2f} "
              f"| {int(info.status)} | {int(info.extra.working_set)} | {int(info.extra.rounds)} |")


if __name__ == "__main__":
    main()
