"""Gymnasium integration: a safety wrapper that filters every action of an env (extra ``safefilter[gym]``).

``SafetyWrapper(env, filt, state_fn)`` passes each action of a ``Box``-action env through a safefilter
filter before the env sees it, and reports the filter's verdict in the step's ``info``.
``safefilter.gym.pendulum`` is the worked example on gymnasium's own ``Pendulum-v1`` (docs/gym.md).

Importing this package needs gymnasium; ``import safefilter`` never imports it.
"""

try:
    import gymnasium  # noqa: F401
except ImportError as e:  # pragma: no cover - exercised in a subprocess by tests/test_gym.py
    raise ImportError("safefilter.gym needs gymnasium, which is not installed: pip install 'safefilter[gym]' "
                      "(or: pip install gymnasium)") from e

from .wrapper import EpisodeStats, SafetyWrapper

__all__ = ["SafetyWrapper", "EpisodeStats"]
