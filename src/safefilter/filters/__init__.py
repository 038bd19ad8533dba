"""Safety filters. All share the call contract ``u, info = filt(x, u_des[, params=p])``."""

from .base import CompiledFilter, FilterInfo, FilterStatus, QPFilter
from .blending import BlendingExtra, BlendingFilter
from .fault import FaultTolerant
from .explicit import ExplicitCBFFilter, RelaxedCBFExtra, RelaxedCBFFilter
from .finite_time import FiniteTimeExtra, FiniteTimeFilter
from .implicit import ImplicitFilter

__all__ = ["FilterInfo", "FilterStatus", "QPFilter", "ExplicitCBFFilter", "RelaxedCBFFilter", "RelaxedCBFExtra",
           "ImplicitFilter", "FiniteTimeFilter", "FiniteTimeExtra", "BlendingFilter", "BlendingExtra",
           "CompiledFilter", "FaultTolerant"]
