"""The line prior on (U, W) and the shape-checked CustomFactor wrapper."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from linebackend.factors.custom import checked_custom_factor
from linebackend.factors.line_prior import line_prior_factor

U_KEY, W_KEY = gtsam.symbol("u", 1), gtsam.symbol("w", 1)


def values_of(U, W):
    values = gtsam.Values()
    values.insert(U_KEY, U)
    values.insert(W_KEY, W)
    return values


def test_line_prior_jacobians_match_numerical_derivatives():
    rng = np.random.default_rng(20)
    for _ in range(100):
        U_prior = gtsam.Rot3.Expmap(rng.normal(0, 1, 3))
        W_prior = gtsam.Rot2(rng.uniform(-3, 3))
        factor = line_prior_factor(U_KEY, W_KEY, U_prior, W_prior,
                                   gtsam.noiseModel.Isotropic.Sigma(4, 1.0))
        U = U_prior.retract(rng.normal(0, 0.7, 3))  # far from the prior: J_r⁻¹ ≠ I
        W = W_prior.retract(rng.normal(0, 0.7, 1))

        def error(u, w, factor=factor):
            return factor.unwhitenedError(values_of(u, w))

        A, _ = factor.linearize(values_of(U, W)).jacobian()
        np.testing.assert_allclose(A[:, :3], numericalDerivative21(error, U, W, 1e-6), atol=1e-7)
        np.testing.assert_allclose(A[:, 3:], numericalDerivative22(error, U, W, 1e-6), atol=1e-7)


def test_line_prior_equals_gtsam_rot_priors_for_diagonal_noise():
    rng = np.random.default_rng(21)
    sigmas = np.array([0.1, 0.2, 0.3, 0.05])
    U_prior, W_prior = gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), gtsam.Rot2(0.4)
    U, W = U_prior.retract(rng.normal(0, 0.3, 3)), W_prior.retract(np.array([0.2]))
    ours = line_prior_factor(U_KEY, W_KEY, U_prior, W_prior,
                             gtsam.noiseModel.Diagonal.Sigmas(sigmas))
    reference = gtsam.NonlinearFactorGraph()
    diagonal = gtsam.noiseModel.Diagonal.Sigmas
    reference.add(gtsam.PriorFactorRot3(U_KEY, U_prior, diagonal(sigmas[:3])))
    reference.add(gtsam.PriorFactorRot2(W_KEY, W_prior, diagonal(sigmas[3:])))
    values = values_of(U, W)
    assert ours.error(values) == pytest.approx(reference.error(values), rel=1e-10)
    H_ours = gtsam.GaussianFactorGraph()
    H_ours.push_back(ours.linearize(values))
    ordering = gtsam.Ordering()
    ordering.push_back(U_KEY)
    ordering.push_back(W_KEY)
    np.testing.assert_allclose(H_ours.hessian(ordering)[0],
                               reference.linearize(values).hessian(ordering)[0], rtol=1e-9)


def test_line_prior_rejects_wrong_noise_dimension():
    with pytest.raises(ValueError, match="4-D"):
        line_prior_factor(U_KEY, W_KEY, gtsam.Rot3(), gtsam.Rot2(),
                          gtsam.noiseModel.Isotropic.Sigma(3, 1.0))


def test_checked_custom_factor_turns_a_wrong_jacobian_shape_into_an_exception():
    """A wrong shape assigned to H would crash the process; the wrapper raises instead."""
    def wrong(values, need_jacobians):
        return np.zeros(4), (np.zeros((4, 3)), np.zeros((4, 2)))  # Rot2 block must be 4×1

    factor = checked_custom_factor(gtsam.noiseModel.Isotropic.Sigma(4, 1.0), [U_KEY, W_KEY],
                                   (3, 1), wrong)
    values = values_of(gtsam.Rot3(), gtsam.Rot2())
    assert factor.error(values) == 0.0  # error alone asks for no Jacobians
    with pytest.raises(ValueError, match=r"Jacobian 1 has shape \(4, 2\)"):
        factor.linearize(values)


def test_checked_custom_factor_rejects_non_finite_errors():
    factor = checked_custom_factor(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), [U_KEY], (3,),
                                   lambda values, need: (np.array([np.nan]), None))
    with pytest.raises(ValueError, match="finite"):
        factor.error(values_of(gtsam.Rot3(), gtsam.Rot2()))
