"""Safety filters. All share the call contract ``u, info = filt(x, u_des[, params=p])``.

``x``: the state, shape (n,); ``u_des``: the desired input, shape (m,) (a
scalar when m == 1); ``params=p``: the per-call parameters, exactly when the
filter was built with ``params=``. Returns ``u``, the safe input of shape
(m,) inside U (NumPy float64), and a FilterInfo (status, slack, h_min,
h_backup_end, n_active, qp_iterations, u_backup, extra). A call raises
ValueError on wrong shapes, NaN/inf or malformed params (FaultTolerant never
raises). ``filt.step(x, u_des[, p])`` is the same map as a pure JAX function
for jit/vmap/scan, None where the QP runs on the host.
"""

from .base import CompiledFilter, FilterInfo, FilterStatus, QPFilter
from .blending import BlendingExtra, BlendingFilter
from .fault import FaultTolerant
from .explicit import ExplicitCBFFilter, RelaxedCBFExtra, RelaxedCBFFilter
from .finite_time import FiniteTimeExtra, FiniteTimeFilter
from .implicit import ImplicitFilter

__all__ = ["FilterInfo", "FilterStatus", "QPFilter", "ExplicitCBFFilter", "RelaxedCBFFilter", "RelaxedCBFExtra",
           "ImplicitFilter", "FiniteTimeFilter", "FiniteTimeExtra", "BlendingFilter", "BlendingExtra",
           "CompiledFilter", "FaultTolerant"]
