"""Where a campaign's chunks run: in this process or on Ray workers; and the per-chunk result cache.

A chunk is ``chunk`` closed-loop simulations (padded to that size: one compiled shape) given by its
inputs (initial states, commands, noise, plant scaling). Its result depends only on those inputs and the
setup, so chunks can run anywhere, in any order, and be stored and reloaded:

* ``LocalRunner``: one after the other, in this process.
* ``RayRunner``: spread over Ray actors (``workers`` of them, one CPU each; campaign.ChunkWorker), each of
  which builds the setup and compiles the simulation once. ``address``: a running cluster (``"auto"``, ``"ray://host:10001"``;
  default: the ``RAY_ADDRESS`` environment variable, else a local Ray started here and shut down at the end;
  an already initialised Ray session is used as it is). Ray is imported only here, only when used.
* ``ChunkCache``: every finished chunk written atomically to ``<folder>/<fingerprint>/<stage>_<i>.npz``
  with the hash of its inputs; a rerun loads the chunks whose inputs match and runs only the rest.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

OUTPUTS = ("min_h", "interventions", "sum_du", "status_counts", "bad")


def inputs_hash(arrays) -> str:
    """SHA-256 of the arrays' shapes, dtypes and bytes (a chunk's inputs)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.shape}{a.dtype}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class ChunkCache:
    """Finished chunks on disk under ``folder / fingerprint`` (see the module docstring)."""

    def __init__(self, folder: str | Path, fingerprint: dict):
        text = json.dumps(fingerprint, sort_keys=True, default=repr)
        self.folder = Path(folder) / hashlib.sha256(text.encode()).hexdigest()[:16]
        self.folder.mkdir(parents=True, exist_ok=True)
        meta = self.folder / "campaign.json"
        if not meta.exists():
            meta.write_text(text + "\n")

    def _path(self, stage: str, i: int) -> Path:
        return self.folder / f"{stage}_{i:05d}.npz"

    def get(self, stage: str, i: int, key: str) -> list | None:
        """The stored outputs of chunk i of ``stage`` if its inputs hash to ``key``, else None."""
        p = self._path(stage, i)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                if str(z["key"]) != key:
                    return None
                return [z[k] for k in OUTPUTS]
        except (OSError, ValueError, KeyError):  # a truncated or foreign file: recompute
            return None

    def put(self, stage: str, i: int, key: str, outputs) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.folder, suffix=".npz.tmp")
        os.close(fd)
        with open(tmp, "wb") as fh:
            np.savez(fh, key=key, **dict(zip(OUTPUTS, outputs)))
        os.replace(tmp, self._path(stage, i))  # atomic: a crash leaves no half-written chunk


class LocalRunner:
    """Chunks one after the other in this process."""

    def __init__(self, sim):
        self.sim = sim

    def map(self, jobs: list, done: Callable[[int, list], None]) -> None:
        for i, job in jobs:
            done(i, self.sim.batch(*job))

    def close(self) -> None:
        pass


def setup_payload(app, setup_kw: dict | None, setup) -> tuple:
    """What a Ray worker needs to rebuild the setup: a registered app's name and arguments, or the setup
    itself without its sampler, as cloudpickle bytes (filters pickle as their construction arguments).

    Bytes, loaded inside the worker after float64 is on: Ray would unpickle an argument before the
    worker's code runs, and sets rebuilt while JAX is still in float32 keep float32 numbers."""
    if isinstance(app, str):
        return ("app", app, dict(setup_kw or {}))
    import cloudpickle

    return ("setup", cloudpickle.dumps(dataclasses.replace(setup, sample=None)))


class RayRunner:
    """Chunks spread over Ray actors (see the module docstring)."""

    def __init__(self, worker: type, payload: tuple, sim_args: tuple, *, workers: int | None = None,
                 address: str | None = None, init_kwargs: dict | None = None):
        try:
            import ray
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("backend='ray' needs Ray: pip install 'safefilter[ray]'  (or: pip install ray)") from e
        self.ray = ray
        self.started = False
        if not ray.is_initialized():
            ray.init(address=address or os.environ.get("RAY_ADDRESS"), **(init_kwargs or {}))
            self.started = True
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        if int(workers) < 1:
            raise ValueError(f"workers must be >= 1, got {workers!r}")
        actor = ray.remote(num_cpus=1)(worker)  # worker(payload, sim_args) with .batch(x0s, uds, noise, theta)
        self.actors = [actor.remote(payload, sim_args) for _ in range(int(workers))]

    def map(self, jobs: list, done: Callable[[int, list], None]) -> None:
        ray = self.ray
        queue = list(jobs)
        pending = {}
        free = list(self.actors)
        try:
            while queue or pending:
                while queue and free:  # one chunk in flight per actor: finished chunks report (and are stored) early
                    a = free.pop()
                    i, job = queue.pop(0)
                    pending[a.batch.remote(*job)] = (i, a)
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    i, a = pending.pop(ref)
                    free.append(a)
                    done(i, ray.get(ref))
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            raise

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []
        if self.started:
            self.ray.shutdown()
