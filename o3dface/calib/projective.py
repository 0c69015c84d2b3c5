"""Projective reconstruction from point tracks (Section 2 of the paper: the start of
the self-calibration): fundamental matrices with RANSAC, projective cameras for all
views in one frame, linear triangulation and a projective bundle adjustment.

All coordinates here are normalised (see `observations.ImageFrame`). The frame is
fixed by the reference view, P_ref = [I | 0] (Hartley & Zisserman, 2nd ed., 9.5).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.linalg
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from ..errors import DegenerateInputError, UnplacedViewError
from .observations import Observations


#: lsmr solved to near machine precision: a few accurate trust-region steps beat many
#: inexact ones (measured: converged in 5 evaluations instead of > 50 on 9 views x
#: 300 points).
LSMR_OPTIONS = {"atol": 1e-10, "btol": 1e-10, "maxiter": 500}


@dataclass(frozen=True)
class ProjectiveParams:
    """Thresholds in pixels. ransac_px: epipolar distance of a RANSAC inlier;
    min_parallax_px: median residual of the best homography a reference pair must
    exceed (below it the two views are nearly the same or the points coplanar);
    min_common: tracks two views must share; outlier_px: reprojection error beyond
    which a sighting is dropped; bundle_iterations: function evaluations of the
    projective bundle adjustment (0, the default, skips it: the Euclidean bundle
    adjustment that ends the calibration reaches the same focal length to 0.001 % on
    the sample and ict:2 with or without it, and with tracks over most views it costs
    more than the rest of the calibration); seed: RANSAC's random seed."""
    ransac_px: float = 2.0
    ransac_confidence: float = 0.999
    min_parallax_px: float = 1.0
    full_parallax_px: float = 10.0
    min_common: int = 8
    outlier_px: float = 5.0
    bundle_iterations: int = 0
    seed: int = 0


@dataclass(frozen=True)
class ProjectiveReconstruction:
    """P (n,3,4) cameras with P[reference_pair[0]] = [I | 0]; X (m,4) unit homogeneous
    points (NaN where a track has < 2 inlier sightings); inliers (k,) bool per sighting;
    rmse: reprojection RMSE of the inliers (normalised units)."""
    P: np.ndarray
    X: np.ndarray
    inliers: np.ndarray
    reference_pair: tuple[int, int]
    rmse: float


def reconstruct_projective(obs: Observations, unit_px: float,
                           params: ProjectiveParams = ProjectiveParams()) -> ProjectiveReconstruction:
    """Cameras and points up to a 4x4 projective transform from normalised sightings.

    unit_px: pixels per normalised unit (thresholds are given in pixels). Raises
    `DegenerateInputError` when no two views share enough non-collinear points with
    parallax."""
    a, b, F, common = select_reference_pair(obs, unit_px, params)
    P = np.full((obs.n_views, 3, 4), np.nan)
    P[a], P[b] = np.eye(3, 4), cameras_from_fundamental(F)
    ok = np.isin(obs.view, [a, b]) & np.isin(obs.track, common)
    X = triangulate(P, obs.select(ok), obs.n_tracks)
    while not np.isfinite(P[:, 0, 0]).all():
        view = _next_view(obs, P, X)
        seen = (obs.view == view) & np.isfinite(X[obs.track, 0])
        if seen.sum() < 6:
            raise UnplacedViewError(int(view), "shares fewer than 6 reconstructed points with the other views")
        P[view] = resect(X[obs.track[seen]], obs.xy[seen], params.ransac_px / unit_px, params.seed)
        X = triangulate(P, obs.select(np.isfinite(P[obs.view, 0, 0])), obs.n_tracks)
    X, inliers = triangulate_robust(P, obs, params.outlier_px / unit_px)
    if params.bundle_iterations:
        P, X = bundle_projective(P, X, obs.select(inliers), a, params.bundle_iterations)
    errors = reprojection_errors(P, X, obs)
    inliers = errors < params.outlier_px / unit_px
    return ProjectiveReconstruction(P, X, inliers, (a, b), float(np.sqrt(np.mean(errors[inliers] ** 2))))


def select_reference_pair(obs: Observations, unit_px: float, params: ProjectiveParams):
    """The pair of views with the best RANSAC inlier count weighted by parallax (full
    weight from `full_parallax_px` on: a wide baseline triangulates better).

    Returns (a, b, F (3,3) with x_b^T F x_a = 0, inlier tracks (c,) int). A pair's
    score is at most its count of common points, so the pairs are tried from the most
    shared points down and the search stops below the best score so far (of equal
    scores, the first pair in (a, b) order wins)."""
    best, reasons = None, set()
    seen = coo_matrix((np.ones(len(obs.view)), (obs.view, obs.track)), shape=(obs.n_views, obs.n_tracks)).tocsr()
    shared = (seen @ seen.T).toarray()
    for a, b in sorted(itertools.combinations(range(obs.n_views), 2), key=lambda pair: -shared[pair]):
        if best is not None and shared[a, b] < best[0]:
            break
        common, xa, xb = common_tracks(obs, a, b)
        if len(common) < params.min_common:
            reasons.add(f"fewer than {params.min_common} points common to two views")
        elif _collinear(xa) or _collinear(xb):
            reasons.add("the points are collinear")
        elif (parallax := homography_parallax(xa, xb)) * unit_px < params.min_parallax_px:
            reasons.add("no two views differ by more than a homography (rotation too small, "
                        "views nearly the same, or coplanar points)")
        else:
            try:
                F, inl = fundamental_ransac(xa, xb, params.ransac_px / unit_px,
                                            params.ransac_confidence, params.seed)
            except DegenerateInputError as error:
                reasons.add(error.problem)
                continue
            if inl.sum() < params.min_common:
                reasons.add(f"fewer than {params.min_common} points agree with one fundamental matrix")
                continue
            score = inl.sum() * min(parallax * unit_px / params.full_parallax_px, 1.0)
            if best is None or score > best[0] or (score == best[0] and (a, b) < best[1:3]):
                best = (score, a, b, F, inl, common)
    if best is None:
        raise DegenerateInputError("observations", "; ".join(sorted(reasons)) or "no views")
    _, a, b, F, inl, common = best
    return a, b, F, common[inl]


def common_tracks(obs: Observations, a: int, b: int):
    """Tracks seen in views a and b: (c,) track ids and their (c,2) coordinates in each."""
    in_a, in_b = obs.view == a, obs.view == b
    common, ia, ib = np.intersect1d(obs.track[in_a], obs.track[in_b], return_indices=True)
    return common, obs.xy[in_a][ia], obs.xy[in_b][ib]


def fundamental_8point(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Hartley's normalised 8-point F (rank 2, unit norm) with x2^T F x1 = 0; x1, x2 (c,2)."""
    T1, T2 = _hartley(x1), _hartley(x2)
    h1, h2 = _homog(x1) @ T1.T, _homog(x2) @ T2.T
    A = np.einsum("ni,nj->nij", h2, h1).reshape(len(x1), 9)
    F = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 3)
    U, s, Vt = np.linalg.svd(F)
    F = T2.T @ (U @ np.diag([s[0], s[1], 0.0]) @ Vt) @ T1
    return F / np.linalg.norm(F)


def fundamental_ransac(x1, x2, threshold: float, confidence: float = 0.999, seed: int = 0):
    """Robust F: OpenCV's RANSAC (`cv2.findFundamentalMat`, 7-point samples) picks the
    inliers, then `fundamental_8point` refits on them. threshold in the coordinates'
    units (epipolar distance). Returns (F (3,3), inliers (c,) bool)."""
    cv2.setRNGSeed(seed)
    _, mask = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, threshold, confidence)
    inliers = np.ones(len(x1), bool) if mask is None else mask.ravel().astype(bool)
    if inliers.sum() < 8:
        raise DegenerateInputError("observations", "fewer than 8 points agree with one "
                                                   "fundamental matrix")
    return fundamental_8point(x1[inliers], x2[inliers]), inliers


def homography_parallax(x1: np.ndarray, x2: np.ndarray) -> float:
    """Median transfer residual (coordinates' units) of the best homography x1 -> x2:
    the image motion a homography cannot explain, i.e. the parallax."""
    H, _ = cv2.findHomography(x1, x2, cv2.LMEDS)
    if H is None:
        return np.inf
    mapped = _homog(x1) @ H.T
    return float(np.median(np.linalg.norm(mapped[:, :2] / mapped[:, 2:] - x2, axis=1)))


def cameras_from_fundamental(F: np.ndarray) -> np.ndarray:
    """The second canonical camera [[e']_x F | e'] of F, the first being [I | 0] (HZ 9.14)."""
    e2 = np.linalg.svd(F.T)[2][-1]
    ex = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    P = np.hstack([ex @ F, e2[:, None]])
    return P / np.linalg.norm(P)


def triangulate(P: np.ndarray, obs: Observations, n_tracks: int) -> np.ndarray:
    """Linear (DLT) triangulation of every track at once: (n_tracks, 4) unit homogeneous
    points, NaN for tracks with < 2 sightings. P (n,3,4); obs normalised."""
    Pv = P[obs.view]
    rows = np.concatenate([obs.xy[:, :1] * Pv[:, 2] - Pv[:, 0], obs.xy[:, 1:] * Pv[:, 2] - Pv[:, 1]])
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    track = np.concatenate([obs.track, obs.track])
    A = np.empty((n_tracks, 4, 4))
    for i, j in zip(*np.triu_indices(4)):  # the symmetric sums by track, one entry at a time
        A[:, i, j] = A[:, j, i] = np.bincount(track, rows[:, i] * rows[:, j], minlength=n_tracks)
    X = np.linalg.eigh(A)[1][..., 0]
    X[np.bincount(obs.track, minlength=n_tracks) < 2] = np.nan
    return X


def triangulate_robust(P: np.ndarray, obs: Observations, threshold: float, rounds: int = 4):
    """`triangulate`, then per round each track's worst sighting is dropped if its
    reprojection error exceeds `threshold`, and the tracks retriangulated (an outlier
    drags a linear triangulation, so the worst goes first). Returns (X (m,4), inliers (k,))."""
    inliers = np.ones(len(obs.view), bool)
    for _ in range(rounds):
        X = triangulate(P, obs.select(inliers), obs.n_tracks)
        errors = np.where(inliers, reprojection_errors(P, X, obs), -1.0)
        order = np.lexsort((-errors, obs.track))
        first = order[np.r_[True, obs.track[order][1:] != obs.track[order][:-1]]]
        worst = first[errors[first] > threshold]
        if not len(worst):
            break
        inliers[worst] = False
    return triangulate(P, obs.select(inliers), obs.n_tracks), inliers


def resect(X: np.ndarray, x: np.ndarray, threshold: float, seed: int = 0,
           iterations: int = 200) -> np.ndarray:
    """Camera (3,4) from (c,4) homogeneous points and (c,2) images by RANSAC over
    6-point DLT samples (all samples solved at once), refit on the inliers, then the
    reprojection error minimised (Huber loss beyond `threshold`). The DLT minimises an
    algebraic error that weighs points by their homogeneous scale, which a projective
    frame leaves arbitrary: measured on the sample under the photo preset, views resected
    from the DLT alone were 4.6 px off (median) next to the reference pair and worse down
    the chain, until no focal length put the points in front of the cameras; refined,
    0.2-0.3 px in every view."""
    rng = np.random.default_rng(seed)
    rows = _resection_rows(X / np.linalg.norm(X, axis=1, keepdims=True), x)
    samples = np.stack([rng.choice(len(X), 6, replace=False) for _ in range(iterations)])
    pairs = np.concatenate([2 * samples, 2 * samples + 1], axis=1)
    A = np.einsum("tki,tkj->tij", rows[pairs], rows[pairs])
    candidates = np.linalg.eigh(A)[1][..., 0].reshape(iterations, 3, 4)
    errors = _project_errors(candidates, X, x)
    inliers = errors[np.argmax((errors < threshold).sum(axis=1))] < threshold
    if inliers.sum() < 6:
        inliers[:] = True
    keep = np.repeat(np.flatnonzero(inliers) * 2, 2) + np.tile([0, 1], inliers.sum())
    P = np.linalg.svd(rows[keep], full_matrices=False)[2][-1].reshape(3, 4)
    return _refine_camera(P / np.linalg.norm(P), X, x, threshold)


def _refine_camera(P: np.ndarray, X: np.ndarray, x: np.ndarray, threshold: float) -> np.ndarray:
    """P (3,4) moved to minimise the Huber-robust (scale `threshold`) reprojection error of
    the points X (c,4) seen at x (c,2); unit norm."""
    def residuals(p):
        projected = X @ p.reshape(3, 4).T
        return (projected[:, :2] / projected[:, 2:] - x).ravel()

    def jacobian(p):  # ∂(u, v)/∂P: u = P₀·X / P₂·X, v = P₁·X / P₂·X
        projected = X @ p.reshape(3, 4).T
        w = projected[:, 2:]
        J = np.zeros((len(X), 2, 3, 4))
        J[:, 0, 0], J[:, 1, 1] = X / w, X / w
        J[:, :, 2] = -(projected[:, :2] / w ** 2)[:, :, None] * X[:, None, :]
        return J.reshape(2 * len(X), 12)

    refined = least_squares(residuals, P.ravel(), jac=jacobian, loss="huber", f_scale=threshold, method="trf",
                            max_nfev=50).x
    return refined.reshape(3, 4) / np.linalg.norm(refined)


def reprojection_errors(P: np.ndarray, X: np.ndarray, obs: Observations) -> np.ndarray:
    """(k,) distance between each sighting and its point's projection (inf if unknown)."""
    proj = np.einsum("kij,kj->ki", P[obs.view], X[obs.track])
    err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - obs.xy, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def bundle_projective(P: np.ndarray, X: np.ndarray, obs: Observations, reference: int,
                      max_evaluations: int = 100):
    """Projective bundle adjustment: minimise the reprojection error over cameras and
    points (scipy least_squares, sparse Jacobian). Gauge fixed: P[reference] is held at
    [I | 0]; cameras and points move in the tangent space of their unit sphere (no scale
    freedom); four anchor points keep their ratio w/|x| (the 4 remaining dof of the
    projective frame). Returns refined (P, X)."""
    views = np.flatnonzero(np.isfinite(P[:, 0, 0]) & (np.arange(len(P)) != reference))
    tracks = np.flatnonzero(np.isfinite(X[:, 0]))
    obs = obs.select(np.isin(obs.track, tracks) & np.isfinite(P[obs.view, 0, 0]))
    model = _ProjectiveModel(P, X, views, tracks)
    S = jacobian_sparsity(np.hstack(model.columns(obs)), model.size)
    fun = lambda p: (model.project(p, obs) - obs.xy).ravel()
    result = least_squares(fun, np.zeros(model.size), jac_sparsity=S, method="trf",
                           x_scale="jac", max_nfev=max_evaluations, xtol=1e-10, ftol=1e-10,
                           tr_options=LSMR_OPTIONS)
    return model.unpack(result.x)


class _ProjectiveModel:
    """Minimal parameters of cameras and points around a starting reconstruction."""

    def __init__(self, P, X, views, tracks):
        self.P0, self.X0, self.views, self.tracks = P / _norm(P, (1, 2)), X.copy(), views, tracks
        self.cam_basis = np.linalg.svd(self.P0[views].reshape(-1, 1, 12))[2][:, 1:]
        anchors = tracks[scipy.linalg.qr(X[tracks].T, pivoting=True)[2][:4]]
        self.anchor = np.isin(tracks, anchors)
        self.point_basis = np.linalg.svd(X[tracks][:, None, :])[2][:, 1:]
        x3 = X[tracks, :3]
        self.rho = X[tracks, 3] / np.linalg.norm(x3, axis=1)
        self.dir0 = x3 / np.linalg.norm(x3, axis=1, keepdims=True)
        self.dir_basis = np.linalg.svd(self.dir0[:, None, :])[2][:, 1:]
        self.n_cam = 11 * len(views)
        self.point_dof = np.where(self.anchor, 2, 3)
        self.point_start = self.n_cam + np.concatenate([[0], np.cumsum(self.point_dof)[:-1]])
        self.size = self.n_cam + int(self.point_dof.sum())

    def unpack(self, p):
        P = self.P0.copy()
        P[self.views] = (self.P0[self.views].reshape(-1, 12) + np.einsum(
            "vk,vkj->vj", p[:self.n_cam].reshape(-1, 11), self.cam_basis)).reshape(-1, 3, 4)
        P[self.views] /= _norm(P[self.views], (1, 2))
        q = np.zeros((len(self.tracks), 3))
        idx = self.point_start[:, None] + np.arange(3)
        q[:, :2] = p[idx[:, :2]]
        q[~self.anchor, 2] = p[idx[~self.anchor, 2]]
        free = self.X0[self.tracks] + np.einsum("tk,tkj->tj", q, self.point_basis)
        direction = self.dir0 + np.einsum("tk,tkj->tj", q[:, :2], self.dir_basis)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        anchored = np.hstack([direction, self.rho[:, None]])
        pts = np.where(self.anchor[:, None], anchored, free)
        X = self.X0.copy()
        X[self.tracks] = pts / np.linalg.norm(pts, axis=1, keepdims=True)
        return P, X

    def project(self, p, obs):
        P, X = self.unpack(p)
        proj = np.einsum("kij,kj->ki", P[obs.view], X[obs.track])
        return proj[:, :2] / proj[:, 2:]

    def columns(self, obs):
        """Per sighting: (k,11) camera columns and (k,3) point columns (-1: none)."""
        view_slot = np.full(len(self.P0), -1)
        view_slot[self.views] = np.arange(len(self.views))
        slot = view_slot[obs.view]
        col_view = np.where(slot[:, None] >= 0, 11 * slot[:, None] + np.arange(11), -1)
        track_slot = np.searchsorted(self.tracks, obs.track)
        col_track = self.point_start[track_slot][:, None] + np.arange(3)
        col_track[self.anchor[track_slot], 2] = -1
        return col_view, col_track


def jacobian_sparsity(columns: np.ndarray, size: int) -> coo_matrix:
    """(2k, size) 0/1 pattern: rows 2o and 2o+1 (the x, y residuals of sighting o)
    depend on the parameters `columns[o]` (k, c) int, -1 meaning none."""
    sighting, slot = np.nonzero(columns >= 0)
    cols = columns[sighting, slot]
    rows = np.concatenate([2 * sighting, 2 * sighting + 1])
    return coo_matrix((np.ones(len(rows), np.int8), (rows, np.concatenate([cols, cols]))),
                      shape=(2 * len(columns), size))


def _next_view(obs: Observations, P: np.ndarray, X: np.ndarray) -> int:
    """The unregistered view that sees most reconstructed points."""
    known = np.isfinite(X[obs.track, 0])
    counts = np.bincount(obs.view[known], minlength=len(P)).astype(float)
    counts[np.isfinite(P[:, 0, 0])] = -1
    return int(np.argmax(counts))


def _resection_rows(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(2c, 12) DLT rows of P from X (c,4) and x (c,2), interleaved per point."""
    zero = np.zeros_like(X)
    r1 = np.hstack([zero, -X, x[:, 1:] * X])
    r2 = np.hstack([X, zero, -x[:, :1] * X])
    return np.stack([r1, r2], axis=1).reshape(-1, 12)


def _project_errors(P: np.ndarray, X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(t, c) image distances for t cameras P (t,3,4)."""
    proj = (P.reshape(-1, 4) @ X.T).reshape(len(P), 3, len(X))  # one matrix product for every camera
    err = np.hypot(proj[:, 0] / proj[:, 2] - x[:, 0], proj[:, 1] / proj[:, 2] - x[:, 1])
    return np.where(np.isfinite(err), err, np.inf)


def _collinear(x: np.ndarray, tolerance: float = 1e-3) -> bool:
    s = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    return bool(s[1] <= tolerance * s[0])


def _hartley(x: np.ndarray) -> np.ndarray:
    c = x.mean(axis=0)
    s = np.sqrt(2) / np.mean(np.linalg.norm(x - c, axis=1))
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])


def _homog(x: np.ndarray) -> np.ndarray:
    return np.hstack([x, np.ones((len(x), 1))])


def _norm(A: np.ndarray, axes) -> np.ndarray:
    return np.sqrt(np.sum(A**2, axis=axes, keepdims=True))
