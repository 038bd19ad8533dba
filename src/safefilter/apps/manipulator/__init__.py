"""Industrial manipulator next to a moving human, paper Sec. VII-B, eqs. (51)-(57), Fig. 17.

model.py (IRB 6640 and UR10 arms), safety.py (the filter: exact backup closed loop, torque rows, human
set (54), Union safety set), scenario.py (plant, task giver, computed torque, human), figures.py, cli.py,
campaign.py (``safefilter verify manipulator``). Registers the apps ``manipulator`` (command
``safefilter manipulator``, campaign of the IRB 6640) and ``manipulator-ur10`` (the UR10's campaign).
"""

from functools import partial

from ..registry import App, register
from . import campaign as _campaign
from .cli import add_commands as _add_commands
from .model import ARMS, Arm, irb6640, ur10  # noqa: F401
from .safety import Gains, Human, ManipulatorFilter  # noqa: F401

#: Campaign defaults: T and rollout step of the filter, 200 Hz control, the task-cycle controller as u_des.
_DEFAULTS = {"horizon": _campaign.HORIZON, "dt": _campaign.DT, "control_dt": 0.005, "adversaries": "nominal"}
register(App("manipulator", "industrial arm next to a moving human (Sec. VII-B)", _add_commands, _campaign.setup,
             _DEFAULTS))
register(App("manipulator-ur10", "the UR10 next to a moving human (Sec. VII-B)", None,
             partial(_campaign.setup, arm="ur10"), _DEFAULTS))
