"""SafetyWrapper: every action of a gymnasium env passed through a safefilter filter."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from ..filters.base import FilterStatus

INFO_KEYS = ("safety_status", "safety_status_code", "safety_du", "safety_h_min", "safety_intervened",
             "safety_fallback")


@dataclass
class EpisodeStats:
    """What the filter did over one episode (``info["safety_episode"]`` at its last step, as a dict).

    ``interventions``: steps with |u - u_des| > the wrapper's ``intervention_tol``; ``fallbacks``: steps whose
    output is the backup law (status FALLBACK_* or FAULT_INPUT); ``max_du``: the largest |u - u_des|
    (Euclidean, input units); ``min_h``: the smallest ``info.h_min`` the filter reported (min of h over
    its backup rollouts, eq. 17; negative means a state outside the filter's safe backward image)."""

    steps: int = 0
    interventions: int = 0
    fallbacks: int = 0
    max_du: float = 0.0
    min_h: float = float("inf")
    status_counts: dict = field(default_factory=dict)

    def add(self, status: int, du: float, h_min: float, tol: float) -> None:
        self.steps += 1
        self.interventions += int(du > tol)
        self.fallbacks += int(status >= FilterStatus.FALLBACK_INFEASIBLE)
        self.max_du = max(self.max_du, du)
        self.min_h = min(self.min_h, h_min)
        name = FilterStatus(status).name
        self.status_counts[name] = self.status_counts.get(name, 0) + 1

    def to_dict(self) -> dict:
        return asdict(self)


class SafetyWrapper(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Filter every action of ``env`` through ``filt`` (any safefilter filter with the call contract
    ``u, info = filt(x, u_des)``) before the env sees it.

    Args:
        env: a gymnasium env with a ``Box`` action space of shape (m,); the filter's input u is the env's
            action, so the filter's input box [u_min, u_max] must lie inside the action space's bounds.
        filt: the filter (e.g. ``sf.ImplicitFilter``); ``sf.FaultTolerant(filt)`` for loops that must not raise.
        state_fn: ``state_fn(obs) -> x``, the filter's state (shape (n,), the filter model's units) from the
            env's observation (called after every ``reset`` and ``step``). Shapes are checked here; NaN/inf in
            the state or the action are the filter's to handle (ValueError, or FAULT_INPUT under FaultTolerant).
        intervention_tol: |u - u_des| above this counts as an intervention (input units).
        reset_options: default ``options`` for ``reset`` (merged under the caller's), e.g. initial-state bounds
            that keep episodes starting inside the filter's safe backward image, also on a vector env's autoreset.

    Each ``step`` adds to ``info``: ``safety_status`` (FilterStatus name), ``safety_status_code`` (int),
    ``safety_du`` (|u - u_des|, Euclidean), ``safety_h_min`` (the filter's ``info.h_min``),
    ``safety_intervened``, ``safety_fallback`` (bools), ``safety_u_des`` (the policy's action); on the last step
    of an episode (terminated or truncated) also ``safety_episode`` (``EpisodeStats.to_dict()``).
    ``last_filter_info`` is the filter's full ``FilterInfo`` of the last step.

    Raises:
        TypeError: The action space is not a ``Box``, ``filt`` is not a safefilter filter, ``state_fn`` is not
            callable, or ``reset_options`` is not a dict.
        ValueError: The action space's shape is not ``(m,)``, the filter's input box is not inside it, or
            ``intervention_tol`` is negative or not finite.
    """

    def __init__(self, env: gym.Env, filt: Callable, state_fn: Callable[[Any], np.ndarray], *,
                 intervention_tol: float = 1e-6, reset_options: dict | None = None):
        # env.spec can rebuild the wrapper; the filter is shared, not deep-copied (a copy rebuilds and re-verifies it)
        gym.utils.RecordConstructorArgs.__init__(self, filt=filt, state_fn=state_fn, intervention_tol=intervention_tol,
                                                 reset_options=reset_options, _disable_deepcopy=True)
        gym.ActionWrapper.__init__(self, env)
        space = env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"SafetyWrapper needs a Box action space, got {type(space).__name__}")
        system = getattr(filt, "system", None)
        if system is None or not callable(filt):
            raise TypeError("filt must be a safefilter filter: callable (x, u_des) -> (u, info) with .system")
        if not callable(state_fn):
            raise TypeError("state_fn must be a callable obs -> filter state x")
        m = system.m
        if space.shape != (m,):
            raise ValueError(f"the action space has shape {space.shape}, the filter has m = {m} inputs: "
                             f"the wrapper needs shape ({m},)")
        lo, hi = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
        slack = 1e-6 * np.maximum(1.0, np.abs(lo) + np.abs(hi))  # float32 bounds
        if np.any(np.asarray(system.u_min) < lo - slack) or np.any(np.asarray(system.u_max) > hi + slack):
            raise ValueError(f"the filter's input box [{system.u_min}, {system.u_max}] is not inside the action "
                             f"space [{lo}, {hi}]: the env would clip the filtered action")
        tol = float(intervention_tol)
        if not (np.isfinite(tol) and tol >= 0):
            raise ValueError(f"intervention_tol must be a finite number >= 0, got {intervention_tol!r}")
        if reset_options is not None and not isinstance(reset_options, dict):
            raise TypeError(f"reset_options must be a dict or None, got {type(reset_options).__name__}")
        self.filt, self.state_fn, self.intervention_tol = filt, state_fn, tol
        self.reset_options = dict(reset_options or {})
        self._n = system.n
        self._obs = None
        self._stats = EpisodeStats()
        self.last_filter_info = None

    @property
    def episode_stats(self) -> EpisodeStats:
        """Statistics of the current (or just finished) episode."""
        return self._stats

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env (``options`` merged over ``reset_options``) and start new episode statistics.

        Args:
            seed: Passed to the env's ``reset``. Default None.
            options: Reset options; override the wrapper's ``reset_options``. Default None.

        Returns:
            (tuple): ``(obs, info)`` of the env.
        """
        merged = {**self.reset_options, **(options or {})}
        obs, info = self.env.reset(seed=seed, options=merged or options)
        self._obs, self._stats, self.last_filter_info = obs, EpisodeStats(), None
        return obs, info

    def state(self) -> np.ndarray:
        """The filter's state from the last observation (shape (n,), checked; values are the filter's to check:
        a plain filter raises ValueError on NaN/inf, ``sf.FaultTolerant`` returns the backup law, FAULT_INPUT)."""
        if self._obs is None:
            raise RuntimeError("call reset() before step(): the wrapper filters from the last observation")
        x = np.asarray(self.state_fn(self._obs), dtype=np.float64)
        if x.shape != (self._n,):
            raise ValueError(f"state_fn returned shape {x.shape}, the filter's state has shape ({self._n},)")
        return x

    def _filter(self, action):
        try:
            u_des = np.asarray(action, dtype=np.float64).reshape(self.action_space.shape)
        except (TypeError, ValueError):
            raise ValueError(f"the action must be {self.action_space.shape} numbers, got {action!r}") from None
        u, finfo = self.filt(self.state(), u_des)
        a = np.clip(np.asarray(u, np.float64), self.action_space.low, self.action_space.high)  # float32 rounding
        return a.astype(self.action_space.dtype), u_des, finfo

    def action(self, action):
        """The filtered action for the last observation (ActionWrapper contract; ``step`` also reports).

        Args:
            action (array_like): The policy's action u_des, ``m`` numbers.

        Returns:
            (np.ndarray): The filtered action, shape ``(m,)``, in the action space's dtype.

        Raises:
            ValueError: ``action`` is not ``m`` numbers, or (plain filters) the state or action is invalid.
            RuntimeError: ``reset()`` was not called first.
        """
        return self._filter(action)[0]

    def step(self, action):
        """Filter ``action``, step the env with the result, and add the ``safety_*`` keys to ``info``.

        Args:
            action (array_like): The policy's action u_des, ``m`` numbers.

        Returns:
            (tuple): ``(obs, reward, terminated, truncated, info)`` of the env, ``info`` extended as in the
                class docstring.

        Raises:
            ValueError: ``action`` is not ``m`` numbers, or (plain filters) the state or action is invalid.
            RuntimeError: ``reset()`` was not called first.
        """
        a, u_des, finfo = self._filter(action)
        obs, reward, terminated, truncated, info = self.env.step(a)
        status = int(finfo.status)
        du = float(np.linalg.norm(np.asarray(a, np.float64) - u_des))
        h_min = float(finfo.h_min)
        self._stats.add(status, du, h_min, self.intervention_tol)
        info = dict(info)
        info.update(safety_status=FilterStatus(status).name, safety_status_code=status, safety_du=du,
                    safety_h_min=h_min, safety_intervened=du > self.intervention_tol,
                    safety_fallback=status >= FilterStatus.FALLBACK_INFEASIBLE, safety_u_des=u_des)
        if terminated or truncated:
            info["safety_episode"] = self._stats.to_dict()
        self._obs, self.last_filter_info = obs, finfo
        return obs, reward, terminated, truncated, info
