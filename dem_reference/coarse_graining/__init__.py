"""Coarse graining of DEM particles and contacts into depth profiles (paper Sec. III, V A-B).

Public API: :class:`CoarseGraining` (streaming, time-averaged, several widths in one pass),
:class:`CoarseGrainingParams`, and the kernels :data:`LUCY`, :data:`HEAVISIDE`
(:class:`Kernel`: 3D kernel, laterally integrated kernel, its antiderivative, derivatives and
the exact contact line integral).
"""

from .accumulator import CoarseGraining, CoarseGrainingParams
from .kernels import HEAVISIDE, KERNELS, LUCY, Kernel, get_kernel

__all__ = [
    "CoarseGraining",
    "CoarseGrainingParams",
    "Kernel",
    "LUCY",
    "HEAVISIDE",
    "KERNELS",
    "get_kernel",
]
