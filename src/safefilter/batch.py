"""Compiled evaluation of a function on many states, in fixed-shape chunks, compiled once per function.

Construction (margins, backup-set checks, the Lyapunov search) evaluates a
handful of functions on thousands of sampled states, and on one core its
cost is mostly XLA compiling (BENCHMARKS.md, "Construction"). So every batch
evaluation here runs one compiled program per (function, chunk shape):
states are padded to whole chunks of ``CHUNK`` rows (NumPy, no eager JAX op,
each of which would compile), each chunk goes through the same compiled
vmap, and a function given again (the same object, or the same bound method
of the same object) reuses its compiled program. ``memoized`` keeps what is
made from objects (a closed loop from a system and a law, an evaluator of a
set) by their identity, so callers that rebuild a closure per call still
share one compile.

Memoized programs read their objects when first traced: an object changed in
place afterwards (a set's bounds edited) keeps its old program. The library's
sets, systems and laws are not changed after construction.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

T = TypeVar("T")

CHUNK = 1024  # states per compiled vmapped batch: bounded memory for sets of many components
MEMO_SIZE = 32  # entries kept by ``memoized`` (each holds its objects and program alive; one build needs ~10)

_memo: OrderedDict[tuple, tuple[tuple, Any]] = OrderedDict()


def _identity(obj) -> tuple:
    """Objects that identify ``obj``: a bound method is its instance and function (a new one per access)."""
    self = getattr(obj, "__self__", None)
    func = getattr(obj, "__func__", None)
    return (obj,) if self is None or func is None else (self, func)


def memoized(tag: str, objs: tuple, make: Callable[[], T]) -> T:
    """``make()``, made once per ``tag`` and identity of ``objs`` (the most recent MEMO_SIZE kept)."""
    objs = tuple(o for obj in objs for o in _identity(obj))
    key = (tag,) + tuple(map(id, objs))
    hit = _memo.get(key)
    if hit is not None:
        _memo.move_to_end(key)
        return hit[1]
    value = make()
    _memo[key] = (objs, value)  # holding objs keeps their ids from being reused while the entry lives
    if len(_memo) > MEMO_SIZE:
        _memo.popitem(last=False)
    return value


def chunks(X, chunk: int = CHUNK) -> tuple[np.ndarray, int]:
    """X (B, ...) as NumPy, padded with its first row to whole chunks, shaped (B', chunk, ...), and B.

    Padding repeats a real row, so a max or min over the rows is unchanged.
    """
    X = np.asarray(X)
    total = X.shape[0]
    if total == 0:
        raise ValueError("no states to evaluate")
    pad = (-total) % chunk
    if pad:
        X = np.concatenate([X, np.broadcast_to(X[:1], (pad,) + X.shape[1:])])
    return X.reshape((-1, chunk) + X.shape[1:]), total


def _mapper(fn: Callable) -> Callable:
    return memoized("map", (fn,), lambda: jax.jit(jax.vmap(fn)))


def _maximiser(fn: Callable) -> Callable:
    def top(xs):
        return jax.tree.map(lambda a: jnp.max(a, axis=0), jax.vmap(fn)(xs))

    return memoized("max", (fn,), lambda: jax.jit(top))


def batch_map(fn: Callable, X, chunk: int = CHUNK):
    """fn at every row of X (a pytree of NumPy arrays, stacked), one compiled chunk program per fn."""
    X = np.asarray(X)
    if X.shape[0] == 0:  # no rows: empty outputs of the right shapes, nothing compiled
        shapes = jax.eval_shape(jax.vmap(fn), jax.ShapeDtypeStruct(X.shape, X.dtype))
        return jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), shapes)
    Xc, total = chunks(X, chunk)
    run = _mapper(fn)
    out = [jax.tree.map(np.asarray, run(Z)) for Z in Xc]
    return jax.tree.map(lambda *a: np.concatenate(a)[:total], *out)


def batch_max(fn: Callable, X, chunk: int = CHUNK):
    """max over the rows x of X of fn(x) (a pytree of NumPy arrays); memory of one chunk."""
    Xc, _ = chunks(X, chunk)
    run = _maximiser(fn)
    out = None
    for Z in Xc:
        top = jax.tree.map(np.asarray, run(Z))
        out = top if out is None else jax.tree.map(np.maximum, out, top)
    return out


def h_extent(s) -> Callable:
    """x -> (min_i h_i(x), max_i |h_i(x)|) of a set: membership (>= 0 exactly on it) and scale, one program per set."""
    def make():
        def fn(x):
            h = s.h(x)
            return jnp.min(h), jnp.max(jnp.abs(h))

        return fn

    return memoized("h_extent", (s,), make)


def inside(s, X) -> np.ndarray:
    """(B,) whether each row of X lies in the set s (min_i h_i >= 0; NaN: outside)."""
    return batch_map(h_extent(s), X)[0] >= 0


def closed_loop(system, law) -> Callable:
    """system.closed_loop(law), the same function object for the same system and law."""
    return memoized("f_cl", (system, law), lambda: system.closed_loop(law))
