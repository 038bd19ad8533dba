"""Lower-body exoskeleton virtual guides, paper Sec. VII-C, eqs. (58)-(64), Figs. 20-25.

gait.py (the nominal gait), leg.py (the swing leg, Winter's anthropometrics), joint.py (joint guides
(58)-(62) with the robust-condition check), foot.py (the feature guide (63)-(64)), users.py (simulated
users), scenario.py (batched steps), figures.py, campaign.py, cli.py. Registers the apps ``exoskeleton``
(joint guides) and ``exoskeleton-foot`` (the foot guide's campaign).
"""

from ..registry import App, register
from . import campaign as _campaign
from .cli import add_commands as _add_commands
from .foot import FootGuide, vertex_gap  # noqa: F401
from .gait import Gait  # noqa: F401
from .joint import (CONTROL_DT, DT, SHAPES, JointGuide, JointParams, default_horizon, default_joints, impulse_response,  # noqa: F401
                    make_joint_guides, robust_condition, tube)
from .leg import LegParams  # noqa: F401
from .users import USERS  # noqa: F401

_DEFAULTS = {"horizon": default_horizon(Gait().swing, DT), "dt": CONTROL_DT}
register(App("exoskeleton", "exoskeleton joint guides (Sec. VII-C2)", _add_commands, _campaign.setup, _DEFAULTS))
register(App("exoskeleton-foot", "exoskeleton foot guide (Sec. VII-C3)", None, _campaign.foot_setup, _DEFAULTS))
