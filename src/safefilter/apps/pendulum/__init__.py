"""Inverted pendulum, paper Secs. III-C, IV-D, V, VI: the model (model.py), Figs. 3-5 (figures.py),
finite time (finite_time.py, Figs. 6-7), blending (blending.py, Figs. 9-10), optimal backup laws
(optimal.py, Fig. 8), its campaign setup (campaign.py) and commands (cli.py). Registers ``pendulum``.

``from safefilter.apps import pendulum; pendulum.make()`` works as before the split.
"""

from ...optimal.ocp import register_model
from ..registry import App, register
from . import campaign as _campaign
from .cli import add_commands as _add_commands
from .figures import (default_angles, draw_sbi_sets, figure_sbi, figure_trajectories, sbi_grid,  # noqa: F401
                      trajectory_figure, zero_velocity_extent)
from .finite_time import FiniteTimePendulum, figure6, figure7, make_finite_time  # noqa: F401
from .model import U_MAX, Pendulum, casadi_rhs, make, plant, rhs, safety_set, system  # noqa: F401

register_model("pendulum", 2, 1, casadi_rhs)  # the backup OCP's model (Sec. V): the same formula as system()
register(App("pendulum", "inverted pendulum (Secs. III-C, IV-D, V, VI; Figs. 3-10)", _add_commands,
             _campaign.setup, {"horizon": _campaign.HORIZON, "dt": _campaign.DT}, (Pendulum,)))
