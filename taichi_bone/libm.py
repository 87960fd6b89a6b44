"""exp, log, log1p and pow on arrays, each value computed by the C library's scalar function.

NumPy chooses its vectorised exp/log/pow by the CPU it runs on (AVX-512 code on some CPUs, the C library on
others), and the choices differ in the last bit. Host values that seed a simulation (the steady state of every
RVE, the sampling of a scan) go through these functions instead, so that they do not depend on which CPU NumPy
found (docs/taichi.md, "Reproducibility"); the kernels' own exp and log come from the C library too.
"""
from __future__ import annotations

import math

import numpy as np


def _elementwise(scalar_function, n_args: int):
    ufunc = np.frompyfunc(scalar_function, n_args, 1)

    def apply(*args) -> np.ndarray:
        return np.asarray(ufunc(*args), dtype=np.float64)

    apply.__name__ = scalar_function.__name__
    apply.__doc__ = f"``math.{scalar_function.__name__}`` of every element (float64 arrays, NumPy broadcasting)."
    return apply


exp = _elementwise(math.exp, 1)
log = _elementwise(math.log, 1)
log1p = _elementwise(math.log1p, 1)
power = _elementwise(math.pow, 2)
