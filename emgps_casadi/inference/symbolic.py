"""Symbolic CasADi graphs of the closed-loop filter, smoother and EM auxiliary function (SPEC §4–§5).

One name for the symbolic side of :mod:`emgps_casadi.inference`; the code lives in one-idea
modules, all re-exported here:

- :mod:`.packing`: layouts of the parameter columns and the packing of NumPy arrays into them;
- :mod:`.kernels`: the SX step kernels (closed loop, filter step, RTS step, ``q_k``);
- :mod:`.graphs`: :class:`SymbolicInference`, the per-shape Functions, and :func:`symbolic_inference`;
- :mod:`.function_cache`: the disk cache of serialized Functions;
- :mod:`.lgssm_graph`: :func:`symbolic_lgssm_loglik`, the likelihood of a generic LGSSM.
"""

from .function_cache import code_fingerprint
from .graphs import SymbolicInference, symbolic_inference
from .kernels import CONSTRUCTIONS, check_construction
from .lgssm_graph import symbolic_lgssm_loglik
from .packing import (
    LGSSMLayout,
    ModelLayout,
    MomentsLayout,
    lgssm_layout,
    model_layout,
    moments_layout,
    pack_lgssm,
    pack_model,
    pack_moments,
    pack_sequences,
    unpack_covs,
    unpack_states,
)

__all__ = [
    "CONSTRUCTIONS",
    "LGSSMLayout",
    "ModelLayout",
    "MomentsLayout",
    "SymbolicInference",
    "check_construction",
    "code_fingerprint",
    "lgssm_layout",
    "model_layout",
    "moments_layout",
    "pack_lgssm",
    "pack_model",
    "pack_moments",
    "pack_sequences",
    "symbolic_inference",
    "symbolic_lgssm_loglik",
    "unpack_covs",
    "unpack_states",
]
