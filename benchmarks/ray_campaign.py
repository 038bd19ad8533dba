"""Time one pendulum campaign locally and on a local Ray cluster of 2 CPUs; check that the per-trial results
are identical (docs/ray.md).  Run: .venv/bin/python benchmarks/ray_campaign.py"""

import tempfile
import time

import numpy as np
import ray

from safefilter.verify import run_campaign

KW = dict(trials=512, duration=2.0, chunk=16, adversaries=("max", "min", "bangbang"), progress=False, seed=0,
          setup_kw={"interpolate": 10})

if __name__ == "__main__":
    t = time.perf_counter()
    a = run_campaign("pendulum", **KW)
    t_local = time.perf_counter() - t
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             _temp_dir=tempfile.mkdtemp(prefix="sfray", dir="/tmp"))
    t = time.perf_counter()
    b = run_campaign("pendulum", backend="ray", workers=2, **KW)
    t_ray = time.perf_counter() - t
    ray.shutdown()
    same = all(np.array_equal(a.per_trial[k], b.per_trial[k]) for k in a.per_trial)
    print(f"local {t_local:.1f} s, ray (2 workers, local cluster, startup included) {t_ray:.1f} s, "
          f"identical per-trial results: {same}, violations {a.violations} {b.violations}")
