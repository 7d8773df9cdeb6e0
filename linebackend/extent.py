"""Robust extents of map lines: which part of an infinite Plücker line was observed.

Conventions
-----------
- Camera poses are T_world_camera, passed as rotations ``world_R_camera`` ``(n, 3, 3)`` and
  camera centres ``world_t_camera`` ``(n, 3)``; camera x right, y down, z forward.
- Pixels ``[x1, y1, x2, y2]`` with the origin at the centre of the top-left pixel, so a camera
  point X projects to ``K X / Z``.
- Lines are Plücker lines, unit direction ``d`` and moment ``m = p × d`` (``p`` any point of the
  line); a point of the line is ``p0 + λ d`` with ``p0 = d × m`` its point closest to the
  origin. Extents are ``(2, 3)`` world points ordered along ``d`` (smaller λ first).

Where each endpoint lands on the line
-------------------------------------
The line projects to ``x(λ) ∝ A + λ B`` (homogeneous pixels), ``A = K Rᵀ (p0 − t)``,
``B = K Rᵀ d``. A detected endpoint ``e`` is placed on the line where the projection of the line
passes the foot of ``e`` on the projected line: with ``τ`` the image direction of the projected
line and ``s = e·τ``, ``λ = (A_z s − A_xy·τ) / (B_xy·τ − B_z s)``, depth ``Z = A_z + λ B_z``.
Unlike the closest point of the endpoint's ray (``triangulation.endpoint_points_on_line``,
which the old extent used) the pixel noise across the line does not move λ; only the error
along the line does, and to first order ``σ_λ = σ_px |Z / (B_xy·τ − B_z s)| ≈ ρ σ_px /
(f sin α)`` (``ρ`` the range, ``α`` the angle between the endpoint's ray and the line). That σ
grows without bound as the ray grazes the line, and so does the effect of an error in the line
itself (a line 0.5° off meets a ray at ``α`` about ``ρ · 0.5° / sin α`` away from where it
should): a grazing view must not decide where the line ends.

The rule (:class:`ExtentConfig`)
--------------------------------
Each view gives an observed interval ``[λ_lo, λ_hi]`` (its endpoints ordered along the line's
image direction of increasing λ). An endpoint *determines* its end of the line when its depth
is positive and its ray makes at least ``min_ray_angle_deg`` with the line. Each end is then
estimated from the views that determine it, the low end from their ``λ_lo`` and the high end
from their ``λ_hi`` (so the union of what different views saw counts: a view that saw only
part of the line does not pull an end inwards):

1. shift each ``λ`` outwards by ``inward_bias_px`` pixels along the line (LSD-style detections
   end short of the true endpoint: in the simulator's model truncation is uniform in
   [−1, 4] px, mean 1.5 px);
2. upper confidence bounds ``u_i = λ_i + κ σ_i`` (low end; mirrored for the high end) with
   ``κ = consistency_sigmas``: view ``i`` says the line reaches at least ``u_i``. The bound
   ``b`` is the ``support_views``-th most outward ``u_i`` (fewer views: the most inward), so
   where two or more views determine an end no single one can extend the line on its own;
3. the views whose interval ``λ_i ± κ σ_i`` contains ``b`` — those that saw the end there, not
   the ones that stopped short (partial views, fragments, image borders) nor those that ran
   outward beyond their own σ — give the end as their ``1/σ²``-weighted mean; its σ is
   ``(Σ 1/σ_i²)^{-1/2}``;
4. with the image size given (the pipeline gives it), the candidate ``b`` of step 2 is put to
   the vote of the views that looked at it: a view *contradicts* ``b`` when the line's point at
   ``b`` is in front of it and in its image (``vote_margin_px`` inside the border) while its
   own end lies inwards of ``b`` beyond its ``κ σ`` — it looked at that part of the line and
   saw none of it (the fragments of one frame vote once, against only when all of them end
   inwards). While at least as many views contradict ``b`` as support it (the views whose
   bound reaches it), ``b`` moves to the next view inwards. A detector that merges a line with
   a collinear neighbour across a small gap in a minority of the views (OpenCV's LSD on the
   room's split edges, 15 cm gaps: regression case ``room_render_lsd`` extents to 2.2× the
   true length) no longer stretches the line over the neighbour; views that could not see an
   end (image border, behind the camera) never pull it in.

Fallback, when no view determines an end: the median of that end's ``λ`` over the
``fallback_views`` least grazing views with positive depth (σ: the median of theirs),
flagged ``determined = False``; with no such view either, the end is NaN. When the two ends
come out crossed (a line seen too short to resolve), both become their σ-weighted mean.

:func:`line_extents` does many lines in one numpy pass (the views of all lines stacked, a
line index per view); :func:`line_extent` is the same for one line. Measured in
``tests/test_extent.py`` on a busy shared machine: 1596 lines with 6 views each, 23 µs per
line batched, ~1.8 ms per line one call at a time (numpy call overhead): for a whole map, use
:func:`line_extents`.

Measured at the true poses and lines (``tests/test_extent.py``, 40 frames, σ = 1 px), median
endpoint error against the old min/max rule: room 6.2 vs 7.3 mm, corridor (forward) 10.7 vs
14.8 mm, street 25.7 vs 28.1 mm; no extent above 1.23× its true length. On maps refined by the
pipeline (100 frames, estimated poses and lines) the old rule's worst extent was 27.5× the true
length, this rule's 2.2× (a line 14° off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Number of pixel coordinates of a segment, [x1, y1, x2, y2].
SEGMENT_DIM = 4


@dataclass(frozen=True)
class ExtentConfig:
    """Parameters of :func:`line_extent` (the rule: module docstring).

    Attributes
    ----------
    min_ray_angle_deg
        An endpoint whose ray makes a smaller angle (deg) with the line does not determine that
        end. Default 5°, measured (``test_ray_angle_gate_measurement_behind_the_default``:
        drives along 24 edges 0.05-0.4 m beside the path, σ = 1 px, the lines 0.5° off as a
        triangulated line is): the p95 error of one view's endpoint is 0.76 m below 3°,
        0.41 m at 3-5°, 0.20 m at 5-8°, 0.07 m above. With the lines 2° off, the extents'
        length / true length is 0.72-1.37 without a gate, 0.73-1.24 with 5°, and 0.34-1.12
        with 8°: from about 8° whole ends lose every determining view but fragments' inner
        ends, and lines shrink. In the room / corridor (forward) / street scenes (100 frames,
        true lines) no endpoint ray is below 5° and 0.01 % are below 8°, so the gate acts on
        grazing drives and on lines well off, where a ray can graze the estimate (the street
        line 14° off that the old rule stretched to 27.5× its length is 2.2× with it).
    pixel_sigma
        σ (px) of an endpoint's position along the segment; gives each view's σ_λ (the weights
        and the consistency test) and the reported ``endpoint_sigma_m``.
    support_views
        The bound of an end is the ``support_views``-th most outward confidence bound: a
        single view cannot extend the line alone (fewer determining views: the most inward).
    consistency_sigmas
        κ of the confidence bounds and of the consistency test.
    inward_bias_px
        Mean shortening (px) of a detected endpoint along the segment, added back outwards.
        1.5 px is the mean of the simulator's LSD-style model (truncation uniform in
        [−1, 4] px); measured median signed endpoint error (outward positive) on the
        simulator's scenes at the true lines: −2 to −7 mm with 1.5 px, −18 to −55 mm with 0;
        with OpenCV's LSD on rendered frames (room, 30 frames) +2.4 mm with 1.5 px, −2.8 mm
        with 1.0, −14.7 mm with 0 — calibrate it for another detector.
    fallback_views
        How many of the least grazing views give an end nobody determines (their median).
    min_depth_m
        An endpoint placed at a smaller depth in its camera is invalid.
    vote_margin_px
        Step 4: a view votes on a candidate end only where it projects this far inside the
        image (a detection may stop a few pixels short of the border).
    max_vote_steps
        Step 4 moves a candidate at most this many views inwards.
    """

    min_ray_angle_deg: float = 5.0
    pixel_sigma: float = 1.0
    support_views: int = 2
    consistency_sigmas: float = 3.0
    inward_bias_px: float = 1.5
    fallback_views: int = 5
    min_depth_m: float = 1e-3
    vote_margin_px: float = 5.0
    max_vote_steps: int = 64

    def __post_init__(self) -> None:
        for name in ("min_ray_angle_deg", "consistency_sigmas", "inward_bias_px", "min_depth_m",
                     "vote_margin_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and non-negative, got {value}")
        if not (math.isfinite(self.pixel_sigma) and self.pixel_sigma > 0.0):
            raise ValueError(f"pixel_sigma must be finite and positive, got {self.pixel_sigma}")
        for name in ("support_views", "fallback_views"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if int(self.max_vote_steps) < 0:
            raise ValueError(f"max_vote_steps must be non-negative, got {self.max_vote_steps}")


@dataclass(frozen=True, eq=False)
class LineExtent:
    """The observed part of a line.

    Attributes
    ----------
    endpoints_world
        ``(2, 3)`` world endpoints ordered along ``d`` (NaN where nothing placed an end).
    endpoint_sigma_m
        ``(2,)`` first-order σ (m) of each endpoint along the line, from ``pixel_sigma``.
    views_used
        ``(2,)`` number of views each endpoint was computed from.
    determined
        ``(2,)`` whether each endpoint came from views that determine it (False: fallback).
    lambdas
        ``(2,)`` the endpoints as ``λ`` of ``p0 + λ d``, ``p0 = d × m``.
    """

    endpoints_world: np.ndarray
    endpoint_sigma_m: np.ndarray
    views_used: np.ndarray
    determined: np.ndarray
    lambdas: np.ndarray

    @property
    def length_m(self) -> float:
        """Length of the extent (NaN when an end is missing)."""
        return float(self.lambdas[1] - self.lambdas[0])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` along the last axis of broadcast 3-vectors (without its axis handling)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _unit_lines(d: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(d, dtype=float).reshape(-1, 3)
    m = np.asarray(m, dtype=float).reshape(-1, 3)
    norms = np.sqrt(np.einsum("ni,ni->n", d, d))
    if not (np.all(norms > 0.0) and np.all(np.isfinite(d)) and np.all(np.isfinite(m))):
        raise ValueError("line directions must be finite and non-zero, moments finite")
    return d / norms[:, None], m / norms[:, None]


def endpoint_lambdas(
    K: np.ndarray,  # noqa: N803 - the standard name of the intrinsic matrix
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    d: np.ndarray,
    m: np.ndarray,
    pixel_sigma: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Place every view's endpoints on its line (module docstring), ordered along it.

    ``d``, ``m`` are one line ``(3,)`` or one per view ``(n, 3)`` (``d`` unit). Returns
    ``(lambdas, sigmas, sin_ray_angle, depths)``, each ``(n, 2)``: column 0 is the endpoint
    first along the image direction of increasing λ, column 1 the other; ``λ`` of
    ``p0 + λ d`` (``p0 = d × m``), its first-order σ for ``pixel_sigma`` along the segment,
    the sine of the angle between its ray and the line, and its depth in the camera. Entries
    with a non-positive depth or a degenerate projection are NaN.
    """
    rotations = np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3)
    centres = np.asarray(world_t_camera, dtype=float).reshape(-1, 3)
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    d = np.broadcast_to(np.asarray(d, dtype=float), centres.shape)
    p0 = _cross(d, np.broadcast_to(np.asarray(m, dtype=float), centres.shape))
    offset = p0 - centres
    # Camera-frame offset and direction (rows Rᵀ v), then the homogeneous image A + λ B.
    a_cam = np.einsum("nji,nj->ni", rotations, offset)
    b_cam = np.einsum("nji,nj->ni", rotations, d)
    a = a_cam @ K.T
    b = b_cam @ K.T
    # The projected line l = A × B has the image direction τ = (l_y, −l_x).
    tau_x = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    tau_y = a[:, 2] * b[:, 1] - a[:, 1] * b[:, 2]
    tau_norm = np.hypot(tau_x, tau_y)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau_x = tau_x / tau_norm
        tau_y = tau_y / tau_norm
        a_t = a[:, 0] * tau_x + a[:, 1] * tau_y
        b_t = b[:, 0] * tau_x + b[:, 1] * tau_y
        s = segments[:, 0::2] * tau_x[:, None] + segments[:, 1::2] * tau_y[:, None]
        # Orient by the sign of ds/dλ at the segment's midpoint (constant where depth > 0).
        orientation = np.sign(b_t - b[:, 2] * (0.5 * (s[:, 0] + s[:, 1])))
        swap = orientation * s[:, 0] > orientation * s[:, 1]
        s[swap] = s[swap, ::-1]
        denominator = b_t[:, None] - b[:, 2, None] * s  # ds/dλ times the depth
        lambdas = (a[:, 2, None] * s - a_t[:, None]) / denominator
        depths = a_cam[:, 2, None] + lambdas * b_cam[:, 2, None]
        sigmas = pixel_sigma * np.abs(depths / denominator)
        # sin of the ray angle: |r × d| / |r| with r = offset + λ d, d unit, so
        # |r × d| = |offset × d| and |r|² = |offset|² + 2 λ offset·d + λ².
        cross_norm = np.sqrt(np.einsum("ni,ni->n", *(2 * [_cross(offset, d)])))
        od = np.einsum("ni,ni->n", offset, d)
        oo = np.einsum("ni,ni->n", offset, offset)
        ray_norm = np.sqrt(np.maximum(oo[:, None] + lambdas * (2.0 * od[:, None] + lambdas), 0.0))
        sin_angle = cross_norm[:, None] / ray_norm
    bad = ~(np.isfinite(lambdas) & np.isfinite(sigmas) & np.isfinite(sin_angle) & (depths > 0.0))
    for array in (lambdas, sigmas, sin_angle, depths):
        array[bad] = np.nan
    return lambdas, sigmas, sin_angle, depths


def _group_starts(groups: np.ndarray, lines: int) -> tuple[np.ndarray, np.ndarray]:
    """Start row and count of each group in rows sorted by group."""
    counts = np.bincount(groups, minlength=lines)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return starts, counts


def _robust_ends(
    groups: np.ndarray,
    x: np.ndarray,
    sigma: np.ndarray,
    lines: int,
    config: ExtentConfig,
    contradictions=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per group, the low end (smallest x) from its determining rows: rule steps 2-4.

    ``contradictions(bound, active)``, when given, returns per group the number of views that
    contradict the candidate ``bound`` (step 4), computed for the groups in ``active``.
    """
    kappa = config.consistency_sigmas
    upper = x + kappa * sigma
    order = np.lexsort((upper, groups))
    starts, counts = _group_starts(groups, lines)
    present = counts > 0
    rank = np.minimum(int(config.support_views), counts) - 1
    bound = np.full(lines, np.nan)
    bound[present] = upper[order[starts[present] + rank[present]]]
    active = present & (rank < counts - 1)
    # Step 4, the candidates of a few ranks at once (the same result as one rank at a time:
    # the first rank from the start that fewer views contradict than support is taken).
    last = np.minimum(counts - 1, rank + int(config.max_vote_steps))
    while contradictions is not None and active.any():
        ranks = np.minimum(rank[:, None] + np.arange(_VOTE_WINDOW)[None, :], last[:, None])
        candidates = np.full((lines, _VOTE_WINDOW), np.nan)
        candidates[active] = upper[order[starts[active, None] + ranks[active]]]
        against = contradictions(candidates, active)
        accept = (against < ranks + 1) | (ranks == last[:, None])
        found = accept.any(axis=1)
        first = np.argmax(accept, axis=1)
        take = active & found
        rank[take] = ranks[take, first[take]]
        rank[active & ~found] = ranks[active & ~found, -1] + 1
        bound[active] = upper[order[starts[active] + rank[active]]]
        active = active & ~found
    row_bound = bound[groups]
    used = (x - kappa * sigma <= row_bound) & (upper >= row_bound)
    weights = np.where(used, 1.0 / np.square(sigma), 0.0)
    total = np.bincount(groups, weights, minlength=lines)
    weighted = np.bincount(groups, weights * x, minlength=lines)
    with np.errstate(divide="ignore", invalid="ignore"):
        value = weighted / total
        value_sigma = 1.0 / np.sqrt(total)
    return value, value_sigma, np.bincount(groups, used, minlength=lines)


#: Candidate ranks step 4 tests in one pass.
_VOTE_WINDOW = 8


class _Vote:
    """Step 4 of the rule: per line, the views that contradict a candidate end.

    A view contradicts the candidate ``b`` (``x`` units of :func:`_robust_ends`: ``λ``, or
    ``−λ`` for the high end) when the line's point at ``b`` lies in its image, in front of it
    and ``vote_margin_px`` inside the border, and its own end is inwards of ``b`` beyond its
    ``κ σ``: the view looked at that part of the line and saw none of it. The rows of one
    frame (fragments of one detection) vote once, against ``b`` only when all of them end
    inwards. Where a view sees the line is one interval of λ per view, made once (the
    conditions are linear in λ once multiplied by the positive depth); a candidate is tested
    against it by two comparisons instead of being projected (on the 1000-frame warehouse
    log's replay, the votes 13.1 → 7.3 s; the same extents bit for bit there and at 500
    frames).
    """

    def __init__(self, K, rotations, centres, groups, x, sigma, sign, p0, directions,  # noqa: N803
                 lines, config, image_size, frames):
        self.groups, self.sign = groups, sign
        self.lines = lines
        self.inner = x - config.consistency_sigmas * sigma
        margin, min_depth = config.vote_margin_px, config.min_depth_m
        width, height = float(image_size[0]), float(image_size[1])
        # The line's point p0 + λ d in each row's camera is a + λ e (a = Rᵀ (p0 − t),
        # e = Rᵀ d), and K (a + λ e) its homogeneous pixel: made once, per row.
        K = np.asarray(K, dtype=float)  # noqa: N806
        camera_a = np.einsum("nji,nj->ni", rotations, p0[groups] - centres)
        camera_e = np.einsum("nji,nj->ni", rotations, directions[groups])
        pixel_a = camera_a @ K.T
        pixel_e = camera_e @ K.T
        # The λ where the point is in front (depth > min_depth) and inside the image margins:
        # with the depth positive, u ≥ margin is pixel_x − margin·pixel_z ≥ 0, linear in λ,
        # and so is every bound: their intersection is one interval [seen_lo, seen_hi] per row
        # (a candidate is then seen by two comparisons instead of a projection).
        high_u = width - 1.0 - margin
        high_v = height - 1.0 - margin
        a_z, e_z = camera_a[:, 2:3], camera_e[:, 2:3]  # = pixel z (K's last row)
        lows = np.array([margin, margin])
        highs = np.array([high_u, high_v])
        c0 = np.concatenate([a_z - min_depth, pixel_a[:, :2] - lows * a_z,
                             highs * a_z - pixel_a[:, :2]], axis=1)  # (n, 5): c0 + λ c1 ≥ 0
        c1 = np.concatenate([e_z, pixel_e[:, :2] - lows * e_z, highs * e_z - pixel_e[:, :2]],
                            axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            root = -c0 / c1
            self.seen_lo = np.max(np.where(c1 > 0, root, -np.inf), axis=1)
            self.seen_hi = np.min(np.where(c1 < 0, root, np.inf), axis=1)
            never = np.any(((c1 == 0) & ~(c0 >= 0)) | ~np.isfinite(c0) | ~np.isfinite(c1),
                           axis=1)
        self.seen_lo[never] = np.inf
        self.keys = None
        if frames is not None:
            frames = np.asarray(frames, dtype=np.int64).reshape(-1)
            if frames.size:
                frames = frames - frames.min()
                # one key per (line, frame), ordered as the pairs sorted line-major
                _, self.keys = np.unique(groups * (int(frames.max()) + 1) + frames,
                                         return_inverse=True)
                self.keys = self.keys.reshape(-1)
            else:
                self.keys = np.zeros(0, dtype=np.int64)

    def __call__(self, bound: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Per line and candidate: the views that contradict ``bound`` ``(lines, k)``."""
        rows = np.flatnonzero(active[self.groups])
        g = self.groups[rows]
        b = bound[g]  # (n, k)
        lam = self.sign * b  # λ of the candidate, (n, k)
        seen = (self.seen_lo[rows, None] <= lam) & (lam <= self.seen_hi[rows, None])
        inward = self.inner[rows][:, None] > b
        columns = b.shape[1]
        column = np.arange(columns)
        if self.keys is None:
            flat = (g[:, None] * columns + column).ravel()
            against = np.bincount(flat, (seen & inward).ravel(), minlength=self.lines * columns)
            return against.reshape(self.lines, columns).astype(np.int64)
        keys = self.keys[rows]
        size = int(self.keys.max()) + 1
        key_group = np.zeros(size, dtype=np.int64)
        key_group[keys] = g
        flat = (keys[:, None] * columns + column).ravel()
        reached = np.bincount(flat, (~inward).ravel(), minlength=size * columns) > 0
        looked = np.bincount(flat, seen.ravel(), minlength=size * columns) > 0
        flat = (key_group[:, None] * columns + column).ravel()
        against = np.bincount(flat, (looked & ~reached), minlength=self.lines * columns)
        return against.reshape(self.lines, columns).astype(np.int64)


def _fallback_ends(
    groups: np.ndarray,
    x: np.ndarray,
    sigma: np.ndarray,
    sin_angle: np.ndarray,
    lines: int,
    config: ExtentConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per group, the medians of ``x`` and σ over its least grazing rows."""
    order = np.lexsort((-sin_angle, groups))
    starts, counts = _group_starts(groups, lines)
    rank = np.arange(len(groups)) - starts[groups[order]]
    best = order[rank < config.fallback_views]
    chosen = groups[best]
    taken = np.minimum(counts, config.fallback_views)
    value = np.full(lines, np.nan)
    value_sigma = np.full(lines, np.nan)
    for out, column in ((value, x[best]), (value_sigma, sigma[best])):
        sorted_rows = np.lexsort((column, chosen))
        first, _ = _group_starts(chosen, lines)
        present = taken > 0
        lo = first[present] + (taken[present] - 1) // 2
        hi = first[present] + taken[present] // 2
        out[present] = 0.5 * (column[sorted_rows[lo]] + column[sorted_rows[hi]])
    return value, value_sigma, taken


def line_extents(
    K: np.ndarray,  # noqa: N803 - the standard name of the intrinsic matrix
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    line_index: np.ndarray,
    directions: np.ndarray,
    moments: np.ndarray,
    config: ExtentConfig = ExtentConfig(),  # noqa: B008 - frozen dataclass
    image_size: tuple[int, int] | None = None,
    view_frames: np.ndarray | None = None,
) -> list[LineExtent]:
    """Extents of many lines in one vectorised pass (same results as :func:`line_extent`).

    The views of every line are stacked: row ``i`` of ``world_R_camera`` ``(n, 3, 3)``,
    ``world_t_camera`` ``(n, 3)`` and ``segments_px`` ``(n, 4)`` is a view of line
    ``line_index[i]``, an index into ``directions`` / ``moments`` ``(L, 3)`` (Plücker d,
    m = p × d). With ``image_size`` (width, height in pixels) the candidate ends are put to
    the vote of the views that would have seen them (rule step 4); ``view_frames``
    (row-aligned frame ids) makes the rows of one frame (fragments) one vote. Returns one
    :class:`LineExtent` per line, in order (a line without views gets NaN endpoints and
    ``views_used = 0``).
    """
    directions, moments = _unit_lines(directions, moments)
    lines = len(directions)
    groups = np.asarray(line_index, dtype=np.int64).reshape(-1)
    if groups.size and (groups.min() < 0 or groups.max() >= lines):
        raise ValueError(f"line_index must lie in [0, {lines}), got {groups.min()}..{groups.max()}")
    rotations = np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3)
    centres = np.asarray(world_t_camera, dtype=float).reshape(-1, 3)
    segments = np.asarray(segments_px, dtype=float).reshape(-1, SEGMENT_DIM)
    if not len(rotations) == len(centres) == len(segments) == len(groups):
        raise ValueError(
            f"row-aligned inputs differ in length: {len(rotations)} rotations, "
            f"{len(centres)} centres, {len(segments)} segments, {len(groups)} line indices"
        )
    lambdas, sigmas, sin_angle, depths = endpoint_lambdas(
        K, rotations, centres, segments, directions[groups], moments[groups], config.pixel_sigma
    )
    valid = depths >= config.min_depth_m  # False where NaN
    sin_min = math.sin(math.radians(config.min_ray_angle_deg))
    determining = valid & (sin_angle >= sin_min)
    ends = np.full((lines, 2), np.nan)
    ends_sigma = np.full((lines, 2), np.nan)
    used = np.zeros((lines, 2), dtype=np.int64)
    determined = np.zeros((lines, 2), dtype=bool)
    bias = config.inward_bias_px / config.pixel_sigma
    for k, sign in ((0, 1.0), (1, -1.0)):  # the high end mirrored: x = −λ
        x = sign * lambdas[:, k]
        rows = determining[:, k]
        x_rows = x[rows] - bias * sigmas[rows, k]
        vote = None
        if image_size is not None:
            vote = _Vote(K, rotations[rows], centres[rows], groups[rows], x_rows,
                         sigmas[rows, k], sign, _cross(directions, moments), directions, lines,
                         config, image_size,
                         None if view_frames is None else np.asarray(view_frames)[rows])
        value, value_sigma, count = _robust_ends(
            groups[rows], x_rows, sigmas[rows, k], lines, config, vote
        )
        has = count > 0
        determined[:, k] = has
        rows = valid[:, k] & ~has[groups]
        if rows.any():
            f_value, f_sigma, f_count = _fallback_ends(
                groups[rows], x[rows], sigmas[rows, k], sin_angle[rows, k], lines, config
            )
            value = np.where(has, value, f_value)
            value_sigma = np.where(has, value_sigma, f_sigma)
            count = np.where(has, count, f_count)
        ends[:, k] = sign * value
        ends_sigma[:, k] = value_sigma
        used[:, k] = count
    crossed = ends[:, 0] > ends[:, 1]  # seen too short to resolve: both at the weighted mean
    if crossed.any():
        w = 1.0 / np.square(ends_sigma[crossed])
        ends[crossed] = (np.sum(w * ends[crossed], axis=1) / np.sum(w, axis=1))[:, None]
    points = _cross(directions, moments)[:, None, :] + ends[..., None] * directions[:, None, :]
    return [
        LineExtent(
            endpoints_world=points[i],
            endpoint_sigma_m=ends_sigma[i],
            views_used=used[i],
            determined=determined[i],
            lambdas=ends[i],
        )
        for i in range(lines)
    ]


def line_extent(
    K: np.ndarray,  # noqa: N803 - the standard name of the intrinsic matrix
    world_R_camera: np.ndarray,
    world_t_camera: np.ndarray,
    segments_px: np.ndarray,
    d: np.ndarray,
    m: np.ndarray,
    config: ExtentConfig = ExtentConfig(),  # noqa: B008 - frozen dataclass
) -> LineExtent:
    """Robust extent of the line (d, m) from its views (rule: module docstring).

    Parameters
    ----------
    K
        ``(3, 3)`` intrinsic matrix (pixels: origin at the centre of the top-left pixel).
    world_R_camera, world_t_camera
        ``(n, 3, 3)`` rotations and ``(n, 3)`` centres of the cameras, T_world_camera (camera x
        right, y down, z forward).
    segments_px
        ``(n, 4)`` segments ``[x1, y1, x2, y2]``, row-aligned with the poses; several rows may
        come from one frame (fragments: each piece is its own row, its inner ends simply do
        not reach the line's ends).
    d, m
        The line in Plücker coordinates, direction ``d`` and moment ``m = p × d`` (``d`` is
        normalised here, ``m`` with it).
    config
        :class:`ExtentConfig`.

    Returns
    -------
    LineExtent
        Endpoints ordered along ``d``, their σ along the line, the views used and whether each
        end was determined (or came from the fallback). Endpoints are NaN when no view placed
        them (no views, or every endpoint behind its camera).
    """
    rotations = np.asarray(world_R_camera, dtype=float).reshape(-1, 3, 3)
    (extent,) = line_extents(
        K,
        rotations,
        world_t_camera,
        segments_px,
        np.zeros(len(rotations), dtype=np.int64),
        np.asarray(d, dtype=float).reshape(1, 3),
        np.asarray(m, dtype=float).reshape(1, 3),
        config,
    )
    return extent
