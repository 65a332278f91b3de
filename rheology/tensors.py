"""Objective decomposition of symmetric rank-2 tensors (paper Sec. IV, Eqs 17–31, 39).

Conventions (see ``docs/theory.md``):

* Compressive stress is positive. Axes: x flow, y vorticity, z normal to the base.
* ``rotation_y(phi)`` is R(φ) of Eq 24; its first column e1(φ) = (cos φ, 0, −sin φ) is the
  major principal direction of a tensor with orientation φ (Fig 2: measured from the x axis,
  clockwise in the x–z plane, i.e. e1 points down-and-forward for φ > 0).
* Orientation angles are in radians, in (−π/2, π/2] (directions are defined modulo π).
* Eigenvalues of the deviator are sorted as in Sec. IV A for stress and fabric: λ1 is the
  largest; λ2 is the one of the other two whose eigenvector has the largest |y| component
  (n2 ≈ y in plane shear); λ3 is the remaining one. λ2 and λ3 are therefore *not* ordered
  by value (λ2 < λ3 whenever Λ12 < −1/2).
* The velocity gradient is L[..., i, j] = ∂V_i/∂x_j, so chute flow has L[0, 2] = γ̇ = ∂V_x/∂z
  (the paper's ∇V = γ̇ x z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "TensorDescriptors",
    "VelocityGradientParts",
    "decompose",
    "reconstruct",
    "rotation_y",
    "unit_deviator",
    "decompose_velocity_gradient",
    "simple_shear_strain_rate",
    "wrap_angle",
]

#: Relative tolerance on the asymmetry |A − Aᵀ| / max(|A|) accepted as "symmetric".
SYMMETRY_TOLERANCE = 1e-8
#: A deviator with Frobenius norm below this fraction of |A| is treated as zero (isotropic).
ZERO_DEVIATOR_TOLERANCE = 1e-12


def wrap_angle(angle):
    """Map an orientation angle (defined modulo π) into (−π/2, π/2]."""
    angle = np.asarray(angle, dtype=float)
    return np.pi / 2 - np.mod(np.pi / 2 - angle, np.pi)


def rotation_y(phi) -> np.ndarray:
    """Rotation R(φ) about the y axis, Eq 24.

    Parameters
    ----------
    phi : array_like, shape (...)
        Angle in radians.

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``[[cos φ, 0, sin φ], [0, 1, 0], [−sin φ, 0, cos φ]]``.
    """
    phi = np.asarray(phi, dtype=float)
    c, s = np.cos(phi), np.sin(phi)
    out = np.zeros(phi.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 2] = s
    out[..., 1, 1] = 1.0
    out[..., 2, 0] = -s
    out[..., 2, 2] = c
    return out


def unit_deviator(phi) -> np.ndarray:
    """Unit deviator D(φ) = R(φ) diag(1, 0, −1) R(φ)ᵀ, Eq 23.

    Note: Eq 23 as printed gives D_zz = cos²φ − sin²φ; the product on its left-hand side
    (and tracelessness) gives D_zz = sin²φ − cos²φ, which is what is returned. The two agree
    at φ = π/4, the only angle at which the paper uses the explicit form (Eqs 25–27).

    Parameters
    ----------
    phi : array_like, shape (...)
        Orientation in radians.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    phi = np.asarray(phi, dtype=float)
    c2, s2 = np.cos(2 * phi), np.sin(2 * phi)
    out = np.zeros(phi.shape + (3, 3))
    out[..., 0, 0] = c2
    out[..., 2, 2] = -c2
    out[..., 0, 2] = -s2
    out[..., 2, 0] = -s2
    return out


def simple_shear_strain_rate(gamma_dot) -> np.ndarray:
    """Deviatoric strain rate S^D of simple shear V = (γ̇ z, 0, 0), Eqs 22 and 25.

    S^D = (γ̇/2)(x z + z x) = −(γ̇/2) D(π/4). For γ̇ > 0 the most compressive direction has
    orientation φ_ε = π/4 (for γ̇ < 0 it is −π/4).

    Parameters
    ----------
    gamma_dot : array_like, shape (...)
        Shear rate ∂V_x/∂z.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    gamma_dot = np.asarray(gamma_dot, dtype=float)
    if not np.isfinite(gamma_dot).all():
        raise ValueError("simple_shear_strain_rate: gamma_dot must be finite (got NaN or inf)")
    out = np.zeros(gamma_dot.shape + (3, 3))
    out[..., 0, 2] = gamma_dot / 2
    out[..., 2, 0] = gamma_dot / 2
    return out


@dataclass(frozen=True)
class VelocityGradientParts:
    """The split L = ε̇_v 1 + S^D + W of a velocity gradient (Eqs 17–19).

    Attributes
    ----------
    volumetric_rate : ndarray, shape (...)
        ε̇_v = tr(L)/3.
    deviatoric : ndarray, shape (..., 3, 3)
        S^D = (L + Lᵀ)/2 − ε̇_v 1 (Eq 18), symmetric and trace-free.
    vorticity : ndarray, shape (..., 3, 3)
        W = (L − Lᵀ)/2 (Eq 19), antisymmetric.
    """

    volumetric_rate: np.ndarray
    deviatoric: np.ndarray
    vorticity: np.ndarray

    @property
    def vorticity_vector(self) -> np.ndarray:
        """ω = ½ ∇×V, shape (..., 3); (0, γ̇/2, 0) in simple shear."""
        W = self.vorticity
        return np.stack([-W[..., 1, 2], W[..., 0, 2], -W[..., 0, 1]], axis=-1)


def _as_tensor(tensor, name: str) -> np.ndarray:
    array = np.asarray(tensor, dtype=float)
    if array.ndim < 2 or array.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf")
    return array


def _check_symmetric(array: np.ndarray, name: str) -> None:
    asymmetry = np.abs(array - np.swapaxes(array, -1, -2)).max(axis=(-2, -1))
    scale = np.abs(array).max(axis=(-2, -1))
    bad = asymmetry > SYMMETRY_TOLERANCE * np.maximum(scale, np.finfo(float).tiny)
    if bad.any():
        worst = float((asymmetry / np.maximum(scale, np.finfo(float).tiny)).max())
        raise ValueError(
            f"{name} must be symmetric: relative asymmetry {worst:.3g} exceeds "
            f"{SYMMETRY_TOLERANCE:g} (pass the symmetric part, e.g. "
            "decompose_velocity_gradient(L).deviatoric for a velocity gradient)"
        )


def decompose_velocity_gradient(grad_v) -> VelocityGradientParts:
    """Split a velocity gradient into volumetric, deviatoric and rotational parts (Eqs 17–19).

    Parameters
    ----------
    grad_v : array_like, shape (..., 3, 3)
        L[..., i, j] = ∂V_i/∂x_j (chute flow: L[0, 2] = γ̇).

    Returns
    -------
    VelocityGradientParts
    """
    L = _as_tensor(grad_v, "grad_v")
    volumetric_rate = np.trace(L, axis1=-2, axis2=-1) / 3
    symmetric = 0.5 * (L + np.swapaxes(L, -1, -2))
    deviatoric = symmetric - volumetric_rate[..., None, None] * np.eye(3)
    vorticity = 0.5 * (L - np.swapaxes(L, -1, -2))
    return VelocityGradientParts(volumetric_rate, deviatoric, vorticity)


@dataclass(frozen=True)
class TensorDescriptors:
    """Objective descriptors of a symmetric tensor (Eqs 10b, 30a–c, 39). Shapes: (...) unless noted.

    Attributes
    ----------
    pressure : ndarray
        p = tr(A)/3 (Eq 10b).
    deviatoric_ratio : ndarray
        s_D* = √((λ1−λ2)² + (λ2−λ3)² + (λ3−λ1)²) / (√6 p) (Eq 30a, prefactor 1/(√6 p); the
        printed 1/√(6p) is a typo, it would not be dimensionless). 0 for an isotropic tensor,
        NaN where p = 0, negative where p < 0.
    eigenvalue_ratio : ndarray
        Λ12 = λ2/λ1 (Eq 30b); NaN for an isotropic tensor.
    eigenvalues : ndarray, shape (..., 3)
        Deviatoric eigenvalues (λ1, λ2, λ3): λ1 largest, λ2 with eigenvector closest to y,
        λ3 the remaining one; exactly 0 for an isotropic tensor.
    eigenvectors : ndarray, shape (..., 3, 3)
        Column k is the unit eigenvector n_{k+1}, sign fixed by n_x ≥ 0 (then n_z < 0 if n_x = 0);
        NaN for an isotropic tensor.
    phi : ndarray
        Orientation φ_σ of n1 in the x–z plane, φ = −atan(n1z/n1x) ∈ (−π/2, π/2] (Fig 2, Eq 24:
        n1 ∝ (cos φ, ·, −sin φ)); NaN for an isotropic tensor.
    alpha_xy, alpha_yz, alpha_xz : ndarray
        α_ab = −atan(n1b/n1a) ∈ [−π/2, π/2] (Eq 39); α_xz = φ except at φ = π/2.
        In plane shear α_yz = ±π/2 (n1y ≈ 0); the text's vanishing "α_zy" is ``alpha_zy``.
    alpha_zy : ndarray
        −atan(n1y/n1z), ≈ 0 in plane shear.
    lag_angle : ndarray
        Δφ = φ_σ − φ_ε (Eq 30c), wrapped into (−π/2, π/2]; φ_ε from the strain rate given to
        ``decompose`` (π/4 if none). NaN if either deviator vanishes.
    strain_rate_phi : ndarray
        φ_ε used for ``lag_angle``.
    """

    pressure: np.ndarray
    deviatoric_ratio: np.ndarray
    eigenvalue_ratio: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    phi: np.ndarray
    alpha_xy: np.ndarray
    alpha_yz: np.ndarray
    alpha_xz: np.ndarray
    alpha_zy: np.ndarray
    lag_angle: np.ndarray
    strain_rate_phi: np.ndarray


def _orientation(vectors: np.ndarray) -> np.ndarray:
    """φ = −atan(n_z/n_x) ∈ (−π/2, π/2] of direction vectors (..., 3), sign-independent."""
    nx, nz = vectors[..., 0], vectors[..., 2]
    flip = (nx < 0) | ((nx == 0) & (nz > 0))
    nx = np.where(flip, -nx, nx)
    nz = np.where(flip, -nz, nz)
    with np.errstate(invalid="ignore"):
        phi = np.arctan2(-nz, nx)
    # nx = nz = 0 (direction along y): the x-z orientation is undefined.
    return np.where((nx == 0) & (nz == 0), np.nan, phi)


def _alpha(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return -np.arctan(numerator / denominator)


def _sorted_deviator_eigensystem(deviator: np.ndarray):
    """Eigenvalues (..., 3) and eigenvectors (..., 3, 3) in the paper's stress/fabric order."""
    values, vectors = np.linalg.eigh(deviator)  # ascending
    # λ1: the largest. Of the two others, λ2 is the one whose eigenvector is closest to y.
    lower_is_y = np.abs(vectors[..., 1, 0]) >= np.abs(vectors[..., 1, 1])
    index2 = np.where(lower_is_y, 0, 1)
    index3 = 1 - index2
    order = np.stack([np.full_like(index2, 2), index2, index3], axis=-1)
    values = np.take_along_axis(values, order, axis=-1)
    vectors = np.take_along_axis(vectors, order[..., None, :], axis=-1)
    # Fix eigenvector signs: n_x >= 0 (n_z < 0 when n_x = 0, n_y > 0 when n_x = n_z = 0).
    nx, ny, nz = vectors[..., 0, :], vectors[..., 1, :], vectors[..., 2, :]
    flip = (nx < 0) | ((nx == 0) & (nz > 0)) | ((nx == 0) & (nz == 0) & (ny < 0))
    vectors = np.where(flip[..., None, :], -vectors, vectors)
    return values, vectors


def decompose(tensor, strain_rate=None) -> TensorDescriptors:
    """Objective descriptors of symmetric rank-2 tensors (Sec. IV, Eqs 10b, 30, 39).

    Parameters
    ----------
    tensor : array_like, shape (..., 3, 3)
        Symmetric tensor (stress, contact or kinetic stress, fabric), compressive positive.
    strain_rate : array_like, shape (..., 3, 3), optional
        Symmetric strain-rate tensor (broadcast against ``tensor``). Its most compressive
        direction (the eigenvector of its smallest deviatoric eigenvalue) defines φ_ε. If
        omitted, φ_ε = π/4 (simple shear with γ̇ > 0, Eq 25).

    Returns
    -------
    TensorDescriptors

    Raises
    ------
    ValueError
        Wrong shape, NaN/inf, or asymmetry beyond ``SYMMETRY_TOLERANCE``.

    Notes
    -----
    An isotropic tensor (deviator norm ≤ 1e-12 |A|) gives s_D* = 0, eigenvalues 0 and NaN for
    Λ12, the eigenvectors and every angle.
    """
    A = _as_tensor(tensor, "tensor")
    _check_symmetric(A, "tensor")
    A = 0.5 * (A + np.swapaxes(A, -1, -2))
    pressure = np.trace(A, axis1=-2, axis2=-1) / 3
    deviator = A - pressure[..., None, None] * np.eye(3)
    deviator_norm = np.linalg.norm(deviator, axis=(-2, -1))
    scale = np.linalg.norm(A, axis=(-2, -1))
    isotropic = deviator_norm <= ZERO_DEVIATOR_TOLERANCE * scale

    values, vectors = _sorted_deviator_eigensystem(deviator)
    values = np.where(isotropic[..., None], 0.0, values)
    vectors = np.where(isotropic[..., None, None], np.nan, vectors)

    l1, l2, l3 = values[..., 0], values[..., 1], values[..., 2]
    norm = np.sqrt((l1 - l2) ** 2 + (l2 - l3) ** 2 + (l3 - l1) ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        deviatoric_ratio = np.where(pressure == 0, np.nan, norm / (np.sqrt(6.0) * pressure))
        deviatoric_ratio = np.where(isotropic, 0.0, deviatoric_ratio)
        eigenvalue_ratio = np.where(isotropic, np.nan, l2 / l1)

    n1 = vectors[..., :, 0]
    phi = _orientation(n1)
    alpha_xy = _alpha(n1[..., 1], n1[..., 0])
    alpha_yz = _alpha(n1[..., 2], n1[..., 1])
    alpha_xz = _alpha(n1[..., 2], n1[..., 0])
    alpha_zy = _alpha(n1[..., 1], n1[..., 2])

    if strain_rate is None:
        strain_rate_phi = np.full(pressure.shape, np.pi / 4)
    else:
        S = _as_tensor(strain_rate, "strain_rate")
        _check_symmetric(S, "strain_rate")
        S = 0.5 * (S + np.swapaxes(S, -1, -2))
        S_dev = S - (np.trace(S, axis1=-2, axis2=-1) / 3)[..., None, None] * np.eye(3)
        s_values, s_vectors = np.linalg.eigh(S_dev)
        strain_rate_phi = _orientation(s_vectors[..., :, 0])  # most compressive direction
        s_zero = np.linalg.norm(S_dev, axis=(-2, -1)) <= ZERO_DEVIATOR_TOLERANCE * np.linalg.norm(
            S, axis=(-2, -1)
        )
        strain_rate_phi = np.where(s_zero, np.nan, strain_rate_phi)
        strain_rate_phi = np.broadcast_to(strain_rate_phi, np.broadcast_shapes(
            strain_rate_phi.shape, pressure.shape)).copy()
    lag_angle = wrap_angle(phi - strain_rate_phi)

    return TensorDescriptors(
        pressure=pressure,
        deviatoric_ratio=deviatoric_ratio,
        eigenvalue_ratio=eigenvalue_ratio,
        eigenvalues=values,
        eigenvectors=vectors,
        phi=phi,
        alpha_xy=alpha_xy,
        alpha_yz=alpha_yz,
        alpha_xz=alpha_xz,
        alpha_zy=alpha_zy,
        lag_angle=lag_angle,
        strain_rate_phi=strain_rate_phi,
    )


def reconstruct(p, s_D, Lambda12, delta_phi, phi_eps=np.pi / 4) -> np.ndarray:
    """Plane-shear tensor from its four objective descriptors, Eqs 29 and 31.

    σ = p 1 + λ1 R(φ_σ) [diag(1, 0, −1) + Λ12 diag(0, 1, −1)] R(φ_σ)ᵀ with
    φ_σ = φ_ε + Δφ and λ1 = s_D* p / √(1 + Λ12 + Λ12²) (Eq 42a). For φ_ε = π/4 this is the
    explicit matrix of Eq 31.

    Parameters
    ----------
    p, s_D, Lambda12, delta_phi, phi_eps : array_like, broadcastable, shape (...)
        Pressure, deviatoric ratio s_D*, eigenvalue ratio Λ12, lag angle Δφ (radians) and
        strain-rate orientation φ_ε (radians).

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    p, s_D, Lambda12, delta_phi, phi_eps = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (p, s_D, Lambda12, delta_phi, phi_eps))
    )
    for name, value in (("p", p), ("s_D", s_D), ("Lambda12", Lambda12),
                        ("delta_phi", delta_phi), ("phi_eps", phi_eps)):
        if not np.isfinite(value).all():
            raise ValueError(f"reconstruct: {name} must be finite (got NaN or inf)")
    shape_factor = 1 + Lambda12 + Lambda12**2  # > 0 for every real Λ12
    lambda1 = s_D * p / np.sqrt(shape_factor)
    phi_sigma = phi_eps + delta_phi
    c2, s2 = np.cos(2 * phi_sigma), np.sin(2 * phi_sigma)
    planar = 1 + Lambda12 / 2
    out = np.zeros(p.shape + (3, 3))
    # λ1 [D(φ) + Λ (y y − e3 e3)], e3 = (sin φ, 0, cos φ): written with double angles.
    out[..., 0, 0] = p + lambda1 * (planar * c2 - Lambda12 / 2)
    out[..., 2, 2] = p + lambda1 * (-planar * c2 - Lambda12 / 2)
    out[..., 1, 1] = p + lambda1 * Lambda12
    out[..., 0, 2] = out[..., 2, 0] = -lambda1 * planar * s2
    return out
