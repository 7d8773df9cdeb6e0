"""GTSAM factors for line landmarks (installed as ``linebackend.factors``).

The public names of the submodules are importable from here::

    from linebackend.factors import line_reprojection_factor, LineReprojectionBatch
    from linebackend.factors import line_prior_factor, pose_key, line_u_key, line_w_key

Submodules: :mod:`~linebackend.factors.line_reprojection` (the line reprojection factor and its
batch), :mod:`~linebackend.factors.line_prior` (a prior on (U, W)),
:mod:`~linebackend.factors.custom` (a shape-checked ``gtsam.CustomFactor``) and
:mod:`~linebackend.factors.keys` (the key scheme: ``x`` poses, ``u``/``w`` lines).

``__all__`` holds every public function and class of the submodules, the type of a custom
factor's callback, the key symbols and the constants a caller of the vectorised kernel needs
(dimensions, packed layouts, defaults).
"""

from linebackend.factors.custom import ErrorFunction, checked_custom_factor
from linebackend.factors.keys import (
    LINE_U_SYMBOL,
    LINE_W_SYMBOL,
    POSE_SYMBOL,
    copy_value,
    key_symbol,
    line_u_key,
    line_w_key,
    pose_key,
    value_indices,
    values_subset,
)
from linebackend.factors.line_prior import LINE_DOF, line_prior_factor
from linebackend.factors.line_reprojection import (
    DEFAULT_DEGENERACY_TOL,
    DEFAULT_DEGENERATE_RESIDUAL_PX,
    LINE_ROWS,
    MEASUREMENT_ROWS,
    POSE_DOF,
    POSE_ROWS,
    RESIDUAL_DIM,
    LineReprojectionBatch,
    line_reprojection_errors,
    line_reprojection_factor,
    measurement_constants,
)

__all__ = [
    # line_reprojection
    "LineReprojectionBatch",
    "line_reprojection_factor",
    "line_reprojection_errors",
    "measurement_constants",
    "POSE_DOF",
    "RESIDUAL_DIM",
    "POSE_ROWS",
    "LINE_ROWS",
    "MEASUREMENT_ROWS",
    "DEFAULT_DEGENERATE_RESIDUAL_PX",
    "DEFAULT_DEGENERACY_TOL",
    # line_prior
    "line_prior_factor",
    "LINE_DOF",
    # custom
    "checked_custom_factor",
    "ErrorFunction",
    # keys
    "pose_key",
    "line_u_key",
    "line_w_key",
    "copy_value",
    "values_subset",
    "value_indices",
    "key_symbol",
    "POSE_SYMBOL",
    "LINE_U_SYMBOL",
    "LINE_W_SYMBOL",
]
