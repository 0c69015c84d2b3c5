"""Euclidean bundle adjustment with one camera shared by all views (the end of the
self-calibration, Section 2 of the paper, our reading): refine the focal length
(and, if asked, the principal point), every pose and every point by minimising the
reprojection error.

Levenberg-Marquardt with the analytic Jacobian of the pinhole projection (through a
radial lens distortion k1, k2 when asked: `radial_terms`), solved by
the Schur complement of the points' 3x3 blocks (the reduced system has one row per
camera parameter: at most 5 + 6 x views), poses updated on the rotation manifold
(R <- exp([dω]x) R). Measured on the sample (1,500 tracks, 9 views): the same minimum
as scipy's sparse `least_squares` with finite differences (the same focal length to
1e-4 %), the calibration's three adjustments in 0.8 s where that took 4.5 s. A sighting
touches the intrinsics, one view's pose and one point, so the normal equations are
assembled a view at a time, never as a (sightings x all camera parameters) matrix, and
the Schur complement a group of points at a time, the points first and last seen by the
same views (a track's views are consecutive: a few hundred groups at 33 views), each group
one matrix product: the adjustment over all 5,500 tracks of the sample at 9 views (23,600
sightings) in 1.2 s of CPU against 2.1-2.9 s with the dense assembly; a step's Schur
complement over all 6,300 tracks at 9 views (28,400 sightings) in 4.3 ms and over all
11,600 at 33 views (167,000) in 45 ms, against 8.2 and 207 ms summed a pair of views at
a time (grouped by the exact set of views instead, 4,081 groups of the photo-like
capture's 33 views took 283 ms, the bands 40).

Gauge: the reference view's pose is held (R = I, t = 0 in the frame of
`selfcalib.to_reference_frame`), and the scale by holding the largest translation
component of the view farthest from it. Coordinates are normalised
(`observations.ImageFrame`); errors are reported in pixels through `unit_px`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from ..lens import bend
from .observations import Observations


@dataclass(frozen=True)
class BundleParams:
    """free_principal_point: estimate it (else held at the image centre, the a priori
    assumption); radial_terms: 0 (a pinhole), 1 (k1) or 2 (k1, k2) of a radial lens
    distortion estimated with the rest (OpenCV's model on normalised coordinates,
    `distortion` holds the start); hold_focal: keep the focal length as given (known from the user or
    chosen by a sweep; its standard deviation is then NaN); max_evaluations: Levenberg-Marquardt steps tried; tolerance: stop
    when a step lowers the cost by less than this fraction. From a self-calibration 13 %
    off (the sample under the photo preset), the cost falls slowly along the focal-depth
    valley: 170 steps took it to 1.2 %, where 50 left it several per cent off."""
    free_principal_point: bool = False
    radial_terms: int = 0
    hold_focal: bool = False
    max_evaluations: int = 200
    tolerance: float = 1e-10


@dataclass(frozen=True)
class BundleResult:
    """K (3,3), R (n,3,3), t (n,3), points (m,3) (NaN where unknown), normalised units;
    errors (k,) pixels per sighting; rmse pixels; intrinsic_std_px: standard deviation
    of (f, x0, y0) in pixels from the Gauss-Newton covariance (NaN if held); distortion:
    (k1, k2) of the radial distortion (zeros for a pinhole) and their standard deviations
    (NaN where not estimated)."""
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    errors: np.ndarray
    rmse: float
    intrinsic_std_px: np.ndarray
    evaluations: int
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(2))
    distortion_std: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))


def bundle_adjust(K, R, t, points, obs: Observations, reference: int, unit_px: float,
                  params: BundleParams = BundleParams(), distortion=(0.0, 0.0)) -> BundleResult:
    """Refine a shared K, poses and points against normalised sightings `obs`.

    K (3,3) with zero skew and unit aspect; R (n,3,3); t (n,3); points (m,3), NaN rows
    and their sightings are ignored; distortion (k1, k2): the lens's radial distortion,
    held unless `params.radial_terms` frees it. Returns the refined calibration."""
    obs = obs.select(np.isfinite(points[obs.track, 0]))
    state = _State(K.copy(), R.copy(), t.copy(), points.copy(), np.array(distortion, float))
    free = _free_columns(len(R), reference, t, _Intrinsics(params.free_principal_point, params.radial_terms),
                         params.hold_focal)
    residual = state.residuals(obs)
    cost, damping, steps = float(residual @ residual), 1e-3, 0
    sightings = _Sightings(obs, len(R), len(points))
    system = _NormalEquations(state, obs, residual, free, sightings)  # always linearised at `state`
    for steps in range(1, params.max_evaluations + 1):
        trial = state.moved(*system.solve(damping), free)
        trial_residual = trial.residuals(obs)
        trial_cost = float(trial_residual @ trial_residual)
        if trial_cost < cost:
            converged = cost - trial_cost < params.tolerance * cost
            state, residual, cost, damping = trial, trial_residual, trial_cost, max(damping / 10, 1e-12)
            system = _NormalEquations(state, obs, residual, free, sightings)
            if converged:
                break
        else:
            damping *= 10
            if damping > 1e8:
                break
    errors = np.linalg.norm(residual.reshape(-1, 2), axis=1) * unit_px
    sigma2 = cost / max(len(residual) - len(free.index) - 3 * len(np.unique(obs.track)), 1)
    std, distortion_std, n = np.full(3, np.nan), np.full(2, np.nan), free.intrinsics
    intrinsic_std = system.intrinsic_std(sigma2)
    std[:n.n_matrix], distortion_std[:n.radial_terms] = intrinsic_std[:n.n_matrix] * unit_px, intrinsic_std[n.n_matrix:]
    known = np.zeros(len(points), bool)
    known[obs.track] = True
    out_points = np.where(known[:, None], state.points, np.nan)
    return BundleResult(state.K, state.R, state.t, out_points, errors,
                        float(np.sqrt(np.mean(errors**2))), std, steps, state.k, distortion_std)


@dataclass
class _State:
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    k: np.ndarray  # (k1, k2) radial distortion

    def camera(self, obs: Observations) -> np.ndarray:
        """(k, 3) camera coordinates Y = R X + t of every sighting's point."""
        return np.einsum("kij,kj->ki", self.R[obs.view], self.points[obs.track]) + self.t[obs.view]

    def residuals(self, obs: Observations) -> np.ndarray:
        """(2k,) projection minus sighting, normalised units."""
        Y = self.camera(obs)
        uv = Y[:, :2] / Y[:, 2:]
        return (uv * (self.K[0, 0] * bend(uv, self.k))[:, None] + self.K[:2, 2] - obs.xy).ravel()


    def moved(self, camera_step: np.ndarray, point_step: np.ndarray, free: "_Columns") -> "_State":
        """The state after a step: camera_step over the free camera columns, point_step (m, 3)."""
        full = np.zeros(free.n_total)
        full[free.index] = camera_step
        K, k, n = self.K.copy(), self.k.copy(), free.intrinsics
        K[0, 0] = K[1, 1] = K[0, 0] + full[0]
        K[:2, 2] += full[1:n.n_matrix] if n.n_matrix == 3 else 0.0
        k[:n.radial_terms] += full[n.n_matrix:n.count]
        poses = full[n.count:].reshape(-1, 6)
        R = Rotation.from_rotvec(poses[:, :3]).as_matrix() @ self.R
        return _State(K, R, self.t + poses[:, 3:], self.points + point_step, k)


class _Intrinsics(NamedTuple):
    """The shared camera columns: f, then x0, y0 when the principal point is free, then
    the radial terms."""
    principal_point: bool
    radial_terms: int

    @property
    def n_matrix(self) -> int:
        return 3 if self.principal_point else 1

    @property
    def count(self) -> int:
        return self.n_matrix + self.radial_terms


class _Columns:
    """The camera parameters [intrinsics] [dω, dt per view]: which are free (the
    reference pose and the scale component are held)."""

    def __init__(self, n_views: int, intrinsics: _Intrinsics, held: np.ndarray):
        self.intrinsics, self.n_intrinsic = intrinsics, intrinsics.count
        self.n_total = self.n_intrinsic + 6 * n_views
        self.index = np.setdiff1d(np.arange(self.n_total), held)


def _free_columns(n_views: int, reference: int, t: np.ndarray, intrinsics: _Intrinsics, hold_focal: bool) -> _Columns:
    scale_view = int(np.argmax(np.abs(t).max(axis=1)))
    start = intrinsics.count + 6 * np.arange(n_views)
    held = np.concatenate([[0] if hold_focal else [], start[reference] + np.arange(6),
                           [start[scale_view] + 3 + int(np.argmax(np.abs(t[scale_view])))]]).astype(int)
    return _Columns(n_views, intrinsics, held)


class _Group(NamedTuple):
    """Points first and last seen by the same views: their sightings (indices), the
    points, each sighting's point (0..G-1) and view (0..L-1) in the group, the first view
    and the count of views L."""
    sightings: np.ndarray
    points: np.ndarray
    rank: np.ndarray
    offset: np.ndarray
    first: int
    views: int


class _Sightings:
    """The sightings grouped by view (`by_view`, for the camera blocks) and by point
    (`by_point`: a point's sightings together), and the points in groups by the first and
    last views that see them (`groups`, see `_Group`). A point
    is seen once a view and a track's views are mostly consecutive, so the layout is
    nearly full and a few hundred groups hold every point even at 33 views."""

    def __init__(self, obs: Observations, n_views: int, n_points: int):
        self.n_views, self.n_points = n_views, n_points
        self.view_order = np.lexsort((obs.track, obs.view))
        self.by_view = np.split(self.view_order, np.searchsorted(obs.view[self.view_order], np.arange(1, n_views)))
        self.view_starts, self.views_seen = _runs(obs.view[self.view_order])
        first, last = np.full(n_points, n_views), np.full(n_points, -1)
        np.minimum.at(first, obs.track, obs.view)
        np.maximum.at(last, obs.track, obs.view)
        self.by_point = np.lexsort((obs.view, obs.track, last[obs.track], first[obs.track]))
        track, view = obs.track[self.by_point], obs.view[self.by_point]
        self.point_starts, self.points_seen = _runs(track)
        band = first[track] * n_views + last[track]
        group_starts, _ = _runs(band)
        self.groups = []
        for a, b in zip(group_starts, [*group_starts[1:], len(track)]):
            points, rank = np.unique(track[a:b], return_inverse=True)
            low = first[points[0]]
            self.groups.append(_Group(self.by_point[a:b], points, rank.ravel(), view[a:b] - low, int(low),
                                      int(last[points[0]] - low + 1)))

    def sum_by_point(self, values: np.ndarray) -> np.ndarray:
        """(n_points, ...) sums of the sightings' (k, ...) `values` by point."""
        return self._sum(values, self.by_point, self.point_starts, self.points_seen, self.n_points)

    def sum_by_view(self, values: np.ndarray) -> np.ndarray:
        """(n_views, ...) sums of the sightings' (k, ...) `values` by view."""
        return self._sum(values, self.view_order, self.view_starts, self.views_seen, self.n_views)

    @staticmethod
    def _sum(values, order, starts, seen, n) -> np.ndarray:
        out = np.zeros((n,) + values.shape[1:])
        if len(order):
            out[seen] = np.add.reduceat(values[order], starts, axis=0)
        return out


class _NormalEquations:
    """JᵀJ and Jᵀr split into camera (c) and point (p) parts: U = Jcᵀ Jc (c, c), V = Jpᵀ
    Jp as (m, 3, 3) blocks, gc, gp, and W = Jcᵀ Jp kept as one (3, q) block a sighting
    (q: the intrinsics and its view's six pose columns), also laid out by group of points
    (`grouped_B`, see `_Sightings`) for the Schur complement, whose cost then grows with
    the sightings and the views' overlap, not with sightings x views."""

    def __init__(self, state: _State, obs: Observations, residual: np.ndarray, free: _Columns,
                 sightings: _Sightings):
        Y, R = state.camera(obs), state.R  # R: (n, 3, 3) per view
        f, z = state.K[0, 0], Y[:, 2]
        k = len(z)
        uv = Y[:, :2] / z[:, None]
        dY = np.zeros((k, 2, 3))                           # ∂uv/∂Y = 1 / z [[1, 0, -u], [0, 1, -v]]
        dY[:, 0, 0] = dY[:, 1, 1] = 1 / z
        dY[:, :, 2] = -uv / z[:, None]
        factor, r2 = bend(uv, state.k), np.einsum("ki,ki->k", uv, uv)
        # ∂p/∂uv = f (factor I + 2 (k1 + 2 k2 r²) uv uvᵀ); a pinhole: f I
        slope = 2 * (state.k[0] + 2 * state.k[1] * r2)
        dY = f * (factor[:, None, None] * dY + (slope[:, None] * uv)[:, :, None] * np.einsum("ki,kij->kj", uv, dY)[:, None, :])
        RX = Y - state.t[obs.view]
        intrinsic = [(factor[:, None] * uv)[:, :, None]]   # ∂p/∂f
        if free.intrinsics.principal_point:
            intrinsic.append(np.broadcast_to(np.eye(2), (k, 2, 2)))  # ∂p/∂(x0, y0)
        for power in range(1, free.intrinsics.radial_terms + 1):  # ∂p/∂k1 = f r² uv, ∂p/∂k2 = f r⁴ uv
            intrinsic.append((f * r2 ** power)[:, None, None] * uv[:, :, None])
        pose = np.concatenate([np.cross(RX[:, None, :], dY), dY], axis=2)  # ∂p/∂(dω, dt): ∂Y/∂dω = -[R X]x
        values = np.concatenate([*intrinsic, pose], axis=2)  # (k, 2, q)
        # each view's q columns among all camera parameters (the intrinsics are shared)
        self.columns = np.concatenate([np.broadcast_to(np.arange(free.n_intrinsic), (len(R), free.n_intrinsic)),
                                       free.n_intrinsic + 6 * np.arange(len(R))[:, None] + np.arange(6)], axis=1)
        r = residual.reshape(-1, 2)
        U, gc = np.zeros((free.n_total, free.n_total)), np.zeros(free.n_total)
        for columns, in_view in zip(self.columns, sightings.by_view):  # one matrix product a view
            J = values[in_view].reshape(-1, values.shape[2])  # (2 k_v, q)
            U[np.ix_(columns, columns)] += J.T @ J
            gc[columns] += J.T @ r[in_view].ravel()
        self.U, self.gc = U[np.ix_(free.index, free.index)], gc[free.index]
        Jp = np.empty_like(dY)                             # (k, 2, 3) = ∂p/∂Y R, one matrix product a view
        for rotation, in_view in zip(R, sightings.by_view):
            Jp[in_view] = (dY[in_view].reshape(-1, 3) @ rotation).reshape(-1, 2, 3)
        self.B = np.swapaxes(Jp, 1, 2) @ values            # (k, 3, q): W's block of each sighting, transposed
        q = self.B.shape[2]
        self.grouped_B = []  # (G, 3, L q) a group: its points' blocks in its views' columns, zero where unseen
        for group in sightings.groups:
            layout = np.zeros((len(group.points), 3, group.views, q))
            layout[group.rank, :, group.offset] = self.B[group.sightings]
            self.grouped_B.append(layout.reshape(len(group.points), 3, group.views * q))
        # JpᵀJp and Jpᵀr as sums over the two image rows (numpy's stacked 3 x 2 products are slower)
        self.V = sightings.sum_by_point(Jp[:, 0, :, None] * Jp[:, 0, None, :] + Jp[:, 1, :, None] * Jp[:, 1, None, :])
        self.gp = sightings.sum_by_point(Jp[:, 0] * r[:, :1] + Jp[:, 1] * r[:, 1:])
        self.obs, self.free, self.sightings = obs, free, sightings

    def solve(self, damping: float) -> tuple[np.ndarray, np.ndarray]:
        """Levenberg-Marquardt step (camera (c,), points (m, 3)) for the damping λ:
        (JᵀJ + λ diag JᵀJ) δ = -Jᵀr by the Schur complement of the point blocks. A point
        block near singular at a small damping (a point the sightings barely place) can
        overflow into a step of NaN: its cost is NaN, the step is refused and the damping
        raised, so the overflow is not reported."""
        U = self.U + damping * np.diag(np.diag(self.U))
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            return self._step(U, _block_inverse(self.V + damping * self.V * np.eye(3)))

    def _step(self, U: np.ndarray, V_inv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        S, VB = self._schur(U, V_inv)
        WVi_gp = np.zeros(self.free.n_total)
        np.add.at(WVi_gp, self.columns, self.sightings.sum_by_view(np.einsum("kiq,ki->kq", VB, self.gp[self.obs.track])))
        WVi_gp = WVi_gp[self.free.index]
        camera = -np.linalg.solve(S, self.gc - WVi_gp)
        full = np.zeros(self.free.n_total)
        full[self.free.index] = camera
        Wt_camera = self.sightings.sum_by_point(np.einsum("kiq,kq->ki", self.B, full[self.columns[self.obs.view]]))
        points = -np.einsum("mij,mj->mi", V_inv, self.gp + Wt_camera)
        return camera, points

    def intrinsic_std(self, sigma2: float) -> np.ndarray:
        """Standard deviations of the intrinsic columns (f, [x0, y0], [k1, k2]; NaN where
        held): the Gauss-Newton covariance σ² (JᵀJ)⁻¹ reduced to the cameras by the Schur
        complement of the point blocks."""
        free = self.free.index[self.free.index < self.free.n_intrinsic]
        std = np.full(self.free.n_intrinsic, np.nan)
        try:
            covariance = sigma2 * np.linalg.inv(self._schur(self.U, _block_inverse(self.V))[0])
        except np.linalg.LinAlgError:  # a direction the sightings leave free: undetermined
            std[free] = np.inf
            return std
        std[free] = np.sqrt(np.abs(np.diag(covariance)[:len(free)]))
        return std

    def _schur(self, U: np.ndarray, V_inv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """U - Σ_points W V⁻¹ Wᵀ, and V⁻¹ Wᵀ per sighting (k, 3, q). The points seen by
        the same views, G of them over L views, give every pair of those views' blocks
        in one matrix product of (3G, L q) matrices."""
        n, q = self.columns.shape
        blocks = np.zeros((n * q, n * q))
        for group, B in zip(self.sightings.groups, self.grouped_B):
            width = group.views * q
            VB = (V_inv[group.points] @ B).reshape(-1, width)
            band = slice(group.first * q, group.first * q + width)
            blocks[band, band] += VB.T @ B.reshape(-1, width)
        full = np.zeros((self.free.n_total, self.free.n_total))
        columns = self.columns.ravel()
        np.add.at(full, (columns[:, None], columns[None, :]), blocks)  # the views' intrinsic columns are one
        return U - full[np.ix_(self.free.index, self.free.index)], V_inv[self.obs.track] @ self.B


def _runs(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The start of each run of equal `values` (sorted) and its value."""
    starts = np.flatnonzero(np.r_[True, values[1:] != values[:-1]]) if len(values) else np.zeros(0, np.int64)
    return starts, values[starts]


def _block_inverse(blocks: np.ndarray) -> np.ndarray:
    """(m, 3, 3) inverses; a block of a point no sighting reaches stays zero."""
    empty = np.abs(blocks).sum(axis=(1, 2)) == 0
    safe = np.where(empty[:, None, None], np.eye(3), blocks)
    return np.where(empty[:, None, None], 0.0, np.linalg.inv(safe))
