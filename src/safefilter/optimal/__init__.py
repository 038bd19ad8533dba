"""Optimal backup laws (paper Sec. V): the backup OCP (39) on a grid and a neural-network backup.

Optional extra: ``pip install 'safefilter[optimal]'`` (CasADi for the OCP,
equinox + optax for the network; ``safefilter[ray]`` for the Ray backend).
Those packages are imported only inside the functions that use them.
"""

from .dataset import BACKENDS, OCPDataset, grid_states, solve_dataset  # noqa: F401
from .mlp import MLPBackup, TrainReport, fit_mlp_backup, load_mlp_backup, save_mlp_backup  # noqa: F401
from .ocp import MODELS, BackupOCP, OCPSettings, OCPSolution, get_ocp, register_model, solve_states  # noqa: F401

__all__ = [
    "OCPSettings", "BackupOCP", "OCPSolution", "get_ocp", "solve_states", "register_model", "MODELS",
    "OCPDataset", "solve_dataset", "grid_states", "BACKENDS",
    "MLPBackup", "TrainReport", "fit_mlp_backup", "save_mlp_backup", "load_mlp_backup",
]
