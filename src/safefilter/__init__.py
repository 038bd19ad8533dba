"""safefilter: backup-set (implicit) safety filters for nonlinear control systems.

Implements "A Scalable Safety Critical Control Framework for Nonlinear Systems"
(Gurriet et al.): explicit/relaxed CBF-QP filters (10)-(11), the implicit
filter on the safe backward image (21), SBI evaluation (14)-(17) and the
Theorem 1 tightening. Filter math runs in JAX float64 (see _config.py for the
float64, XLA CPU and dispatch settings and how they are applied).
"""

from ._config import _apply_xla_tuning

_apply_xla_tuning()  # before anything initialises a JAX backend; speed only, opt out: SAFEFILTER_XLA_TUNING=0

from ._config import enable_compilation_cache, ensure_x64, filter_dispatch, sync_dispatch, xla_tuning_status  # noqa: E402,E501
from .analysis import (Margins, SafeBackwardImage, SBIValues, SBRSValues, grid_2d, safe_backward_image,  # noqa: E402
                       safe_backward_reachable_set, theorem1_margins)
from .backup import (InvarianceReport, LinearBackup, LyapunovReport, SaturatedBackup,  # noqa: E402
                     UnverifiedBackupSetWarning, check_backup_set_in_safety, check_backup_set_invariance,
                     lyapunov_backup_set, saturate, smooth_saturation)
from .problem import BackupProblem  # noqa: E402
from .filters import (BlendingExtra, BlendingFilter, ExplicitCBFFilter, FaultTolerant, FilterInfo,  # noqa: E402
                      FilterStatus, FiniteTimeExtra, FiniteTimeFilter, ImplicitFilter, RelaxedCBFExtra,
                      RelaxedCBFFilter)
from .rollouts import DisturbanceVertices, ExactClosedLoop, NominalRollout  # noqa: E402
from .sets import Box, Ellipsoid, Embedded, FunctionSet, Intersection, PointCloud, Set, Union, as_set  # noqa: E402
from .sim import SimResult, simulate, simulate_batch  # noqa: E402
from . import verify  # noqa: E402,F401
from .verify import CampaignResult, replay, run_campaign  # noqa: E402
from .systems import ControlAffine  # noqa: E402
from . import optimal  # noqa: E402,F401  (Sec. V; CasADi/equinox/optax/Ray imported only when used)

__version__ = "0.1.0"

__all__ = [
    "ControlAffine", "Set", "Box", "Ellipsoid", "FunctionSet", "Intersection", "Union", "Embedded", "PointCloud", "as_set",
    "LinearBackup", "SaturatedBackup", "saturate", "smooth_saturation", "lyapunov_backup_set", "LyapunovReport",
    "UnverifiedBackupSetWarning", "check_backup_set_invariance", "check_backup_set_in_safety", "InvarianceReport",
    "BackupProblem", "NominalRollout", "ExactClosedLoop", "DisturbanceVertices",
    "ExplicitCBFFilter", "RelaxedCBFFilter", "RelaxedCBFExtra", "ImplicitFilter", "FilterInfo", "FilterStatus",
    "FiniteTimeFilter", "FiniteTimeExtra", "BlendingFilter", "BlendingExtra", "FaultTolerant", "safe_backward_reachable_set", "SBRSValues",
    "safe_backward_image", "SafeBackwardImage", "SBIValues", "grid_2d", "theorem1_margins", "Margins",
    "simulate", "simulate_batch", "SimResult", "ensure_x64", "enable_compilation_cache", "xla_tuning_status", "sync_dispatch", "filter_dispatch", "optimal",
    "verify", "run_campaign", "replay", "CampaignResult",
]
