"""Campaign backends: chunks on Ray workers give the local results exactly; resumable partial results."""

import argparse
import pickle
import shutil
import tempfile

import numpy as np
import pytest

from safefilter.verify import as_setup, run_campaign
from safefilter.verify.campaign import ChunkWorker, _Sim
from safefilter.verify.cli import add_parser
from safefilter.verify.runners import OUTPUTS, ChunkCache, inputs_hash, setup_payload

KW = dict(trials=10, duration=0.3, chunk=4, cem_population=4, cem_iterations=2, progress=False, seed=5,
          setup_kw={"horizon": 1.0})
# the same campaign on the command line
CLI = ["verify", "pendulum", "--trials", "10", "--duration", "0.3", "--chunk", "4", "--cem-population", "4",
       "--cem-iterations", "2", "--seed", "5", "--horizon", "1"]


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


def parser():
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="command"))
    return ap


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray starts its daemons by fork+exec
def test_ray_backend_matches_local_and_its_chunks_resume_on_the_command_line(local, tmp_path):
    import ray

    ray_dir = tempfile.mkdtemp(prefix="sfray", dir="/tmp")  # own session dir (socket paths <= 107 chars)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=ray_dir)
    try:
        seen = []
        r = run_campaign("pendulum", backend="ray", workers=2, resume=tmp_path / "chunks",
                         on_chunk=lambda st, i: seen.append((st, i)), **KW)
        assert ray.is_initialized()  # an existing session is used and left running
    finally:
        ray.shutdown()
        shutil.rmtree(ray_dir, ignore_errors=True)
    same(local, r)
    # trials 3 max, 3 min, 2 bangbang: 2 chunks; 2 CEM rounds of 2 trials x 4 candidates: 2 + 2 chunks
    assert r.chunks == {"computed": 6, "loaded": 0, "backend": "ray"}
    assert sorted(seen) == [("cem0", 0), ("cem0", 1), ("cem1", 0), ("cem1", 1), ("fixed", 0), ("fixed", 1)]
    # the same campaign from the command line, resumed from the chunks the Ray workers stored: nothing to run
    ap = parser()
    args = ap.parse_args(CLI + ["--out", str(tmp_path / "out"), "--resume", str(tmp_path / "chunks")])
    assert args.func(args) == 0
    text = (tmp_path / "out" / "summary_pendulum.txt").read_text()
    assert "chunks: 0 run (local backend), 6 loaded (resume)" in text
    assert f"min over all runs of min_t min_i h_i(x(t)): {local.min_h:.6g}" in text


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
    # other settings with the same chunk inputs (delay) reuse nothing
    assert run_campaign(setup, resume=tmp_path, delay=True, **KW).chunks["loaded"] == 0


def test_chunk_cache(tmp_path):
    out = [np.arange(3.0), np.ones(3), np.zeros(3), np.ones((3, 8), np.int64), np.zeros(3, np.int64)]
    key = inputs_hash([np.ones((2, 2)), np.zeros(3)])
    assert key != inputs_hash([np.ones((2, 2)), np.zeros(4)]) and key != inputs_hash([np.ones((4,)), np.zeros(3)])
    c = ChunkCache(tmp_path, {"app": "x", "dt": 0.01})
    assert c.get("fixed", 0, key) is None
    c.put("fixed", 0, key, out)
    got = c.get("fixed", 0, key)
    assert len(got) == len(OUTPUTS) and all(np.array_equal(a, b) for a, b in zip(got, out))
    assert c.get("fixed", 0, "another key") is None  # other inputs: recomputed
    assert ChunkCache(tmp_path, {"app": "x", "dt": 0.02}).get("fixed", 0, key) is None  # other settings
    (c.folder / "fixed_00000.npz").write_bytes(b"garbage")  # a damaged file: recomputed, not trusted
    assert c.get("fixed", 0, key) is None


def test_a_custom_setup_travels_pickled(setup):
    """What a Ray actor does with a setup that is not a registered app: bytes, loaded after float64 is on."""
    kind, blob = setup_payload(setup, None, setup)
    assert kind == "setup" and pickle.loads(blob).sample is None
    sim_args = (0.01, 20, False, 4)
    w = ChunkWorker((kind, blob), sim_args)
    rng = np.random.default_rng(0)
    job = (setup.sample(rng, 3), np.clip(rng.normal(size=(3, 20, 1)), -1.5, 1.5), np.zeros((3, 20, 2)), np.ones((3, 2)))
    ref = _Sim(setup, *sim_args).batch(*job)
    assert all(np.array_equal(a, b) for a, b in zip(w.batch(*job), ref))
    assert setup_payload("pendulum", {"horizon": 1.0}, setup) == ("app", "pendulum", {"horizon": 1.0})


def test_cli_backend_options():
    ap = parser()
    args = ap.parse_args(["verify", "pendulum", "--backend", "ray", "--workers", "3", "--ray-address", "auto",
                          "--resume", "d"])
    assert (args.backend, args.workers, args.ray_address, args.resume) == ("ray", 3, "auto", "d")
    args = ap.parse_args(["verify", "pendulum"])
    assert (args.backend, args.workers, args.ray_address, args.resume) == ("local", None, None, None)
    for bad in (["--backend", "dask"], ["--workers", "0"]):
        with pytest.raises(SystemExit):
            ap.parse_args(["verify", "pendulum"] + bad)


def test_bad_backend_arguments(setup):
    with pytest.raises(ValueError, match="backend"):
        run_campaign(setup, backend="dask", **KW)
    with pytest.raises(ValueError, match="workers"):
        run_campaign(setup, backend="ray", workers=0, **KW)
