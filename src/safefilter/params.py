"""Per-call parameters: data that changes between filter calls without a recompile.

A filter built with ``params=<example pytree>`` is called as
``filt(x, u_des, params=p)``; p (same structure, shapes and dtypes) is traced,
never baked in. It reaches every user callable that takes two positional
arguments, ``fn(x, p)`` (the dynamics f and g, a ``FunctionSet``'s h, the
backup law, an exact closed loop); one-argument callables are unchanged.
Library objects forward p to what they wrap through ``bind(p)``, which
returns the parameter-free object for that p (inside a trace: closures over
the traced p).
"""

from __future__ import annotations

import inspect
from typing import Any, Callable

import jax
import numpy as np


def takes_params(fn: Callable) -> bool:
    """True when ``fn`` is called as fn(x, p): at least two positional parameters without defaults.

    Args:
        fn: Any callable (builtins without a signature count as one-argument).

    Returns:
        Whether ``fn`` takes per-call parameters.
    """
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):  # builtins, C extensions: called with x only
        return False
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    required = [q for q in sig.parameters.values() if q.kind in kinds and q.default is inspect.Parameter.empty]
    return len(required) >= 2


def is_parametric(obj) -> bool:
    """Whether obj needs p: a library object that says so, or a callable of (x, p).

    Args:
        obj (Any): A library object with a boolean ``parametric`` attribute, or a callable.

    Returns:
        Whether ``obj`` needs per-call parameters.
    """
    flag = getattr(obj, "parametric", None)
    if isinstance(flag, bool):
        return flag
    return callable(obj) and takes_params(obj)


def require_params(parts: dict, spec) -> None:
    """ValueError when some named part takes (x, p) but the filter was built without params=.

    Args:
        parts: Name (for the message) -> object (None entries are skipped).
        spec (ParamSpec | None): The filter's parameter spec, None without parameters.

    Raises:
        ValueError: A part takes parameters and ``spec`` is None.
    """
    uses = [name for name, obj in parts.items() if obj is not None and is_parametric(obj)]
    if uses and spec is None:
        raise ValueError(f"{uses[0]} takes per-call parameters (x, p): give the filter params=<an example "
                         "pytree of them>")


def bind(obj, p):
    """obj with the parameters p filled in: ``obj.bind(p)`` for library objects, ``x -> obj(x, p)`` for a
    callable of (x, p), obj itself otherwise.

    Args:
        obj (Any): A library object with ``bind``, a callable of ``(x, p)``, or anything else.
        p (Any): The parameters (a pytree of arrays, possibly traced).

    Returns:
        (Any): The parameter-free object for ``p``.
    """
    if hasattr(obj, "bind") and not isinstance(obj, type):
        return obj.bind(p)
    if callable(obj) and takes_params(obj):
        return _Bound(obj, p)
    return obj


class _Bound:
    """fn(x, p) with p fixed: a callable of x."""

    def __init__(self, fn: Callable, p):
        self.fn, self.p = fn, p

    def __call__(self, x):
        return self.fn(x, self.p)


class ParamSpec:
    """The structure, shapes and dtypes of a filter's parameters (from the example), and the call check.

    Args:
        example: A pytree with at least one leaf, every leaf an array of bool/int/float (floats are
            stored as float64).

    Raises:
        ValueError: The pytree has no leaves or a leaf is not numeric.
    """

    def __init__(self, example: Any):
        leaves, self.treedef = jax.tree.flatten(example)
        if not leaves:
            raise ValueError("params must be a pytree with at least one array leaf (None: no parameters)")
        arrays = []
        for i, leaf in enumerate(leaves):
            a = np.asarray(leaf)
            if a.dtype.kind not in "biuf":
                raise ValueError(f"params leaf {i} must be numbers (an array of bool/int/float), got {a.dtype}")
            arrays.append(a.astype(np.float64) if a.dtype.kind == "f" else a)
        self.shapes = [a.shape for a in arrays]
        self.dtypes = [a.dtype for a in arrays]
        self.example = jax.tree.unflatten(self.treedef, arrays)

    def check(self, p):
        """p as NumPy leaves of the example's dtypes; ValueError naming what differs (structure, shape, dtype, NaN).

        Args:
            p (Any): Parameters with the example's structure and leaf shapes.

        Returns:
            (Any): ``p`` with NumPy leaves cast to the example's dtypes.

        Raises:
            ValueError: The structure, a shape or a dtype differs, or a float leaf is NaN/inf.
        """
        leaves, treedef = jax.tree.flatten(p)
        if treedef != self.treedef:
            raise ValueError(f"params must have the structure of the example given at construction: "
                             f"expected {self.treedef}, got {treedef}")
        out = []
        for i, (leaf, shape, dtype) in enumerate(zip(leaves, self.shapes, self.dtypes)):
            a = leaf if type(leaf) is np.ndarray and leaf.dtype == dtype else np.asarray(leaf)
            if a.shape != shape:
                raise ValueError(f"params leaf {i} must have shape {shape} (as the example), got {a.shape}")
            if a.dtype != dtype:
                if a.dtype.kind not in "biuf" or (dtype.kind in "biu" and a.dtype.kind == "f"):
                    raise ValueError(f"params leaf {i} must have dtype {dtype} (as the example), got {a.dtype}")
                a = a.astype(dtype)
            if dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise ValueError(f"params leaf {i} contains NaN or inf")
            out.append(a)
        return jax.tree.unflatten(self.treedef, out)


def param_spec(params) -> ParamSpec | None:
    """ParamSpec of an example, or None for a filter without parameters.

    Args:
        params (Any): The example pytree, or None.

    Returns:
        ``ParamSpec(params)``, or None when ``params`` is None.

    Raises:
        ValueError: As ParamSpec.
    """
    return None if params is None else ParamSpec(params)
