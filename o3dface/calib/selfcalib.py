"""Self-calibration with the absolute dual quadric Q*∞ (Section 2 of the paper;
Triggs 1997; Pollefeys et al. 1999): from projective cameras to a metric frame.

Each view sees Q*∞ as the dual image of the absolute conic, Ω*_i ∝ P_i Q*∞ P_iᵀ, and
Ω* = K Kᵀ. Coordinates are normalised (`observations.ImageFrame`): the principal point
prior is the origin, so with zero skew s and unit aspect ratio γ,
Ω* = diag(f², f², 1). For a head turning about one vertical axis, zero skew alone
leaves Ω* + μ (K d)(K d)ᵀ free (d: the axis); γ = 1 removes μ.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares

from ..errors import DegenerateInputError
from .observations import Observations

_UPPER = np.triu_indices(4)
_UPPER3 = np.triu_indices(3)


@dataclass(frozen=True)
class SelfCalibParams:
    """unit_aspect: impose γ = 1 in the linear start (the paper's fix of the
    degeneracy; off only to show it); free_principal_point: estimate the principal
    point in the iterative stage instead of holding it at the image centre;
    min_focal: smallest plausible focal length (normalised units, 0.2 = a 136° field
    of view) — below it lies the spurious solution Ω* = diag(0, 0, 1) of views that
    all fixate one point (Q*∞ replaced by that point's rank-1 quadric); focal_grid:
    (first, last, count) focal lengths, geometrically spaced, that also start the
    iterative stage; min_in_front: fraction of sightings that must lie in front of
    their camera for a solution to count (cheirality)."""
    unit_aspect: bool = True
    free_principal_point: bool = False
    min_focal: float = 0.2
    focal_grid: tuple[float, float, int] = (0.3, 10.0, 8)
    min_in_front: float = 0.95


@dataclass(frozen=True)
class SelfCalibration:
    """K (3,3) normalised units; R (n,3,3), t (n,3): x_cam = R X + t; points (m,3)
    (NaN where unknown), in the reference view's camera frame; Q (4,4) the refined
    Q*∞ (unit norm); H (4,4) the metric upgrade; singular_values (10,) of the linear
    system; residual: RMS of the iterative stage's cross products."""
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    singular_values: np.ndarray
    residual: float


def self_calibrate(P: np.ndarray, X: np.ndarray, obs: Observations, reference: int,
                   params: SelfCalibParams = SelfCalibParams()) -> SelfCalibration:
    """Metric cameras and points from a projective reconstruction with P[reference] =
    [I | 0]: Q*∞ from several starts (the linear solutions, else a focal-length grid),
    each refined iteratively and upgraded; the best-fitting one whose points lie in
    front of the cameras wins. P (n,3,4), X (m,4) homogeneous, obs the sightings
    (normalised). Raises `DegenerateInputError` if no real camera fits."""
    P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    A = constraint_matrix(P, unit_aspect=params.unit_aspect)
    singular_values = np.linalg.svd(A, compute_uv=False)
    best = _best_fit(P, X, obs, linear_dual_quadric_candidates(A), params)
    if best is None:
        grid = [dual_quadric_for_focal(P, f) for f in np.geomspace(*params.focal_grid)]
        best = _best_fit(P, X, obs, grid, params)
    if best is None:
        raise DegenerateInputError("observations", "self-calibration found no real camera: no "
                                   "absolute dual quadric puts the points in front of the views "
                                   "(too little rotation, too much noise, or a critical motion); "
                                   "give the lens with --focal PX or --fov DEG, or try --sweep")
    Q, K, residual, H, R, t, points = best
    R, t, points = to_reference_frame(R, t, points, reference)
    return SelfCalibration(K, R, t, points, Q, H, singular_values, residual)


def upgrade_for_focal(P: np.ndarray, X: np.ndarray, obs: Observations, reference: int, focal: float,
                      params: SelfCalibParams = SelfCalibParams()) -> SelfCalibration:
    """Metric cameras and points from a projective reconstruction for a known focal
    length (normalised units; principal point at the centre, zero skew, unit aspect):
    Q*∞ fitted linearly to it (`dual_quadric_for_focal`), made rank 3, upgraded. For
    views that do not pin the focal length down, where `self_calibrate` finds no camera.
    Raises `DegenerateInputError` if the points do not lie in front of the views."""
    P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    Q = _rank3_semidefinite(dual_quadric_for_focal(P, focal))
    H = metric_upgrade(Q)
    R, t, points, in_front = euclidean_frame(P, X, H, obs)
    if in_front < params.min_in_front:
        raise DegenerateInputError("observations", f"a focal length of {focal:.3g} (normalised) puts only "
                                   f"{100 * in_front:.0f}% of the points in front of the views")
    R, t, points = to_reference_frame(R, t, points, reference)
    K = np.array([[focal, 0.0, 0.0], [0.0, focal, 0.0], [0.0, 0.0, 1.0]])
    return SelfCalibration(K, R, t, points, Q, H, np.full(10, np.nan), float("nan"))


def _best_fit(P, X, obs, starts, params: SelfCalibParams):
    """The refined start with the smallest residual among those with a plausible focal
    length and the points in front of the cameras: (Q, K, residual, H, R, t, points)."""
    best = None
    for Q0 in starts:
        fit = refine_dual_quadric(P, Q0, params.free_principal_point)
        if fit is None or fit[1][0, 0] < params.min_focal or (best and fit[2] >= best[2]):
            continue
        H = metric_upgrade(fit[0])
        R, t, points, in_front = euclidean_frame(P, X, H, obs)
        if in_front >= params.min_in_front:
            best = (*fit, H, R, t, points)
    return best


def dual_quadric_for_focal(P: np.ndarray, focal: float) -> np.ndarray:
    """Q*∞ = [[Ω, b], [bᵀ, c]] for a guessed focal length (Ω = diag(f², f², 1), the
    reference view's ω* since P_ref = [I | 0]): b, c and the per-view scales λ_i
    solve P_i Q*∞ P_iᵀ = λ_i Ω linearly (least squares). A start that needs no
    linear solution to be semidefinite."""
    omega = np.diag([focal**2, focal**2, 1.0])
    T = projection_tensor(P)[:, _UPPER3[0], _UPPER3[1]]
    in_block = _UPPER[1] < 3
    constant = T[..., in_block] @ _symmetric_upper(omega)
    unknown = T[..., ~in_block]
    n = len(P)
    design = np.zeros((n, 6, 4 + n))
    design[:, :, :4] = unknown
    design[np.arange(n), :, 4 + np.arange(n)] = -omega[_UPPER3]
    solution = np.linalg.lstsq(design.reshape(6 * n, -1), -constant.ravel(), rcond=None)[0]
    Q = np.zeros((4, 4))
    Q[:3, :3] = omega
    Q[:3, 3] = Q[3, :3] = solution[:3]
    Q[3, 3] = solution[3]
    return Q


def constraint_matrix(P: np.ndarray, *, unit_aspect: bool = True) -> np.ndarray:
    """Linear equations A q = 0 on the 10 entries q of symmetric Q*∞ (upper triangle,
    row-major): per view ω*_13 = ω*_23 = 0 (principal point at the origin),
    ω*_12 = 0 (zero skew), and if `unit_aspect` ω*_11 = ω*_22. P (n,3,4) unit norm.
    Returns (3n or 4n, 10)."""
    W = projection_tensor(P)
    rows = [W[:, 0, 2], W[:, 1, 2], W[:, 0, 1]]
    if unit_aspect:
        rows.append(W[:, 0, 0] - W[:, 1, 1])
    return np.concatenate(rows)


def projection_tensor(P: np.ndarray) -> np.ndarray:
    """(n,3,3,10) T with (P_i Q P_iᵀ)_rc = T[i,r,c] · q for q = Q's upper triangle."""
    T = np.einsum("nrk,ncl->nrckl", P, P)
    T = T + np.swapaxes(T, 3, 4) * (1 - np.eye(4))
    return T[..., _UPPER[0], _UPPER[1]]


def linear_dual_quadric_candidates(A: np.ndarray) -> list[np.ndarray]:
    """Rank-3 Q*∞ candidates from the two smallest right singular vectors of A:
    the real roots μ of det(Q₁ + μ Q₂) = 0 (a quartic, found exactly from five samples),
    which also resolves a two-dimensional null space (views fixating one point)."""
    V = np.linalg.svd(A, full_matrices=False)[2]
    Q1, Q2 = _symmetric(V[-1]), _symmetric(V[-2])
    mu = np.linspace(-2.0, 2.0, 5)
    dets = [np.linalg.det(Q1 + m * Q2) for m in mu]
    roots = np.roots(np.polyfit(mu, dets, 4))
    candidates = [Q1 + r.real * Q2 for r in roots if abs(r.imag) < 1e-9 * max(1, abs(r))]
    return [_rank3_semidefinite(Q) for Q in candidates + [Q1]]


def refine_dual_quadric(P: np.ndarray, Q0: np.ndarray, free_principal_point: bool = False):
    """Iterative stage: minimise Σ_i ‖Ω* ∧ P_i Q*∞ P_iᵀ‖² over Q*∞ and one shared
    Ω* = K Kᵀ with s = 0, γ = 1 (and principal point at the origin unless freed),
    both scaled to unit norm. Q*∞ = C A Cᵀ, C = [I; -πᵀ], A = M Mᵀ, is rank 3
    and semidefinite by construction (det Q*∞ = 0; π: the plane at infinity, which
    does not pass through the reference camera's centre). Returns (Q, K, residual)
    or None when Q0 is not a usable start."""
    A0 = Q0[:3, :3]
    omega = P @ Q0 @ P.transpose(0, 2, 1)
    focal2 = np.median((omega[:, 0, 0] + omega[:, 1, 1]) / (2 * omega[:, 2, 2]))
    if not (A0[2, 2] > 0 and focal2 > 0) or np.linalg.eigvalsh(A0)[0] <= 0:
        return None
    M = _upper_cholesky(A0 / A0[2, 2])
    plane = -np.linalg.solve(A0, Q0[:3, 3])
    principal_point = np.zeros(2 if free_principal_point else 0)
    x0 = np.concatenate([M[_UPPER3][:5], plane, [np.sqrt(focal2)], principal_point])
    fun = lambda x: _cross_residuals(P, *_unpack(x))
    result = least_squares(fun, x0, method="lm", xtol=1e-14, ftol=1e-14, max_nfev=50)
    Q, K = _unpack(result.x)
    return Q / np.linalg.norm(Q), K, float(np.sqrt(np.mean(result.fun**2)))


def metric_upgrade(Q: np.ndarray) -> np.ndarray:
    """H (4,4) with Q*∞ = H diag(1,1,1,0) Hᵀ, from the eigen-decomposition of Q*∞
    (positive semidefinite, rank 3): columns are eigenvectors scaled by √λ, the null
    vector (the plane at infinity's dual) last."""
    values, vectors = np.linalg.eigh(Q)
    order = np.argsort(values)[::-1]
    values, vectors = values[order], vectors[:, order]
    return vectors @ np.diag([*np.sqrt(np.maximum(values[:3], 0.0)), 1.0])


def euclidean_frame(P: np.ndarray, X: np.ndarray, H: np.ndarray, obs: Observations):
    """Metric poses and points from P_i H and H⁻¹ X, in the frame H defines; signs
    fixed so that det R_i = +1 and the points lie in front of the cameras (cheirality:
    if most sightings are behind, the point reflection through the origin is the
    right solution). Returns R (n,3,3), t (n,3), points (m,3) and the fraction of
    sightings in front."""
    R, t, points, depth = _decompose(P, X, H, obs)
    if np.mean(depth > 0) < 0.5:
        R, t, points, depth = _decompose(P, X, H @ np.diag([-1.0, -1.0, -1.0, 1.0]), obs)
    return R, t, points, float(np.mean(depth > 0))


def to_reference_frame(R, t, points, reference: int):
    """The same poses and points with the reference camera at R = I, t = 0 and unit
    distance from it to the points' centroid (a similarity: images unchanged)."""
    R_ref, t_ref = R[reference], t[reference]
    points = points @ R_ref.T + t_ref
    R = R @ R_ref.T
    t = t - np.einsum("nij,j->ni", R, t_ref)
    scale = 1.0 / np.linalg.norm(np.nanmean(points, axis=0))
    return R, t * scale, points * scale


def _decompose(P, X, H, obs):
    Pm = P @ H
    Pm *= np.sign(np.linalg.det(Pm[:, :, :3]))[:, None, None]
    R, t = np.empty((len(P), 3, 3)), np.empty((len(P), 3))
    for i, Pi in enumerate(Pm):
        K, Rot = scipy.linalg.rq(Pi[:, :3])
        D = np.diag(np.sign(np.diag(K)))
        K, R[i] = K @ D, D @ Rot
        t[i] = np.linalg.solve(K, Pi[:, 3])
    Xm = X @ np.linalg.inv(H).T
    points = Xm[:, :3] / Xm[:, 3:]
    seen = np.isfinite(points[obs.track, 0])
    view, track = obs.view[seen], obs.track[seen]
    depth = np.einsum("kj,kj->k", R[view, 2], points[track]) + t[view, 2]
    return R, t, points, depth


def _unpack(x):
    M = np.zeros((3, 3))
    M[_UPPER3] = np.concatenate([x[:5], [1.0]])
    A = M @ M.T
    C = np.vstack([np.eye(3), -x[5:8]])
    Q = C @ A @ C.T
    f = x[8]
    pp = x[9:11] if len(x) > 9 else np.zeros(2)
    K = np.array([[f, 0.0, pp[0]], [0.0, f, pp[1]], [0.0, 0.0, 1.0]])
    return Q, K


def _cross_residuals(P, Q, K):
    """Per view the 15 entries of a ∧ b, a and b the unit 6-vectors of P_i Q Pᵢᵀ and
    Ω* = K Kᵀ (off-diagonals weighted √2: Frobenius norm): scale-free, zero iff equal."""
    weight = np.where(_UPPER3[0] == _UPPER3[1], 1.0, np.sqrt(2))
    a = (P @ Q @ P.transpose(0, 2, 1))[:, _UPPER3[0], _UPPER3[1]] * weight
    b = (K @ K.T)[_UPPER3] * weight
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b)
    wedge = a[:, :, None] * b[None, None, :] - a[:, None, :] * b[None, :, None]
    k, l = np.triu_indices(6, 1)
    return wedge[:, k, l].ravel()


def _symmetric_upper(S: np.ndarray) -> np.ndarray:
    """The upper-triangle entries of a symmetric 3x3 in `_UPPER` order of the 4x4."""
    in_block = _UPPER[1] < 3
    return S[_UPPER[0][in_block], _UPPER[1][in_block]]


def _symmetric(q: np.ndarray) -> np.ndarray:
    Q = np.zeros((4, 4))
    Q[_UPPER] = q
    return Q + Q.T - np.diag(np.diag(Q))


def _rank3_semidefinite(Q: np.ndarray) -> np.ndarray:
    """The nearest rank-3 matrix, sign chosen so its dominant eigenvalues are positive."""
    values, vectors = np.linalg.eigh(Q)
    values[np.argmin(np.abs(values))] = 0.0
    if values.sum() < 0:
        values = -values
    Q = vectors @ np.diag(values) @ vectors.T
    return Q / np.linalg.norm(Q)


def _upper_cholesky(A: np.ndarray) -> np.ndarray:
    """Upper-triangular M with A = M Mᵀ (A positive definite)."""
    J = np.eye(3)[::-1]
    return J @ np.linalg.cholesky(J @ A @ J) @ J
