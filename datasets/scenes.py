"""Synthetic scenes of 3D line segments with ids (pure numpy).

World frame: metres, z up, the floor at z = 0. A scene is a set of straight segments, each the
true 3D extent of one line landmark, with a unique non-negative integer id, plus the box of free
space in which a camera may move without hitting anything (the trajectories in
:mod:`linebackend.datasets.trajectories` stay inside it).

Scenes put their structure on the boundary of a convex free space (walls, ceilings, façades) or
close to it (furniture along the walls), because the observation model does not compute
occlusions. The exception is ``warehouse``, whose loaded racks stand inside the free space: they
are the scene's ``obstacles``, boxes the camera keeps out of and that hide what is behind them
(:func:`unoccluded_parts`, applied by ``simulate``); it grows block by block with the trajectory
(:func:`scene_size_for_frames`). Long structural edges are broken into pieces a few metres long,
as skirting boards, panels and LSD see them. Every builder takes a target size (number of
segments, tens to thousands) and a ``numpy.random.Generator``; the size sets the extent of the
scene (a longer corridor, a bigger office, a longer street, a wider clutter field, more
warehouse blocks), so the number of segments a camera sees per frame stays about the same and
co-visibility stays local.

Registry: :data:`SCENES` maps a name to a :class:`SceneBuilder`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

#: The trajectory that suits each scene (a key of ``TRAJECTORIES``).
DEFAULT_TRAJECTORIES: dict[str, str] = {
    "corridor": "forward",
    "room": "loop",
    "street": "loop",
    "clutter": "loop",
    "warehouse": "aisles",
}


@dataclass(frozen=True, eq=False)
class Scene:
    """A synthetic scene.

    Attributes
    ----------
    name
        Builder name (a key of :data:`SCENES`).
    line_ids
        ``(n,)`` int64, unique, non-negative.
    segments_world
        ``(n, 2, 3)`` float64: the two world endpoints ``p`` and ``q`` of each segment.
    free_space_min, free_space_max
        Corners (world, metres) of the box a camera centre may occupy; its z range is the eye
        height band.
    default_trajectory
        Name of the trajectory that suits the scene (a key of ``TRAJECTORIES``).
    obstacles
        ``(k, 2, 3)`` float64: ``[low, high]`` corners of boxes inside the free-space box that a
        camera must not enter (the racks of ``warehouse``; empty for the other scenes).
    route
        ``(k, 2)`` float64 or ``None``: the corners (world x, y) of a closed tour through the
        free space that avoids the obstacles (the aisles of ``warehouse``), followed by the
        ``aisles`` trajectory; the tour starts at ``route[0]`` and returns to it.
    """

    name: str
    line_ids: np.ndarray
    segments_world: np.ndarray
    free_space_min: np.ndarray
    free_space_max: np.ndarray
    default_trajectory: str
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))
    route: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.line_ids)

    @property
    def free_space_centre(self) -> np.ndarray:
        """Centre of the free-space box."""
        return 0.5 * (self.free_space_min + self.free_space_max)


#: Samples per segment of the occlusion test (:func:`unoccluded_parts`).
OCCLUSION_SAMPLES = 16
#: Obstacle boxes hide what is behind them shrunk by this much (m), so that the lines on their
#: own faces and edges stay visible.
OCCLUSION_INSET_M = 0.05


def unoccluded_parts(
    segments_world: np.ndarray,
    centre: np.ndarray,
    boxes: np.ndarray,
    samples: int = OCCLUSION_SAMPLES,
    inset_m: float = OCCLUSION_INSET_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Trim world segments ``(n, 2, 3)`` to the part a camera at ``centre`` sees past ``boxes``.

    Each segment is sampled at ``samples`` equally spaced points (endpoints included); a sample
    is hidden when the straight sight line from ``centre`` to it crosses one of the boxes
    ``(k, 2, 3)`` (``[low, high]``, shrunk by ``inset_m``). A segment keeps its longest run of
    seen samples (its endpoints are those samples, so a trimmed end is within one sample
    spacing of the true occlusion boundary; a segment seen whole is returned unchanged).

    Returns
    -------
    segments : (n, 2, 3) float64
        The trimmed segments (defined where ``keep`` is true).
    keep : (n,) bool
        Segments with a seen run of at least two samples.
    """
    segments_world = np.asarray(segments_world, dtype=np.float64).reshape(-1, 2, 3)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 3)
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    n = len(segments_world)
    keep = np.ones(n, dtype=bool)
    trimmed = segments_world.copy()
    if n == 0 or len(boxes) == 0:
        return trimmed, keep
    low = boxes[:, 0] + inset_m - centre  # (k, 3), camera-centred
    high = boxes[:, 1] - inset_m - centre
    p = segments_world[:, 0] - centre
    direction = segments_world[:, 1] - segments_world[:, 0]
    # only pairs whose sight triangle (centre, p, q) has a bounding box overlapping the box
    q = p + direction
    tri_low = np.minimum(np.minimum(p, q), 0.0)
    tri_high = np.maximum(np.maximum(p, q), 0.0)
    overlap = np.all((tri_low[:, None, :] < high) & (tri_high[:, None, :] > low), axis=2)
    pair_rows, pair_boxes = np.nonzero(overlap)  # sorted by row
    if len(pair_rows) == 0:
        return trimmed, keep
    t = np.linspace(0.0, 1.0, samples)
    sight = p[pair_rows, None, :] + t[None, :, None] * direction[pair_rows, None, :]  # (m, s, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / sight
        t_low = low[pair_boxes, None, :] * inverse
        t_high = high[pair_boxes, None, :] * inverse
    t_near = np.minimum(t_low, t_high).max(axis=2)  # (m, s)
    t_far = np.maximum(t_low, t_high).min(axis=2)
    hit = (t_near < t_far) & (t_far > 0.0) & (t_near < 1.0)
    first = np.flatnonzero(np.r_[True, pair_rows[1:] != pair_rows[:-1]])
    hidden = np.logical_or.reduceat(hit, first, axis=0)  # (r, s) per row with a pair
    touched = hidden.any(axis=1)
    rows, hidden = pair_rows[first][touched], hidden[touched]
    if len(rows) == 0:
        return trimmed, keep
    # the longest run of seen samples of each touched row
    seen = np.zeros((len(rows), samples + 2), dtype=np.int8)
    seen[:, 1:-1] = ~hidden
    change = np.diff(seen, axis=1)
    run_rows, run_starts = np.nonzero(change == 1)
    _, run_ends = np.nonzero(change == -1)  # exclusive; same row-major order as the starts
    keep[rows] = False
    if len(run_rows) == 0:
        return trimmed, keep
    order = np.lexsort((run_starts - run_ends, run_rows))
    with_runs, best = np.unique(run_rows[order], return_index=True)
    best = order[best]
    start, end = run_starts[best], run_ends[best] - 1
    rows = rows[with_runs]
    base = segments_world[rows, 0]
    trimmed[rows, 0] = base + t[start, None] * direction[rows]
    trimmed[rows, 1] = base + t[end, None] * direction[rows]
    keep[rows] = end > start
    return trimmed, keep


class _SegmentCollector:
    """Accumulates segments; helpers for the shapes man-made scenes are made of."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.points: list[tuple[np.ndarray, np.ndarray]] = []

    def __len__(self) -> int:
        return len(self.points)

    def add(self, p, q) -> None:
        p = np.asarray(p, dtype=float)
        q = np.asarray(q, dtype=float)
        if np.linalg.norm(q - p) > 1e-6:
            self.points.append((p, q))

    def add_polygon(self, corners, closed: bool = True) -> None:
        corners = [np.asarray(c, dtype=float) for c in corners]
        count = len(corners) if closed else len(corners) - 1
        for i in range(count):
            self.add(corners[i], corners[(i + 1) % len(corners)])

    def add_rectangle(self, corner, u, v) -> None:
        """Add the 4 edges of the rectangle corner, corner+u, corner+u+v, corner+v."""
        corner, u, v = (np.asarray(x, dtype=float) for x in (corner, u, v))
        self.add_polygon([corner, corner + u, corner + u + v, corner + v])

    def add_box(self, low, high) -> None:
        """Add the 12 edges of an axis-aligned box."""
        low = np.asarray(low, dtype=float)
        high = np.asarray(high, dtype=float)
        size = high - low
        for axis in range(3):
            others = [a for a in range(3) if a != axis]
            for i in (0, 1):
                for j in (0, 1):
                    p = low.copy()
                    p[others[0]] += i * size[others[0]]
                    p[others[1]] += j * size[others[1]]
                    q = p.copy()
                    q[axis] += size[axis]
                    self.add(p, q)

    def add_broken(self, p, q, piece_m: float = 2.5, gap_m: float = 0.15) -> None:
        """Add the straight edge p→q as pieces about ``piece_m`` long with small gaps."""
        p = np.asarray(p, dtype=float)
        q = np.asarray(q, dtype=float)
        length = float(np.linalg.norm(q - p))
        pieces = max(1, round(length / piece_m))
        direction = (q - p) / length
        cuts = np.linspace(0.0, length, pieces + 1)
        if pieces > 1:
            jitter = self.rng.uniform(-0.2, 0.2, size=pieces - 1) * (length / pieces)
            cuts[1:-1] += jitter
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            start = a + (gap_m / 2 if a > 0 else 0.0)
            end = b - (gap_m / 2 if b < length else 0.0)
            if end - start > 0.1:
                self.add(p + start * direction, p + end * direction)

    def build(
        self, name, free_low, free_high, default_trajectory, id_offset=0, obstacles=(), route=None
    ) -> Scene:
        segments = np.array([[p, q] for p, q in self.points], dtype=np.float64).reshape(-1, 2, 3)
        line_ids = np.arange(id_offset, id_offset + len(segments), dtype=np.int64)
        return Scene(
            name=name,
            line_ids=line_ids,
            segments_world=segments,
            free_space_min=np.asarray(free_low, dtype=float),
            free_space_max=np.asarray(free_high, dtype=float),
            default_trajectory=default_trajectory,
            obstacles=np.asarray(obstacles, dtype=np.float64).reshape(-1, 2, 3),
            route=None if route is None else np.asarray(route, dtype=np.float64).reshape(-1, 2),
        )


def _wall_frame(wall: int, extent_x: float, extent_y: float):
    """Origin, along-wall unit vector and inward normal of wall 0..3 of a box room at z = 0.

    Walls go anticlockwise seen from above: y = 0, x = extent_x, y = extent_y, x = 0.
    """
    if wall == 0:
        return np.array([0.0, 0.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), extent_x
    if wall == 1:
        return np.array([extent_x, 0, 0.0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0]), extent_y
    if wall == 2:
        return (
            np.array([extent_x, extent_y, 0.0]),
            np.array([-1.0, 0, 0]),
            np.array([0, -1.0, 0]),
            extent_x,
        )
    return np.array([0, extent_y, 0.0]), np.array([0, -1.0, 0]), np.array([1.0, 0, 0]), extent_y


_UP = np.array([0.0, 0.0, 1.0])


def _door(c: _SegmentCollector, base, along, normal, width=0.9, height=2.1) -> None:
    """Add a door: outer frame (two jambs and the head) and the door leaf inside it."""
    base = base + 0.005 * normal
    c.add(base, base + height * _UP)
    c.add(base + width * along, base + width * along + height * _UP)
    c.add(base + height * _UP, base + width * along + height * _UP)
    inset = 0.07
    leaf = base + inset * along + 0.01 * normal
    c.add(leaf, leaf + (height - inset) * _UP)
    c.add(
        leaf + (width - 2 * inset) * along,
        leaf + (width - 2 * inset) * along + (height - inset) * _UP,
    )
    c.add(
        leaf + (height - inset) * _UP, leaf + (width - 2 * inset) * along + (height - inset) * _UP
    )
    # handle
    handle = leaf + (width - 2 * inset - 0.1) * along + 1.0 * _UP + 0.04 * normal
    c.add(handle, handle - 0.12 * along)


def _window(c: _SegmentCollector, base, along, normal, width=1.2, height=1.3, mullions=True):
    """Add a window: outer frame, inner frame, and a cross of mullions."""
    base = base + 0.005 * normal
    c.add_rectangle(base, width * along, height * _UP)
    inset = 0.06
    inner = base + inset * (along + _UP) + 0.01 * normal
    c.add_rectangle(inner, (width - 2 * inset) * along, (height - 2 * inset) * _UP)
    if mullions:
        mid = inner + 0.5 * (width - 2 * inset) * along
        c.add(mid, mid + (height - 2 * inset) * _UP)
        mid = inner + 0.5 * (height - 2 * inset) * _UP
        c.add(mid, mid + (width - 2 * inset) * along)


def _panel(c: _SegmentCollector, base, along, normal, width, height) -> None:
    """Add a flat rectangle on a wall (poster, whiteboard, notice board)."""
    c.add_rectangle(base + 0.01 * normal, width * along, height * _UP)


def _desk(c: _SegmentCollector, corner, along, normal, length=1.4, depth=0.7, height=0.75):
    """Add a desk: the top and bottom outlines of its top slab, and four legs."""
    thickness = 0.04
    top = corner + (height - thickness) * _UP
    corners = [
        top,
        top + length * along,
        top + length * along + depth * normal,
        top + depth * normal,
    ]
    for lift in (0.0, thickness):
        c.add_polygon([p + lift * _UP for p in corners])
    for p in corners:
        leg = corner + (p - top) * 0.95 + 0.025 * (along + normal)
        c.add(leg, leg + (height - thickness) * _UP)


def _cabinet(c: _SegmentCollector, corner, along, normal, width=0.8, depth=0.45, height=1.9):
    """Add a cabinet: a box with doors and shelves visible as lines on its front."""
    p0 = corner
    box = [p0, p0 + width * along, p0 + width * along + depth * normal, p0 + depth * normal]
    for z in (0.0, height):
        c.add_polygon([p + z * _UP for p in box])
    for p in box:
        c.add(p, p + height * _UP)
    front = p0 + depth * normal + 0.005 * normal
    c.add(
        front + 0.5 * width * along + 0.05 * _UP,
        front + 0.5 * width * along + (height - 0.05) * _UP,
    )
    for z in np.linspace(0.4, height - 0.4, 3):
        c.add(front + 0.05 * along + z * _UP, front + (width - 0.05) * along + z * _UP)


def corridor(size: int | None, rng: np.random.Generator) -> Scene:
    """Office corridor along +x: doors on both walls, ceiling lights, notice boards.

    Width 2.2 m, height 2.7 m; the length grows with ``size`` (about 8.5 segments per metre).
    The free space is a thin tube along the centre line, so forward motion is parallel to the
    long edges (the degenerate case for lines parallel to the motion).
    """
    size = 400 if size is None else size
    width, height = 2.2, 2.7
    length = max(8.0, size / 8.5)
    c = _SegmentCollector(rng)
    y_walls = (-width / 2, width / 2)
    for y in y_walls:
        for z in (0.0, height):
            c.add_broken([0.0, y, z], [length, y, z], piece_m=2.0)
        # skirting board top edge
        c.add_broken([0.0, y, 0.1], [length, y, 0.1], piece_m=3.0, gap_m=0.3)
    # end walls
    for x in (0.0, length):
        normal = np.array([1.0 if x == 0.0 else -1.0, 0, 0])
        along = np.array([0, -normal[0], 0.0])
        origin = np.array([x, width / 2 * normal[0], 0.0])
        c.add(origin, origin + height * _UP)
        c.add(origin + width * along, origin + width * along + height * _UP)
        _door(c, origin + 0.65 * along, along, normal)
        _window(
            c,
            origin + 0.25 * along + 2.25 * _UP,
            along,
            normal,
            width=0.5,
            height=0.35,
            mullions=False,
        )
    # walls: doors, panel joints and notice boards, left and right alternating
    for side, y in enumerate(y_walls):
        normal = np.array([0, -np.sign(y), 0.0])
        along = np.array([1.0, 0, 0])
        x = 1.0 + rng.uniform(0, 1.0) + side * 1.5
        while x < length - 2.0:
            kind = rng.random()
            base = np.array([x, y, 0.0])
            if kind < 0.45:
                _door(c, base, along, normal)
                x += 0.9
            elif kind < 0.75:
                w, h = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.9)
                _panel(c, base + rng.uniform(1.2, 1.5) * _UP, along, normal, w, h)
                x += w
            else:
                # vertical panel joint, broken at a chair rail
                c.add(base + 0.1 * _UP + 0.005 * normal, base + 0.9 * _UP + 0.005 * normal)
                c.add(base + 1.0 * _UP + 0.005 * normal, base + height * _UP + 0.005 * normal)
            x += rng.uniform(1.0, 2.5)
    # ceiling lights
    x = 1.5
    while x < length - 1.0:
        c.add_rectangle([x, -0.3, height - 0.005], [0.6, 0, 0], [0, 0.6, 0])
        x += 2.5
    free_low = [min(1.5, length / 4), -0.35, 1.45]
    free_high = [max(length - 1.5, 3 * length / 4), 0.35, 1.65]
    return c.build("corridor", free_low, free_high, DEFAULT_TRAJECTORIES["corridor"])


_MIN_ROOM_AREA_M2 = 12.0


def room(size: int | None, rng: np.random.Generator) -> Scene:
    """Manhattan room / open office: doors, windows, whiteboards, ceiling lights, furniture.

    Height 3 m; the floor area grows with ``size`` (searched so that the room has about
    ``size`` segments; the default is a 12 × 9 m office). Furniture stands along the walls;
    the free space is the interior at least 1.6 m from the walls.
    """
    size = 340 if size is None else size
    # The count grows with the perimeter (wall items) and the area (lights): search the floor
    # area whose room has about ``size`` segments, replaying the same random stream each time.
    state = rng.bit_generator.state
    area = max(_MIN_ROOM_AREA_M2, size / 3.3)
    for _ in range(8):
        rng.bit_generator.state = state
        count = len(_room_segments(area, rng)[0])
        if abs(count - size) <= 0.03 * size or (area <= _MIN_ROOM_AREA_M2 and count > size):
            break
        area = max(_MIN_ROOM_AREA_M2, area * (size / max(count, 1)) ** 1.3)
    rng.bit_generator.state = state
    c, extent_x, extent_y = _room_segments(area, rng)
    margin = min(1.6, 0.3 * extent_y)
    free_low = [margin, margin, 1.4]
    free_high = [extent_x - margin, extent_y - margin, 1.7]
    return c.build("room", free_low, free_high, DEFAULT_TRAJECTORIES["room"])


def _room_segments(area: float, rng: np.random.Generator):
    """Build the segments of a room of floor ``area`` m²: (collector, extent_x, extent_y)."""
    height = 3.0
    extent_x = math.sqrt(area * 1.3)
    extent_y = area / extent_x
    c = _SegmentCollector(rng)
    for wall in range(4):
        origin, along, normal, wall_length = _wall_frame(wall, extent_x, extent_y)
        end = origin + wall_length * along
        c.add_broken(origin, end, piece_m=2.5)
        c.add_broken(origin + height * _UP, end + height * _UP, piece_m=2.5)
        c.add(origin, origin + height * _UP)
        c.add_broken(origin + 0.1 * _UP, end + 0.1 * _UP, piece_m=3.0, gap_m=0.3)
        # items along the wall
        s = rng.uniform(0.4, 1.0)
        while s < wall_length - 1.0:
            base = origin + s * along
            kind = rng.random()
            room_left = wall_length - s - 0.3
            if kind < 0.2 and room_left > 0.9:
                _door(c, base, along, normal)
                s += 0.9
            elif kind < 0.5 and room_left > 1.2:
                w = min(rng.uniform(0.8, 1.6), room_left)
                _window(c, base + 0.9 * _UP, along, normal, width=w, height=1.4)
                s += w
            elif kind < 0.65 and room_left > 1.0:
                w = min(rng.uniform(0.8, 2.0), room_left)
                _panel(c, base + 0.9 * _UP, along, normal, w, rng.uniform(0.6, 1.1))
                s += w
            elif kind < 0.85 and room_left > 1.4:
                _desk(c, base + 0.05 * normal, along, normal)
                s += 1.4
            elif room_left > 0.8:
                _cabinet(c, base + 0.02 * normal, along, normal)
                s += 0.8
            s += rng.uniform(0.3, 1.2)
    # ceiling lights on a grid
    for x in np.arange(1.5, extent_x - 1.0, 2.4):
        for y in np.arange(1.5, extent_y - 1.0, 2.4):
            c.add_rectangle([x, y, height - 0.005], [1.2, 0, 0], [0, 0.6, 0])
    return c, extent_x, extent_y


def street(size: int | None, rng: np.random.Generator) -> Scene:
    """Street between two rows of building façades along +x, with curbs and lamp posts.

    Façades at y = ±7 m with floors, window grids, shop fronts and doors; curbs at y = ±5 m.
    The length grows with ``size`` (about 25 segments per metre of street).
    """
    size = 1200 if size is None else size
    length = max(8.0, size / 25.0)
    facade_y = 7.0
    c = _SegmentCollector(rng)
    for side in (-1.0, 1.0):
        y = side * facade_y
        normal = np.array([0, -side, 0.0])
        along = np.array([1.0, 0, 0])
        x = 0.0
        while x < length:
            building_width = min(rng.uniform(8.0, 15.0), length - x)
            if building_width < 4.0:
                break
            floors = int(rng.integers(3, 7)) if size >= 400 else int(rng.integers(1, 3))
            floor_height = rng.uniform(2.8, 3.4)
            building_height = floors * floor_height + 0.6
            base = np.array([x, y, 0.0])
            c.add(base, base + building_height * _UP)
            c.add(
                base + building_width * along, base + building_width * along + building_height * _UP
            )
            c.add_broken(
                base + building_height * _UP,
                base + building_width * along + building_height * _UP,
                4.0,
                0.0,
            )
            for floor in range(1, floors):
                z = floor * floor_height
                c.add_broken(base + z * _UP, base + building_width * along + z * _UP, 4.0, 0.2)
            # shop front or doors on the ground floor
            s = 0.5
            while s < building_width - 1.5:
                if rng.random() < 0.5:
                    w = min(rng.uniform(1.5, 3.0), building_width - s - 0.5)
                    _window(c, base + s * along + 0.4 * _UP, along, normal, width=w, height=2.0)
                    s += w
                else:
                    _door(c, base + s * along, along, normal, width=1.1, height=2.3)
                    s += 1.1
                s += rng.uniform(0.5, 1.5)
            # upper floors: a regular window grid
            window_w = rng.uniform(1.0, 1.5)
            spacing = rng.uniform(2.2, 3.2)
            columns = max(1, int((building_width - 1.0) / spacing))
            offset = (building_width - (columns - 1) * spacing - window_w) / 2
            for floor in range(1, floors):
                for col in range(columns):
                    corner = (
                        base + (offset + col * spacing) * along + (floor * floor_height + 0.9) * _UP
                    )
                    _window(
                        c,
                        corner,
                        along,
                        normal,
                        width=window_w,
                        height=1.4,
                        mullions=rng.random() < 0.5,
                    )
            x += building_width + rng.uniform(0.0, 1.0)
        # curb and sidewalk edge
        c.add_broken([0.0, side * 5.0, 0.15], [length, side * 5.0, 0.15], piece_m=3.0, gap_m=0.3)
        c.add_broken([0.0, side * 5.0, 0.0], [length, side * 5.0, 0.0], piece_m=3.0, gap_m=0.3)
        # lamp posts
        for x_post in np.arange(5.0, length - 2.0, 15.0):
            foot = np.array([x_post + (0 if side < 0 else 7.5), side * 5.4, 0.15])
            top = foot + 5.0 * _UP
            c.add(foot, top)
            c.add(top, top - side * np.array([0, 1.2, 0]))
    # lane markings (dashes)
    for x_dash in np.arange(2.0, length - 2.0, 6.0):
        c.add([x_dash, 0.0, 0.005], [x_dash + 3.0, 0.0, 0.005])
    free_low = [min(4.0, length / 4), -2.5, 1.4]
    free_high = [max(length - 4.0, 3 * length / 4), 2.5, 1.7]
    return c.build("street", free_low, free_high, DEFAULT_TRAJECTORIES["street"])


def clutter(size: int | None, rng: np.random.Generator) -> Scene:
    """Random clutter: segments of random direction and length (0.3–2 m) around a free box.

    The field is square, 4 m high, with about 5 segments per square metre of floor; segments
    do not enter the free space (expanded by 0.5 m).
    """
    size = 500 if size is None else size
    side = max(8.0, math.sqrt(size / 5.0))
    free_low = np.array([side * 0.3, side * 0.3, 1.3])
    free_high = np.array([side * 0.7, side * 0.7, 1.8])
    keep_out_low = free_low - 0.5
    keep_out_high = free_high + 0.5
    c = _SegmentCollector(rng)
    samples = np.linspace(0.0, 1.0, 11)[:, None]
    attempts = 0
    while len(c) < size and attempts < 100 * size:
        attempts += 1
        p = rng.uniform([0.0, 0.0, 0.0], [side, side, 4.0])
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        q = p + rng.uniform(0.3, 2.0) * direction
        points = p + samples * (q - p)
        inside = np.all((points > keep_out_low) & (points < keep_out_high), axis=1)
        if inside.any():
            continue
        c.add(p, q)
    return c.build("clutter", free_low, free_high, DEFAULT_TRAJECTORIES["clutter"])


#: The step (m per frame) the warehouse's ``aisles`` tour is sized for when ``simulate`` picks
#: the number of blocks: 1 m/s at 20 frames per second.
WAREHOUSE_STEP_M = 0.05
#: Radius (m) of the rounded corners of the ``aisles`` tour.
AISLE_CORNER_RADIUS_M = 0.8
#: Default number of blocks of ``warehouse`` when neither a size nor a frame count is given.
WAREHOUSE_DEFAULT_BLOCKS = 2

_RACK_DEPTH_M = 1.1  # front to back upright of a rack row
_AISLE_WIDTH_M = 2.9  # clear width between two rack rows
_BAY_WIDTH_M = 2.5  # beam length
_BAYS_PER_ROW = 3
_UPRIGHT_HEIGHT_M = 4.4
_BEAM_LEVELS_M = (1.4, 2.8, 4.2)
_FRONT_AISLE_M = 5.0  # racks start at y = 0, the front wall is at y = -5 m
_BACK_AISLE_M = 3.5
_LEFT_END_M = 3.0  # from the left wall to the first rack row
_OUTBOUND_LANE_Y = -1.2  # the tour's lanes in the front aisle: outbound and return
_RETURN_LANE_Y = -2.8
_BACK_LANE_FROM_RACKS_M = 1.6  # the tour's lane in the back aisle, from the rack ends


def _warehouse_geometry(blocks: int) -> dict:
    """Layout numbers of a warehouse of ``blocks`` blocks (x of rack rows and aisles, extents)."""
    unit = _RACK_DEPTH_M + _AISLE_WIDTH_M
    row_x = _LEFT_END_M + unit * np.arange(blocks + 1)  # low x of each rack row
    aisle_x = row_x + _RACK_DEPTH_M + 0.5 * _AISLE_WIDTH_M  # centre of the aisle right of a row
    row_length = _BAYS_PER_ROW * _BAY_WIDTH_M
    return {
        "row_x": row_x,
        "aisle_x": aisle_x,
        "row_length": row_length,
        "extent_x": float(row_x[-1] + _RACK_DEPTH_M + _AISLE_WIDTH_M),
        "y_min": -_FRONT_AISLE_M,
        "y_max": row_length + _BACK_AISLE_M,
    }


def _warehouse_route(geometry: dict, blocks: int) -> np.ndarray:
    """Corners of the closed tour: a serpentine up and down the aisles, back along the front.

    The tour starts (``route[0]``) in the front aisle, half way between its left turn and the
    first aisle, heading +x.
    """
    x_turn = 0.5 * _LEFT_END_M
    y_out, y_back = _OUTBOUND_LANE_Y, geometry["row_length"] + _BACK_LANE_FROM_RACKS_M
    aisle_x = geometry["aisle_x"]
    corners = [(0.5 * (x_turn + aisle_x[0]), y_out)]
    for k in range(blocks):
        ends = (y_out, y_back) if k % 2 == 0 else (y_back, y_out)
        corners += [(aisle_x[k], ends[0]), (aisle_x[k], ends[1])]
    # the end aisle (right of the closing rack row) down to the return lane
    corners += [(aisle_x[blocks], corners[-1][1]), (aisle_x[blocks], _RETURN_LANE_Y)]
    corners += [(x_turn, _RETURN_LANE_Y), (x_turn, y_out)]
    return np.array(corners, dtype=np.float64)


def _rack_row(c: _SegmentCollector, x: float, length: float, levels: int) -> None:
    """Add one rack row at ``x`` (low x), along +y from y = 0: upright frames, beams, markings."""
    depth, height = _RACK_DEPTH_M, _UPRIGHT_HEIGHT_M
    frame_y = np.linspace(0.0, length, _BAYS_PER_ROW + 1)
    for y in frame_y:
        for face in (x, x + depth):
            c.add([face, y, 0.0], [face, y, height])
    # the end frames, seen from the cross aisles: a diagonal brace and a row sign
    for y, sign in ((0.0, -1.0), (length, 1.0)):
        c.add([x, y, 0.3], [x + depth, y, 1.9])
        c.add_rectangle([x + 0.15, y + 0.01 * sign, 2.2], [depth - 0.3, 0, 0], [0, 0, 0.5])
    for y0, y1 in zip(frame_y[:-1], frame_y[1:], strict=True):
        for z in _BEAM_LEVELS_M[:levels]:
            for face in (x, x + depth):
                c.add([face, y0 + 0.05, z], [face, y1 - 0.05, z])
    # yellow floor markings along both faces (in the aisles)
    for face in (x - 0.1, x + depth + 0.1):
        c.add_broken([face, 0.0, 0.0], [face, length, 0.0], piece_m=2.5, gap_m=0.3)


def _dock_door(c: _SegmentCollector, x: float, y: float, width: float = 3.0) -> None:
    """Add a sectional dock door in the front wall (normal +y): jambs, head, a panel joint."""
    low, high = np.array([x - width / 2, y + 0.01, 0.0]), np.array([x + width / 2, y + 0.01, 0.0])
    c.add(low, low + 3.5 * _UP)
    c.add(high, high + 3.5 * _UP)
    c.add(low + 3.5 * _UP, high + 3.5 * _UP)
    c.add(low + 1.75 * _UP + [0.05, 0, 0], high + 1.75 * _UP - [0.05, 0, 0])


def _warehouse_walls(c: _SegmentCollector, g: dict, rng: np.random.Generator) -> None:
    """Walls: floor edge and plinth lines, building columns, doors, signs, dock doors."""
    extent_x, y_min, y_max, aisle_x = g["extent_x"], g["y_min"], g["y_max"], g["aisle_x"]
    # corners anticlockwise from above: front (y_min), right (x = extent_x), back, left
    corners = [
        np.array(p)
        for p in ([0.0, y_min, 0.0], [extent_x, y_min, 0.0], [extent_x, y_max, 0.0],
                  [0.0, y_max, 0.0])
    ]
    for wall in range(4):
        p, q = corners[wall], corners[(wall + 1) % 4]
        for z in (0.0, 1.2):
            c.add_broken(p + z * _UP, q + z * _UP, piece_m=6.0, gap_m=0.3)
    # building columns (the two edges of a 0.3 m pilaster): opposite every rack row on the back
    # wall, every ~5 m on the side walls
    for x in g["row_x"] + 0.5 * _RACK_DEPTH_M:
        for dx in (-0.15, 0.15):
            c.add([x + dx, y_max - 0.3, 0.0], [x + dx, y_max - 0.3, 6.0])
    for x, inward in ((0.0, 1.0), (extent_x, -1.0)):
        for y in np.linspace(y_min, y_max, max(2, round((y_max - y_min) / 5.0)) + 1)[1:-1]:
            for dy in (-0.15, 0.15):
                c.add([x + 0.3 * inward, y + dy, 0.0], [x + 0.3 * inward, y + dy, 6.0])
    # back wall: a door or a notice board opposite every aisle
    back_along, back_normal = np.array([-1.0, 0, 0]), np.array([0, -1.0, 0])
    for x in aisle_x:
        base = np.array([x + 0.45, y_max, 0.0])
        if rng.random() < 0.5:
            _door(c, base, back_along, back_normal)
        else:
            _panel(c, base + 1.1 * _UP, back_along, back_normal, 0.9, 0.7)
    # side walls: a door in the front aisle, signs and panels at eye level along the aisles
    for x, inward in ((0.0, 1.0), (extent_x, -1.0)):
        normal = np.array([inward, 0.0, 0.0])
        along = np.array([0.0, inward, 0.0])  # left to right seen from inside
        _door(c, np.array([x, -3.5 - 0.45 * inward, 0.0]), along, normal)
        for y in np.arange(-2.5, y_max - 1.0, 2.0):
            w, h = rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.8)
            _panel(c, np.array([x, y, rng.uniform(1.0, 1.6)]), along, normal, w, h)
    # dock doors in the front wall, one every second block, and the front aisle's floor markings
    for x in aisle_x[:-1:2]:
        _dock_door(c, float(x), y_min)
    c.add_broken([0.0, -0.5, 0.0], [extent_x, -0.5, 0.0], piece_m=4.0, gap_m=0.5)


def warehouse(size: int | None, rng: np.random.Generator, blocks: int | None = None) -> Scene:
    """Warehouse: blocks of pallet-rack rows and aisles between a front and a back cross aisle.

    Block ``k`` is rack row ``k`` and the aisle on its right (+x); a closing rack row and an end
    aisle follow the last block. Rack rows run along +y: 3 bays of 2.5 m, 1.1 m deep, 4.4 m
    high, upright frames with a diagonal brace and a row sign at both ends, beams on both faces
    at 2 or 3 levels, floor markings along the faces; aisles are 2.9 m wide. The front cross
    aisle (5 m, dock doors in its wall, a stop line before the racks) and the back one (3.5 m,
    doors and notice boards opposite the aisles) join them; the walls carry a floor edge and a
    plinth line, building columns and signs. The racks are loaded: they are the
    scene's ``obstacles``, which hide what is behind them in ``simulate``. The scene grows
    along +x, one block (about 51 segments, 153 more for the rest) at a time: ``blocks`` sets
    the number, else ``size`` (segments) gives ``max(1, round((size - 153) / 51))``, else
    :data:`WAREHOUSE_DEFAULT_BLOCKS`; ``simulate`` without a size picks the blocks whose tour
    fits the frame count at 5 cm per frame (:func:`warehouse_blocks_for_frames`, about one block
    per 360 frames).
    Its ``route`` tours the aisles (trajectory ``aisles``; the other trajectories ignore the
    racks and cross them).
    """
    if blocks is None:
        blocks = (
            WAREHOUSE_DEFAULT_BLOCKS
            if size is None
            else max(1, round((size - _WAREHOUSE_FIXED_SEGMENTS) / _WAREHOUSE_SEGMENTS_PER_BLOCK))
        )
    if blocks < 1:
        raise ValueError(f"a warehouse needs at least 1 block, got {blocks}")
    g = _warehouse_geometry(blocks)
    length, extent_x, y_min, y_max = g["row_length"], g["extent_x"], g["y_min"], g["y_max"]
    c = _SegmentCollector(rng)
    for x in g["row_x"]:
        _rack_row(c, float(x), length, int(rng.integers(2, 4)))
    _warehouse_walls(c, g, rng)
    obstacles = [
        [[x, 0.0, 0.0], [x + _RACK_DEPTH_M, length, _UPRIGHT_HEIGHT_M]] for x in g["row_x"]
    ]
    margin = 0.6
    free_low = [margin, y_min + margin, 1.4]
    free_high = [extent_x - margin, y_max - margin, 1.7]
    return c.build(
        "warehouse",
        free_low,
        free_high,
        DEFAULT_TRAJECTORIES["warehouse"],
        obstacles=obstacles,
        route=_warehouse_route(g, blocks),
    )


#: Segments of a warehouse: about ``_WAREHOUSE_FIXED_SEGMENTS`` + this many per block (measured
#: means; they turn a size into a number of blocks and back).
_WAREHOUSE_SEGMENTS_PER_BLOCK = 51
_WAREHOUSE_FIXED_SEGMENTS = 153


#: A scene builder: ``builder(size, rng) -> Scene``; ``size=None`` means the default size.
SceneBuilder = Callable[[int | None, np.random.Generator], Scene]

#: Scene builders by name.
SCENES: dict[str, SceneBuilder] = {
    "corridor": corridor,
    "room": room,
    "street": street,
    "clutter": clutter,
    "warehouse": warehouse,
}


def warehouse_tour_length(blocks: int, corner_radius_m: float = AISLE_CORNER_RADIUS_M) -> float:
    """Length (m) of the ``aisles`` tour of a warehouse of ``blocks`` blocks.

    17.6 m per block; an odd number of blocks adds the end aisle (the tour must come back to the
    front aisle): 37.8 m for 1 block, 45.2 for 2, 73.1 for 3, 80.4 for 4, 186.1 for 10.
    """
    route = _warehouse_route(_warehouse_geometry(blocks), blocks)
    sides = np.diff(np.vstack([route, route[:1]]), axis=0)
    lengths = np.linalg.norm(sides, axis=1)
    units = sides / lengths[:, None]
    previous = np.roll(units, 1, axis=0)
    turns = np.abs(previous[:, 0] * units[:, 1] - previous[:, 1] * units[:, 0]) > 1e-9
    # every turn is a right angle whose sides are at least two radii long
    return float(lengths.sum() - np.count_nonzero(turns) * (2.0 - math.pi / 2) * corner_radius_m)


def warehouse_blocks_for_frames(frames: int) -> int:
    """Return the number of warehouse blocks whose ``aisles`` tour fits ``frames`` frames best.

    The one whose tour, walked at :data:`WAREHOUSE_STEP_M` per frame, is closest to the frame
    count: about ``frames / 360`` for long logs (1 block up to 829 frames, 2 up to 1182, 3 up to
    1534, 10 for 4000), so the camera walks at about 1 m/s (3.8–6.2 cm per frame from 700
    frames on).
    """
    target = WAREHOUSE_STEP_M * frames
    blocks = 1
    while warehouse_tour_length(blocks + 1) - target < target - warehouse_tour_length(blocks):
        blocks += 1
    return blocks


def scene_size_for_frames(name: str, frames: int) -> int | None:
    """Size for a scene that grows with the trajectory, or ``None`` (the scene's default).

    ``warehouse``: the size of :func:`warehouse_blocks_for_frames` blocks; the other scenes:
    ``None``.
    """
    if name != "warehouse":
        return None
    blocks = warehouse_blocks_for_frames(frames)
    return _WAREHOUSE_FIXED_SEGMENTS + blocks * _WAREHOUSE_SEGMENTS_PER_BLOCK


def build_scene(
    name: str, size: int | None = None, rng: np.random.Generator | None = None
) -> Scene:
    """Build the scene ``name`` (a key of :data:`SCENES`) with about ``size`` segments.

    Raises
    ------
    KeyError
        If the name is unknown (the message lists the known names).
    """
    if name not in SCENES:
        raise KeyError(f"unknown scene {name!r}; known scenes: {', '.join(SCENES)}")
    if size is not None and size < 1:
        raise ValueError(f"scene size must be positive, got {size}")
    return SCENES[name](size, rng if rng is not None else np.random.default_rng(0))
