"""1D depth-resolved finite-element chute-flow solver (scikit-fem).

Steady and transient uniform flow down an incline, ρ ∂u/∂t = ∂τ/∂z + ρ g sin θ with
τ = μ(I) σ_zz from any ``rheology.Rheology`` and the lithostatic σ_zz (Eq 36), on P1 or P2
Lagrange elements (``MeshLine``). See ``docs/solver.md``.

>>> from rheology import AnisotropicRheology
>>> from solver import ChuteProblem, solve_steady
>>> profile = solve_steady(ChuteProblem(theta_deg=24, height=20, rheology=AnisotropicRheology()))
>>> profile.status, profile.z.shape
('flowing', (401,))
>>> import math  # basal shear stress = weight's down-slope component (g = 1)
>>> abs(profile.basal_shear_stress / (profile.mass * math.sin(math.radians(24))) - 1) < 1e-9
True
"""

from rheology import __version__

from .arrest import FlowingBranch, stopping_height
from .constitutive import inertial_number, regularised_shear_stress
from .density import PARTICLE_DENSITY, ConstantVolumeFraction, LinearVolumeFraction
from .discretisation import ChuteDiscretisation, mesh_nodes
from .problem import ChuteProblem
from .profile import FlowProfile
from .steady import check_steady_flow_exists, solve_steady
from .transient import TransientResult, solve_transient

__all__ = [
    "__version__",
    "PARTICLE_DENSITY",
    "ChuteDiscretisation",
    "ChuteProblem",
    "ConstantVolumeFraction",
    "FlowProfile",
    "FlowingBranch",
    "LinearVolumeFraction",
    "TransientResult",
    "check_steady_flow_exists",
    "inertial_number",
    "mesh_nodes",
    "regularised_shear_stress",
    "solve_steady",
    "solve_transient",
    "stopping_height",
]
