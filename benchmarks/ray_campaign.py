"""Time one pendulum campaign locally and on a local Ray cluster of 2 CPUs; check the per-trial results are identical (docs/ray.md)."""
import time, tempfile, numpy as np, ray
from safefilter.verify import run_campaign
kw = dict(trials=512, duration=2.0, chunk=16, adversaries=("max", "min", "bangbang"), progress=False, seed=0,
          setup_kw={"interpolate": 10})
t = time.perf_counter(); a = run_campaign("pendulum", **kw); tl = time.perf_counter() - t
d = tempfile.mkdtemp(prefix="sfray", dir="/tmp")
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=d)
t = time.perf_counter(); b = run_campaign("pendulum", backend="ray", workers=2, **kw); tr = time.perf_counter() - t
ray.shutdown()
same = all(np.array_equal(a.per_trial[k], b.per_trial[k]) for k in a.per_trial)
print(f"local {tl:.1f} s, ray (2 workers, local cluster, startup included) {tr:.1f} s, identical per-trial results: {same}, violations {a.violations} {b.violations}")
