"""The OCP dataset job: solve the backup OCP (39) over many initial states.

* chunks: the states are split, in order, into chunks of ``chunk_size``; each
  chunk is solved sequentially (warm-starting neighbours) by one worker, so
  a chunk's result depends only on the settings and its states: the job is
  deterministic whatever the backend, worker count or completion order.
* resumable: every finished chunk is written atomically to
  ``<cache_dir>/<key>/chunk_XXXXX.npz``, where ``key`` hashes the OCP
  settings, the states and the chunk size. A rerun (after an interruption,
  a crash, Ctrl-C) loads the finished chunks and solves only the rest.
* parallel: ``backend="process"`` (concurrent.futures ProcessPoolExecutor,
  'spawn' start method: the parent has JAX threads, fork is unsafe),
  ``"ray"`` (one Ray task per chunk, on a running cluster or a local Ray
  started here), or ``"serial"`` (in this process).
* progress: a tqdm bar over states.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .ocp import OCPSettings, solve_states

BACKENDS = ("process", "ray", "serial")
FIELDS = ("feasible", "u0", "cost", "status", "iterations", "solve_time", "violation", "tries", "U")
DEFAULT_CACHE = Path(os.environ.get("SAFEFILTER_CACHE", Path.home() / ".cache" / "safefilter")) / "ocp"


@dataclass
class OCPDataset:
    """Solutions of (39) at ``states`` (B, n); see ``safefilter.optimal.ocp.solve_states`` for the fields."""

    settings: OCPSettings
    states: np.ndarray
    feasible: np.ndarray
    u0: np.ndarray
    cost: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    solve_time: np.ndarray
    violation: np.ndarray
    tries: np.ndarray
    U: np.ndarray
    cache_path: Path | None = None
    computed: list = field(default_factory=list)  # chunk indices solved in this run
    loaded: list = field(default_factory=list)  # chunk indices read from the cache
    wall_time: float = 0.0

    @property
    def fraction_feasible(self) -> float:
        return float(np.mean(self.feasible))

    def status_counts(self) -> dict[str, int]:
        names, counts = np.unique(self.status, return_counts=True)
        return {str(k): int(v) for k, v in zip(names, counts)}

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in FIELDS}


def states_key(settings: OCPSettings, states: np.ndarray, chunk_size: int) -> str:
    """Cache key: hash of the settings, the exact states (float64 bytes) and the chunk size."""
    h = hashlib.sha256()
    h.update(settings.key().encode())
    h.update(np.ascontiguousarray(states, dtype=np.float64).tobytes())
    h.update(str(states.shape).encode())
    h.update(f"chunk={int(chunk_size)}".encode())
    return h.hexdigest()[:20]


def _solve_chunk(settings: OCPSettings, states: np.ndarray, index: int, call_log: str | None):
    """Worker: solve one chunk (top level, so process pools and Ray can ship it)."""
    res = solve_states(settings, states)
    if call_log is not None:  # audit trail of actual solver work (one line per chunk), e.g. for resume tests
        with open(call_log, "a") as f:
            f.write(f"{index} {len(states)} {os.getpid()}\n")
    return index, res


def _chunk_file(folder: Path, i: int) -> Path:
    return folder / f"chunk_{i:05d}.npz"


def _write_chunk(folder: Path, i: int, states: np.ndarray, res: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".chunk_{i:05d}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, states=states, **res)
        os.replace(tmp, _chunk_file(folder, i))  # atomic: a chunk file is complete or absent
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _read_chunk(folder: Path, i: int, states: np.ndarray) -> dict | None:
    p = _chunk_file(folder, i)
    if not p.exists():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            if z["states"].shape != states.shape or not np.array_equal(z["states"], states):
                return None
            return {k: z[k] for k in FIELDS}
    except Exception:  # unreadable / truncated: solve it again
        return None


def solve_dataset(settings: OCPSettings, states, *, cache_dir: str | Path | None = DEFAULT_CACHE,
                  chunk_size: int = 100, backend: str = "process", workers: int | None = None,
                  progress: bool = True, ray_address: str | None = None, ray_init_kwargs: dict | None = None,
                  call_log: str | Path | None = None, on_chunk: Callable[[int], None] | None = None,
                  priority=None) -> OCPDataset:
    """Solve (39) at every state (B, n), in chunks, cached per chunk, in parallel.

    ``cache_dir=None`` disables the cache. ``workers`` (process backend):
    default all local cores. ``ray_address``: an existing cluster (``"auto"``)
    or None to use an already initialised Ray / start a local one (shut down
    again at the end). ``call_log``: a file the workers append one line to per
    solved chunk. ``on_chunk(i)``: called in this process after chunk i is
    stored (an exception there stops the job; finished chunks stay cached).
    ``priority``: chunk indices to solve first, in that order (the rest follow
    in order); e.g. grid rows spread over the grid, so that a job stopped early
    leaves an evenly spaced subset (see chunk_priority). It changes only the
    order of the work, not the results or the cache.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    states = np.ascontiguousarray(np.asarray(states, dtype=np.float64).reshape(-1, settings.n))
    if not np.all(np.isfinite(states)):
        raise ValueError("states contain NaN/inf")
    chunk_size = max(1, int(chunk_size))
    B = states.shape[0]
    bounds = [(a, min(a + chunk_size, B)) for a in range(0, B, chunk_size)]
    folder = None
    if cache_dir is not None:
        folder = Path(cache_dir) / states_key(settings, states, chunk_size)
        folder.mkdir(parents=True, exist_ok=True)
        meta = folder / "meta.json"
        if not meta.exists():
            meta.write_text(json.dumps({"settings": settings.to_dict(), "states": B, "chunk_size": chunk_size,
                                        "chunks": len(bounds)}, indent=1, default=repr))
    call_log = None if call_log is None else str(call_log)
    t0 = time.perf_counter()
    results: dict[int, dict] = {}
    loaded = []
    for i, (a, b) in enumerate(bounds):
        r = None if folder is None else _read_chunk(folder, i, states[a:b])
        if r is not None:
            results[i] = r
            loaded.append(i)
    todo = _ordered([i for i in range(len(bounds)) if i not in results], priority, len(bounds))
    computed: list[int] = []

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=B, initial=sum(bounds[i][1] - bounds[i][0] for i in loaded), desc="backup OCP",
                   unit="state", smoothing=0.05)

    def done(i, res):
        if folder is not None:
            _write_chunk(folder, i, states[slice(*bounds[i])], res)
        results[i] = res
        computed.append(i)
        if bar is not None:
            bar.update(bounds[i][1] - bounds[i][0])
            feas = np.mean(np.concatenate([results[j]["feasible"] for j in results]))
            bar.set_postfix(feasible=f"{100 * feas:.0f}%")
        if on_chunk is not None:
            on_chunk(i)

    try:
        if todo:
            if backend == "serial" or (backend == "process" and (workers == 1 or len(todo) == 1)):
                for i in todo:
                    done(*_solve_chunk(settings, states[slice(*bounds[i])], i, call_log))
            elif backend == "process":
                _run_process_pool(settings, states, bounds, todo, workers, call_log, done)
            else:
                _run_ray(settings, states, bounds, todo, call_log, done, ray_address, ray_init_kwargs)
    finally:
        if bar is not None:
            bar.close()
    merged = {k: np.concatenate([results[i][k] for i in range(len(bounds))]) for k in FIELDS}
    return OCPDataset(settings, states, cache_path=folder, computed=sorted(computed), loaded=loaded,
                      wall_time=time.perf_counter() - t0, **merged)


def _ordered(todo: list[int], priority, n: int) -> list[int]:
    """``todo`` with the chunks named in ``priority`` first (in its order), the rest after them in order."""
    if priority is None:
        return todo
    first = [int(i) for i in priority]
    if any(i < 0 or i >= n for i in first) or len(set(first)) != len(first):
        raise ValueError(f"priority must name distinct chunk indices in [0, {n}), got {list(priority)!r}")
    left = set(todo)
    head = [i for i in first if i in left]
    return head + [i for i in todo if i not in set(head)]


def chunk_priority(n: int) -> list[int]:
    """0..n-1 in van der Corput (bit-reversed) order: every prefix is spread evenly over the range."""
    bits = max(1, int(np.ceil(np.log2(max(n, 2)))))
    rev = [int(format(i, f"0{bits}b")[::-1], 2) for i in range(2 ** bits)]
    return [i for i in rev if i < n]


def _run_process_pool(settings, states, bounds, todo, workers, call_log, done):
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    workers = min(len(todo), workers or os.cpu_count() or 1)
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        pending = {ex.submit(_solve_chunk, settings, states[slice(*bounds[i])], i, call_log) for i in todo}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in sorted(finished, key=lambda f: f.result()[0]):
                done(*fut.result())
    except BaseException:
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)


def _run_ray(settings, states, bounds, todo, call_log, done, address, init_kwargs):
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("backend='ray' needs Ray: pip install 'safefilter[ray]'  (or: pip install ray)") from e
    started = False
    if not ray.is_initialized():
        ray.init(address=address, **(init_kwargs or {}))
        started = True
    try:
        task = ray.remote(num_cpus=1)(_solve_chunk)
        pending = [task.remote(settings, states[slice(*bounds[i])], i, call_log) for i in todo]
        try:
            while pending:
                finished, pending = ray.wait(pending, num_returns=1)
                for ref in finished:
                    done(*ray.get(ref))
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            raise
    finally:
        if started:
            ray.shutdown()


def grid_states(settings: OCPSettings, num: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, Y, states (num*num, 2)): the num x num grid over the OCP's state box (2-D models),
    the same points as ``safefilter.grid_2d`` over the safety box."""
    if settings.n != 2:
        raise ValueError("grid_states is for 2-D models; pass your own states to solve_dataset")
    from ..analysis import grid_2d

    hi = np.asarray(settings.x_max)
    X, Y, G = grid_2d(-hi, hi, num)
    return X, Y, G.reshape(-1, 2)
