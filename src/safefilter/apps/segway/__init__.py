"""Planar Segway, paper Sec. VII-A: the model (model.py), the Fig. 13 scenario (scenario.py),
its campaign setup (campaign.py) and commands (cli.py). Registers the app ``segway``.

``from safefilter.apps import segway; segway.make()`` works as before the split.
"""

from ..registry import App, register
from . import campaign as _campaign
from .cli import add_commands as _add_commands
from .model import (ALPHA, ALPHA_B, P_MAX, PSI_MAX, PUBLISHED_K, Q_BACKUP, R_BACKUP, U_MAX, V_MAX, W_MAX, Params, Segway, drift,  # noqa: F401
                    equilibrium, equilibrium_pitch, exact_inside_level, input_matrix, lqr, make, params, rhs,
                    safety_set, sampling_domain, system)
from .scenario import (DURATION, FELL, FORMULATIONS, SCHEDULE, Tracker, blending_filter, compare_formulations,  # noqa: F401
                       comparison_text, fall_index, figure13, input_metrics, nominal, random_schedule, run,
                       summarize_run, summary_text)

register(App("segway", "planar Segway (Sec. VII-A, Fig. 13)", _add_commands, _campaign.setup,
             {"horizon": _campaign.HORIZON, "dt": _campaign.DT}, (Segway,)))
