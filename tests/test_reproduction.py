"""Issue #17's figure fixes: vector output, padded safety box, no equilibrium run in Fig. 5, units in the
Segway summary."""

import numpy as np
import pytest

from safefilter import plot


def test_vector_formats_written_next_to_the_png(tmp_path, monkeypatch):
    fig, ax = plot.figure()
    plot.draw_box(ax, [-1.0, -2.0], [1.0, 2.0])
    lo, hi = ax.get_xlim()
    assert lo < -1.0 and hi > 1.0 and ax.get_ylim()[0] < -2.0  # the box is not on the frame
    plot.set_formats("pdf", "svg")
    try:
        plot.save(fig, tmp_path / "a.png")
    finally:
        plot.set_formats()
    assert all((tmp_path / f"a.{e}").stat().st_size > 0 for e in ("png", "pdf", "svg"))
    monkeypatch.setenv("SAFEFILTER_FIGURE_FORMATS", "tiff")
    with pytest.raises(ValueError, match="SAFEFILTER_FIGURE_FORMATS"):
        plot.extra_formats()
    with pytest.raises(ValueError, match="figure formats"):
        plot.set_formats("png8")


def test_fig5_angles_leave_out_the_equilibrium(pend):
    from safefilter.apps.pendulum.figures import default_angles

    th = default_angles(pend, 5.0, 0.01)
    assert len(th) == 8 and np.all(np.abs(th) > 0.1) and np.allclose(th, -th[::-1])


def test_segway_summary_gives_violation_per_coordinate_with_units():
    from safefilter.apps.segway import scenario
    from safefilter.apps.segway.model import make

    seg = make()
    res, tr = scenario.run(seg, None, duration=21.0)
    d = scenario.summarize_run(seg, res, tr)
    assert d["max_violation_p_m"] > 0.5 and d["max_violation_psi_rad"] > 0.5  # the fall: both breached
    assert d["max_violation"] == max(d["max_violation_p_m"], d["max_violation_psi_rad"])
    text = scenario.summary_text({"setup": {"psi_eq": 0.1, "backup_K": [1, 2, 3, 4], "nominal_K": [1, 2, 3, 4],
                                            "backup_set_level": seg.backup_set.level, "backup_set_verified": True,
                                            "epsilon": [0.1], "horizon": 1.0, "dt": 0.01, "schedule": [],
                                            "duration": 21.0, "filtered_run_us_per_step": 1.0},
                                  "without_filter": d, "with_filter": d})
    assert " m, psi " in text and " rad;" in text and f"{seg.backup_set.level:.5g}" in text


def test_fig3_higher_gain_larger_sbi_only_with_a_common_backup_set(pend):
    """The paper's Fig. 3 claim: with each gain's own (shrinking) Lyapunov set K = [3, 3]'s SBI is not much
    larger than K = [1.5, 1]'s and [8, 6]'s is smaller than [3, 3]'s (issue #17); with one backup set
    invariant for both gains, the higher gain's SBI is clearly larger (200^2 grid: 61.2 % vs 71.1 %)."""
    from safefilter.apps.pendulum.figures import common_backup_set, sbi_grid
    from safefilter.apps.pendulum.model import make

    low = make((1.5, 1.0))
    (c_low, c_high), levels = common_backup_set([low, pend])
    assert c_low.backup_set.level == pytest.approx(low.backup_set.level) and levels[1] > levels[0]
    area = lambda p: sbi_grid(p, 5.0, 0.01, 48)[3]  # noqa: E731
    a_low, a_own, a_common = area(low), area(pend), area(c_high)
    assert a_common > a_low + 0.06
    assert a_common > a_own + 0.03


def test_fig6_reports_the_reachable_share_left_of_the_hard_stop(tmp_path):
    """docs/reproduction.md quotes the reachable set's share of the states left of the hard stop
    (200^2: 92.22 % at T = 11 vs 94.50 % at T = 20); figure6 returns it next to the whole-grid share."""
    from safefilter.apps.pendulum.finite_time import figure6, make_finite_time

    d = figure6(make_finite_time(), tmp_path / "fig6.png", 11.0, 0.01, num=24, progress=False)
    assert 0.5 < d["sbrs_fraction_left_of_stop"] <= 1.0
    assert d["sbrs_fraction_left_of_stop"] > d["sbrs_fraction"]  # right of the stop is mostly not reachable
    assert (tmp_path / "fig6.png").stat().st_size > 0
