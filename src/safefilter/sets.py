"""Sets as super-level sets {x : h(x) >= 0} of a vector function h, eq. (4).

Every set maps a state of shape (n,) to a vector h(x) of shape (N,); the set is
where all components are non-negative. Sets know a bounding box (for sampling,
e.g. Lipschitz estimates and backup-set checks) and, where it is exact, the
Lipschitz constant of each component.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .params import bind, takes_params

Array = jax.Array


class Set:
    """Base class: ``h(x) -> (N,)``; the set is {x : h(x) >= 0 componentwise}."""

    n: int

    def h(self, x: Array) -> Array:  # pragma: no cover - abstract
        """The safety functions at a state.

        Args:
            x: State, shape ``(n,)``.

        Returns:
            h(x), shape ``(N,)``; the set is where every entry is >= 0.
        """
        raise NotImplementedError

    def __call__(self, x: Array) -> Array:
        return self.h(x)

    @property
    def num_constraints(self) -> int:
        """N, the number of functions h_i."""
        return int(jax.eval_shape(self.h, jax.ShapeDtypeStruct((self.n,), jnp.float64)).shape[0])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """A box (lo, hi) containing the set (entries may be infinite)."""
        return np.full(self.n, -np.inf), np.full(self.n, np.inf)

    def lipschitz(self) -> np.ndarray | None:
        """Exact global Lipschitz constant of each h_i, or None if unknown."""
        return None

    def affine(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(C, d) if h(x) = C x + d exactly, else None (lets callers use exact formulas)."""
        return None

    def jacobian(self, x: Array) -> Array:
        """grad h(x), shape (N, n): forward-mode autodiff, or the constant C of an affine set.

        The constant matters: inside the rollout loop XLA does not always fold
        jacfwd of an affine map (measured: a 13-state box, 539 vs 99 us per rollout).

        Args:
            x: State, shape ``(n,)``.

        Returns:
            The Jacobian of h at x, shape ``(N, n)``.
        """
        aff = self.affine()
        if aff is not None:
            return jnp.asarray(aff[0])
        return jax.jacfwd(self.h)(x)

    def components(self, x: Array, idx: Array) -> tuple[Array, Array]:
        """(h_i(x), grad h_i(x)) for the components ``idx`` (shape (k,)) only, shapes (k,) and (k, n).

        Sets with many components (PointCloud) override it so that filters
        which keep only a few rows per constraint time never form all N gradients.

        Args:
            x: State, shape ``(n,)``.
            idx: Integer component indices, shape ``(k,)``.

        Returns:
            ``(h_idx, J_idx)`` of shapes ``(k,)`` and ``(k, n)``.
        """
        return self.h(x)[idx], self.jacobian(x)[idx]

    def h_batch(self, X: Array) -> Array:
        """h at B states X (B, n), components first: (N, B).

        Components first because reductions over them then run along the
        leading axis, vectorised over states (XLA CPU: ~1.5x faster than
        over the trailing axis). Sets with many components override it with
        a closed form.

        Args:
            X: States, shape ``(B, n)``.

        Returns:
            h at every state, shape ``(N, B)``.
        """
        return jax.vmap(self.h, out_axes=1)(X)

    def rates(self, X: Array, W: Array) -> tuple[Array, Array]:
        """(h(x_b), grad h(x_b) . w_b) for B states and directions, each (N, B): one JVP per state.

        What a filter verifying every component along a rollout needs; sets
        with many components override it with a cheaper closed form.

        Args:
            X: States, shape ``(B, n)``.
            W: Directions (e.g. state derivatives), shape ``(B, n)``.

        Returns:
            ``(h, dh)``, each of shape ``(N, B)``: the values and their directional derivatives along W.
        """
        return jax.vmap(lambda x, w: jax.jvp(self.h, (x,), (w,)), out_axes=1)(X, W)

    def value(self, x: Array) -> Array:
        """min_i h_i(x): >= 0 exactly on the set.

        Args:
            x: State, shape ``(n,)``.

        Returns:
            A scalar JAX array.
        """
        return jnp.min(self.h(x))

    def contains(self, x: Array) -> Array:
        """Whether x is in the set (min_i h_i(x) >= 0).

        Args:
            x: State, shape ``(n,)``.

        Returns:
            A scalar boolean JAX array.
        """
        return self.value(x) >= 0

    def __and__(self, other: "Set") -> "Intersection":
        return Intersection(self, other)

    def __or__(self, other: "Set") -> "Union":
        return Union(self, other)

    parametric: bool = False  # h takes per-call parameters (bind(p) first)

    def bind(self, p) -> "Set":
        """The set for parameters p (params.py); a set without parameters is returned as is.

        Args:
            p (Any): The per-call parameters (a pytree, possibly traced).

        Returns:
            The parameter-free set.
        """
        return self

    def on(self, coords: Sequence[int], n: int) -> "Embedded":
        """This set as a set of R^n that constrains only the coordinates ``coords`` (e.g. not time).

        Args:
            coords: ``self.n`` distinct indices into ``0..n-1``.
            n: Dimension of the full state.

        Returns:
            The Embedded set.

        Raises:
            ValueError: ``coords`` are not ``self.n`` distinct indices in ``0..n-1``.
        """
        return Embedded(self, coords, n)


class Box(Set):
    """lower <= x <= upper; infinite bounds are dropped (no constraint).

    h = [x_j - lower_j (finite lower), upper_j - x_j (finite upper)], each 1-Lipschitz.

    Args:
        lower: Lower bounds, shape ``(n,)``, in state units; ``-inf`` for none.
        upper: Upper bounds, shape ``(n,)``; ``inf`` for none.

    Raises:
        ValueError: Shapes differ or are not 1-D, a bound is NaN, ``lower > upper``, or every bound is infinite.
    """

    def __init__(self, lower: Sequence[float], upper: Sequence[float]):
        lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
        hi = np.atleast_1d(np.asarray(upper, dtype=np.float64))
        if lo.shape != hi.shape or lo.ndim != 1:
            raise ValueError(f"Box: lower and upper must be 1-D of equal length, got {lo.shape}, {hi.shape}")
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError("Box: bounds contain NaN")
        if np.any(lo > hi):
            i = int(np.nonzero(lo > hi)[0][0])
            raise ValueError(f"Box: lower > upper in dimension {i}: {lo[i]} > {hi[i]}")
        self.n = lo.shape[0]
        self.lower, self.upper = lo, hi
        self._ilo = np.nonzero(np.isfinite(lo))[0]
        self._ihi = np.nonzero(np.isfinite(hi))[0]
        if self._ilo.size + self._ihi.size == 0:
            raise ValueError("Box: all bounds are infinite, the box constrains nothing")
        eye = np.eye(self.n)
        # h(x) = C x + d: a dense affine map compiles to fewer XLA ops than gathers.
        self._C = np.vstack([eye[self._ilo], -eye[self._ihi]])
        self._d = np.concatenate([-lo[self._ilo], hi[self._ihi]])

    def h(self, x):
        return jnp.sum(self._C * x, axis=1) + self._d

    def bounds(self):
        return self.lower.copy(), self.upper.copy()

    def lipschitz(self):
        return np.ones(self._ilo.size + self._ihi.size)

    def affine(self):
        return self._C.copy(), self._d.copy()

    def __repr__(self):
        return f"Box(lower={self.lower.tolist()}, upper={self.upper.tolist()})"


class Ellipsoid(Set):
    """(x - c)^T P (x - c) <= level, as h(x) = level - (x - c)^T P (x - c) (one function).

    Args:
        P (array_like): Symmetric positive definite matrix, shape ``(n, n)``.
        level: Positive, finite level of the sublevel set. Default 1.0.
        center (array_like | None): Centre c, shape ``(n,)``; default None: the origin.

    Raises:
        ValueError: ``P`` is not square, symmetric or positive definite; ``level`` is not positive and
            finite; or ``center`` has the wrong shape.
    """

    def __init__(self, P, level: float = 1.0, center=None):
        P = np.asarray(P, dtype=np.float64)
        if P.ndim != 2 or P.shape[0] != P.shape[1]:
            raise ValueError(f"Ellipsoid: P must be square, got shape {P.shape}")
        if not np.allclose(P, P.T, atol=1e-10 * max(1.0, np.abs(P).max())):
            raise ValueError("Ellipsoid: P must be symmetric")
        eig = np.linalg.eigvalsh(P)
        if eig.min() <= 0:
            raise ValueError(f"Ellipsoid: P must be positive definite (smallest eigenvalue {eig.min():.3g})")
        if not np.isfinite(level) or level <= 0:
            raise ValueError(f"Ellipsoid: level must be positive and finite, got {level}")
        self.n = P.shape[0]
        self.P, self.level = P, float(level)
        self.center = np.zeros(self.n) if center is None else np.asarray(center, dtype=np.float64)
        if self.center.shape != (self.n,):
            raise ValueError(f"Ellipsoid: center must have shape ({self.n},), got {self.center.shape}")

    def h(self, x):
        d = x - self.center
        return jnp.reshape(self.level - jnp.sum(self.P * d[:, None] * d[None, :]), (1,))

    def bounds(self):
        r = np.sqrt(self.level * np.diag(np.linalg.inv(self.P)))
        return self.center - r, self.center + r

    def area(self) -> float:
        """Volume (area for n = 2) of the ellipsoid."""
        from math import gamma, pi

        unit = pi ** (self.n / 2) / gamma(self.n / 2 + 1)
        return float(unit * self.level ** (self.n / 2) / np.sqrt(np.linalg.det(self.P)))

    def __repr__(self):
        return f"Ellipsoid(P={self.P.tolist()}, level={self.level:.6g}, center={self.center.tolist()})"


class FunctionSet(Set):
    """Any smooth callable h: (n,) -> scalar or (N,) as a set {h >= 0}.

    ``h(x, p)`` (two positional arguments) makes a parametric set: it is
    evaluated for the per-call parameters p of the filter that uses it
    (``bind(p)``; see params.py), and its shape is checked then.

    Args:
        h: ``h(x) -> ()`` or ``(N,)`` (or ``h(x, p)``), written in ``jax.numpy``; x has shape ``(n,)``.
        n: State dimension.
        bounds (tuple | None): Optional box ``(lo, hi)`` of two ``(n,)`` arrays containing the set (where states are
            sampled for margins and checks); default None: unbounded.
        lipschitz (float | array_like | None): Optional exact global Lipschitz constant of each h_i (scalar or
            ``(N,)``); default None.

    Raises:
        TypeError: ``h`` is not callable.
        ValueError: ``h`` fails on a state of shape ``(n,)`` or does not return a scalar or 1-D array.
    """

    def __init__(self, h: Callable[[Array], Array], n: int, *, bounds=None, lipschitz=None):
        if not callable(h):
            raise TypeError("FunctionSet: h must be callable")
        self.n = int(n)
        self._h = h
        self.parametric = takes_params(h)
        self._bounds = None if bounds is None else tuple(np.asarray(b, dtype=np.float64) for b in bounds)
        self._lip = None if lipschitz is None else np.asarray(lipschitz, float)
        if not self.parametric:
            self._check_shape()

    def _check_shape(self) -> None:
        try:
            shape = jax.eval_shape(self.h, jax.ShapeDtypeStruct((self.n,), jnp.float64)).shape
        except Exception as e:
            raise ValueError(f"FunctionSet: h failed on a state of shape ({self.n},): {e}") from e
        if len(shape) != 1:
            raise ValueError(f"FunctionSet: h must return a scalar or a 1-D array, got shape {shape}")
        if self._lip is not None:
            self._lip = np.broadcast_to(self._lip, shape).copy()

    def h(self, x):
        if self.parametric:
            raise TypeError("this FunctionSet's h takes (x, p): evaluate set.bind(p).h(x), or give the filter "
                            "params=... so that it binds them")
        return jnp.atleast_1d(self._h(x))

    def bind(self, p) -> "FunctionSet":
        if not self.parametric:
            return self
        out = object.__new__(FunctionSet)
        out.n, out._h, out.parametric = self.n, bind(self._h, p), False
        out._bounds, out._lip = self._bounds, self._lip
        return out

    def bounds(self):
        return super().bounds() if self._bounds is None else (self._bounds[0].copy(), self._bounds[1].copy())

    def lipschitz(self):
        return self._lip


class Intersection(Set):
    """Intersection of sets: h is the concatenation of their h.

    Args:
        *sets: The sets (nested Intersections are flattened); all of the same state dimension n.

    Raises:
        ValueError: No set is given, or the sets' dimensions differ.
    """

    def __init__(self, *sets: Set):
        sets = tuple(s for st in sets for s in (st.sets if isinstance(st, Intersection) else (st,)))
        if not sets:
            raise ValueError("Intersection needs at least one set")
        ns = {s.n for s in sets}
        if len(ns) != 1:
            raise ValueError(f"Intersection: sets have different state dimensions {sorted(ns)}")
        self.n = ns.pop()
        self.sets = sets
        self.parametric = any(s.parametric for s in sets)

    def h(self, x):
        return jnp.concatenate([s.h(x) for s in self.sets])

    def bind(self, p) -> "Intersection":
        return Intersection(*(s.bind(p) for s in self.sets)) if self.parametric else self

    def h_batch(self, X):
        return jnp.concatenate([s.h_batch(X) for s in self.sets])

    def rates(self, X, W):
        parts = [s.rates(X, W) for s in self.sets]
        return tuple(jnp.concatenate([p[j] for p in parts]) for j in range(2))

    def components(self, x, idx):
        """Each part evaluates only the selected components that are its own (no part's full Jacobian)."""
        h, J, start = jnp.zeros(idx.shape), jnp.zeros(idx.shape + (self.n,)), 0
        for part in self.sets:
            size = part.num_constraints
            mine = (idx >= start) & (idx < start + size)
            hp, Jp = part.components(x, jnp.clip(idx - start, 0, size - 1))
            h, J = jnp.where(mine, hp, h), jnp.where(mine[:, None], Jp, J)
            start += size
        return h, J

    def bounds(self):
        los, his = zip(*(s.bounds() for s in self.sets))
        return np.max(los, axis=0), np.min(his, axis=0)

    def lipschitz(self):
        lips = [s.lipschitz() for s in self.sets]
        return None if any(l is None for l in lips) else np.concatenate(lips)

    def affine(self):
        parts = [s.affine() for s in self.sets]
        if any(p is None for p in parts):
            return None
        return np.vstack([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


class Embedded(Set):
    """A set of the coordinates ``coords`` of R^n: h(x) = inner.h(x[coords]) (``inner.on(coords, n)``).

    What a state augmented with time (t' = 1, paper eq. (51)) needs: a safety
    or backup set that does not constrain t. Bounds are infinite outside
    ``coords``; Lipschitz constants and affinity carry over.

    Args:
        inner: The set on the ``len(coords)`` coordinates.
        coords: Distinct integer indices into ``0..n-1``, one per inner coordinate.
        n: Dimension of the full state.

    Raises:
        ValueError: ``coords`` is not ``inner.n`` distinct integer indices in ``0..n-1``.
    """

    def __init__(self, inner: Set, coords: Sequence[int], n: int):
        idx = np.asarray(coords)
        if idx.ndim != 1 or idx.dtype.kind not in "iu" or idx.size != inner.n:
            raise ValueError(f"coords must be {inner.n} integer indices (the inner set's dimension), got {coords!r}")
        if np.any(idx < 0) or np.any(idx >= n) or np.unique(idx).size != idx.size:
            raise ValueError(f"coords must be distinct indices in 0..{n - 1}, got {idx.tolist()}")
        self.inner, self.coords, self.n = inner, idx, int(n)
        self.parametric = inner.parametric

    def h(self, x):
        return self.inner.h(x[self.coords])

    def bind(self, p) -> "Embedded":
        return Embedded(self.inner.bind(p), self.coords, self.n) if self.parametric else self

    def h_batch(self, X):
        return self.inner.h_batch(X[:, self.coords])

    def rates(self, X, W):
        return self.inner.rates(X[:, self.coords], W[:, self.coords])

    def components(self, x, idx):
        h, J = self.inner.components(x[self.coords], idx)
        return h, jnp.zeros((J.shape[0], self.n), J.dtype).at[:, self.coords].set(J)

    def bounds(self):
        lo, hi = np.full(self.n, -np.inf), np.full(self.n, np.inf)
        ilo, ihi = self.inner.bounds()
        lo[self.coords], hi[self.coords] = ilo, ihi
        return lo, hi

    def lipschitz(self):
        return self.inner.lipschitz()

    def affine(self):
        aff = self.inner.affine()
        if aff is None:
            return None
        C = np.zeros((aff[0].shape[0], self.n))
        C[:, self.coords] = aff[0]
        return C, aff[1]

    def __repr__(self):
        return f"{self.inner!r}.on({self.coords.tolist()}, n={self.n})"


class PointCloud(Set):
    """Stay ``radius`` away from every point: h_i(x) = |x[coords] - p_i|^2 - radius^2, i = 1..N (paper eq. (65)).

    ``points``: an (N, k) array (k = len(coords)), or a callable p -> (N, k)
    of the filter's per-call parameters (a new cloud on every call, the
    quadrotor's lidar scan). N is fixed by the example: pad a smaller scan by
    repeating one of its points (a repeated point changes nothing). ``bounds``
    (lo, hi) over all n coordinates: where states are sampled for margins and
    checks. Gradients are analytic (2 (x[coords] - p_i)) and per component
    (``components``), so filters that keep a few rows per constraint time
    never form N x n Jacobians. Theorem 1's margin for it is the radius
    inflated by half the distance travelled between constraint times
    (problem.tightening).

    Args:
        points (array_like | Callable): ``(N, k)`` array of points, or a callable ``p -> (N, k)`` of per-call
            parameters.
        radius: Clearance, finite and >= 0, in the units of ``x[coords]``.
        coords: Distinct integer indices (``k`` of them) of the coordinates compared with the points.
        n: State dimension.
        bounds (tuple | None): Optional ``(lo, hi)`` sampling box of two ``(n,)`` arrays; default None.

    Raises:
        ValueError: Bad ``coords``, a negative or non-finite ``radius``, or points that are not finite
            or not shape ``(N, k)`` with N >= 1.
    """

    def __init__(self, points, radius: float, coords: Sequence[int], n: int, *, bounds=None):
        idx = np.asarray(coords)
        if idx.ndim != 1 or idx.dtype.kind not in "iu" or idx.size == 0 or np.unique(idx).size != idx.size:
            raise ValueError(f"PointCloud: coords must be distinct integer indices, got {coords!r}")
        if np.any(idx < 0) or np.any(idx >= n):
            raise ValueError(f"PointCloud: coords must lie in 0..{n - 1}, got {idx.tolist()}")
        if not (np.isfinite(radius) and radius >= 0):
            raise ValueError(f"PointCloud: radius must be finite and >= 0, got {radius}")
        self.coords, self.n, self.radius = idx, int(n), float(radius)
        self.parametric = callable(points)
        self._points = points if self.parametric else self._checked(points)
        self._bounds = None if bounds is None else tuple(np.asarray(b, dtype=np.float64).reshape(n) for b in bounds)

    def _checked(self, points):
        if isinstance(points, jax.core.Tracer):  # bound from traced per-call parameters: checked by the caller
            pts = points
        else:
            pts = np.asarray(points, dtype=np.float64)
            if not np.all(np.isfinite(pts)):
                raise ValueError("PointCloud: points must be finite")
        if pts.ndim != 2 or pts.shape[1] != self.coords.size or pts.shape[0] == 0:
            raise ValueError(f"PointCloud: points must have shape (N, {self.coords.size}) with N >= 1, "
                             f"got {tuple(pts.shape)}")
        return jnp.asarray(pts).T  # (k, N): reductions over points run along the fast axis

    @property
    def points(self) -> Array:
        """The (N, k) points (a set bound from parameters holds them traced)."""
        if self.parametric:
            raise TypeError("this PointCloud takes its points from per-call parameters: use bind(p) first")
        return self._points.T

    @property
    def num_constraints(self) -> int:
        if self.parametric:
            raise TypeError("this PointCloud takes its points from per-call parameters: use bind(p) first")
        return int(self._points.shape[1])

    def bind(self, p) -> "PointCloud":
        if not self.parametric:
            return self
        out = object.__new__(PointCloud)
        out.coords, out.n, out.radius, out._bounds, out.parametric = self.coords, self.n, self.radius, self._bounds, False
        out._points = out._checked(self._points(p))
        return out

    def _offsets(self, x):  # (k, N): x[coords] - p_i
        return x[self.coords][:, None] - self._points

    def h(self, x):
        d = self._offsets(x)
        return jnp.sum(d * d, axis=0) - self.radius ** 2

    def jacobian(self, x):
        d = self._offsets(x)
        return jnp.zeros((d.shape[1], self.n), d.dtype).at[:, self.coords].set(2.0 * d.T)

    def h_batch(self, X):
        # |q - p_i|^2 = |q|^2 + |p_i|^2 - 2 q . p_i: a small matrix product, not B x N x k differences
        Q, P = X[:, self.coords], self._points.T  # (B, k), (N, k)
        return jnp.sum(P * P, axis=1)[:, None] + jnp.sum(Q * Q, axis=1)[None, :] - 2.0 * (P @ Q.T) - self.radius ** 2

    def rates(self, X, W):  # 2 (q - p_i) . w likewise (together measured 2.3x faster than a JVP per state)
        Q, Wq = X[:, self.coords], W[:, self.coords]
        return self.h_batch(X), 2.0 * jnp.sum(Q * Wq, axis=1)[None, :] - 2.0 * (self._points.T @ Wq.T)

    def components(self, x, idx):
        d = x[self.coords][None, :] - self._points.T[idx]  # (k_sel, k)
        J = jnp.zeros((d.shape[0], self.n), d.dtype).at[:, self.coords].set(2.0 * d)
        return jnp.sum(d * d, axis=1) - self.radius ** 2, J

    def bounds(self):
        return super().bounds() if self._bounds is None else (self._bounds[0].copy(), self._bounds[1].copy())

    def __repr__(self):
        size = "per-call" if self.parametric else str(self._points.shape[1])
        return f"PointCloud({size} points, radius={self.radius:g}, coords={self.coords.tolist()}, n={self.n})"



class Union(Set):
    """Union of two sets A = {h_A >= 0} and B = {h_B >= 0} (the manipulator's S_b or the human's complement, Sec. VII-B).

    By distributivity, A u B = {x : max(h_A,j(x), h_B,k(x)) >= 0 for every pair (j, k)}: h has
    N_A N_B components h_jk = max(h_A,j, h_B,k), each the max of two smooth functions. Gradients
    (and the rows of (21) built from them) are those of the **active** piece, the larger of the two
    (A on a tie). Why this is sound: along any C^1 curve s -> x(s) the right derivative of a max of
    C^1 functions exists and equals the largest derivative among the active pieces, so it is at
    least that of the piece chosen: enforcing grad h_active . v + alpha(h - eps) >= 0 enforces the
    same inequality for the one-sided derivative of h_jk, which is what the comparison argument
    behind (21) needs. (A smooth under-approximation would shrink the set; this treatment keeps it
    exact.) The rows are discontinuous where the active piece switches: a QP filter tolerates that.

    Args:
        a: The first set (put the one with fewer components here).
        b: The second set; same state dimension.

    Raises:
        ValueError: The dimensions differ.
    """

    def __init__(self, a: Set, b: Set):
        if a.n != b.n:
            raise ValueError(f"Union: sets have different state dimensions {a.n} and {b.n}")
        self.a, self.b, self.n = a, b, a.n
        self.parametric = a.parametric or b.parametric

    @staticmethod
    def _pair(ha, hb):  # (N_A, ...) and (N_B, ...) -> (N_A N_B, ...) maxima and whether A is active
        hA, hB = ha[:, None], hb[None, :]
        use_a = hA >= hB
        shape = (ha.shape[0] * hb.shape[0],) + ha.shape[1:]
        return jnp.where(use_a, hA, hB).reshape(shape), use_a

    def h(self, x):
        return self._pair(self.a.h(x), self.b.h(x))[0]

    def jacobian(self, x):
        ha, hb = self.a.h(x), self.b.h(x)
        Ja, Jb = self.a.jacobian(x), self.b.jacobian(x)
        use_a = (ha[:, None] >= hb[None, :])[..., None]
        return jnp.where(use_a, Ja[:, None], Jb[None, :]).reshape(-1, self.n)

    def components(self, x, idx):
        nb = self.b.num_constraints
        ha, Ja = self.a.components(x, idx // nb)
        hb, Jb = self.b.components(x, idx % nb)
        use_a = ha >= hb
        return jnp.where(use_a, ha, hb), jnp.where(use_a[:, None], Ja, Jb)

    def h_batch(self, X):
        return self._pair(self.a.h_batch(X), self.b.h_batch(X))[0]

    def rates(self, X, W):
        (ha, da), (hb, db) = self.a.rates(X, W), self.b.rates(X, W)
        h, use_a = self._pair(ha, hb)
        return h, jnp.where(use_a, da[:, None], db[None, :]).reshape(h.shape)

    def bind(self, p) -> "Union":
        return Union(self.a.bind(p), self.b.bind(p)) if self.parametric else self

    def bounds(self):
        (la, ua), (lb, ub) = self.a.bounds(), self.b.bounds()
        return np.minimum(la, lb), np.maximum(ua, ub)

    def lipschitz(self):
        la, lb = self.a.lipschitz(), self.b.lipschitz()
        return None if la is None or lb is None else np.maximum(la[:, None], lb[None, :]).reshape(-1)

    def __repr__(self):
        return f"Union({self.a!r}, {self.b!r})"


def as_set(obj, n: int) -> Set:
    """A Set unchanged (dimension checked), or a callable wrapped as FunctionSet."""
    if isinstance(obj, Set):
        if obj.n != n:
            raise ValueError(f"set has state dimension {obj.n}, the system has {n}")
        return obj
    if callable(obj):
        return FunctionSet(obj, n)
    raise TypeError(f"expected a safefilter Set or a callable h(x), got {type(obj).__name__}")
