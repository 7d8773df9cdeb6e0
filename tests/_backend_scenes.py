"""Tiny inline scenes for the backend tests (independent of the synthetic dataset module)."""

from __future__ import annotations

import gtsam
import numpy as np

from linebackend.types import EUROC_LIKE_CAMERA, PinholeCamera


def look_at_pose(centre, target, up=(0.0, 0.0, 1.0)) -> gtsam.Pose3:
    """T_world_camera of a camera at ``centre`` looking at ``target`` (x right, y down, z fwd)."""
    centre = np.asarray(centre, float)
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return gtsam.Pose3(gtsam.Rot3(np.column_stack([x, y, z])), centre)


def project_point(camera: PinholeCamera, world_T_camera: gtsam.Pose3, x) -> np.ndarray:
    p = world_T_camera.transformTo(np.asarray(x, float))
    return np.array([camera.fx * p[0] / p[2] + camera.cx, camera.fy * p[1] / p[2] + camera.cy])


def random_segments(rng: np.random.Generator, n: int, centre=(0.0, 0.0, 0.0), size=2.0):
    """``n`` random 3D segments ``(n, 2, 3)`` in a box around ``centre``."""
    mids = np.asarray(centre) + rng.uniform(-size, size, size=(n, 3))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    half = rng.uniform(0.5, 1.0, size=(n, 1))
    return np.stack([mids - half * dirs, mids + half * dirs], axis=1)


def orbit_poses(n: int, radius=6.0, height=0.5, arc=0.8):
    """Cameras on an arc around the origin, looking at it."""
    poses = []
    for k in range(n):
        a = -arc / 2 + arc * k / max(n - 1, 1)
        poses.append(look_at_pose([radius * np.cos(a), radius * np.sin(a), height], [0, 0, 0]))
    return poses


def observe(camera, poses, segments, sigma=0.0, rng=None):
    """Pixel segments ``(n_views, n_lines, 4)`` of every segment in every pose (sub-segments
    are not simulated: the true endpoints are projected, plus noise)."""
    out = np.empty((len(poses), len(segments), 4))
    for i, pose in enumerate(poses):
        for j, (p, q) in enumerate(segments):
            out[i, j, :2] = project_point(camera, pose, p)
            out[i, j, 2:] = project_point(camera, pose, q)
    if sigma > 0:
        out += rng.normal(scale=sigma, size=out.shape)
    return out


CAMERA = EUROC_LIKE_CAMERA
