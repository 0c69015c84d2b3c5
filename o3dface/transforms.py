"""Similarity transforms x -> s R x + t, and their least-squares fit (Umeyama 1991).

Used wherever two frames meet: the generic head onto S1, a model onto its scan, one
reconstruction's cameras onto another's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DegenerateInputError


@dataclass(frozen=True)
class Similarity:
    """x -> scale * R @ x + t; R (3, 3) a rotation, t (3,)."""
    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3)."""
        return self.scale * np.einsum("ij,nj->ni", self.R, np.asarray(points, float)) + self.t

    def compose(self, first: "Similarity") -> "Similarity":
        """The map `self` after `first`."""
        return Similarity(self.scale * first.scale, self.R @ first.R, self.scale * self.R @ first.t + self.t)

    def inverse(self) -> "Similarity":
        return Similarity(1.0 / self.scale, self.R.T, -self.R.T @ self.t / self.scale)

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix."""
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = self.scale * self.R, self.t
        return M

    @staticmethod
    def from_matrix(M: np.ndarray) -> "Similarity":
        A = np.asarray(M, float)[:3, :3]
        scale = float(np.cbrt(np.linalg.det(A)))
        return Similarity(scale, A / scale, np.asarray(M, float)[:3, 3].copy())

    @staticmethod
    def identity() -> "Similarity":
        return Similarity(1.0, np.eye(3), np.zeros(3))

    def as_dict(self) -> dict:
        return {"scale": self.scale, "R": self.R.tolist(), "t": self.t.tolist()}


def fit_similarity(source: np.ndarray, target: np.ndarray, *, with_scale: bool = True,
                   weights: np.ndarray | None = None) -> Similarity:
    """The similarity minimising sum w_i |s R source_i + t - target_i|^2 (Umeyama).

    source, target: (n, 3) corresponding points, n >= 3 and not collinear.
    """
    source, target = np.asarray(source, float), np.asarray(target, float)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise DegenerateInputError(None, f"need two (n, 3) point sets of one shape, got "
                                         f"{source.shape} and {target.shape}")
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    xs, xt = source - mu_s, target - mu_t
    cov = (xt * w[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(cov)
    if len(source) < 3 or S[1] < 1e-12 * max(S[0], 1e-300):
        raise DegenerateInputError(None, "the corresponding points are collinear or too few "
                                         "to fix a rotation")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    var_s = float(w @ (xs ** 2).sum(axis=1))
    scale = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    return Similarity(scale, R, mu_t - scale * R @ mu_s)
