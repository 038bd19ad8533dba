"""A non-raising wrapper for deployed control loops.

In a running loop an exception is itself a failure mode. ``FaultTolerant(filt)``
has the same call contract, but bad input never raises: a non-finite or
malformed ``u_des`` gives the backup law at x; a non-finite or malformed
``x`` gives the backup law at the last valid state (or the centre of U
before any valid state); malformed per-call ``params`` (or params outside
the declared range) give the backup law at x with the last valid params
(or the example); all with ``info.status == FAULT_INPUT``. The
output is always finite and inside U.
"""

from __future__ import annotations

import numpy as np

from .base import CompiledFilter, FilterStatus


class FaultTolerant:
    """Wrap a filter so that invalid input returns the backup law with status FAULT_INPUT.

    Call: ``u, info = ft(x, u_des[, params=p])`` as the wrapped filter, but
    never raising on bad input: ``u`` is always finite, shape ``(m,)``, in U.
    Other attributes (``step``, ``margins``, ...) are the wrapped filter's.

    Args:
        filt: The safefilter filter to wrap (any CompiledFilter).

    Raises:
        TypeError: ``filt`` is not a safefilter filter.
    """

    def __init__(self, filt: CompiledFilter):
        if not isinstance(filt, CompiledFilter):
            raise TypeError(f"FaultTolerant wraps a safefilter filter, got {type(filt).__name__}")
        self.filt = filt
        self.system = filt.system
        self._last_x: np.ndarray | None = None
        self._last_p = None

    def __getattr__(self, name):  # step, margins, ... of the wrapped filter
        return getattr(self.filt, name)

    def _valid(self, v, shape) -> np.ndarray | None:
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            return None
        if a.shape == () and shape == (1,):
            a = a.reshape(1)
        return a if a.shape == shape and np.isfinite(a).all() else None

    def _valid_params(self, params):
        """params if the filter accepts them, else the last valid ones (or the example), and whether they were valid."""
        if self.filt.param_spec is None:
            return None, params is None
        try:
            p = self.filt._check_params(params)
        except (TypeError, ValueError):
            return (self.filt.param_spec.example if self._last_p is None else self._last_p), False
        self._last_p = p
        return p, True

    def __call__(self, x, u_des, params=None):
        """u, info = ft(x, u_des[, params=p]), never raising on bad input.

        Args:
            x: State, shape ``(n,)``; invalid: the last valid state is used.
            u_des: Desired input, shape ``(m,)`` (a scalar when m == 1); invalid: the backup law is used.
            params: Per-call parameters when the filter takes them; invalid: the last valid ones.

        Returns:
            ``(u, info)``: ``u`` of shape ``(m,)`` in U and a FilterInfo (status FAULT_INPUT on bad input).
        """
        s = self.system
        xv, uv = self._valid(x, (s.n,)), self._valid(u_des, (s.m,))
        p, p_ok = self._valid_params(params)
        if xv is not None and uv is not None and p_ok:
            self._last_x = xv
            return self.filt._call(xv, uv, p)  # p already checked
        if xv is None and self._last_x is None:  # nothing known: the centre of U
            mid = 0.5 * (s.u_min + s.u_max)
            _, info = self.filt._call(np.zeros(s.n), mid, p)
            nan = float("nan")
            return mid.copy(), info._replace(status=int(FilterStatus.FAULT_INPUT), h_min=nan, h_backup_end=nan,
                                            u_backup=mid.copy())
        x_use = xv if xv is not None else self._last_x
        if xv is not None:
            self._last_x = xv
        _, info = self.filt._call(x_use, 0.5 * (s.u_min + s.u_max), p)
        u = np.clip(np.asarray(info.u_backup, dtype=np.float64), s.u_min, s.u_max)
        return u, info._replace(status=int(FilterStatus.FAULT_INPUT))
