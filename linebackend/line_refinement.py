"""Many lines refined at fixed cameras in one numpy pass: robust Levenberg–Marquardt per line.

Conventions
-----------
- Cameras are T_world_camera, given as rotations ``world_R_camera`` ``(n, 3, 3)`` and centres
  *relative to their line's anchor* ``anchor_t_camera`` ``(n, 3)`` (camera centre minus the
  anchor point the line's moment is taken about; :mod:`linebackend.factors.line_reprojection`);
  camera x right, y down, z forward; pixels with the origin at the centre of the top-left pixel.
- Lines are in the orthonormal representation of the graph: ``U`` ``(L, 3, 3)`` (a rotation)
  and ``w`` ``(L, 2)`` = (cos, sin) of the ``Rot2`` W, updated on the right, ``U·Exp(θ)`` and
  ``W·R(φ)``, tangent ``[θ (3), φ (1)]`` — the same parameters, Jacobians and errors as the line
  reprojection factor (endpoint distances, px).

The cost
--------
Per observation (row) the whitened norm ``r = |e| / σ`` of its two endpoint distances ``e`` and
the loss of the graph's robust kernel: ``½ r²`` (none), Huber ``½ r²`` up to ``k`` and
``k (r − k/2)`` beyond, Cauchy ``½ k² log(1 + r²/k²)``: the numbers GTSAM's robust noise model
gives a line factor (``GraphBuilder.line_factors_cost`` computes the same sum). A line's cost
is the sum over its rows; the cameras do not move, so the lines are independent problems.

The step (per line)
-------------------
Iteratively reweighted Gauss–Newton with Levenberg–Marquardt damping, as GTSAM linearises a
robust factor (weights ``ω = ρ'(r)/r``: 1 / ``k/r`` / ``1/(1 + r²/k²)``):
``δ = −(H + μ diag(H))⁻¹ g``, ``H = Σ ω JᵀJ / σ²``, ``g = Σ ω Jᵀ e / σ²``. A step is taken only
where it lowers that line's cost (then ``μ /= 10``), else ``μ *= 10``; a line stops when its
step is below ``step_tol`` or ``μ`` exceeds ``1e8``. Every line's cost never increases.

Used by the final convergence (:class:`linebackend.isam.IsamRunner`, the batch): a few
landmarks can move along a valley of their own while the poses barely move (measured, 2000-frame
warehouse log: one landmark with 315 views stepping 0.15 → 0.02 rad per whole-graph iteration,
14 iterations at 1.4 s each); here they get the steps of their own problem at a cost of
milliseconds.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from linebackend.triangulation import line_reprojection_errors


class Loss(enum.Enum):
    """The robust loss of a row's whitened norm (values those of the graph's ``RobustKernel``)."""

    QUADRATIC = "none"
    HUBER = "huber"
    CAUCHY = "cauchy"


@dataclass(frozen=True)
class LineRefinement:
    """Result of :func:`refine_lines_at_fixed_cameras` (arrays over the ``L`` lines)."""

    U: np.ndarray  # noqa: N815 - the name of the representation
    w: np.ndarray
    cost_before: np.ndarray
    cost_after: np.ndarray
    #: steps taken per line
    steps: np.ndarray


def row_losses(r: np.ndarray, loss: Loss, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Return the loss of whitened norms ``r`` and the IRLS weights ``ρ'(r)/r``."""
    if loss is Loss.HUBER:
        inside = r <= k
        with np.errstate(divide="ignore"):
            weights = np.where(inside, 1.0, k / np.where(inside, 1.0, r))
        return np.where(inside, 0.5 * r * r, k * (r - 0.5 * k)), weights
    if loss is Loss.CAUCHY:
        ratio2 = (r / k) ** 2
        return 0.5 * k * k * np.log1p(ratio2), 1.0 / (1.0 + ratio2)
    return 0.5 * r * r, np.ones_like(r)


def exp_so3(theta: np.ndarray) -> np.ndarray:
    """Return ``Exp`` of rotation vectors ``(L, 3)`` as ``(L, 3, 3)`` matrices (Rodrigues)."""
    theta = np.asarray(theta, dtype=float).reshape(-1, 3)
    angle2 = np.einsum("ni,ni->n", theta, theta)
    angle = np.sqrt(angle2)
    small = angle < 1e-4
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0 - angle2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - angle2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    x, y, z = theta[:, 0], theta[:, 1], theta[:, 2]
    zero = np.zeros_like(x)
    skew = np.stack([np.stack([zero, -z, y], axis=1),
                     np.stack([z, zero, -x], axis=1),
                     np.stack([-y, x, zero], axis=1)], axis=1)
    return np.eye(3) + a[:, None, None] * skew + b[:, None, None] * (skew @ skew)


def _per_line(values: np.ndarray, line_index: np.ndarray, lines: int) -> np.ndarray:
    """Sum rows ``(n, …)`` into their lines ``(L, …)`` (one ``bincount`` per component)."""
    flat = values.reshape(len(values), -1)
    out = np.empty((lines, flat.shape[1]))
    for column in range(flat.shape[1]):
        out[:, column] = np.bincount(line_index, weights=flat[:, column], minlength=lines)
    return out.reshape((lines,) + values.shape[1:])


def refine_lines_at_fixed_cameras(
    world_R_camera: np.ndarray,
    anchor_t_camera: np.ndarray,
    U: np.ndarray,  # noqa: N803
    w_cos_sin: np.ndarray,
    intrinsics_fx_fy_cx_cy: np.ndarray,
    segments_px: np.ndarray,
    line_index: np.ndarray,
    sigma_px: float,
    loss: Loss = Loss.HUBER,
    k: float = 2.45,
    iterations: int = 20,
    step_tol: float = 1e-9,
) -> LineRefinement:
    """Refine ``L`` lines, each on its rows, at fixed cameras (module docstring).

    Row ``i`` (``world_R_camera[i]``, ``anchor_t_camera[i]``, ``segments_px[i]`` ``[x1, y1,
    x2, y2]``) observes line ``line_index[i]`` in ``[0, L)``; ``intrinsics_fx_fy_cx_cy`` is one
    ``(4,)`` or ``(n, 4)``. ``sigma_px`` whitens the endpoint distances and ``k`` is the robust
    kernel's threshold on the whitened norm. Lines without rows keep their values.
    """
    U = np.array(U, dtype=float).reshape(-1, 3, 3)  # noqa: N806
    w = np.array(w_cos_sin, dtype=float).reshape(-1, 2)
    lines = len(U)
    index = np.asarray(line_index, dtype=np.int64).reshape(-1)
    n = len(index)
    rotations = np.asarray(world_R_camera, dtype=float).reshape(n, 3, 3)
    centres = np.asarray(anchor_t_camera, dtype=float).reshape(n, 3)
    segments = np.asarray(segments_px, dtype=float).reshape(n, 4)
    intrinsics = np.broadcast_to(np.asarray(intrinsics_fx_fy_cx_cy, dtype=float), (n, 4))
    if n and (index.min() < 0 or index.max() >= lines):
        raise ValueError(f"line_index must lie in [0, {lines}), got {index.min()}..{index.max()}")

    def evaluate(U_lines, w_lines, rows, jacobians):  # noqa: N803
        """Cost per line (and H, g) from ``rows`` (indices, increasing) at the lines' values.

        Lines without rows among ``rows`` get 0 (and zero H, g): the caller keeps theirs. A
        line's sums are over its rows in the same order whichever other rows are included,
        so evaluating the rows of the lines still iterating gives those lines the same bits.
        """
        idx = index[rows]
        m = len(idx)
        e, _, e_D_U, e_D_W, _ = line_reprojection_errors(  # noqa: N806
            rotations[rows], centres[rows], U_lines[idx], w_lines[idx], intrinsics[rows],
            segments[rows], with_jacobians=jacobians)
        e = np.asarray(e).reshape(m, 2)
        r = np.sqrt(np.einsum("ni,ni->n", e, e)) / sigma_px
        row_loss, weights = row_losses(r, loss, k)
        cost = np.bincount(idx, weights=row_loss, minlength=lines)
        if not jacobians:
            return cost, None, None
        jac = np.concatenate([np.asarray(e_D_U).reshape(m, 2, 3),
                              np.asarray(e_D_W).reshape(m, 2, 1)], axis=2)
        scale = weights / sigma_px**2
        H = _per_line(scale[:, None, None] * np.einsum("nki,nkj->nij", jac, jac), idx, lines)  # noqa: N806
        g = _per_line(scale[:, None] * np.einsum("nki,nk->ni", jac, e), idx, lines)
        return cost, H, g

    every_row = np.arange(n)
    cost, H, g = evaluate(U, w, every_row, True)  # noqa: N806
    cost_before = cost.copy()
    steps = np.zeros(lines, dtype=np.int64)
    mu = np.full(lines, 1e-4)
    active = np.bincount(index, minlength=lines) > 0
    for _ in range(iterations):
        if not active.any():
            break
        # only the rows of the lines still iterating (the others' results are final)
        rows = every_row if active.all() else np.flatnonzero(active[index])
        diagonal = np.einsum("lii->li", H)
        damped = H + (mu[:, None] * diagonal + 1e-12 * (1.0 + diagonal))[:, :, None] * np.eye(4)
        try:
            delta = -np.linalg.solve(damped, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:  # a singular line: per line, pseudo-inverse
            delta = -np.einsum("lij,lj->li", np.linalg.pinv(damped), g)
        delta[~active | ~np.all(np.isfinite(delta), axis=1)] = 0.0
        new_u = U @ exp_so3(delta[:, :3])
        c, s = np.cos(delta[:, 3]), np.sin(delta[:, 3])
        new_w = np.stack([w[:, 0] * c - w[:, 1] * s, w[:, 1] * c + w[:, 0] * s], axis=1)
        new_cost, _, _ = evaluate(new_u, new_w, rows, False)
        better = active & np.isfinite(new_cost) & (new_cost < cost)
        U[better], w[better] = new_u[better], new_w[better]  # noqa: N806
        steps += better
        mu = np.where(better, mu / 10.0, mu * 10.0)
        small = np.sqrt(np.einsum("li,li->l", delta, delta)) < step_tol
        active &= ~small & (mu < 1e8)
        if better.any():
            # the lines that stepped: their cost, H and g at the new values (rows of theirs)
            moved = np.flatnonzero(better[index])
            new_cost, new_H, new_g = evaluate(U, w, moved, True)  # noqa: N806
            cost[better], H[better], g[better] = new_cost[better], new_H[better], new_g[better]
    return LineRefinement(U=U, w=w, cost_before=cost_before, cost_after=cost, steps=steps)
