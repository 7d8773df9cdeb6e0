"""Camera trajectories through a scene's free space.

Each builder returns the true camera poses ``world_T_camera`` (``gtsam.Pose3``, T_world_camera;
camera x right, y down, z forward; world z up). Cameras look where a walking person or a robot
would: forward along the direction of travel, nearly level (a few degrees down), with a small
head bob and sway so that no two frames are exactly degenerate. Every pattern is completed in
the number of frames asked for (the step grows when fewer frames are asked).

- ``loop``: an ellipse inscribed in the free space, travelled once; the last frame comes back
  next to the first (a loop closure).
- ``forward``: a straight walk along the long axis of the free space (down a corridor: the lines
  parallel to the motion are the degenerate case for triangulation).
- ``lawnmower``: rows along the long axis joined by U-turns.
- ``sweep``: rotation-dominant: one full turn on the spot, with a small circle of the camera
  centre (radius 0.15 m) and a slow pitch nod.
- ``aisles``: the scene's closed ``route`` with rounded corners (``warehouse``: up and down
  every aisle, then back along the front cross aisle, the opposite way, to the start: lines
  leave the view and come back, one loop closure); round the free-space box in scenes without
  a route.

Registry: :data:`TRAJECTORIES` maps a name to a :class:`TrajectoryBuilder`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import gtsam
import numpy as np

from linebackend.datasets.scenes import AISLE_CORNER_RADIUS_M, Scene

_WORLD_UP = np.array([0.0, 0.0, 1.0])
#: Default downward tilt of the camera (rad).
DEFAULT_PITCH_DOWN_RAD = math.radians(4.0)


def look_direction_pose(
    position: np.ndarray, yaw_rad: float, pitch_down_rad: float = 0.0, roll_rad: float = 0.0
) -> gtsam.Pose3:
    """T_world_camera of a camera at ``position`` looking along heading ``yaw_rad``.

    ``yaw_rad`` is the heading in the world x-y plane measured from +x towards +y; a positive
    ``pitch_down_rad`` tilts the optical axis down; ``roll_rad`` rolls about the optical axis.
    """
    forward = np.array(
        [
            math.cos(yaw_rad) * math.cos(pitch_down_rad),
            math.sin(yaw_rad) * math.cos(pitch_down_rad),
            -math.sin(pitch_down_rad),
        ]
    )
    right = np.cross(forward, _WORLD_UP)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    if roll_rad:
        c, s = math.cos(roll_rad), math.sin(roll_rad)
        right, down = c * right + s * down, -s * right + c * down
    world_R_camera = np.column_stack([right, down, forward])
    return gtsam.Pose3(gtsam.Rot3(world_R_camera), np.asarray(position, dtype=float))


def _bob(s: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Head bob (m), yaw sway (rad) and pitch nod (rad) at path parameters ``s`` in [0, 1)."""
    steps = max(frames / 8.0, 1.0)
    bob = 0.02 * np.sin(2 * math.pi * steps * s)
    sway = math.radians(2.0) * np.sin(2 * math.pi * 2.3 * s + 0.4)
    nod = math.radians(1.5) * np.sin(2 * math.pi * 1.7 * s + 1.1)
    return bob, sway, nod


def _along_path(points: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Resample a dense 2D polyline at ``frames`` equal arc-length steps: positions and headings."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    targets = np.linspace(0.0, arc[-1], frames)
    x = np.interp(targets, arc, points[:, 0])
    y = np.interp(targets, arc, points[:, 1])
    tangent = np.gradient(points, axis=0)
    yaw_dense = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    yaw = np.interp(targets, arc, yaw_dense)
    return np.column_stack([x, y]), yaw


def _poses(scene: Scene, xy: np.ndarray, yaw: np.ndarray, frames: int) -> list[gtsam.Pose3]:
    s = np.arange(frames) / max(frames, 1)
    bob, sway, nod = _bob(s, frames)
    z0 = float(scene.free_space_centre[2])
    low, high = scene.free_space_min, scene.free_space_max
    poses = []
    for i in range(frames):
        position = np.array([xy[i, 0], xy[i, 1], z0 + bob[i]])
        position = np.clip(position, low, high)
        poses.append(
            look_direction_pose(position, float(yaw[i] + sway[i]), DEFAULT_PITCH_DOWN_RAD + nod[i])
        )
    return poses


def loop(scene: Scene, frames: int) -> list[gtsam.Pose3]:
    """Travel once round the ellipse inscribed in the free space, looking ahead."""
    centre = scene.free_space_centre
    half = 0.5 * (scene.free_space_max - scene.free_space_min)
    theta = 2 * math.pi * np.arange(frames) / frames
    xy = np.column_stack([centre[0] + half[0] * np.cos(theta), centre[1] + half[1] * np.sin(theta)])
    yaw = np.arctan2(half[1] * np.cos(theta), -half[0] * np.sin(theta))
    return _poses(scene, xy, np.unwrap(yaw), frames)


def forward(scene: Scene, frames: int) -> list[gtsam.Pose3]:
    """Walk straight along the long axis of the free space, looking ahead (a gentle weave)."""
    low, high = scene.free_space_min, scene.free_space_max
    centre = scene.free_space_centre
    s = np.linspace(0.0, 1.0, 400)
    weave = 0.15 * np.sin(2 * math.pi * 1.3 * s)
    if high[0] - low[0] >= high[1] - low[1]:
        dense = np.column_stack(
            [low[0] + s * (high[0] - low[0]), centre[1] + weave * 0.5 * (high[1] - low[1])]
        )
    else:
        dense = np.column_stack(
            [centre[0] + weave * 0.5 * (high[0] - low[0]), low[1] + s * (high[1] - low[1])]
        )
    xy, yaw = _along_path(dense, frames)
    return _poses(scene, xy, yaw, frames)


def lawnmower(scene: Scene, frames: int, rows: int = 4) -> list[gtsam.Pose3]:
    """Rows along the long axis of the free space joined by half-circle U-turns."""
    low, high = scene.free_space_min, scene.free_space_max
    swap = (high[1] - low[1]) > (high[0] - low[0])
    long_lo, long_hi = (low[1], high[1]) if swap else (low[0], high[0])
    short_lo, short_hi = (low[0], high[0]) if swap else (low[1], high[1])
    spacing = (short_hi - short_lo) / (rows - 1)
    radius = spacing / 2
    turn_room = min(radius, 0.25 * (long_hi - long_lo))
    start, end = long_lo + turn_room, long_hi - turn_room
    pieces = []
    for row in range(rows):
        across = short_lo + row * spacing
        along = np.linspace(start, end, 200)
        if row % 2:
            along = along[::-1]
        pieces.append(np.column_stack([along, np.full_like(along, across)]))
        if row + 1 < rows:
            phi = np.linspace(0.0, math.pi, 60)[1:-1]
            sign = 1.0 if row % 2 == 0 else -1.0
            pivot = end if row % 2 == 0 else start
            arc_along = pivot + sign * turn_room * np.sin(phi)
            arc_across = across + radius - radius * np.cos(phi)
            pieces.append(np.column_stack([arc_along, arc_across]))
    dense = np.concatenate(pieces)
    if swap:
        dense = dense[:, ::-1]
    xy, yaw = _along_path(dense, frames)
    return _poses(scene, xy, yaw, frames)


def sweep(scene: Scene, frames: int, radius_m: float = 0.15) -> list[gtsam.Pose3]:
    """Turn once on the spot (rotation-dominant): a small circle and a slow pitch nod."""
    centre = scene.free_space_centre
    s = np.arange(frames) / frames
    yaw = 2 * math.pi * s
    xy = np.column_stack([centre[0] + radius_m * np.cos(yaw), centre[1] + radius_m * np.sin(yaw)])
    poses = []
    for i in range(frames):
        position = np.array([xy[i, 0], xy[i, 1], centre[2]])
        pitch = DEFAULT_PITCH_DOWN_RAD + math.radians(8.0) * math.sin(2 * math.pi * 2 * s[i])
        poses.append(look_direction_pose(position, float(yaw[i]), pitch))
    return poses


def _rounded_tour(corners: np.ndarray, radius_m: float, points_per_m: float = 20.0) -> np.ndarray:
    """Dense closed 2D polyline through ``corners`` (closed), each corner a circular arc.

    A corner's radius is ``radius_m``, or less where a neighbouring side is shorter than two
    radii. The polyline starts at ``corners[0]`` and ends there; ``corners[0]`` must lie on a
    straight side (a point between two collinear sides, not a turn).
    """
    n = len(corners)
    sides = [corners[(i + 1) % n] - corners[i] for i in range(n)]
    lengths = [float(np.linalg.norm(v)) for v in sides]
    units = [v / max(length, 1e-12) for v, length in zip(sides, lengths, strict=True)]
    pieces = [corners[:1]]
    for i in range(1, n + 1):
        corner = corners[i % n]
        incoming, outgoing = units[i - 1], units[i % n]
        turn = math.atan2(
            incoming[0] * outgoing[1] - incoming[1] * outgoing[0], float(incoming @ outgoing)
        )
        if abs(turn) < 1e-9:
            continue
        cut = math.tan(abs(turn) / 2)
        radius = min(radius_m, 0.5 * lengths[i - 1] / cut, 0.5 * lengths[i % n] / cut)
        start = corner - radius * cut * incoming
        left = np.array([-incoming[1], incoming[0]]) * math.copysign(1.0, turn)
        centre = start + radius * left
        count = max(4, int(abs(turn) * radius * points_per_m))
        phi = np.linspace(0.0, turn, count)
        offset = start - centre
        c, s = np.cos(phi), np.sin(phi)
        arc = centre + np.column_stack(
            [c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]]
        )
        pieces.append(arc)
    pieces.append(corners[:1])
    dense = np.concatenate(pieces)
    # straight sides: enough samples for a smooth heading
    out = [dense[:1]]
    for a, b in zip(dense[:-1], dense[1:], strict=True):
        count = max(1, int(np.linalg.norm(b - a) * points_per_m))
        out.append(a + np.linspace(0.0, 1.0, count + 1)[1:, None] * (b - a))
    return np.concatenate(out)


def aisles(
    scene: Scene, frames: int, corner_radius_m: float = AISLE_CORNER_RADIUS_M
) -> list[gtsam.Pose3]:
    """Tour the scene's aisles (warehouse; elsewhere round the free space) back to the start.

    The tour is the scene's closed ``route`` with corners rounded to ``corner_radius_m`` (the
    free-space box's rectangle when the scene has no route), walked once in ``frames`` equal
    steps; the last frame is one step before the first.
    """
    corners = scene.route
    if corners is None:
        low, high = scene.free_space_min[:2], scene.free_space_max[:2]
        corners = np.array(
            [[0.5 * (low[0] + high[0]), low[1]], [high[0], low[1]], [high[0], high[1]],
             [low[0], high[1]], [low[0], low[1]]]
        )
    dense = _rounded_tour(np.asarray(corners, dtype=float), corner_radius_m)
    # a closed tour: ``frames`` equal steps, the last one a step before the start
    xy, yaw = _along_path(dense, frames + 1)
    return _poses(scene, xy[:-1], yaw[:-1], frames)


#: A trajectory builder: ``builder(scene, frames) -> list of world_T_camera``.
TrajectoryBuilder = Callable[[Scene, int], list[gtsam.Pose3]]

#: Trajectory builders by name.
TRAJECTORIES: dict[str, TrajectoryBuilder] = {
    "loop": loop,
    "forward": forward,
    "lawnmower": lawnmower,
    "sweep": sweep,
    "aisles": aisles,
}


def build_trajectory(name: str, scene: Scene, frames: int) -> list[gtsam.Pose3]:
    """Build the trajectory ``name`` (a key of :data:`TRAJECTORIES`) through ``scene``.

    Raises
    ------
    KeyError
        If the name is unknown (the message lists the known names).
    ValueError
        If ``frames`` < 2.
    """
    if name not in TRAJECTORIES:
        raise KeyError(
            f"unknown trajectory {name!r}; known trajectories: {', '.join(TRAJECTORIES)}"
        )
    if frames < 2:
        raise ValueError(f"a trajectory needs at least 2 frames, got {frames}")
    return TRAJECTORIES[name](scene, frames)
