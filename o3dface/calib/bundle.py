"""Euclidean bundle adjustment with one camera shared by all views (the end of the
self-calibration, Section 2 of the paper, our reading): refine the focal length
(and, if asked, the principal point), every pose and every point by minimising the
reprojection error. scipy `least_squares` with a sparse Jacobian pattern.

Gauge: the reference view's pose is held (R = I, t = 0 in the frame of
`selfcalib.to_reference_frame`), and the scale by holding the largest translation
component of the view farthest from it. Coordinates are normalised
(`observations.ImageFrame`); errors are reported in pixels through `unit_px`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .observations import Observations
from .projective import LSMR_OPTIONS, jacobian_sparsity


@dataclass(frozen=True)
class BundleParams:
    """free_principal_point: estimate it (else held at the image centre, the a priori
    assumption); loss: scipy's robust loss ("linear", "soft_l1", "huber", "cauchy");
    robust_px: where the robust loss starts to down-weight (pixels);
    max_evaluations: function evaluations allowed."""
    free_principal_point: bool = False
    loss: str = "linear"
    robust_px: float = 2.0
    max_evaluations: int = 30


@dataclass(frozen=True)
class BundleResult:
    """K (3,3), R (n,3,3), t (n,3), points (m,3) (NaN where unknown), normalised units;
    errors (k,) pixels per sighting; rmse pixels; intrinsic_std_px: standard deviation
    of (f, x0, y0) in pixels from the Gauss-Newton covariance (NaN if held)."""
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    errors: np.ndarray
    rmse: float
    intrinsic_std_px: np.ndarray
    evaluations: int


def bundle_adjust(K, R, t, points, obs: Observations, reference: int, unit_px: float,
                  params: BundleParams = BundleParams()) -> BundleResult:
    """Refine a shared K, poses and points against normalised sightings `obs`.

    K (3,3) with zero skew and unit aspect; R (n,3,3); t (n,3); points (m,3), NaN rows
    and their sightings are ignored. Returns the refined calibration."""
    obs = obs.select(np.isfinite(points[obs.track, 0]))
    model = _EuclideanModel(K, R, t, points, reference, params.free_principal_point)
    S = jacobian_sparsity(model.columns(obs), model.size)
    fun = lambda p: (model.project(p, obs) - obs.xy).ravel()
    result = least_squares(fun, model.start, jac_sparsity=S, method="trf", x_scale="jac",
                           loss=params.loss, f_scale=params.robust_px / unit_px,
                           max_nfev=params.max_evaluations, xtol=1e-12, ftol=1e-12,
                           tr_options=LSMR_OPTIONS)
    K, R, t, pts = model.unpack(result.x)
    points = np.full_like(points, np.nan)
    points[model.tracks] = pts[model.tracks]
    errors = np.linalg.norm(result.fun.reshape(-1, 2), axis=1) * unit_px
    sigma2 = np.sum(result.fun**2) / max(len(result.fun) - model.size, 1)
    std = np.full(3, np.nan)
    std[:model.n_intrinsic] = _intrinsic_std(result.jac.tocsc(), model, sigma2) * unit_px
    return BundleResult(K, R, t, points, errors, float(np.sqrt(np.mean(errors**2))), std,
                        int(result.nfev))


class _EuclideanModel:
    """Parameters: [f (, x0, y0)] [rotation vector, t per view] [X per point], of which
    the gauge-fixed entries are held out of the optimisation."""

    def __init__(self, K, R, t, points, reference, free_principal_point):
        self.n_intrinsic = 3 if free_principal_point else 1
        self.n_views, self.tracks = len(R), np.flatnonzero(np.isfinite(points[:, 0]))
        self.view_start, self.point_start = self.n_intrinsic, self.n_intrinsic + 6 * len(R)
        pts = np.where(np.isfinite(points), points, 0.0)
        full = np.concatenate([[K[0, 0], K[0, 2], K[1, 2]][:self.n_intrinsic],
                               np.hstack([Rotation.from_matrix(R).as_rotvec(), t]).ravel(),
                               pts.ravel()])
        held = np.zeros(len(full), bool)
        held[self.view_start + 6 * reference: self.view_start + 6 * reference + 6] = True
        scale_view = int(np.argmax(np.abs(t).max(axis=1)))
        held[self.view_start + 6 * scale_view + 3 + int(np.argmax(np.abs(t[scale_view])))] = True
        point_known = np.zeros(len(points), bool)
        point_known[self.tracks] = True
        held[self.point_start:] = ~np.repeat(point_known, 3)
        self.K0, self.full, self.free = K, full, ~held
        self.position = np.cumsum(self.free) - 1
        self.start, self.size = full[self.free], int(self.free.sum())

    def unpack(self, p):
        full = self.full.copy()
        full[self.free] = p
        K = self.K0.copy()
        K[0, 0] = K[1, 1] = full[0]
        if self.n_intrinsic == 3:
            K[0, 2], K[1, 2] = full[1], full[2]
        poses = full[self.view_start:self.point_start].reshape(-1, 6)
        R = Rotation.from_rotvec(poses[:, :3]).as_matrix()
        return K, R, poses[:, 3:], full[self.point_start:].reshape(-1, 3)

    def project(self, p, obs):
        K, R, t, points = self.unpack(p)
        cam = np.einsum("kij,kj->ki", R[obs.view], points[obs.track]) + t[obs.view]
        uv = cam[:, :2] / cam[:, 2:]
        return uv * K[0, 0] + K[:2, 2]

    def columns(self, obs):
        """(k, c) free-parameter columns each sighting depends on (-1: held)."""
        full = np.hstack([np.broadcast_to(np.arange(self.n_intrinsic), (len(obs.view), self.n_intrinsic)),
                          self.view_start + 6 * obs.view[:, None] + np.arange(6),
                          self.point_start + 3 * obs.track[:, None] + np.arange(3)])
        return np.where(self.free[full], self.position[full], -1)


def _intrinsic_std(J, model: _EuclideanModel, sigma2: float) -> np.ndarray:
    """Standard deviations of the intrinsic parameters: Gauss-Newton covariance
    σ² (JᵀJ)⁻¹ reduced to them by the Schur complement of the 3x3 point blocks."""
    n_points = 3 * len(model.tracks)
    Jc, Jp = J[:, :model.size - n_points], J[:, model.size - n_points:]
    V = (Jp.T @ Jp).tocsr()
    base = 3 * np.arange(len(model.tracks))[:, None, None]
    rows, cols = base + np.arange(3)[None, :, None], base + np.arange(3)[None, None, :]
    rows, cols = np.broadcast_arrays(rows, cols)
    blocks = np.asarray(V[rows.ravel(), cols.ravel()]).reshape(-1, 3, 3)
    W = (Jc.T @ Jp).toarray().reshape(Jc.shape[1], -1, 3)
    schur = (Jc.T @ Jc).toarray() - np.einsum("cmi,mij,dmj->cd", W, np.linalg.inv(blocks), W)
    covariance = sigma2 * np.linalg.inv(schur)
    return np.sqrt(np.diag(covariance)[:model.n_intrinsic])
