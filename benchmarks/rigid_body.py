"""Rigid-body dynamics in JAX for the manipulator (issue #13): safefilter.robots (own serial chain) vs adam-robotics.

UR10 from example-robot-data; Pinocchio (pin) is the accuracy oracle. Times are medians of jitted calls
(float64, CPU), per call: M(q) + b(q, qd) at one state, the same vmapped over 151 states (one backup
rollout's constraint times), and a JVP of b in one direction. Run pinned to one core:

    taskset -c 0 python benchmarks/rigid_body.py
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)


def median_us(fn, *args, reps: int = 200) -> float:
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(ts))


def attempt(fn, *args):
    """fn(*args), or the exception's type when it fails (adam 0.5 under vmap with jax 0.10 does)."""
    try:
        return f"{fn(*args):.1f}"
    except Exception as e:  # noqa: BLE001 - a benchmark reports what broke
        return f"fails ({type(e).__name__})"


def main() -> None:
    import pinocchio as pin
    from adam.jax import KinDynComputations

    from safefilter.robots import bias, example_robot_urdf, load_urdf, mass_matrix

    path = example_robot_urdf()
    chain = load_urdf(path)
    model = pin.buildModelFromUrdf(str(path))
    data = model.createData()
    kd = KinDynComputations(str(path), list(chain.names), gravity=jnp.array([0, 0, -9.81, 0, 0, 0]))
    H = jnp.eye(4)

    def own(q, qd):
        return mass_matrix(chain, q), bias(chain, q, qd)

    def adam(q, qd):
        return kd.mass_matrix(H, q)[6:, 6:], kd.bias_force(H, q, jnp.zeros(6), qd)[6:]

    rng = np.random.default_rng(0)
    Q, QD = rng.standard_normal((2, 151, 6))
    rows = []
    for name, fn in (("safefilter.robots", own), ("adam-robotics (JAX)", adam)):
        t0 = time.perf_counter()
        one = jax.jit(fn)
        jax.block_until_ready(one(Q[0], QD[0]))
        compile_s = time.perf_counter() - t0
        err = 0.0
        for q, qd in zip(Q[:20], QD[:20]):
            M, b = one(q, qd)
            Mp = pin.crba(model, data, q)
            Mp = np.triu(Mp) + np.triu(Mp, 1).T
            err = max(err, np.abs(np.asarray(M) - Mp).max(), np.abs(np.asarray(b) - pin.nle(model, data, q, qd)).max())
        many = jax.jit(jax.vmap(fn))
        jvp = jax.jit(lambda q, qd, w: jax.jvp(lambda qq: fn(qq, qd)[1], (q,), (w,)))
        rows.append((name, compile_s, err, median_us(one, Q[0], QD[0]), attempt(median_us, many, Q, QD),
                     attempt(median_us, jvp, Q[0], QD[0], QD[1])))
    t_pin = median_us(lambda q, qd: (pin.crba(model, data, q), pin.nle(model, data, q, qd)), Q[0], QD[0])
    print(f"jax {jax.__version__}, pin {pin.__version__}; UR10, float64, medians")
    print("| library | compile (s) | max error vs Pinocchio | M + b, 1 state (us) | M + b, 151 states vmapped (us) "
          "| JVP of b (us) |")
    print("|---|---|---|---|---|---|")
    for name, c, e, a, b, j in rows:
        print(f"| {name} | {c:.2f} | {e:.1e} | {a:.1f} | {b} | {j} |")
    print(f"| Pinocchio (C++, from Python, not traceable) | - | - | {t_pin:.1f} | - | - |")


if __name__ == "__main__":
    main()
