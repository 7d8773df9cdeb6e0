"""Synthetic segment logs: scene + trajectory + observation model + odometry -> a log.

Conventions: ``world_T_camera`` is a ``gtsam.Pose3`` T_world_camera (camera x right, y down,
z forward; world z up); ``previous_T_current`` is T_previous_current; GTSAM's tangent order
``[ω, v]`` (rotation first) for the odometry noise, which perturbs on the right:
``measured = true · Exp(ξ)``, ``ξ ~ N(0, diag(odometry_sigma²))``.

The pose guess of frame 0 is the true pose; the guess of frame k is the dead-reckoned chain
``guess_{k-1} · measured_k``, so the guesses drift as a real front end's do. How the pose
information is given is :class:`PoseGuesses`: odometry and dead-reckoned guesses (the default),
the dead-reckoned guesses alone, or independent guesses ``true_k · Exp(ξ_k)``,
``ξ_k ~ N(0, diag(pose_sigma²))`` with no odometry (GPS-like). The ``obstacles`` of a scene
(the racks of ``warehouse``) hide what is behind them (:func:`unoccluded_parts`). The track id
of a correctly associated segment is the id of its true line. All randomness comes from one seed:
:class:`numpy.random.SeedSequence` ``(seed)`` is split into independent streams for the scene,
the odometry and the observations, so (scene, trajectory, frames, config, seed) reproduces the
log byte for byte, and changing an observation knob leaves the scene and the odometry unchanged.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum

import gtsam
import numpy as np

from linebackend.datasets.observation import (
    DEFAULT_ODOMETRY_SIGMA,
    POSE_DOF,
    FrameObservations,
    ObservationConfig,
    ObservationMode,
    ObservationStats,
    RenderConfig,
    observe_lines,
    project_segments,
    visible_projections,
)
from linebackend.datasets.scenes import (
    SCENES,
    Scene,
    build_scene,
    scene_size_for_frames,
    unoccluded_parts,
)
from linebackend.datasets.trajectories import TRAJECTORIES, build_trajectory
from linebackend.types import EUROC_LIKE_CAMERA, Frame, GroundTruth, PinholeCamera, SegmentLogHeader

__all__ = [
    "DEFAULT_ODOMETRY_SIGMA",
    "FRAME_PERIOD_S",
    "ObservationConfig",
    "ObservationMode",
    "ObservationStats",
    "PoseGuesses",
    "RenderConfig",
    "SCENES",
    "TRAJECTORIES",
    "SyntheticLog",
    "simulate",
]

#: Time between frames of a synthetic log (seconds).
FRAME_PERIOD_S = 0.05
#: Default number of frames.
DEFAULT_FRAMES = 100

#: ``progress(done, total)`` callback.
ProgressCallback = Callable[[int, int], None]

#: Default σ of an independent pose guess (``PoseGuesses.INDEPENDENT``): rad ×3, then m ×3.
DEFAULT_POSE_SIGMA: tuple[float, float, float, float, float, float] = (
    0.01,
    0.01,
    0.01,
    0.05,
    0.05,
    0.05,
)


class PoseGuesses(Enum):
    """How a synthetic log gives pose information (the header's ``pose_guess`` when no odometry).

    Every mode draws its noise from the same stream, so the scene and the segments do not depend
    on the mode.
    """

    #: Every frame but the first carries the measured odometry (noise ``odometry_sigma`` per
    #: step) and its dead-reckoned pose guess; the first frame's guess is the true pose.
    ODOMETRY = "odometry"
    #: The same dead-reckoned guesses without the odometry field: consecutive guesses differ by
    #: the noisy relative motion (σ ``odometry_sigma`` per step, written as ``pose_step_sigma``),
    #: so the absolute error is a random walk; header ``pose_guess: "dead_reckoning"``.
    DEAD_RECKONING = "dead_reckoning"
    #: No odometry; every frame's guess (the first one too) is ``true · Exp(ξ)``, ξ ~ N(0,
    #: diag(pose_sigma²)) drawn independently per frame; header ``pose_guess: "independent"``
    #: and ``pose_sigma``.
    INDEPENDENT = "independent"


@dataclass(frozen=True, eq=False)
class SyntheticLog:
    """A generated log with its ground truth.

    Attributes
    ----------
    header, frames
        What a segment log file holds (with ``PoseGuesses.ODOMETRY``: ``frames[0]`` has the
        true pose and no odometry, later frames carry the measured odometry and the
        dead-reckoned pose guess; the other modes have no odometry, see :class:`PoseGuesses`).
    groundtruth
        True poses per frame, true 3D segments per line id, and the label (source line id, −1
        for a false positive) of every segment row per frame (``source_line_ids``).
    observations
        Per frame, the truth behind each row (source line id, visible lines); row-aligned with
        ``frames[i].segments_px``.
    stats
        Totals over the log of what the observation model did.
    scene
        The scene the log was generated from.
    """

    header: SegmentLogHeader
    frames: list[Frame]
    groundtruth: GroundTruth
    observations: list[FrameObservations] = field(default_factory=list)
    stats: ObservationStats = field(default_factory=ObservationStats)
    scene: Scene | None = None

    @property
    def mean_visible_lines(self) -> float:
        """Mean number of visible lines per frame."""
        if not self.observations:
            return 0.0
        return float(np.mean([len(o.visible_line_ids) for o in self.observations]))


def _noisy_odometry(
    true_poses: Sequence[gtsam.Pose3], sigma: Sequence[float], rng: np.random.Generator
) -> list[gtsam.Pose3]:
    """Measured T_previous_current for frames 1..n-1 (right-perturbed true relative poses)."""
    sigma_vec = np.asarray(sigma, dtype=float)
    measured = []
    for previous, current in zip(true_poses[:-1], true_poses[1:], strict=True):
        previous_T_current = previous.between(current)
        xi = rng.normal(size=POSE_DOF) * sigma_vec
        measured.append(previous_T_current.compose(gtsam.Pose3.Expmap(xi)))
    return measured


def _independent_guesses(
    true_poses: Sequence[gtsam.Pose3], sigma: Sequence[float], rng: np.random.Generator
) -> list[gtsam.Pose3]:
    """Guesses ``true · Exp(ξ)`` with independent ``ξ ~ N(0, diag(sigma²))`` per frame."""
    sigma_vec = np.asarray(sigma, dtype=float)
    return [
        pose.compose(gtsam.Pose3.Expmap(rng.normal(size=POSE_DOF) * sigma_vec))
        for pose in true_poses
    ]


def _visible_scene(
    scene: Scene, world_T_camera: gtsam.Pose3, camera: PinholeCamera, config: ObservationConfig
) -> Scene:
    """Return the scene as a camera sees it: the segments in view, trimmed to what is not hidden.

    Only for scenes with ``obstacles``; the others are returned as they are.
    """
    if len(scene.obstacles) == 0:
        return scene
    indices, _ = project_segments(
        scene.segments_world, world_T_camera, camera, config.near_m, config.max_depth_m
    )
    centre = np.asarray(world_T_camera.translation(), dtype=float)
    trimmed, keep = unoccluded_parts(scene.segments_world[indices], centre, scene.obstacles)
    return replace(scene, line_ids=scene.line_ids[indices[keep]], segments_world=trimmed[keep])


def simulate(
    scene: str | Scene = "room",
    trajectory: str | Sequence[gtsam.Pose3] | None = None,
    frames: int = DEFAULT_FRAMES,
    seed: int = 0,
    config: ObservationConfig = ObservationConfig(),  # noqa: B008 - frozen, immutable default
    scene_size: int | None = None,
    camera: PinholeCamera = EUROC_LIKE_CAMERA,
    progress: ProgressCallback | None = None,
    pose_guesses: PoseGuesses | str = PoseGuesses.ODOMETRY,
    pose_sigma: Sequence[float] | None = None,
) -> SyntheticLog:
    """Generate a synthetic segment log and its ground truth.

    Parameters
    ----------
    scene
        A name of :data:`SCENES` or a prebuilt :class:`Scene`.
    trajectory
        A name of :data:`TRAJECTORIES`, or explicit true poses ``world_T_camera`` (then
        ``frames`` is their number); ``None``: the scene's default trajectory.
    frames
        Number of frames (at least 2).
    seed
        Seed of every random choice (scene layout, odometry noise, observations).
    config
        The observation model (:class:`ObservationConfig`); ``ObservationConfig.noise_free()``
        gives exact data.
    scene_size
        Approximate number of segments of the scene (``None``: the scene's default; for a
        scene that grows with the trajectory, ``warehouse``, a size that fits the frame count:
        the blocks whose tour is walked at about 5 cm per frame, ≈ one per 360 frames,
        :func:`scene_size_for_frames`).
    camera
        Intrinsics and image size.
    progress
        Called as ``progress(done, total)`` after each frame.
    pose_guesses
        How pose information is given (:class:`PoseGuesses` or its value: ``"odometry"``,
        ``"dead_reckoning"``, ``"independent"``).
    pose_sigma
        σ of an independent guess, rad ×3 then m ×3 (``None``: :data:`DEFAULT_POSE_SIGMA`);
        only with ``PoseGuesses.INDEPENDENT``.

    Returns
    -------
    SyntheticLog
    """
    try:
        pose_guesses = PoseGuesses(pose_guesses)
    except ValueError:
        known = ", ".join(m.value for m in PoseGuesses)
        raise ValueError(f"unknown pose_guesses {pose_guesses!r}; known: {known}") from None
    if pose_sigma is not None:
        if pose_guesses is not PoseGuesses.INDEPENDENT:
            raise ValueError("pose_sigma is the noise of independent pose guesses only")
        pose_sigma = tuple(float(v) for v in pose_sigma)
        if len(pose_sigma) != POSE_DOF or not all(np.isfinite(pose_sigma)) or min(pose_sigma) < 0:
            raise ValueError(f"pose_sigma must be {POSE_DOF} finite non-negative numbers")
    elif pose_guesses is PoseGuesses.INDEPENDENT:
        pose_sigma = DEFAULT_POSE_SIGMA
    scene_seq, odometry_seq, observation_seq = np.random.SeedSequence(seed).spawn(3)
    if isinstance(scene, Scene):
        scene_obj = scene
    else:
        if scene_size is None:
            named = trajectory is None or isinstance(trajectory, str)
            scene_size = scene_size_for_frames(scene, frames if named else len(trajectory))
        scene_obj = build_scene(scene, scene_size, np.random.default_rng(scene_seq))
    if trajectory is None:
        trajectory = scene_obj.default_trajectory
    if isinstance(trajectory, str):
        trajectory_name = trajectory
        true_poses = build_trajectory(trajectory, scene_obj, frames)
    else:
        trajectory_name = "custom"
        true_poses = list(trajectory)
        if len(true_poses) < 2:
            raise ValueError("a trajectory needs at least 2 poses")
    frame_count = len(true_poses)

    if pose_guesses is PoseGuesses.INDEPENDENT:
        odometry = None
        guesses = _independent_guesses(true_poses, pose_sigma, np.random.default_rng(odometry_seq))
    else:
        odometry = _noisy_odometry(
            true_poses, config.odometry_sigma, np.random.default_rng(odometry_seq)
        )
        guesses = [true_poses[0]]
        for previous_T_current in odometry:
            guesses.append(guesses[-1].compose(previous_T_current))
        if pose_guesses is PoseGuesses.DEAD_RECKONING:
            odometry = None

    observation_rng = np.random.default_rng(observation_seq)
    renderer = None
    if config.mode is ObservationMode.RENDER:
        from linebackend.datasets.render import FrameRenderer

        renderer = FrameRenderer(camera, config)

    line_ids = scene_obj.line_ids
    log_frames: list[Frame] = []
    observations: list[FrameObservations] = []
    stats = ObservationStats()
    for index, world_T_camera in enumerate(true_poses):
        seen = _visible_scene(scene_obj, world_T_camera, camera, config)
        visible_ids, visible_px = visible_projections(
            seen.line_ids, seen.segments_world, world_T_camera, camera, config
        )
        if renderer is None:
            observed = observe_lines(
                visible_ids, visible_px, line_ids, camera, config, observation_rng
            )
        else:
            observed = renderer.observe(
                seen, world_T_camera, visible_ids, line_ids, observation_rng
            )
        stats.add(observed.stats)
        observations.append(observed)
        log_frames.append(
            Frame(
                frame=index,
                stamp=round(index * FRAME_PERIOD_S, 9),
                world_T_camera=guesses[index],
                previous_T_current=None if index == 0 or odometry is None else odometry[index - 1],
                track_ids=observed.track_ids,
                segments_px=observed.segments_px,
            )
        )
        if progress is not None:
            progress(index + 1, frame_count)

    pixel_sigma = config.render.nominal_pixel_sigma if renderer is not None else config.pixel_sigma
    odometry_sigma = tuple(float(s) for s in config.odometry_sigma)
    header = SegmentLogHeader(
        camera=camera,
        pixel_sigma=float(pixel_sigma),
        odometry_sigma=odometry_sigma if odometry is not None else None,  # type: ignore[arg-type]
        pose_sigma=pose_sigma,  # type: ignore[arg-type]
        pose_guess=None if pose_guesses is PoseGuesses.ODOMETRY else pose_guesses.value,
        pose_step_sigma=(  # type: ignore[arg-type]
            odometry_sigma if pose_guesses is PoseGuesses.DEAD_RECKONING else None
        ),
        extra={
            "generator": {
                "name": "linebackend.datasets.synthetic",
                "scene": scene_obj.name,
                "scene_lines": int(len(scene_obj)),
                "trajectory": trajectory_name,
                "frames": int(frame_count),
                "seed": int(seed),
                "observations": config.mode.value,
                "pose_guesses": pose_guesses.value,
            }
        },
    )
    groundtruth = GroundTruth(
        poses={i: pose for i, pose in enumerate(true_poses)},
        lines={
            int(line_id): np.array(segment, dtype=np.float64)
            for line_id, segment in zip(line_ids.tolist(), scene_obj.segments_world, strict=True)
        },
        # the label of every written row (the reader's Frame.rows index into these)
        source_line_ids={
            index: np.asarray(observed.source_line_ids, dtype=np.int64).copy()
            for index, observed in enumerate(observations)
        },
    )
    return SyntheticLog(
        header=header,
        frames=log_frames,
        groundtruth=groundtruth,
        observations=observations,
        stats=stats,
        scene=scene_obj,
    )
