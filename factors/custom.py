"""A ``gtsam.CustomFactor`` whose callback results are checked before GTSAM sees them.

The gtsam 4.3 wheel calls ``fn(this, values, H)``; when ``H`` is not ``None`` every ``H[i]`` must
be assigned a matrix of exactly ``(error_dim, dim_i)``: a wrong shape is a segfault later in C++,
not an exception. :func:`checked_custom_factor` validates shapes (and finiteness) in Python and
raises ``ValueError`` instead, at the cost of a few µs per call — use it for factors off the hot
path (priors); the line reprojection factor guarantees its shapes by construction.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gtsam
import numpy as np

#: ``error_fn(values) -> (error, [J_0, J_1, …] or None)``; Jacobians only when ``need_jacobians``.
ErrorFunction = Callable[[gtsam.Values, bool], tuple[np.ndarray, Sequence[np.ndarray] | None]]


def checked_custom_factor(
    noise_model: gtsam.noiseModel.Base,
    keys: Sequence[int],
    tangent_dims: Sequence[int],
    error_fn: ErrorFunction,
    name: str = "custom factor",
) -> gtsam.CustomFactor:
    """Wrap ``error_fn`` in a ``gtsam.CustomFactor`` that checks every shape it returns."""
    keys = list(keys)
    dims = tuple(int(d) for d in tangent_dims)
    if len(dims) != len(keys):
        raise ValueError(f"{name}: {len(keys)} keys but {len(dims)} tangent dimensions")
    error_dim = noise_model.dim()

    def evaluate(this, values, H):  # noqa: ARG001 - signature fixed by gtsam.CustomFactor
        error, jacobians = error_fn(values, H is not None)
        error = np.asarray(error, dtype=float).reshape(-1)
        if error.shape != (error_dim,) or not np.all(np.isfinite(error)):
            raise ValueError(f"{name}: error must be {error_dim} finite numbers, got {error}")
        if H is not None:
            if jacobians is None or len(jacobians) != len(keys):
                raise ValueError(f"{name}: expected {len(keys)} Jacobians")
            for i, (J, dim) in enumerate(zip(jacobians, dims)):
                J = np.asarray(J, dtype=float)
                if J.shape != (error_dim, dim):
                    raise ValueError(f"{name}: Jacobian {i} has shape {J.shape}, "
                                     f"expected {(error_dim, dim)}")
                H[i] = J
        return error

    return gtsam.CustomFactor(noise_model, keys, evaluate)
