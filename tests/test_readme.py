"""The README's usage example runs as written (keeps the docs true)."""

import re
from pathlib import Path


def test_readme_python_example_runs():
    text = (Path(__file__).parent.parent / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README has no python example"
    ns: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), ns)  # noqa: S102
    u, info = ns["u"], ns["info"]
    assert abs(float(u[0])) <= 1.5 and info.status_name == "OK"
