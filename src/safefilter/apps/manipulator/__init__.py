"""Industrial manipulator next to a moving human, paper Sec. VII-B, eqs. (51)-(57), Fig. 17.

model.py (IRB 6640 and UR10 arms), safety.py (the filter: exact backup closed loop, torque rows, human
set (54), Union safety set), scenario.py (plant, task giver, computed torque, human), figures.py, cli.py.
Registers the app ``manipulator`` (command ``safefilter manipulator``).
"""

from ..registry import App, register
from .cli import add_commands as _add_commands
from .model import ARMS, Arm, irb6640, ur10  # noqa: F401
from .safety import Gains, Human, ManipulatorFilter  # noqa: F401

register(App("manipulator", "industrial arm next to a moving human (Sec. VII-B)", _add_commands, None,
             {"horizon": 1.5, "dt": 0.01}))
