"""Optimal backup laws (paper Sec. V): the backup OCP (39) on a grid, the dataset job, the MLP backup."""

import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# The optional extras are installed by `make test` (safefilter[dev]); a missing one is an error, not a skip.
import casadi  # noqa: E402,F401
import equinox  # noqa: E402,F401
import optax  # noqa: E402,F401

import safefilter as sf  # noqa: E402
from safefilter.apps.pendulum import optimal as po  # noqa: E402
from safefilter.flow import rk_step  # noqa: E402
from safefilter.optimal import (grid_states, load_mlp_backup, save_mlp_backup, solve_dataset,  # noqa: E402
                                solve_states)

T, DT = 5.0, 0.01


@pytest.fixture(scope="module")
def settings(pend):
    return po.ocp_settings(pend, T)


@pytest.fixture(scope="module")
def data8(pend, settings, tmp_path_factory):
    """OCP on an 8 x 8 grid over the safety box, process pool of 2 workers."""
    _, _, G = grid_states(settings, 8)
    return solve_dataset(settings, G, cache_dir=tmp_path_factory.mktemp("ocp8"), chunk_size=16,
                         backend="process", workers=2, progress=False)


@pytest.fixture(scope="module")
def mlp(pend, data8):
    """MLP backup fitted to the 8 x 8 data (with the LQR anchor at 0: few data points near 0 here)."""
    law, rep = po.fit_backup(data8, pend, steps=3000, anchor_K=po.lqr_gain())
    return law, rep


def _resimulate(settings, x0, U, substeps):
    """Re-simulate piecewise-constant U (intervals, 1) with the library's RK4, `substeps` steps per interval.
    Returns the states at every step (intervals * substeps + 1, 2) and the cost (43) by the trapezoid rule."""
    h = settings.dt / substeps
    f = lambda x, u: jnp.array([x[1], jnp.sin(x[0]) + u[0]])  # noqa: E731

    def interval(x, u):
        def sub(z, _):
            z = rk_step(lambda s: f(s, u), z, h, "rk4")
            return z, z

        return jax.lax.scan(sub, x, None, length=substeps)

    _, xs = jax.lax.scan(interval, jnp.asarray(x0), jnp.asarray(U))
    xs = np.concatenate([np.asarray(x0)[None], np.asarray(xs).reshape(-1, 2)])
    u_rep = np.repeat(np.asarray(U)[:, 0], substeps)
    L = 10 * xs[:, 0] ** 2 + xs[:, 1] ** 2
    cost = float(np.sum(0.5 * h * (L[:-1] + L[1:])) + np.sum(0.1 * u_rep**2) * h)
    return xs, cost


def test_ocp_solutions_satisfy_constraints_and_dynamics(pend, settings, data8):
    ds = data8
    F = ds.feasible
    assert 0.2 < F.mean() < 0.95, ds.status_counts()  # some states feasible, some not (corners heading out)
    assert set(ds.status[F]) <= {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
    assert np.all(np.isnan(ds.u0[~F]))
    for i in np.nonzero(F)[0]:
        x0, U = ds.states[i], ds.U[i]
        assert np.all(np.abs(U) <= 1.5 + 1e-9) and ds.u0[i, 0] == U[0, 0]
        # the OCP's own discretisation (4 RK4 steps per interval): exact constraint satisfaction
        xs, _ = _resimulate(settings, x0, U, settings.substeps)
        assert np.max(np.abs(xs)) <= np.pi + 1e-6
        assert settings.h_b(xs[-1]) >= -1e-6
        # finer integration of the same inputs: the continuous-time trajectory
        xf, cost = _resimulate(settings, x0, U, 10 * settings.substeps)
        assert np.max(np.abs(xf)) <= np.pi + 2e-3
        assert settings.h_b(xf[-1]) >= -1e-4
        assert np.max(np.abs(xf[::10] - xs)) < 1e-4  # converged discretisation
        assert cost == pytest.approx(ds.cost[i], rel=2e-3, abs=1e-3)
    # (40): every state of the linear law's SBI is OCP-feasible (same backup set as terminal set)
    v = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, T, DT, ds.states)
    lin = np.asarray(v.inside)
    assert lin.sum() > 10 and np.all(F[lin])
    # and a state obviously outside is infeasible: theta = pi moving outward
    assert not solve_states(settings, np.array([[np.pi, 1.0]]))["feasible"][0]


def test_learned_backup_is_smooth_and_admissible(pend, data8, mlp):
    law, rep = mlp
    assert rep.history[-1][1] < 0.2 * rep.history[0][1]  # training reduced the loss
    assert rep.rmse < 0.5
    _, _, G = sf.grid_2d(pend.safety.lower, pend.safety.upper, 41)
    G = jnp.asarray(G.reshape(-1, 2))
    U = np.asarray(jax.vmap(law)(G))
    assert U.shape == (G.shape[0], 1) and np.all(np.abs(U) < 1.5)
    J = np.asarray(jax.vmap(jax.jacfwd(law))(G))
    assert J.shape == (G.shape[0], 1, 2) and np.all(np.isfinite(J))
    # eq. (42) by autodiff agrees with central differences
    eps = 1e-6
    for x in np.asarray(G)[::97]:
        fd = [(law(jnp.asarray(x + eps * e)) - law(jnp.asarray(x - eps * e)))[0] / (2 * eps) for e in np.eye(2)]
        assert np.allclose(np.asarray(law.jacobian(x))[0], fd, atol=1e-6)
    assert np.allclose(np.asarray(jax.jit(law)(G[5])), np.asarray(law(G[5])), atol=1e-14)
    assert np.array_equal(np.asarray(law(jnp.zeros(2))), np.zeros(1))  # equilibrium at 0 by construction
    A = np.asarray(jax.jacfwd(pend.system.closed_loop(law))(jnp.zeros(2)))
    assert np.max(np.linalg.eigvals(A).real) < 0  # stabilising at 0


def test_save_load_round_trip(mlp, tmp_path):
    law, _ = mlp
    path = save_mlp_backup(tmp_path / "w.eqx", law)
    back = load_mlp_backup(path)
    X = jnp.asarray(np.random.default_rng(0).uniform(-np.pi, np.pi, (200, 2)))
    assert np.array_equal(np.asarray(jax.vmap(law)(X)), np.asarray(jax.vmap(back)(X)))
    assert np.array_equal(np.asarray(jax.vmap(law.jacobian)(X)), np.asarray(jax.vmap(back.jacobian)(X)))
    (tmp_path / "bad.eqx").write_bytes(b'{"format": "other"}\n')
    with pytest.raises(ValueError, match="not a safefilter MLP"):
        load_mlp_backup(tmp_path / "bad.eqx")


class _Stop(Exception):
    pass


def test_dataset_resumes_after_interruption_without_recomputing(settings, tmp_path):
    _, _, G = grid_states(settings, 5)  # 25 states, 5 chunks of 5
    cache = tmp_path / "cache"
    stored = []

    def interrupt(i):
        stored.append(i)
        if len(stored) == 2:
            raise _Stop

    with pytest.raises(_Stop):
        solve_dataset(settings, G, cache_dir=cache, chunk_size=5, backend="process", workers=2,
                      progress=False, on_chunk=interrupt)
    (folder,) = [p for p in cache.iterdir() if p.is_dir()]
    assert sorted(int(p.stem.split("_")[1]) for p in folder.glob("chunk_*.npz")) == sorted(stored)
    log = tmp_path / "calls.log"
    ds = solve_dataset(settings, G, cache_dir=cache, chunk_size=5, backend="process", workers=2,
                       progress=False, call_log=log)
    rest = sorted(set(range(5)) - set(stored))
    assert ds.loaded == sorted(stored) and ds.computed == rest
    assert sorted(int(line.split()[0]) for line in log.read_text().splitlines()) == rest  # solver ran only there
    # a third run solves nothing
    ds3 = solve_dataset(settings, G, cache_dir=cache, chunk_size=5, backend="serial", progress=False, call_log=log)
    assert ds3.computed == [] and len(log.read_text().splitlines()) == len(rest)
    # deterministic: the resumed result equals one uninterrupted serial run without a cache
    ref = solve_dataset(settings, G, cache_dir=None, chunk_size=5, backend="serial", progress=False)
    for k in ("feasible", "status", "iterations"):
        assert np.array_equal(getattr(ds, k), getattr(ref, k)), k
    for k in ("u0", "cost", "U"):
        assert np.array_equal(getattr(ds, k), getattr(ref, k), equal_nan=True), k
    # the cache is keyed by the problem: other settings do not reuse it
    other = solve_dataset(settings.replace(horizon=4.0), G[:5], cache_dir=cache, chunk_size=5, backend="serial",
                          progress=False)
    assert other.computed == [0]


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray starts its daemons by fork+exec
def test_ray_backend_matches_process_pool(settings, tmp_path):
    import ray
    _, _, G = grid_states(settings, 4)
    pool = solve_dataset(settings, G, cache_dir=None, chunk_size=4, backend="process", workers=2, progress=False)
    # A session directory of its own (short: Ray's socket paths must fit 107 characters), so that two test
    # runs on one machine do not share /tmp/ray/session_latest.
    ray_dir = tempfile.mkdtemp(prefix="sfray", dir="/tmp")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, _temp_dir=ray_dir)
    try:
        rr = solve_dataset(settings, G, cache_dir=tmp_path, chunk_size=4, backend="ray", progress=False)
        assert ray.is_initialized()  # an existing Ray session is used, not shut down
    finally:
        ray.shutdown()
        shutil.rmtree(ray_dir, ignore_errors=True)
    assert rr.computed == [0, 1, 2, 3]
    for k in ("feasible", "status"):
        assert np.array_equal(getattr(rr, k), getattr(pool, k)), k
    for k in ("u0", "cost", "U"):
        assert np.array_equal(getattr(rr, k), getattr(pool, k), equal_nan=True), k
    assert 0 < pool.feasible.sum() < len(G)


def test_mlp_backup_filter_keeps_the_pendulum_safe(pend, mlp, adversarial_inputs):
    law, _ = mlp
    bset, _ = po.mlp_backup_set(pend, law)
    filt = sf.ImplicitFilter(pend.system, pend.safety, law, bset, T, DT)
    _, _, G = sf.grid_2d(pend.safety.lower * 0.97, pend.safety.upper * 0.97, 7)
    G = G.reshape(-1, 2)
    v = sf.safe_backward_image(pend.system, pend.safety, law, bset, T, DT, G)
    X0 = G[np.asarray(v.value) > 1e-3]
    assert len(X0) > 15
    X0 = X0[np.argsort(-np.abs(X0).max(axis=1))][:8]  # the states closest to the box edge
    steps = 400
    U = adversarial_inputs(len(X0), steps, np.random.default_rng(0))
    r = sf.simulate_batch(pend.system, filt, np.concatenate([X0] * 3), U, DT)
    margin = np.pi - np.abs(r.x)
    assert margin.min() >= -1e-6, f"left the safety set by {-margin.min():.2e}"
    assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 1.5)
    assert np.mean(np.abs(r.u - U) > 1e-6) > 0.1  # the filter resisted the adversary
    # without the filter, +max input from the same states leaves the box
    free = sf.simulate_batch(pend.system, _Passthrough(pend.system), X0, U[:len(X0)], DT)
    assert np.max(np.abs(free.x)) > np.pi


class _Passthrough:
    """u = clip(u_des): the unfiltered loop for simulate_batch."""

    def __init__(self, system):
        self.system = system

    def step(self, x, ud):
        return jnp.clip(ud, self.system.u_min, self.system.u_max), jnp.zeros(())


def test_chunk_priority_spreads_every_prefix_and_orders_the_work():
    from safefilter.optimal.dataset import _ordered, chunk_priority

    order = chunk_priority(100)
    assert sorted(order) == list(range(100))
    assert max(order[:4]) - min(order[:4]) >= 50  # the first four already span half the range
    assert _ordered([0, 1, 2, 3, 4], [3, 1], 5) == [3, 1, 0, 2, 4]
    assert _ordered([0, 2, 4], [3, 4], 5) == [4, 0, 2]  # chunks already done are skipped
    with pytest.raises(ValueError, match="distinct chunk indices"):
        _ordered([0, 1], [1, 1], 2)
    with pytest.raises(ValueError, match="distinct chunk indices"):
        _ordered([0, 1], [2], 2)


def test_row_priority_solves_the_lower_half_first_with_one_mirror_check():
    order = po.row_priority(200)
    assert sorted(order) == list(range(200))
    assert 199 - order[1] in order[:3]  # the mirror of an early row, as the symmetry check
    assert all(j < 100 for j in order[:3] if j != 199 - order[1]) and set(order[:101]) >= set(range(100))


def test_grid_progress_counts_mirrored_rows(pend, settings, tmp_path):
    """Rows written as the full grid's chunks (one per row): the estimate uses each row and its mirror."""
    from safefilter.optimal.dataset import FIELDS, _write_chunk, states_key

    num = 6
    _, _, G = grid_states(settings, num)
    folder = tmp_path / states_key(settings, G, num)
    folder.mkdir()
    feas = np.sum(G ** 2, axis=1) < 6.0  # point-symmetric, like the OCP's feasible set

    def write(j, flip=None):
        rows = slice(j * num, (j + 1) * num)
        f = feas[rows].copy()
        if flip is not None:
            f[flip] = ~f[flip]
        res = {k: np.zeros(num) for k in FIELDS}
        res |= {"feasible": f, "status": np.array(["x"] * num), "U": np.zeros((num, settings.intervals, 1)),
                "u0": np.zeros((num, 1)), "solve_time": np.full(num, 0.5)}
        _write_chunk(folder, j, G[rows], res)

    write(0)
    write(2)
    g = po.grid_progress(pend, num, tmp_path)
    assert g["rows_solved"] == 2 and g["rows_covered_with_mirrors"] == 4 and not g["complete"]
    covered = np.concatenate([feas[j * num:(j + 1) * num] for j in (0, 2, 3, 5)])
    assert g["area_estimate"] == pytest.approx(covered.mean()) and g["solve_time_per_state_s"] == 0.5
    write(5, flip=1)  # the mirror of row 0, one point disagreeing
    g = po.grid_progress(pend, num, tmp_path)
    assert g["symmetry_pairs_checked"] == 1 and g["symmetry_mismatch"] == 1


def test_training_data_mirrors_weights_the_boundary_and_adds_path_tails(data8):
    F = data8.feasible
    X0, U0, w0 = po.training_data(data8)
    assert len(X0) == F.sum() and np.all(w0 == 1.0)
    X, U, w = po.training_data(data8, (8, 8), mirror=True, boundary_weight=4.0)
    assert len(X) == 2 * F.sum() and np.allclose(X[len(X0):], -X0) and np.allclose(U[len(X0):], -U0)
    wb = po.boundary_weights(F.reshape(8, 8), 4.0)
    assert set(np.unique(wb)) <= {1.0, 4.0} and wb[~F].max() == 1.0  # only feasible states are weighted
    Fg = F.reshape(8, 8)
    assert wb.reshape(8, 8)[0].max() == 4.0 if Fg[0].any() else True  # the grid's edge counts as boundary
    assert np.array_equal(w[:len(X0)], wb[F])
    Xt, Ut, _ = po.training_data(data8, tails=2)
    assert len(Xt) == 3 * F.sum() and np.all(np.abs(Ut) <= 1.5 + 1e-9)
    with pytest.raises(ValueError, match="grid_shape"):
        po.training_data(data8, boundary_weight=2.0)
