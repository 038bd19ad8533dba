"""Run docs/tutorial.md's code blocks in a folder (default docs/figures): prints its output, writes its figure.

    python docs/run_tutorial.py [--out DIR]
"""

import argparse
import os
import re
from pathlib import Path

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE / "figures"))
    out = Path(ap.parse_args().out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    code = "\n".join(re.findall(r"```python\n(.*?)```", (HERE / "tutorial.md").read_text(), re.S))
    os.chdir(out)
    exec(compile(code, str(HERE / "tutorial.md"), "exec"), {"__name__": "tutorial"})  # noqa: S102
    print(f"figure: {out / 'tutorial_robot.png'}")
