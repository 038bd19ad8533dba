"""Control-affine systems x' = f(x) + g(x) u, paper eq. (1)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._config import ensure_x64

Array = jax.Array


def matvec(M: Array, v: Array) -> Array:
    """M @ v as a broadcast multiply-and-sum: for the tiny matrices here XLA CPU
    fuses this into neighbouring ops, while ``@`` becomes a separate dot call."""
    return jnp.sum(M * v, axis=-1)


def _probe_state_dim(f: Callable, max_n: int = 64) -> int:
    """Find n such that f maps shape (n,) to shape (n,), by abstract evaluation."""
    for n in range(1, max_n + 1):
        try:
            out = jax.eval_shape(f, jax.ShapeDtypeStruct((n,), jnp.float64))
        except Exception:
            continue
        if getattr(out, "shape", None) == (n,):
            return n
    raise ValueError(
        "could not infer the state dimension from f: f(x) must return an array of "
        "the same shape (n,) as x; pass n=... explicitly"
    )


@dataclass(frozen=True, eq=False, init=False)
class ControlAffine:
    """x' = f(x) + g(x) u with the input box u_min <= u <= u_max (eq. (1)).

    ``f(x)`` returns shape (n,), ``g(x)`` shape (n, m) (or (n,) when m == 1).
    Both must be written with ``jax.numpy`` so that Jacobians come from autodiff.
    Shapes are checked eagerly at construction.
    """

    f: Callable[[Array], Array]
    g: Callable[[Array], Array]
    u_min: np.ndarray
    u_max: np.ndarray
    n: int = field(default=0)
    name: str = "system"

    def __init__(self, f, g, u_min, u_max, *, n: int | None = None, name: str = "system"):
        ensure_x64()
        if not callable(f) or not callable(g):
            raise TypeError("ControlAffine(f, g, ...): f and g must be callables x -> array")
        u_min = np.atleast_1d(np.asarray(u_min, dtype=np.float64))
        u_max = np.atleast_1d(np.asarray(u_max, dtype=np.float64))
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
        n = _probe_state_dim(f) if n is None else int(n)
        if n <= 0:
            raise ValueError(f"state dimension n must be positive, got {n}")
        m = u_min.shape[0]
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
            raise ValueError(f"g(x) failed on a state of shape ({n},): {e}") from e
        if g_shape == (n,) and m == 1:
            g_user = g
            g = lambda x: jnp.reshape(g_user(x), (n, 1))  # noqa: E731
        elif g_shape != (n, m):
            raise ValueError(
                f"g(x) must return shape (n, m) = ({n}, {m}) (m from u_min), got {g_shape}"
            )
        object.__setattr__(self, "f", f)
        object.__setattr__(self, "g", g)
        object.__setattr__(self, "u_min", u_min)
        object.__setattr__(self, "u_max", u_max)
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "name", name)

    @property
    def m(self) -> int:
        """Number of inputs."""
        return int(self.u_min.shape[0])

    def dynamics(self, x: Array, u: Array) -> Array:
        """x' = f(x) + g(x) u."""
        return self.f(x) + matvec(self.g(x), u)

    def clip(self, u: Array) -> Array:
        """Project u onto the input box U."""
        return jnp.clip(u, self.u_min, self.u_max)

    def closed_loop(self, law: Callable[[Array], Array]) -> Callable[[Array], Array]:
        """f_cl(x) = f(x) + g(x) law(x), the vector field under a feedback law."""
        return lambda x: self.f(x) + matvec(self.g(x), law(x))

    def linearize(self, x: Array, u: Array) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) = (d/dx, d/du) of f(x) + g(x) u at (x, u), by forward-mode autodiff."""
        x = jnp.asarray(x, jnp.float64)
        u = jnp.asarray(u, jnp.float64)
        A = jax.jacfwd(self.dynamics, argnums=0)(x, u)
        B = jax.jacfwd(self.dynamics, argnums=1)(x, u)
        return np.asarray(A), np.asarray(B)

    def check_state(self, x, what: str = "x") -> np.ndarray:
        """Validate a state: shape (n,), finite. Returns it as float64 NumPy."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.n,):
            raise ValueError(f"{what} must have shape ({self.n},) for system '{self.name}', got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{what} contains NaN or inf: {x}")
        return x

    def check_input(self, u, what: str = "u_des") -> np.ndarray:
        """Validate an input: shape (m,) (a scalar is accepted when m == 1), finite."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape == () and self.m == 1:
            u = u.reshape(1)
        if u.shape != (self.m,):
            raise ValueError(f"{what} must have shape ({self.m},) for system '{self.name}', got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"{what} contains NaN or inf: {u}")
        return u
