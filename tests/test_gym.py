"""safefilter.gym: the SafetyWrapper on gymnasium's own Pendulum-v1 (model, margin, episodes, checker, vector envs)."""

import subprocess
import sys

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import safefilter as sf
from safefilter.gym import SafetyWrapper
from safefilter.gym import pendulum as gp

EPISODES = 100  # as in the recorded run, `python -m safefilter.gym.pendulum --episodes 100` (docs/gym.md)


@pytest.fixture(scope="module")
def sp():
    p = gp.build()
    p.filt.compile()
    return p


def test_core_does_not_import_gymnasium_and_the_error_names_the_extra():
    code = ("import sys, safefilter\nprint('gymnasium' in sys.modules)\nsys.modules['gymnasium'] = None\n"
            "try:\n    import safefilter.gym\nexcept ImportError as e:\n    print(e)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stdout
    first, error = out.split("\n", 1)
    assert first == "False" and "pip install 'safefilter[gym]'" in error


def test_model_is_the_envs_step():
    env = gym.make(gp.ENV_ID)
    model = gp.PendulumModel.from_env(env)
    assert model == gp.PendulumModel()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.uniform([-np.pi, -8], [np.pi, 8])
        u = rng.uniform(-2.5, 2.5)  # beyond the limit too: the env clips
        env.unwrapped.state = x.copy()
        env.step(np.array([u], np.float32))
        assert np.allclose(env.unwrapped.state, model.env_step(x, np.float32(u)), rtol=0, atol=1e-12)


def test_discrepancy_is_real_and_measured_right(sp):
    model = sp.model
    for x, u in [((0.3, 1.0), 2.0), ((-0.2, 0.5), -2.0), ((0.0, 0.0), 1.0)]:
        ref = solve_ivp(lambda t, z: [z[1], model.a * np.sin(z[0]) + model.b * u], (0, model.dt), x,
                        rtol=1e-12, atol=1e-12).y[:, -1]
        assert np.allclose(model.flow(np.array(x), u), ref, atol=1e-9)
    assert np.all(sp.discrepancy > 1e-3)  # the env's step is not the model's flow
    assert np.all(sp.margin >= gp.MARGIN_FACTOR * sp.discrepancy - 1e-15)
    assert np.allclose(sp.filter_box.upper, np.asarray(gp.BOX) - sp.margin)
    with pytest.raises(ValueError, match="margin"):
        gp.build(margin=(0.5, 0.1))


def test_initial_states_lie_in_the_sbi(sp):
    f = sp.filt
    X, Y, grid = sf.grid_2d((-gp.INIT[0], gp.INIT[0]), (-gp.INIT[1], gp.INIT[1]), 9)
    v = sf.safe_backward_image(f.system, f.safety, f.backup, f.backup_set, f.horizon, f.dt, grid)
    assert np.all(np.asarray(v.inside))


@pytest.mark.parametrize("policy", ["random", "scripted"])
def test_episodes_safe_with_the_wrapper_and_not_without(sp, policy):
    raw = gp.run_episodes(sp, policy, EPISODES, filtered=False)
    safe = gp.run_episodes(sp, policy, EPISODES, filtered=True)
    assert raw["violating_episodes"] > 0
    assert safe["violating_episodes"] == 0 and safe["min_h_box"] >= 0
    assert safe["steps"] == EPISODES * 200 and safe["interventions"] > 0


def test_info_and_episode_statistics(sp):
    env = sp.make_env()
    obs, _ = env.reset(seed=3)
    assert np.all(np.abs(gp.state_fn(obs)) <= np.asarray(gp.INIT) + 1e-6)
    env.action_space.seed(3)
    n_int = n_fb = 0
    for k in range(200):
        x = gp.state_fn(obs)
        ud = env.action_space.sample()
        u_ref, finfo = sp.filt(x, ud.astype(np.float64))
        obs, _, term, trunc, info = env.step(ud)
        assert info["safety_status_code"] == int(finfo.status) and info["safety_status"] == finfo.status_name
        assert info["safety_du"] == pytest.approx(abs(float(u_ref[0]) - float(ud[0])), abs=1e-6)
        assert info["safety_h_min"] == pytest.approx(float(finfo.h_min))
        n_int += info["safety_intervened"]
        n_fb += info["safety_fallback"]
        assert ("safety_episode" in info) == (term or trunc)
    st = info["safety_episode"]
    assert trunc and st["steps"] == 200 and st["interventions"] == n_int and st["fallbacks"] == n_fb
    assert sum(st["status_counts"].values()) == 200
    assert env.episode_stats.steps == 200
    env.reset(seed=4)
    assert env.episode_stats.steps == 0


def test_passes_gymnasiums_env_checker(sp):
    from gymnasium.utils.env_checker import check_env

    check_env(sp.make_env(), skip_render_check=True)  # raises on a failed check


def test_sync_vector_env_of_wrapped_envs(sp):
    venv = gym.vector.SyncVectorEnv([sp.make_env for _ in range(3)])
    obs, _ = venv.reset(seed=0)
    venv.action_space.seed(0)
    assert obs.shape == (3, 3)
    episodes = 0
    for _ in range(230):  # past the 200-step truncation: autoreset starts inside the INIT box again
        obs, _, term, trunc, info = venv.step(venv.action_space.sample())
        if "safety_status" in info:
            assert set(np.asarray(info["safety_status"])[info["_safety_status"]]) <= {s.name for s in sf.FilterStatus}
        if "safety_episode" in info:
            episodes += int(np.sum(info["_safety_episode"]))
            assert np.all(info["safety_episode"]["steps"][info["_safety_episode"]] == 200)
        for e in venv.envs:
            assert not sp.violated(e.unwrapped.state)
    assert episodes == 3
    venv.close()


class _DiscreteEnv(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (3,))
    action_space = gym.spaces.Discrete(3)


def test_bad_use_is_refused(sp):
    env = gym.make(gp.ENV_ID)
    with pytest.raises(TypeError, match="Box action space"):
        SafetyWrapper(_DiscreteEnv(), sp.filt, gp.state_fn)
    with pytest.raises(TypeError, match="state_fn"):
        SafetyWrapper(env, sp.filt, None)
    with pytest.raises(TypeError, match="safefilter filter"):
        SafetyWrapper(env, lambda x, u: (u, None), gp.state_fn)
    big = sf.ControlAffine(f=lambda x: jnp.array([x[1], 15.0 * jnp.sin(x[0])]), g=lambda x: jnp.array([[0.0], [3.0]]),
                           u_min=[-3.0], u_max=[3.0])
    wide = sf.ExplicitCBFFilter(big, sf.Box([-1.0, -1.0], [1.0, 1.0]))
    with pytest.raises(ValueError, match="not inside the action space"):
        SafetyWrapper(env, wide, gp.state_fn)
    w = SafetyWrapper(env, sp.filt, lambda obs: obs)  # 3 numbers for a 2-state filter
    with pytest.raises(RuntimeError, match="reset"):
        w.step(np.zeros(1, np.float32))
    w.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        w.step(np.zeros(1, np.float32))
    w = sp.wrap(gym.make(gp.ENV_ID))
    w.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):  # the filter's own input check
        w.step(np.array([np.nan], np.float32))
    with pytest.raises(ValueError, match="numbers"):
        w.step(np.zeros(2, np.float32))
    # a fault-tolerant filter turns the bad action into the backup law and says so
    ft = SafetyWrapper(gym.make(gp.ENV_ID), sf.FaultTolerant(sp.filt), gp.state_fn,
                       reset_options={"x_init": 0.1, "y_init": 0.2})
    ft.reset(seed=0)
    _, _, _, _, info = ft.step(np.array([np.nan], np.float32))
    assert info["safety_status"] == "FAULT_INPUT" and info["safety_fallback"]
    assert np.isfinite(ft.unwrapped.state).all()
    with pytest.raises(ValueError, match="policy"):
        gp.run_episodes(sp, "nope", 1, True)
