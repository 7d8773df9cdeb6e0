"""Map file (``linebackend.map`` version 1) and TUM trajectory: typed records, atomic IO.

Conventions
-----------
- Poses are ``gtsam.Pose3`` **T_world_camera** (``world_T_camera``; camera x right, y down,
  z forward).
- Quaternions in files are ``[qx, qy, qz, qw]`` (TUM and Rerun order).
- Lines are Plücker lines in the world frame: unit direction ``d`` and moment ``m = p × d``
  (``p`` any point of the line). The covariance of a line, when present, is the 4×4 marginal
  covariance in the tangent of the orthonormal representation ``[θ (3), φ (1)]`` (update
  ``U·Exp(θ)``, ``W·R(φ)``).

Map format, version 1 (one JSON object)::

    {"format": "linebackend.map", "version": 1,
     "poses": [{"frame": 0, "stamp": 0.0, "t": [x, y, z], "q": [qx, qy, qz, qw],
                "covariance": 6×6 (optional, Pose3 tangent [ω, v])}, ...],
     "lines": [{"id": 7, "d": [dx, dy, dz], "m": [mx, my, mz],
                "endpoints": [[x, y, z], [x, y, z]], "observations": 12, "inliers": 11,
                "covariance": 4×4 (optional)}, ...],
     "stats": {...}}

``endpoints`` is the extent of the line spanned by its observations (the back-projected segment
endpoints projected onto the line). ``stats`` is a free JSON object written by the pipeline
(see :class:`linebackend.pipeline.RefineStats`); unknown keys are kept on reading.

TUM trajectory: one pose per line, ``stamp tx ty tz qx qy qz qw`` (T_world_camera), ``#``
comments allowed — the format read by evo and the TUM RGB-D tools.

All writers are atomic: the text goes to a temporary file in the target directory, which then
replaces the target with :func:`os.replace`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from linebackend.atomic_io import atomic_write_text
from linebackend.errors import InputError

MAP_FORMAT = "linebackend.map"
MAP_VERSION = 1
#: Tangent dimension of a line on the orthonormal manifold, [θ (3), φ (1)].
LINE_TANGENT_DIM = 4
#: Tangent dimension of a Pose3, [ω (3), v (3)].
POSE_TANGENT_DIM = 6


@dataclass(frozen=True, eq=False)
class MapPose:
    """One estimated camera pose: frame index, time stamp and ``world_T_camera``."""

    frame: int
    stamp: float
    world_T_camera: gtsam.Pose3
    covariance: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class MapLine:
    """One estimated line landmark (world frame).

    ``direction`` is the unit direction d, ``moment`` the moment m = p × d, ``endpoints_world``
    a ``(2, 3)`` array of the extent spanned by the views that determine it, ``covariance`` a
    4×4 matrix in the orthonormal tangent [θ (3), φ (1)] (world frame; from the line's own
    information with the poses held fixed, or the joint marginal with ``--covariances``).
    ``quality`` is ``"good"`` (uncertainty within the initialisation gates: direction σ ≤ 2°,
    position σ ≤ 10 % of its distance) or ``"weak"``; ``in_graph`` says whether the line is a
    landmark of the final graph (optimised with the poses) or a line-only estimate at the final
    poses; ``direction_sigma_deg`` and ``position_sigma_m`` summarise its uncertainty.
    """

    id: int
    direction: np.ndarray
    moment: np.ndarray
    endpoints_world: np.ndarray
    observations: int
    inliers: int
    covariance: np.ndarray | None = None
    quality: str = "good"
    in_graph: bool = True
    direction_sigma_deg: float | None = None
    position_sigma_m: float | None = None

    @property
    def endpoints(self) -> np.ndarray:
        """Alias of ``endpoints_world`` (the map file's key)."""
        return self.endpoints_world


@dataclass(frozen=True, eq=False)
class LineMap:
    """A refined map: poses (by frame), lines (by id) and the pipeline's statistics."""

    poses: tuple[MapPose, ...]
    lines: tuple[MapLine, ...]
    stats: dict[str, Any] = field(default_factory=dict)

    def pose_by_frame(self) -> dict[int, gtsam.Pose3]:
        """``{frame: world_T_camera}``."""
        return {p.frame: p.world_T_camera for p in self.poses}

    def line_by_id(self) -> dict[int, MapLine]:
        """``{id: MapLine}``."""
        return {line.id: line for line in self.lines}


# --------------------------------------------------------------------------- atomic writes


# --------------------------------------------------------------------------- pose helpers


def pose_to_t_quat_xyzw(world_T_camera: gtsam.Pose3) -> tuple[list[float], list[float]]:
    """Return a pose's translation ``[x, y, z]`` and quaternion ``[qx, qy, qz, qw]``, qw ≥ 0."""
    t = np.asarray(world_T_camera.translation(), dtype=float)
    q = world_T_camera.rotation().toQuaternion()
    quat_xyzw = np.array([q.x(), q.y(), q.z(), q.w()])
    if quat_xyzw[3] < 0:
        quat_xyzw = -quat_xyzw
    return [float(v) for v in t], [float(v) for v in quat_xyzw]


def pose_from_t_quat_xyzw(t: Sequence[float], quat_xyzw: Sequence[float]) -> gtsam.Pose3:
    """``gtsam.Pose3`` from a translation and a (normalised here) quaternion [qx, qy, qz, qw]."""
    q = np.asarray(quat_xyzw, dtype=float)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"quaternion {list(quat_xyzw)} has no direction")
    q = q / norm
    rot = gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2])
    return gtsam.Pose3(rot, np.asarray(t, dtype=float))


# --------------------------------------------------------------------------- map


def _finite_list(values: np.ndarray, what: str) -> list:
    array = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"refusing to write a non-finite {what}")
    return array.tolist()


def map_to_json(line_map: LineMap) -> dict[str, Any]:
    """Return the JSON object of a map (version 1)."""
    poses = []
    for pose in line_map.poses:
        t, q = pose_to_t_quat_xyzw(pose.world_T_camera)
        entry: dict[str, Any] = {
            "frame": int(pose.frame),
            "stamp": float(pose.stamp),
            "t": _finite_list(t, "pose translation"),
            "q": _finite_list(q, "pose quaternion"),
        }
        if pose.covariance is not None:
            entry["covariance"] = _finite_list(pose.covariance, "pose covariance")
        poses.append(entry)
    lines = []
    for line in line_map.lines:
        entry = {
            "id": int(line.id),
            "d": _finite_list(line.direction, "line direction"),
            "m": _finite_list(line.moment, "line moment"),
            "endpoints": _finite_list(line.endpoints_world, "line extent"),
            "observations": int(line.observations),
            "inliers": int(line.inliers),
        }
        if line.covariance is not None and np.all(np.isfinite(line.covariance)):
            entry["covariance"] = _finite_list(line.covariance, "line covariance")
        entry["quality"] = str(line.quality)
        entry["in_graph"] = bool(line.in_graph)
        for key in ("direction_sigma_deg", "position_sigma_m"):
            value = getattr(line, key)
            if value is not None and math.isfinite(value):
                entry[key] = float(value)
        lines.append(entry)
    return {
        "format": MAP_FORMAT,
        "version": MAP_VERSION,
        "poses": poses,
        "lines": lines,
        "stats": line_map.stats,
    }


def write_map(path: str | os.PathLike, line_map: LineMap) -> None:
    """Write a map (version 1) atomically as JSON."""
    text = json.dumps(map_to_json(line_map), indent=1, allow_nan=False)
    atomic_write_text(path, text + "\n")


def _vector(obj: Any, size: int, where: str) -> np.ndarray:
    try:
        array = np.asarray(obj, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected {size} numbers, got {obj!r}") from None
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise InputError(f"{where}: expected {size} finite numbers, got {obj!r}")
    return array


def _matrix(obj: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        array = np.asarray(obj, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected a {shape[0]}×{shape[1]} matrix") from None
    if array.shape != shape or not np.all(np.isfinite(array)):
        raise InputError(f"{where}: expected a finite {shape[0]}×{shape[1]} matrix")
    return array


#: The quality flags of a map line.
LINE_QUALITIES = ("good", "weak")


def _quality(value: Any, where: str) -> str:
    if value not in LINE_QUALITIES:
        raise InputError(f"{where}: expected one of {LINE_QUALITIES}, got {value!r}")
    return str(value)


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)


def map_from_json(obj: Any, source: str = "<map>") -> LineMap:
    """Parse the JSON object of a map; errors name ``source`` and the offending entry."""
    if not isinstance(obj, dict) or obj.get("format") != MAP_FORMAT:
        raise InputError(f"{source}: not a {MAP_FORMAT} file (missing 'format')")
    if obj.get("version") != MAP_VERSION:
        raise InputError(f"{source}: unsupported map version {obj.get('version')!r}")
    poses = []
    for index, entry in enumerate(obj.get("poses", [])):
        where = f"{source}: poses[{index}]"
        if not isinstance(entry, dict) or "frame" not in entry:
            raise InputError(f"{where}: expected an object with 'frame', 't', 'q'")
        t = _vector(entry.get("t"), 3, f"{where}.t")
        q = _vector(entry.get("q"), 4, f"{where}.q")
        if np.linalg.norm(q) < 1e-12:
            raise InputError(f"{where}.q: zero quaternion")
        cov = entry.get("covariance")
        poses.append(
            MapPose(
                frame=int(entry["frame"]),
                stamp=float(entry.get("stamp", entry["frame"])),
                world_T_camera=pose_from_t_quat_xyzw(t, q),
                covariance=None
                if cov is None
                else _matrix(cov, (POSE_TANGENT_DIM,) * 2, f"{where}.covariance"),
            )
        )
    lines = []
    for index, entry in enumerate(obj.get("lines", [])):
        where = f"{source}: lines[{index}]"
        if not isinstance(entry, dict) or "id" not in entry:
            raise InputError(f"{where}: expected an object with 'id', 'd', 'm'")
        d = _vector(entry.get("d"), 3, f"{where}.d")
        m = _vector(entry.get("m"), 3, f"{where}.m")
        norm = float(np.linalg.norm(d))
        if norm < 1e-12:
            raise InputError(f"{where}.d: zero direction")
        endpoints = entry.get("endpoints")
        cov = entry.get("covariance")
        lines.append(
            MapLine(
                id=int(entry["id"]),
                direction=d / norm,
                moment=m / norm,
                endpoints_world=np.full((2, 3), np.nan)
                if endpoints is None
                else _matrix(endpoints, (2, 3), f"{where}.endpoints"),
                observations=int(entry.get("observations", 0)),
                inliers=int(entry.get("inliers", 0)),
                covariance=None
                if cov is None
                else _matrix(cov, (LINE_TANGENT_DIM,) * 2, f"{where}.covariance"),
                quality=_quality(entry.get("quality", "good"), f"{where}.quality"),
                in_graph=bool(entry.get("in_graph", True)),
                direction_sigma_deg=_optional_float(entry.get("direction_sigma_deg")),
                position_sigma_m=_optional_float(entry.get("position_sigma_m")),
            )
        )
    stats = obj.get("stats", {})
    if not isinstance(stats, dict):
        raise InputError(f"{source}: 'stats' must be an object")
    return LineMap(poses=tuple(poses), lines=tuple(lines), stats=stats)


def read_map(path: str | os.PathLike) -> LineMap:
    """Read a map file (version 1). Raises :class:`InputError` on malformed input."""
    try:
        with open(path, encoding="utf-8") as handle:
            obj = json.load(handle)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
    return map_from_json(obj, source=str(path))


# --------------------------------------------------------------------------- TUM


def trajectory_to_tum(poses: Iterable[MapPose]) -> str:
    """TUM text ``stamp tx ty tz qx qy qz qw`` (T_world_camera), one pose per line."""
    rows = ["# stamp tx ty tz qx qy qz qw (T_world_camera)"]
    for pose in poses:
        t, q = pose_to_t_quat_xyzw(pose.world_T_camera)
        values = [pose.stamp, *t, *q]
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"refusing to write a non-finite pose of frame {pose.frame}")
        rows.append(" ".join(repr(float(v)) for v in values))
    return "\n".join(rows) + "\n"


def write_tum(path: str | os.PathLike, poses: Iterable[MapPose]) -> None:
    """Write a TUM trajectory atomically."""
    atomic_write_text(path, trajectory_to_tum(poses))


def read_tum(path: str | os.PathLike) -> list[tuple[float, gtsam.Pose3]]:
    """Read a TUM trajectory: ``[(stamp, world_T_camera), ...]`` in file order.

    Blank lines and lines starting with ``#`` are skipped; anything else must hold 8 finite
    numbers, else :class:`InputError` names the file and line.
    """
    result = []
    with open(path, encoding="utf-8") as handle:
        for lineno, raw in enumerate(handle, start=1):
            text = raw.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.replace(",", " ").split()
            try:
                values = [float(p) for p in parts]
            except ValueError:
                raise InputError(f"{path}:{lineno}: expected 8 numbers") from None
            if len(values) != 8 or not all(math.isfinite(v) for v in values):
                raise InputError(f"{path}:{lineno}: expected 8 finite numbers")
            try:
                pose = pose_from_t_quat_xyzw(values[1:4], values[4:8])
            except ValueError as exc:
                raise InputError(f"{path}:{lineno}: {exc}") from None
            result.append((values[0], pose))
    return result
