"""Per-step parameters in verification campaigns (verify.Scene): a moving obstacle the filter is told about
at every step, a clock that restarts on each measurement, a closed-loop nominal controller, the true h."""

import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.flow import rk_step
from safefilter.verify import CampaignSetup, Scene, replay, run_campaign

BOX = ([-3.0, -3.0, -1.0, -1.0, 0.0], [3.0, 3.0, 1.0, 1.0, 1.0])
DT = 0.02


def _system():
    """x = [p (2), v (2), t], p'' = u, |u_i| <= 1, t' = 1 (the time since the last measurement)."""
    return sf.ControlAffine(lambda x: jnp.concatenate([x[2:4], jnp.zeros(2), jnp.ones(1)]),
                            lambda x: jnp.concatenate([jnp.zeros((2, 2)), jnp.eye(2), jnp.zeros((1, 2))]),
                            [-1, -1], [1, 1], n=5)


def _rows(x, c, speed):
    """Box faces and the outside of a disc around c growing as 0.3 + speed * t (t = x[4])."""
    lo, hi = np.asarray(BOX[0][:4]), np.asarray(BOX[1][:4])
    d = jnp.sqrt(jnp.sum((x[:2] - c) ** 2) + 1e-12) - (0.3 + speed * x[4])
    return jnp.concatenate([x[:4] - lo, hi - x[:4], d[None]])


class Walker(Scene):
    """An obstacle walking at 0.3 in a random direction, measured every step; the nominal drives to the origin."""

    width = 4

    def __init__(self, speed=0.3):
        self.speed = speed

    def __repr__(self):
        return f"Walker({self.speed})"

    def draw(self, rng, steps, dt):
        c0 = rng.uniform(-1.5, 1.5, 2)
        ang = rng.uniform(0, 2 * np.pi)
        C = c0 + self.speed * np.arange(steps + 1)[:, None] * dt * np.array([np.cos(ang), np.sin(ang)])
        return np.column_stack([C[:-1], C[1:]])

    def params(self, w):
        return {"c": w[:2]}

    def jump(self, x, w):
        return x.at[4].set(0.0)

    def h(self, x, w, frac):
        return _rows(x.at[4].set(0.0), w[:2] + frac * (w[2:] - w[:2]), 0.0)

    def nominal(self, x, w):
        return jnp.clip(-2.0 * x[:2] - 2.0 * x[2:4], -1.0, 1.0)


@pytest.fixture(scope="module")
def walker_setup():
    s = _system()
    backup = sf.saturate(lambda x: -3.0 * x[2:4], s)
    bset = sf.FunctionSet(lambda x: jnp.array([0.02 - x[2] ** 2 - x[3] ** 2]), 5, bounds=BOX)
    safety = sf.FunctionSet(lambda x, p: _rows(x, p["c"], 0.3), 5, bounds=BOX)
    filt = sf.ImplicitFilter(s, safety, backup, bset, 0.4, DT, epsilon=2e-3, qp="qpax",
                             params={"c": np.array([1.0, 1.0])}, check_backup_set=False)

    def sample(rng, count):  # at rest, away from where the obstacles start
        return np.column_stack([rng.uniform(2.2, 2.6, (count, 2)), np.zeros((count, 3))])

    return CampaignSetup("walker", s, filt, lambda x, u, th: s.dynamics(x, u), 0, sample, scene=Walker())


def test_scene_params_change_every_step_and_match_a_python_loop(walker_setup, tmp_path):
    r = run_campaign(walker_setup, trials=4, duration=0.4, adversaries=("nominal", "max"), chunk=4,
                     progress=False, seed=2, out=tmp_path)
    assert r.trials == 4 and r.bad_outputs == 0 and r.settings["scene"] == "Walker(0.3)"
    assert sum(r.status_counts.values()) == 4 * 20
    w = r.worst
    W = np.asarray(w["scene"])
    assert W.shape == (20, 4) and np.ptp(W[:, 0]) + np.ptp(W[:, 1]) > 0.05  # the obstacle moved
    # the same loop by hand: clock reset, filter told the step's centre, plant RK4 (4 substeps), true h
    filt, scene, s = walker_setup.filt, walker_setup.scene, walker_setup.system
    x, hs = np.asarray(w["x0"], float), []
    for k in range(20):
        x = np.asarray(scene.jump(jnp.asarray(x), W[k]))
        ud = np.asarray(scene.nominal(x, W[k])) if w["feedback"] else w["u_des"][k]
        u, _ = filt(x, ud, params=scene.params(W[k]))
        np.testing.assert_allclose(w["u"][k], u, atol=1e-9)
        for i in range(4):
            x = np.asarray(rk_step(lambda z: s.dynamics(z, jnp.asarray(u)), jnp.asarray(x), DT / 4, "rk4"))
            hs.append(float(jnp.min(scene.h(jnp.asarray(x), W[k], (i + 1) / 4))))
        np.testing.assert_allclose(w["x"][k + 1], x, atol=1e-9)
    assert min(hs) == pytest.approx(w["min_h"], abs=1e-9)  # h counted at every substep
    rp = replay(r.worst_path, walker_setup)  # the stored scene rows come back
    np.testing.assert_allclose(rp["x"], w["x"], atol=1e-12)


def test_nominal_adversary_needs_a_scene_controller(walker_setup):
    from dataclasses import replace

    with pytest.raises(ValueError, match="nominal"):
        run_campaign(replace(walker_setup, scene=None), trials=1, duration=0.1, adversaries=("nominal",),
                     progress=False)
    with pytest.raises(ValueError, match="unknown adversary"):
        run_campaign(walker_setup, trials=1, duration=0.1, adversaries=("task",), progress=False)
