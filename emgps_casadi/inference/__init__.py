"""E-step machinery: the closed loop, Kalman filter and RTS smoother, numeric and symbolic (SPEC §3–§5).

Numeric (NumPy, the reference): :mod:`.lgssm` (containers, closed loop), :mod:`.kalman`
(filter, smoother, EM statistics). The exact Hessian of ``L_θ(Y)``: :mod:`.filter_hessian`. Symbolic (casadi): :mod:`.packing`, :mod:`.kernels`,
:mod:`.graphs`, :mod:`.function_cache`, :mod:`.lgssm_graph`, gathered in :mod:`.symbolic`.
"""

from .kalman import (
    FilterResult,
    Moments,
    SmootherResult,
    expected_loglik,
    expected_moments,
    kalman_filter,
    kalman_smoother,
)
from .filter_hessian import FilterHessian, filter_hessian
from .lgssm import LGSSM, TVLGModel, closed_loop, closed_loop_gamma, closed_loop_noise
from .symbolic import (
    SymbolicInference,
    pack_lgssm,
    pack_model,
    pack_moments,
    pack_sequences,
    symbolic_inference,
    symbolic_lgssm_loglik,
)

__all__ = [
    "LGSSM",
    "TVLGModel",
    "closed_loop",
    "closed_loop_gamma",
    "closed_loop_noise",
    "kalman_filter",
    "kalman_smoother",
    "FilterResult",
    "SmootherResult",
    "Moments",
    "expected_moments",
    "expected_loglik",
    "SymbolicInference",
    "symbolic_inference",
    "FilterHessian",
    "filter_hessian",
    "symbolic_lgssm_loglik",
    "pack_model",
    "pack_moments",
    "pack_sequences",
    "pack_lgssm",
]
