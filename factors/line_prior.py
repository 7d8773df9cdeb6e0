"""A prior on a line landmark's orthonormal representation (U, W), for gauge fixing and weak priors.

Error (4-D, tangent order [θ (3), φ (1)] — the same as the line's retraction U·Exp(θ), W·R(φ)):
``e = [Log(U_priorᵀ·U), angle(W_priorᵀ·W)]``. Jacobians: ``J_r⁻¹(e_θ)`` (``Rot3.LogmapDerivative``)
for U and 1 for W. For a diagonal noise model it equals a ``PriorFactorRot3`` plus a
``PriorFactorRot2``; the joint 4×4 noise model is what a marginal covariance gives.
"""

from __future__ import annotations

import gtsam
import numpy as np

from linebackend.factors.custom import checked_custom_factor

LINE_DOF = 4
ROT3_DOF = 3
ROT2_DOF = 1


def line_prior_factor(
    u_key: int,
    w_key: int,
    U_prior: gtsam.Rot3,
    W_prior: gtsam.Rot2,
    noise_model: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """Make a 4-D prior factor on the line values ``U`` (Rot3 at ``u_key``) and ``W`` (Rot2)."""
    if noise_model.dim() != LINE_DOF:
        raise ValueError(f"line prior: noise model must be {LINE_DOF}-D, got {noise_model.dim()}-D")
    U_prior_inverse = U_prior.inverse()
    W_prior_inverse = W_prior.inverse()

    def error(values: gtsam.Values, need_jacobians: bool):
        e_theta = gtsam.Rot3.Logmap(U_prior_inverse.compose(values.atRot3(u_key)))
        e_phi = W_prior_inverse.compose(values.atRot2(w_key)).theta()
        e = np.append(e_theta, e_phi)
        if not need_jacobians:
            return e, None
        e_D_U = np.zeros((LINE_DOF, ROT3_DOF))
        e_D_U[:3] = gtsam.Rot3.LogmapDerivative(e_theta)
        e_D_W = np.zeros((LINE_DOF, ROT2_DOF))
        e_D_W[3, 0] = 1.0
        return e, (e_D_U, e_D_W)

    return checked_custom_factor(noise_model, [u_key, w_key], (ROT3_DOF, ROT2_DOF), error,
                                 name="line prior")
