"""Control-affine systems x' = f(x) + g(x) u, paper eq. (1)."""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._config import ensure_x64
from .params import bind, takes_params

Array = jax.Array


def _real_array(v, what: str) -> np.ndarray:
    """v as float64 NumPy; ValueError for None, complex, text or other non-numbers (never silently truncated)."""
    if v is None:
        raise ValueError(f"{what} is None; pass an array of numbers")
    a = np.asarray(v)
    if a.dtype.kind not in "iuf":
        kind = {"c": "complex", "b": "boolean", "U": "text", "S": "bytes", "O": "object"}.get(a.dtype.kind, str(a.dtype))
        raise ValueError(f"{what} must be real numbers, got a {kind} array {a!r}")
    return a.astype(np.float64)


def matvec(M: Array, v: Array) -> Array:
    """M @ v as a broadcast multiply-and-sum: for the tiny matrices here XLA CPU
    fuses this into neighbouring ops, while ``@`` becomes a separate dot call."""
    return jnp.sum(M * v, axis=-1)


def _shape_or_none(fn: Callable, spec) -> tuple | None:
    """The output shape of fn(spec) by abstract evaluation, or None where it fails or is not an array."""
    try:
        out = jax.eval_shape(fn, spec)
    except Exception:
        return None
    shape = getattr(out, "shape", None)
    return tuple(shape) if shape is not None else None


def _format_dims(dims: list[int], limit: int = 8) -> str:
    if len(dims) <= limit:
        return ", ".join(str(d) for d in dims)
    return ", ".join(str(d) for d in dims[:limit]) + f", ... ({len(dims)} values)"


def _probe_state_dim(f: Callable, g: Callable | None = None, m: int = 1, max_n: int = 64) -> tuple[int, str]:
    """Infer n from f AND g by abstract evaluation (jax.eval_shape, nothing is computed).

    A candidate n has f mapping shape (n,) to (n,) and g(x) evaluating to shape (n, m) (or (n,)
    when m == 1) on a state of shape (n,), for n = 1..max_n. Exactly one candidate: it is used.
    Several: ValueError listing them (pass n=...). None: ValueError when f fits no n; when f fits
    but g never does, the smallest n that f fits is returned and the caller's g check reports.
    Returns (n, note), ``note`` being text to append to a g error (empty when g agrees).
    """
    f_fits, both = [], []
    for n in range(1, max_n + 1):
        spec = jax.ShapeDtypeStruct((n,), jnp.float64)
        if _shape_or_none(f, spec) != (n,):
            continue
        f_fits.append(n)
        if g is None:
            break
        g_shape = _shape_or_none(g, spec)
        if g_shape == (n, m) or (m == 1 and g_shape == (n,)):
            both.append(n)
    if not f_fits:
        raise ValueError(
            "could not infer the state dimension from f: f(x) must return an array of "
            f"the same shape (n,) as x (tried n = 1..{max_n}); pass n=... explicitly"
        )
    if g is None:
        return f_fits[0], ""
    if len(both) == 1:
        return both[0], ""
    if len(both) > 1:
        raise ValueError(
            f"the state dimension is ambiguous: f(x) has shape (n,) and g(x) shape (n, {m}) for n = "
            f"{_format_dims(both)} (probed n = 1..{max_n}); pass n=... explicitly"
        )
    return f_fits[0], (
        f" (n = {f_fits[0]} was inferred from f, which maps (n,) -> (n,) for n = {_format_dims(f_fits)}, "
        f"but g(x) has shape (n, {m}) for none of them; pass n=... if n is wrong)"
    )


@dataclass(frozen=True)
class _Column:
    """g(x) of shape (n,) as the (n, 1) matrix of a one-input system (a class, not a closure: it pickles)."""

    g: Callable[[Array], Array]
    n: int

    def __call__(self, x: Array) -> Array:
        return jnp.reshape(self.g(x), (self.n, 1))


def _check_dynamics(f, g, n: int, m: int, note: str):
    """Shape-check f (n,) -> (n,) and g (n,) -> (n, m) (or (n,) when m == 1) by abstract evaluation; returns g,
    wrapped to (n, 1) for a one-input g of shape (n,)."""
    x_spec = jax.ShapeDtypeStruct((n,), jnp.float64)
    try:
        f_shape = jax.eval_shape(f, x_spec).shape
    except Exception as e:
        raise ValueError(f"f(x) failed on a state of shape ({n},): {e}") from e
    if f_shape != (n,):
        raise ValueError(f"f(x) must return shape ({n},), got {f_shape}")
    try:
        g_shape = jax.eval_shape(g, x_spec).shape
    except Exception as e:
        raise ValueError(f"g(x) failed on a state of shape ({n},){note}: {e}") from e
    if g_shape == (n,) and m == 1:
        return _Column(g, n)
    if g_shape != (n, m):
        raise ValueError(f"g(x) must return shape (n, m) = ({n}, {m}) (m from u_min), got {g_shape}{note}")
    return g


@dataclass(frozen=True, eq=False, init=False)
class ControlAffine:
    """x' = f(x) + g(x) u with the input box u_min <= u <= u_max (eq. (1)).

    ``f(x)`` returns shape (n,), ``g(x)`` shape (n, m) (or (n,) when m == 1).
    Both must be written with ``jax.numpy`` so that Jacobians come from autodiff.
    Shapes are checked eagerly at construction. ``f(x, p)`` / ``g(x, p)`` take
    per-call parameters p (params.py): pass ``n``; shapes are checked when a
    filter binds its example parameters.

    Args:
        f (Callable): Drift ``f(x) -> (n,)`` (or ``f(x, p)``), in state units per unit time.
        g (Callable): Input matrix ``g(x) -> (n, m)`` (or ``(n,)`` when m == 1; or ``g(x, p)``).
            A one-input ``g`` of shape ``(n,)`` is wrapped to ``(n, 1)``.
        u_min (array_like): Lower input bounds, shape ``(m,)`` (a scalar for m == 1); finite, in input units.
        u_max (array_like): Upper input bounds, shape ``(m,)``; finite, elementwise ``>= u_min``.
        n: State dimension. Default None: inferred by abstract evaluation of ``f`` and ``g``
            on states of shape ``(n,)``, n = 1..64. Required when ``f`` or ``g`` takes parameters.
        name: Label used in error messages and reports.

    Raises:
        TypeError: ``f`` or ``g`` is not callable.
        ValueError: ``u_min``/``u_max`` are empty, not 1-D of equal length, non-real,
            not finite, or ``u_min > u_max``; ``n`` is not a positive integer, cannot be
            inferred or is ambiguous; or ``f``/``g`` return the wrong shapes.
    """

    f: Callable[[Array], Array]
    g: Callable[[Array], Array]
    u_min: np.ndarray
    u_max: np.ndarray
    n: int = field(default=0)
    name: str = "system"
    parametric: bool = False  # f or g takes (x, p): bind(p) gives the system for parameters p

    def __init__(self, f, g, u_min, u_max, *, n: int | None = None, name: str = "system"):
        ensure_x64()
        if not callable(f) or not callable(g):
            raise TypeError("ControlAffine(f, g, ...): f and g must be callables x -> array")
        u_min = np.atleast_1d(_real_array(u_min, "u_min"))
        u_max = np.atleast_1d(_real_array(u_max, "u_max"))
        if u_min.size == 0 and u_max.size == 0:
            raise ValueError("the system needs at least one input: u_min and u_max are empty (m = 0)")
        if u_min.ndim != 1 or u_min.shape != u_max.shape:
            raise ValueError(
                f"u_min and u_max must be 1-D of equal length, got shapes {u_min.shape} and {u_max.shape}"
            )
        if not (np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max))):
            raise ValueError("u_min and u_max must be finite (the input set U is compact, Assumption 1)")
        bad = np.nonzero(u_min > u_max)[0]
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"u_min > u_max for input {i}: {u_min[i]} > {u_max[i]}")
        m = u_min.shape[0]
        parametric = takes_params(f) or takes_params(g)
        note = ""
        if n is None:
            if parametric:
                raise ValueError("f or g takes parameters (x, p): pass the state dimension n=... (it cannot be "
                                 "inferred without p)")
            n, note = _probe_state_dim(f, g, m)
        else:
            if isinstance(n, (bool, np.bool_)) or not isinstance(n, numbers.Integral):
                raise ValueError(f"state dimension n must be a positive integer, got {n!r}")
            n = int(n)
        if n <= 0:
            raise ValueError(f"state dimension n must be positive, got {n}")
        if not parametric:  # a parametric system is checked once bound to the filter's example params
            g = _check_dynamics(f, g, n, m, note)
        object.__setattr__(self, "f", f)
        object.__setattr__(self, "g", g)
        object.__setattr__(self, "u_min", u_min)
        object.__setattr__(self, "u_max", u_max)
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "parametric", parametric)

    def bind(self, p) -> "ControlAffine":
        """The system for parameters p (f(x, p), g(x, p) with p filled in; see params.py); self if none.

        Args:
            p (Any): The parameters (a pytree of arrays) passed to ``f(x, p)`` and ``g(x, p)``.

        Returns:
            A non-parametric ControlAffine (``self`` when the system takes no parameters).
        """
        if not self.parametric:
            return self
        n, m = self.n, self.m
        g = bind(self.g, p)
        return self._replace(f=bind(self.f, p), g=lambda x: jnp.reshape(g(x), (n, m)), parametric=False)

    def check(self) -> "ControlAffine":
        """Shape-check f and g on a state (for a bound parametric system); returns self.

        Raises:
            ValueError: ``f(x)`` is not shape ``(n,)`` or ``g(x)`` not ``(n, m)``.
        """
        _check_dynamics(self.f, self.g, self.n, self.m, "")
        return self

    def _replace(self, **fields) -> "ControlAffine":
        out = object.__new__(ControlAffine)
        for k in ("f", "g", "u_min", "u_max", "n", "name", "parametric"):
            object.__setattr__(out, k, fields.get(k, getattr(self, k)))
        return out

    def with_time(self) -> "ControlAffine":
        """The system on the augmented state [x, t] with t' = 1 (paper eq. (51)): time-varying sets as sets of it.

        f and g receive the original state x (and p when they take it); use
        ``Set.on(range(n), n + 1)`` for sets that do not depend on t.

        Returns:
            A ControlAffine with state dimension n + 1 (time last, in seconds) and the same input box.
        """
        n, m, f, g = self.n, self.m, self.f, self.g
        if self.parametric:
            fa = lambda z, p: jnp.concatenate([bind(f, p)(z[:n]), jnp.ones(1)])  # noqa: E731
            ga = lambda z, p: jnp.concatenate([jnp.reshape(bind(g, p)(z[:n]), (n, m)), jnp.zeros((1, m))])  # noqa: E731
        else:
            fa = lambda z: jnp.concatenate([f(z[:n]), jnp.ones(1)])  # noqa: E731
            ga = lambda z: jnp.concatenate([g(z[:n]), jnp.zeros((1, m))])  # noqa: E731
        return ControlAffine(fa, ga, self.u_min, self.u_max, n=n + 1, name=f"{self.name} with time")

    @property
    def m(self) -> int:
        """Number of inputs."""
        return int(self.u_min.shape[0])

    def dynamics(self, x: Array, u: Array) -> Array:
        """x' = f(x) + g(x) u.

        Args:
            x: State, shape ``(n,)``.
            u: Input, shape ``(m,)``.

        Returns:
            The state derivative, shape ``(n,)``.
        """
        return self.f(x) + matvec(self.g(x), u)

    def clip(self, u: Array) -> Array:
        """Project u onto the input box U.

        Args:
            u: Input, shape ``(m,)`` (or any shape broadcasting against ``(m,)``).

        Returns:
            ``clip(u, u_min, u_max)``, same shape as ``u``.
        """
        return jnp.clip(u, self.u_min, self.u_max)

    def closed_loop(self, law: Callable[[Array], Array]) -> Callable[[Array], Array]:
        """f_cl(x) = f(x) + g(x) law(x), the vector field under a feedback law.

        Args:
            law: Feedback ``law(x) -> (m,)``.

        Returns:
            The closed-loop vector field ``x (n,) -> (n,)``.
        """
        return lambda x: self.f(x) + matvec(self.g(x), law(x))

    def linearize(self, x: Array, u: Array) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) = (d/dx, d/du) of f(x) + g(x) u at (x, u), by forward-mode autodiff.

        Args:
            x: State, shape ``(n,)``.
            u: Input, shape ``(m,)``.

        Returns:
            ``(A, B)`` as float64 NumPy arrays of shapes ``(n, n)`` and ``(n, m)``.
        """
        x = np.asarray(x, np.float64)  # NumPy into one compiled program: eager JAX ops would compile one by one
        u = np.asarray(u, np.float64)
        A, B = jax.jit(jax.jacfwd(self.dynamics, argnums=(0, 1)))(x, u)
        return np.asarray(A), np.asarray(B)

    def check_state(self, x, what: str = "x") -> np.ndarray:
        """Validate a state: shape (n,), real, finite. Returns it as float64 NumPy.

        Args:
            x (array_like): The state to check, shape ``(n,)``.
            what: Name used in error messages.

        Returns:
            ``x`` as a float64 NumPy array of shape ``(n,)``.

        Raises:
            ValueError: ``x`` is None, non-real, not shape ``(n,)``, or contains NaN/inf.
        """
        x = _real_array(x, what)
        if x.shape != (self.n,):
            raise ValueError(f"{what} must have shape ({self.n},) for system '{self.name}', got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{what} contains NaN or inf: {x}")
        return x

    def check_input(self, u, what: str = "u_des") -> np.ndarray:
        """Validate an input: shape (m,) (a scalar is accepted when m == 1), real, finite.

        Args:
            u (array_like): The input to check, shape ``(m,)``.
            what: Name used in error messages.

        Returns:
            ``u`` as a float64 NumPy array of shape ``(m,)``.

        Raises:
            ValueError: ``u`` is None, non-real, not shape ``(m,)``, or contains NaN/inf.
        """
        u = _real_array(u, what)
        if u.shape == () and self.m == 1:
            u = u.reshape(1)
        if u.shape != (self.m,):
            raise ValueError(f"{what} must have shape ({self.m},) for system '{self.name}', got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"{what} contains NaN or inf: {u}")
        return u
