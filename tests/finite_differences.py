"""Central differences of a scalar function, the independent check of the cost expansions."""

import numpy as np


def numerical_gradient_hessian(f, y, h=1e-4):
    """Return ``(∇f(y), ∇²f(y))`` by central differences of step ``h``."""
    n = y.size
    g, H = np.zeros(n), np.zeros((n, n))
    E = np.eye(n) * h
    for i in range(n):
        g[i] = (f(y + E[i]) - f(y - E[i])) / (2 * h)
        for j in range(n):
            H[i, j] = (f(y + E[i] + E[j]) - f(y + E[i] - E[j]) - f(y - E[i] + E[j]) + f(y - E[i] - E[j])) / (4 * h * h)
    return g, H
