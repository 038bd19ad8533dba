import numpy as np

from safefilter.apps import pendulum


def test_pendulum_filter_runs_and_is_bounded():
    p = pendulum.make()
    f = p.filter(horizon=1.0, dt=0.01)
    u, info = f(np.array([0.5, 0.2]), np.array([1.0]))
    assert np.all(np.isfinite(u)) and abs(u[0]) <= 1.5
    assert info.status_name in ("OK", "RELAXED", "FALLBACK_INFEASIBLE")
