"""Safety filters. All share the call contract ``u, info = filt(x, u_des)``."""

from .base import CompiledFilter, FilterInfo, FilterStatus, QPFilter
from .blending import BlendingFilter
from .fault import FaultTolerant
from .explicit import ExplicitCBFFilter, RelaxedCBFFilter
from .finite_time import FiniteTimeFilter, FiniteTimeInfo
from .implicit import ImplicitFilter

__all__ = ["FilterInfo", "FilterStatus", "QPFilter", "ExplicitCBFFilter", "RelaxedCBFFilter", "ImplicitFilter",
           "FiniteTimeFilter", "FiniteTimeInfo", "BlendingFilter", "CompiledFilter", "FaultTolerant"]
