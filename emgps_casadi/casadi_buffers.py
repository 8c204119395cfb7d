"""Evaluation of casadi Functions on NumPy arrays without conversion to ``DM`` (casadi's FunctionBuffer).

Converting NumPy arrays to and from ``DM`` costs about 60 ns per entry (measured: 22 ms for the
327 000 outputs of the mapped Hessian kernel of :mod:`~emgps_casadi.inference.filter_hessian`,
which itself evaluates in 2 ms); binding the arrays' memory to a FunctionBuffer skips it.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class BufferedCall:
    """Evaluate a Function with dense outputs on NumPy arrays (inputs in any order-F-compatible shape).

    ``call(*arrays)`` returns the outputs as NumPy arrays of the Function's output shapes. One
    buffer per Function: not for concurrent use from several threads.
    """

    def __init__(self, fn: ca.Function):
        self.fn = fn
        self.buffer, self._evaluate = fn.buffer()
        self.out_shapes = [fn.size_out(i) for i in range(fn.n_out())]
        for i in range(fn.n_out()):
            if fn.nnz_out(i) != fn.numel_out(i):
                raise ValueError(f"{fn.name()}: output {i} must be dense")  # a programming error

    def __call__(self, *args) -> list[np.ndarray]:
        flat = [np.ascontiguousarray(np.asarray(a, dtype=float).ravel(order="F")) for a in args]
        for i, a in enumerate(flat):
            if a.size != self.fn.nnz_in(i):
                raise ValueError(f"{self.fn.name()}: input {i} has {a.size} entries, expected {self.fn.nnz_in(i)}")
            self.buffer.set_arg(i, memoryview(a))
        out = [np.empty(r * c) for r, c in self.out_shapes]
        for i, r in enumerate(out):
            self.buffer.set_res(i, memoryview(r))
        self._evaluate()
        if self.buffer.ret() != 0:
            raise RuntimeError(f"{self.fn.name()}: evaluation failed (casadi return code {self.buffer.ret()})")
        return [r.reshape(shape, order="F") for r, shape in zip(out, self.out_shapes)]
