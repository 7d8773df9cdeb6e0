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
