"""The ``linebackend simulate`` command line."""

from __future__ import annotations

import numpy as np
import pytest

from linebackend.cli import main
from linebackend.datasets.observation import ObservationConfig
from linebackend.datasets.synthetic import simulate
from linebackend.segment_log import read_groundtruth, read_segment_log


def test_help_lists_scenes_trajectories_and_knobs(capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for word in (
        "corridor",
        "room",
        "street",
        "clutter",
        "loop",
        "forward",
        "lawnmower",
        "sweep",
        "--pixel-sigma",
        "--outlier-rate",
        "--miss-rate",
        "pixel_sigma",
        "outlier_rate",
        "--observations",
        "warehouse",
        "aisles",
        "--pose-guesses",
        "dead-reckoning",
        "independent",
        "--pose-sigma",
    ):
        assert word in text


def test_simulate_writes_the_same_log_as_the_library(tmp_path, capsys):
    out = tmp_path / "log.jsonl.gz"
    gt = tmp_path / "gt.json"
    code = main(
        [
            "simulate",
            "--scene",
            "corridor",
            "--trajectory",
            "lawnmower",
            "--frames",
            "12",
            "--seed",
            "3",
            "--outlier-rate",
            "0.1",
            "--pixel-sigma",
            "0.5",
            "--out",
            str(out),
            "--gt",
            str(gt),
        ]
    )
    assert code == 0
    assert "wrote" in capsys.readouterr().out
    header, frames, skipped = read_segment_log(out)
    assert len(frames) == 12 and skipped.total == 0
    assert header.pixel_sigma == 0.5
    truth = read_groundtruth(gt)
    assert sorted(truth.poses) == list(range(12))
    expected = simulate(
        "corridor",
        "lawnmower",
        frames=12,
        seed=3,
        config=ObservationConfig(outlier_rate=0.1, pixel_sigma=0.5),
    )
    for a, b in zip(expected.frames, frames, strict=True):
        np.testing.assert_array_equal(a.track_ids, b.track_ids)
        np.testing.assert_array_equal(a.segments_px, b.segments_px)


def test_noise_free_flag(tmp_path):
    out, gt = tmp_path / "log.jsonl", tmp_path / "gt.json"
    assert (
        main(
            [
                "simulate",
                "--scene",
                "room",
                "--frames",
                "5",
                "--noise-free",
                "--quiet",
                "--out",
                str(out),
                "--gt",
                str(gt),
            ]
        )
        == 0
    )
    header, frames, _ = read_segment_log(out)
    assert header.pixel_sigma == 0.0 and header.odometry_sigma == (0.0,) * 6
    assert all(np.all(f.track_ids >= 0) for f in frames)


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--miss-rate", "1.5"], "miss_rate"),
        (["--frames", "1"], "--frames"),
        (["--scene-size", "0"], "--scene-size"),
        (["--pose-sigma", "0.1", "0.1", "0.1", "1", "1", "1"], "--pose-sigma"),
        (
            ["--pose-guesses", "independent", "--pose-sigma", "0.1", "0.1", "0.1", "1", "1", "-1"],
            "--pose-sigma",
        ),
    ],
)
def test_bad_arguments_give_a_one_line_error(tmp_path, capsys, argv, fragment):
    code = main(
        [
            "simulate",
            "--scene",
            "room",
            *argv,
            "--out",
            str(tmp_path / "l.jsonl"),
            "--gt",
            str(tmp_path / "g.json"),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "error" in err and fragment in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "l.jsonl").exists()


def test_unknown_scene_is_rejected_by_argparse(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--scene", "cathedral", "--out", "x", "--gt", "y"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_render_run_reports_progress_without_tty(tmp_path, capsys):
    out, gt = tmp_path / "log.jsonl", tmp_path / "gt.json"
    assert (
        main(
            [
                "simulate",
                "--scene",
                "room",
                "--frames",
                "3",
                "--observations",
                "render",
                "--out",
                str(out),
                "--gt",
                str(gt),
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "simulate: frame 3/3 (100%" in err
    header, frames, _ = read_segment_log(out)
    assert len(frames) == 3 and header.extra["generator"]["observations"] == "render"


def _run(tmp_path, *argv):
    out, gt = tmp_path / "log.jsonl", tmp_path / "gt.json"
    assert main(["simulate", *argv, "--quiet", "--out", str(out), "--gt", str(gt)]) == 0
    return read_segment_log(out)


def test_pose_guess_flags(tmp_path):
    step = ["0.001", "0.001", "0.001", "0.02", "0.02", "0.02"]
    header, frames, _ = _run(
        tmp_path, "--scene", "room", "--frames", "6", "--pose-guesses", "dead-reckoning",
        "--odometry-sigma", *step,
    )  # fmt: skip
    assert header.pose_guess == "dead_reckoning" and header.odometry_sigma is None
    assert header.pose_step_sigma == tuple(float(v) for v in step)
    assert all(f.previous_T_current is None and f.world_T_camera is not None for f in frames)
    config = ObservationConfig(odometry_sigma=tuple(float(v) for v in step))
    library = simulate("room", frames=6, pose_guesses="dead_reckoning", config=config)
    for a, b in zip(library.frames, frames, strict=True):
        np.testing.assert_allclose(a.world_T_camera.matrix(), b.world_T_camera.matrix(), atol=1e-14)
    header, frames, _ = _run(
        tmp_path, "--scene", "room", "--frames", "6", "--pose-guesses", "independent",
        "--pose-sigma", "0.01", "0.01", "0.01", "0.1", "0.1", "0.1",
    )  # fmt: skip
    assert header.pose_guess == "independent" and header.odometry_sigma is None
    assert header.pose_sigma == (0.01, 0.01, 0.01, 0.1, 0.1, 0.1)
    assert all(f.previous_T_current is None for f in frames)
    header, frames, _ = _run(tmp_path, "--scene", "room", "--frames", "6")
    assert header.pose_guess is None and header.odometry_sigma is not None
    assert all(f.previous_T_current is not None for f in frames[1:])


def test_warehouse_scene_from_the_command_line(tmp_path, capsys):
    out, gt = tmp_path / "log.jsonl", tmp_path / "gt.json"
    code = main(["simulate", "--scene", "warehouse", "--frames", "20", "--out", str(out),
                 "--gt", str(gt)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "scene warehouse" in printed and "trajectory aisles" in printed
    header, frames, _ = read_segment_log(out)
    assert len(frames) == 20 and header.extra["generator"]["trajectory"] == "aisles"
