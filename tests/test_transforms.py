"""Similarity fitting recovers known transforms and refuses degenerate point sets."""
import numpy as np
import pytest

from o3dface.errors import DegenerateInputError
from o3dface.transforms import Similarity, fit_similarity


def random_similarity(rng) -> Similarity:
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return Similarity(float(rng.uniform(0.5, 3)), Q * np.sign(np.linalg.det(Q)), rng.normal(size=3))


def test_fit_recovers_a_known_similarity():
    rng = np.random.default_rng(3)
    truth = random_similarity(rng)
    source = rng.normal(size=(9, 3))
    fit = fit_similarity(source, truth.apply(source))
    assert fit.scale == pytest.approx(truth.scale, rel=1e-10)
    np.testing.assert_allclose(fit.R, truth.R, atol=1e-10)
    np.testing.assert_allclose(fit.t, truth.t, atol=1e-10)


def test_compose_inverse_and_matrix_agree():
    rng = np.random.default_rng(4)
    a, b = random_similarity(rng), random_similarity(rng)
    x = rng.normal(size=(5, 3))
    np.testing.assert_allclose(a.compose(b).apply(x), a.apply(b.apply(x)))
    np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-12)
    back = Similarity.from_matrix(a.matrix())
    np.testing.assert_allclose(back.apply(x), a.apply(x))


def test_rigid_fit_keeps_unit_scale_and_reflections_are_refused():
    rng = np.random.default_rng(5)
    source = rng.normal(size=(6, 3))
    mirrored = source * [-1, 1, 1]
    fit = fit_similarity(source, mirrored, with_scale=False)
    assert fit.scale == 1.0 and np.linalg.det(fit.R) == pytest.approx(1.0)


def test_collinear_points_are_degenerate():
    line = np.outer(np.arange(5.0), [1, 2, 3])
    with pytest.raises(DegenerateInputError, match="collinear"):
        fit_similarity(line, line + 1)
