"""docs/tutorial.md ("filter your own system") runs as written, and says what it shows."""

import re
from pathlib import Path

import numpy as np

TUTORIAL = Path(__file__).parent.parent / "docs" / "tutorial.md"


def test_tutorial_runs_and_keeps_the_robot_safe(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", TUTORIAL.read_text(), re.S)
    assert len(blocks) == 8
    monkeypatch.chdir(tmp_path)  # the figure is written to the working directory
    ns: dict = {}
    exec(compile("\n".join(blocks), str(TUTORIAL), "exec"), ns)  # noqa: S102
    assert ns["robot"].m == 2 and ns["report"].verified
    assert ns["info"].status_name == "OK" and np.all(np.abs(ns["u"]) <= 2.0)
    assert 0.2 < ns["inside"].mean() < 0.95  # the SBI slice is neither empty nor everything
    safe, raw, min_h = ns["safe"], ns["raw"], ns["min_h"]
    assert min_h(safe.x) > 0.1 and min_h(raw.x) < -0.1  # the page's claims: about +0.15 and -0.21
    assert np.linalg.norm(safe.x[-1, :2] - ns["goal"]) < 0.05
    counts = safe.status_counts()
    assert counts.get("OK", 0) > 0.9 * len(safe.u)
    assert (tmp_path / "tutorial_robot.png").stat().st_size > 10_000
    # section 7: the unicycle with a hand-made backup set (what the page says it prints)
    us, ur, umh = ns["uni_safe"], ns["uni_raw"], ns["uni_min_h"]
    assert "does not stabilise" in ns["refused"]
    assert float(ns["stopping_distance"](ns["v_b"])) <= ns["delta"]
    assert umh(us.x) > 0.15 and umh(ur.x) < -0.2
    assert us.status_counts() == {"OK": len(us.u)}
    assert np.allclose(us.x[-1, :2], [0.50, 0.06], atol=0.01) and abs(us.x[-1, 3]) < 0.05  # stopped short
