"""The nominal gait q_des(t): sagittal hip and knee angles over one gait cycle, as a short Fourier series.

Where the numbers come from: ``HIP_KEYPOINTS`` and ``KNEE_KEYPOINTS`` are
approximate values (read off to about +-3 deg) of the normative adult
sagittal joint-angle curves at natural cadence in D. A. Winter, *Biomechanics
and Motor Control of Human Movement*, 4th ed., Wiley 2009, ch. 10 (the same
shape as in Perry & Burnfield, *Gait Analysis*, 2010): hip flexion about
+25 deg at heel strike, -9 deg at ~55 % of the cycle, +29 deg in late swing;
knee flexion 3 deg at heel strike, ~18 deg loading response, 62 deg peak in
swing. They are not a data set: a smooth, periodic, gait-like reference.
``fourier_fit`` least-squares fits ``HARMONICS`` harmonics to them (computed
here, at import: no hidden coefficients). Flexion is positive for both joints
(knee flexion bends the shank backwards).

The assisted window is the swing of one leg (paper Sec. VII-C: "the sagittal
hip and knee of the swing leg"): toe-off at ``TOE_OFF`` = 60 % of the cycle to
heel strike at 100 %. A step is that window, phase s = t / T_swing in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

#: (percent of the gait cycle, hip flexion deg): approximate normative curve (see the module docstring).
HIP_KEYPOINTS = ((0, 25), (10, 22), (20, 15), (30, 7), (40, 0), (50, -8), (55, -9), (60, -5), (65, 3),
                 (70, 12), (75, 20), (80, 26), (85, 29), (90, 29), (95, 27))
#: (percent of the gait cycle, knee flexion deg).
KNEE_KEYPOINTS = ((0, 3), (5, 10), (10, 16), (15, 18), (20, 16), (25, 12), (30, 8), (40, 5), (45, 6), (50, 10),
                  (55, 20), (60, 34), (65, 50), (70, 60), (73, 62), (75, 61), (80, 55), (85, 40), (90, 22),
                  (95, 8))
HARMONICS = 5
TOE_OFF = 0.60  # fraction of the cycle where swing starts
CYCLE = 1.5  # s, gait cycle of a slow (rehabilitation) walk; the swing lasts 0.4 * 1.5 = 0.6 s


def fourier_fit(keypoints, harmonics: int = HARMONICS) -> np.ndarray:
    """Coefficients [a0, a1, b1, ..., aK, bK] (rad) of a0 + sum a_k cos(2 pi k c) + b_k sin(2 pi k c) fitted
    in least squares to (percent, degrees) keypoints of one periodic cycle (c = percent / 100)."""
    kp = np.asarray(keypoints, dtype=np.float64)
    c, y = kp[:, 0] / 100.0, np.deg2rad(kp[:, 1])
    if 2 * harmonics + 1 > len(c):
        raise ValueError(f"{harmonics} harmonics need at least {2 * harmonics + 1} keypoints, got {len(c)}")
    cols = [np.ones_like(c)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(2 * np.pi * k * c), np.sin(2 * np.pi * k * c)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, 1), y, rcond=None)
    return coef


def _series(coef: np.ndarray, c, order: int):
    """d^order/dc^order of the Fourier series at cycle fraction c (jax.numpy).

    One cos/sin pair per call: the harmonics k = 2..K come from the angle-addition recurrence
    (cos, sin)(k w) = (cos, sin)((k - 1) w) rotated by w, which is 5x cheaper than K trig pairs
    inside the filter's rollout."""
    c1, s1 = jnp.cos(2 * np.pi * c), jnp.sin(2 * np.pi * c)
    ck, sk = c1, s1
    out = coef[0] * (1.0 if order == 0 else 0.0) + 0.0 * c
    for k in range(1, (len(coef) - 1) // 2 + 1):
        if k > 1:
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
        w = 2 * np.pi * k
        a, b = coef[2 * k - 1], coef[2 * k]
        # derivatives of (cos, sin) cycle with period 4
        cs = (ck, -sk, -ck, sk)[order % 4]
        sn = (sk, ck, -sk, -ck)[order % 4]
        out = out + w ** order * (a * cs + b * sn)
    return out


@dataclass(frozen=True)
class Gait:
    """q_des of both assisted joints over the swing: t in [0, swing] s is the time since toe-off.

    ``scale`` stretches every angle about its cycle mean (1 = the fitted curve), e.g. a
    user's "long steps" intention (scale > 1).
    """

    cycle: float = CYCLE
    toe_off: float = TOE_OFF
    hip: tuple = tuple(fourier_fit(HIP_KEYPOINTS))
    knee: tuple = tuple(fourier_fit(KNEE_KEYPOINTS))

    def __post_init__(self):
        if not (np.isfinite(self.cycle) and self.cycle > 0):
            raise ValueError(f"gait cycle must be a positive duration, got {self.cycle!r}")
        if not 0 <= self.toe_off < 1:
            raise ValueError(f"toe_off must be a fraction of the cycle in [0, 1), got {self.toe_off!r}")

    @property
    def swing(self) -> float:
        """Duration of one assisted step (the swing phase) [s]."""
        return (1.0 - self.toe_off) * self.cycle

    def coefficients(self, joint: int) -> np.ndarray:
        if joint not in (0, 1):
            raise ValueError(f"joint must be 0 (hip) or 1 (knee), got {joint!r}")
        return np.asarray(self.hip if joint == 0 else self.knee)

    def q(self, joint: int, t, order: int = 0, scale: float = 1.0):
        """d^order q_des / dt^order of ``joint`` at time t since toe-off (rad, rad/s, rad/s^2)."""
        coef = self.coefficients(joint)
        c = self.toe_off + jnp.asarray(t) / self.cycle
        out = _series(coef, c, order) / self.cycle ** order
        if isinstance(scale, (int, float)) and scale == 1:
            return out
        return coef[0] + scale * (out - coef[0]) if order == 0 else scale * out  # about the cycle mean

    def joints(self, t, order: int = 0, scale: float = 1.0):
        """[hip, knee] derivative ``order`` at t (jax.numpy, shape (2,) for scalar t)."""
        return jnp.stack([self.q(0, t, order, scale), self.q(1, t, order, scale)], axis=-1)
