"""Campaign backends: chunks on Ray workers give the local results exactly; resumable partial results."""

import argparse
import shutil
import tempfile

import numpy as np
import pytest

from safefilter.apps import pendulum
from safefilter.verify import as_setup, run_campaign
from safefilter.verify.cli import add_parser

KW = dict(trials=10, duration=0.3, chunk=4, cem_population=4, cem_iterations=2, progress=False, seed=5,
          setup_kw={"horizon": 1.0})


def same(a, b):
    """Every per-trial number and the aggregate counts equal, bit for bit."""
    for k in a.per_trial:
        assert np.array_equal(a.per_trial[k], b.per_trial[k]), k
    assert np.array_equal(a.min_h_per_trial, b.min_h_per_trial)
    assert list(a.adversary_per_trial) == list(b.adversary_per_trial)
    assert a.status_counts == b.status_counts and a.simulations == b.simulations
    assert np.array_equal(a.worst["u_des"], b.worst["u_des"]) and a.worst["trial"] == b.worst["trial"]


@pytest.fixture(scope="module")
def setup():
    return as_setup("pendulum", **KW["setup_kw"])


@pytest.fixture(scope="module")
def local(setup):
    return run_campaign(setup, **KW)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray starts its daemons by fork+exec
def test_ray_backend_matches_local(local, tmp_path):
    import ray

    ray_dir = tempfile.mkdtemp(prefix="sfray", dir="/tmp")  # own session dir (socket paths <= 107 chars)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=ray_dir)
    try:
        seen = []
        r = run_campaign("pendulum", backend="ray", workers=2, on_chunk=lambda st, i: seen.append((st, i)), **KW)
        assert ray.is_initialized()  # an existing session is used and left running
        same(local, r)
        # trials 3 max, 3 min, 2 bangbang: 2 chunks; 2 CEM rounds of 2 trials x 4 candidates: 2 + 2 chunks
        assert r.chunks == {"computed": 6, "loaded": 0, "backend": "ray"}
        assert sorted(seen) == [("cem0", 0), ("cem0", 1), ("cem1", 0), ("cem1", 1), ("fixed", 0), ("fixed", 1)]
        # a setup that is not a registered app travels pickled (module-level plant, sampler left behind)
        p = pendulum.make()
        filt = p.filter(1.0, 0.01)
        X0 = np.array([[0.3, -0.2], [-0.5, 0.4], [0.1, 0.1]])
        tup = (p.system, filt, X0, pendulum.plant, 2)
        kw = dict(trials=4, duration=0.2, adversaries=("max", "bangbang"), chunk=2, progress=False, mismatch=0.1)
        same(run_campaign(tup, **kw), run_campaign(tup, backend="ray", workers=1, **kw))
    finally:
        ray.shutdown()
        shutil.rmtree(ray_dir, ignore_errors=True)


class _Stop(Exception):
    pass


def test_resume_after_interruption(setup, local, tmp_path):
    done = []

    def stop(stage, i):
        done.append((stage, i))
        if len(done) == 4:
            raise _Stop

    with pytest.raises(_Stop):
        run_campaign(setup, resume=tmp_path, on_chunk=stop, **KW)
    r = run_campaign(setup, resume=tmp_path, **KW)
    assert r.chunks == {"computed": 2, "loaded": 4, "backend": "local"}
    same(local, r)
    # a damaged chunk file is recomputed, not trusted
    f = next(tmp_path.rglob("fixed_00000.npz"))  # the one campaign folder so far
    f.write_bytes(b"garbage")
    r = run_campaign(setup, resume=tmp_path, **KW)
    assert r.chunks == {"computed": 1, "loaded": 5, "backend": "local"}  # and the other 5 reused
    same(local, r)
    # other settings with the same chunk inputs (delay) reuse nothing
    assert run_campaign(setup, resume=tmp_path, delay=True, **KW).chunks["loaded"] == 0


def test_cli_backend_and_resume_options(tmp_path):
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="command"))
    args = ap.parse_args(["verify", "pendulum", "--backend", "ray", "--workers", "3", "--ray-address", "auto"])
    assert (args.backend, args.workers, args.ray_address) == ("ray", 3, "auto")
    with pytest.raises(SystemExit):
        ap.parse_args(["verify", "pendulum", "--backend", "dask"])
    cmd = ["verify", "pendulum", "--trials", "4", "--duration", "0.2", "--horizon", "1", "--adversaries", "max,min",
           "--chunk", "2", "--out", str(tmp_path / "out"), "--resume", str(tmp_path / "chunks")]
    assert ap.parse_args(cmd).func(ap.parse_args(cmd)) == 0
    first = (tmp_path / "out" / "summary_pendulum.txt").read_text()
    assert "chunks: 2 run (local backend), 0 loaded" in first
    assert ap.parse_args(cmd).func(ap.parse_args(cmd)) == 0
    second = (tmp_path / "out" / "summary_pendulum.txt").read_text()
    assert "chunks: 0 run (local backend), 2 loaded" in second
    strip = lambda t: [ln for ln in t.splitlines() if "wall" not in ln and "chunks:" not in ln]  # noqa: E731
    assert strip(first) == strip(second)


def test_bad_backend_arguments(setup):
    with pytest.raises(ValueError, match="backend"):
        run_campaign(setup, backend="dask", **KW)
    with pytest.raises(ValueError, match="workers"):
        run_campaign(setup, backend="ray", workers=0, **KW)
