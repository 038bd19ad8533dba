"""Construction results of two code versions, compared (issue #11, construction cost: results must not change).

    PYTHONPATH=OLD/src python benchmarks/construction_equality.py --save old.npz
    PYTHONPATH=NEW/src python benchmarks/construction_equality.py --save new.npz
    python benchmarks/construction_equality.py --compare old.npz new.npz

Saves, for the pendulum (T = 5 s) and the Segway (T = 1 s) app filters: the
backup set (P, level) and its report, the Theorem 1 margins (every field of
``filt.margins``, hence ``filt.epsilon``), the SBI values on a grid of 400
states and the filter outputs (u and every info field) on 200 random states
of the sampling box with random commands. ``--compare`` prints the largest
relative difference of every entry and fails above 1e-12, except for the
location of a maximum (``report.worst_boundary_state``, where the Lyapunov
search found its largest dV/dt): at a smooth maximum a value rounded by
eps moves its argmax by ~sqrt(eps), so that entry is held to 1e-6 (and the
maximum itself, ``report.max_vdot_on_boundary``, to 1e-12). It also compares
the compiled filter call (XLA's optimised HLO without source locations): the
same program means the same call latency.
"""

from __future__ import annotations

import argparse
import re
import sys

import numpy as np


def values() -> dict[str, np.ndarray]:
    import jax

    from safefilter.analysis import safe_backward_image
    from safefilter.apps import pendulum, segway

    out: dict[str, np.ndarray] = {}
    rng = np.random.default_rng(123)
    for name, app, filt in (("pendulum", *(lambda a: (a, a.filter(5.0, 0.01)))(pendulum.make())),
                            ("segway", *(lambda a: (a, a.filter()))(segway.make()))):
        out[f"{name}.backup_set.P"] = app.backup_set.P
        out[f"{name}.backup_set.level"] = np.asarray(app.backup_set.level)
        rep = app.report
        for k in ("level", "level_inside_safety", "level_decrease", "max_vdot_on_boundary", "rollout_min_hb",
                  "max_vdot_ratio", "linear_rate", "worst_boundary_state", "attempts", "verified"):
            out[f"{name}.report.{k}"] = np.asarray(getattr(rep, k), dtype=np.float64)
        m = filt.margins
        for k in ("eps", "L_h", "L_phi", "eta", "rate", "samples", "lipschitz_exact"):
            out[f"{name}.margins.{k}"] = np.asarray(getattr(m, k), dtype=np.float64)
        out[f"{name}.epsilon"] = np.asarray(filt.epsilon)
        lo, hi = (np.asarray(b) for b in (getattr(app, "domain", None) or app.safety.bounds()))
        X = lo + (hi - lo) * rng.random((200, lo.size))
        U = np.asarray(app.system.u_max) * (2 * rng.random((200, 1)) - 1)
        us, infos = zip(*(filt(x, u) for x, u in zip(X, U)))
        out[f"{name}.u"] = np.stack(us)
        for k, v in zip(infos[0]._fields, zip(*infos)):
            if k != "extra":
                out[f"{name}.info.{k}"] = np.asarray(v, dtype=np.float64)
        sbi = safe_backward_image(app.system, app.safety, app.backup, app.backup_set, filt.horizon, filt.dt, X[:400])
        out[f"{name}.sbi.h_trajectory"] = np.asarray(sbi.h_trajectory)
        out[f"{name}.sbi.h_backup_end"] = np.asarray(sbi.h_backup_end)
        out[f"{name}.hlo"] = np.asarray(_hlo(filt))
        jax.clear_caches()
    return out


def _hlo(filt) -> str:
    """The filter call's optimised XLA program as text, without source locations (they name the checkout)."""
    text = filt._compiled.lower(np.zeros(filt.system.n + filt.system.m)).compile().as_text()
    text = re.sub(r", (metadata=\{[^}]*\}|stack_frame_id=\d+)", "", text)
    return "\n".join(line for line in text.splitlines() if not re.match(r'^\d+ ["{]', line))


#: entries that are locations of a maximum (conditioned like sqrt(eps)) and their tolerance
LOCATIONS = {"report.worst_boundary_state": 1e-6}


def compare(a_path: str, b_path: str, rtol: float = 1e-12) -> bool:
    a, b = np.load(a_path), np.load(b_path)
    ok = set(a.files) == set(b.files)
    if not ok:
        print("different entries:", sorted(set(a.files) ^ set(b.files)))
    worst = 0.0
    for k in sorted(set(a.files) & set(b.files)):
        x, y = a[k], b[k]
        if k.endswith(".hlo"):
            literals = lambda t: re.sub(r"[-+]?\d+\.\d+(e[-+]?\d+)?", "NUM", str(t))  # noqa: E731
            same = str(x) == str(y)
            print(f"{k:42s} compiled call {'identical' if same else 'differs'}"
                  + ("" if same else f"; identical up to float constants: {literals(x) == literals(y)}"))
            continue
        same_nan = np.array_equal(np.isnan(x), np.isnan(y))
        fin = np.isfinite(x) & np.isfinite(y)
        same_inf = np.array_equal(x[~fin & ~np.isnan(x)], y[~fin & ~np.isnan(y)])
        d = np.abs(x[fin] - y[fin]) / np.maximum(np.maximum(np.abs(x[fin]), np.abs(y[fin])), 1e-300)
        rel = float(d.max()) if d.size else 0.0
        exact = bool(np.array_equal(x, y, equal_nan=True))
        tol = next((t for suffix, t in LOCATIONS.items() if k.endswith(suffix)), rtol)
        if tol == rtol:
            worst = max(worst, rel)
        good = x.shape == y.shape and same_nan and same_inf and rel <= tol
        ok &= good
        print(f"{k:42s} shape {str(x.shape):9s} {'identical' if exact else f'max rel diff {rel:.2e}'}"
              f"{'' if tol == rtol else f' (location of a maximum: limit {tol:g})'}{'' if good else '  <-- DIFFERS'}")
    print(f"largest relative difference of a value {worst:.2e} (limit {rtol:g}): {'OK' if ok else 'FAIL'}")
    return ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save")
    ap.add_argument("--compare", nargs=2)
    a = ap.parse_args()
    if a.compare:
        sys.exit(0 if compare(*a.compare) else 1)
    np.savez(a.save, **values())


if __name__ == "__main__":
    main()
