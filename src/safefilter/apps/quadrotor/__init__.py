"""Quadrotor exploring an unknown cave with point-cloud safety sets, paper Sec. VII-D, eqs. (65)-(67),
Figs. 26-35.

cave.py (procedural seeded cave, a distance field), lidar.py (ray-cast 360-degree lidar and restricted-FOV
depth camera), vehicle.py (rigid body + velocity-attitude-rate cascade PID), safety.py (velocity-loop model,
backup law, performance filter, blending filter over the cloud), mapping.py (OctoMap), planner.py
(frontier clusters, graph search, spline look-ahead), scenario.py (the run and its metrics), figures.py,
cli.py, campaign.py (`safefilter verify quadrotor`: batched adversarial flights). Registers the app ``quadrotor``.
"""

from ..registry import App, register
from .cave import Cave, generate  # noqa: F401
from .cli import add_commands as _add_commands
from .lidar import RangeSensor, Scanner, depth_camera, lidar  # noqa: F401
from .safety import FilterConfig, backup_velocity, make_filter, performance_filter, velocity_model  # noqa: F401
from .scenario import RunConfig, RunResult, run, summary_text  # noqa: F401
from .vehicle import QuadParams, QuadState  # noqa: F401

def _verify(args) -> int:
    from .campaign import cmd_verify

    return cmd_verify(args)


register(App("quadrotor", "quadrotor cave exploration with point-cloud safety sets (Sec. VII-D)", _add_commands,
             None, {"horizon": 1.0, "dt": 0.01}, verify=_verify))
