"""Tests of ``linebackend replay``: exit codes, messages, and the recording it writes."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from linebackend import visualization as viz
from linebackend.cli import main
from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.segment_log import read_segment_log, write_groundtruth, write_segment_log

rerun_chunk = pytest.importorskip("rerun.chunk")

FRAMES = 14


def timeline_points(path, entity: str, component: str, timeline: str) -> dict[int, object]:
    """``{time: value}`` of one component read back from an .rrd (the entity or below it)."""
    out = {}
    for chunk in rerun_chunk.RrdReader(path).stream():
        if chunk.entity_path != "/" + entity and not chunk.entity_path.startswith(
            "/" + entity + "/"
        ):
            continue
        batch = chunk.to_record_batch()
        if timeline not in batch.schema.names or component not in batch.schema.names:
            continue
        for t, v in zip(batch.column(timeline).to_pylist(), batch.column(component).to_pylist()):
            if v is not None:
                out[t] = v
    return out


@pytest.fixture(scope="module")
def log_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("replay")
    log = simulate("room", frames=FRAMES, seed=5, config=ObservationConfig())
    write_segment_log(folder / "room.jsonl", log.header, log.frames)
    write_groundtruth(folder / "room_gt.json", log.groundtruth)
    return folder, log


def test_replay_isam_with_groundtruth(log_files, capsys):
    folder, log = log_files
    out = folder / "isam.rrd"
    code = main(
        [
            "replay",
            str(folder / "room.jsonl"),
            "--gt",
            str(folder / "room_gt.json"),
            "--rrd",
            str(out),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "saved" in text and str(out) in text
    # one chunk (64 centres) holds the whole trajectory; it grows at every frame
    chunk = viz.trajectory_chunk(viz.TRAJECTORY_ESTIMATE, 0)
    strips = timeline_points(out, chunk, "LineStrips3D:strips", "frame")
    assert sorted(strips) == list(range(FRAMES + 1))
    lengths = [len(strips[f][0]) for f in range(1, FRAMES)]
    assert lengths == list(range(2, FRAMES + 1))  # the trajectory grows one pose per frame
    ate = timeline_points(out, "plots/ate_m", "Scalars:scalars", "frame")
    assert len(ate) == FRAMES + 1
    gt_lines = timeline_points(out, viz.LINES_GROUNDTRUTH, "LineStrips3D:strips", "frame")
    assert gt_lines == {}  # static, not on the timeline
    # The header in the file is the one the pinhole was made from.
    header, _, _ = read_segment_log(folder / "room.jsonl")
    assert header.camera == log.header.camera


def test_replay_without_groundtruth_has_no_accuracy_plots(log_files):
    folder, _ = log_files
    out = folder / "nogt.rrd"
    assert main(["replay", str(folder / "room.jsonl"), "--rrd", str(out), "--max-frames", "6"]) == 0
    assert timeline_points(out, "plots/ate_m", "Scalars:scalars", "frame") == {}
    rmse = timeline_points(out, "plots/landmarks", "Scalars:scalars", "frame")
    assert sorted(rmse) == list(range(7))


def test_replay_batch_uses_the_iteration_timeline(log_files):
    folder, _ = log_files
    out = folder / "batch.rrd"
    code = main(
        [
            "replay",
            str(folder / "room.jsonl"),
            "--gt",
            str(folder / "room_gt.json"),
            "--rrd",
            str(out),
            "--mode",
            "batch",
            "--iterations",
            "4",
        ]
    )
    assert code == 0
    cost = timeline_points(out, "plots/cost", "Scalars:scalars", "iteration")
    assert 2 <= len(cost) <= 5 and sorted(cost) == list(range(len(cost)))
    values = [cost[i][0] for i in sorted(cost)]
    assert values[-1] < values[0]
    assert timeline_points(out, viz.TRAJECTORY_ESTIMATE, "LineStrips3D:strips", "frame") == {}


def test_mode_vocabulary_is_the_pipelines_with_isam_a_deprecated_alias(log_files, capsys):
    folder, _ = log_files
    strips = {}
    for mode in ("isam2", "isam"):
        out = folder / f"mode_{mode}.rrd"
        args = ["replay", str(folder / "room.jsonl"), "--rrd", str(out), "--max-frames", "4"]
        assert main(args + ["--mode", mode]) == 0
        captured = capsys.readouterr()
        assert "replay (isam2)" in captured.out
        assert ("deprecated" in captured.err) == (mode == "isam"), captured.err
        strips[mode] = timeline_points(
            out, viz.trajectory_chunk(viz.TRAJECTORY_ESTIMATE, 0), "LineStrips3D:strips", "frame"
        )
    assert sorted(strips["isam2"]) == list(range(5))
    assert strips["isam"] == strips["isam2"]  # the alias runs the same replay


def test_mode_help_names_the_modes_and_the_deprecated_alias(capsys):
    from linebackend.commands.replay import ReplayMode
    from linebackend.pipeline import Mode

    assert {m.value for m in ReplayMode} <= {m.value for m in Mode}
    assert ReplayMode("isam") is ReplayMode.ISAM2 is ReplayMode.ISAM
    with pytest.raises(SystemExit):
        main(["replay", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "{isam2,batch,isam}" in text and "deprecated alias of isam2" in text


def test_spawn_without_a_display_saves_and_says_so(log_files, tmp_path, monkeypatch, capsys):
    folder, _ = log_files
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    code = main(["replay", str(folder / "room.jsonl"), "--spawn", "--max-frames", "4"])
    assert code == 0
    captured = capsys.readouterr()
    assert "cannot start a viewer" in captured.err
    assert "room.rrd" in captured.err  # says where it saved instead
    saved = tmp_path / "room.rrd"
    assert saved.exists()
    assert timeline_points(saved, viz.TRAJECTORY_ESTIMATE, "LineStrips3D:strips", "frame")


def test_errors_are_one_line_messages(log_files, tmp_path, capsys):
    folder, _ = log_files
    assert main(["replay", str(folder / "room.jsonl")]) == 2
    assert "--rrd" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing.jsonl"), "--rrd", str(tmp_path / "x.rrd")]) == 2
    assert "missing.jsonl" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    bad.write_text("not json\n")
    assert main(["replay", str(bad), "--rrd", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err
    assert "bad.jsonl" in err and "Traceback" not in err
    assert not (tmp_path / "x.rrd").exists()


@pytest.mark.skipif(shutil.which("rerun") is None, reason="no rerun CLI")
def test_rerun_cli_verifies_the_recording(log_files):
    folder, _ = log_files
    out = folder / "verify.rrd"
    assert main(["replay", str(folder / "room.jsonl"), "--rrd", str(out), "--max-frames", "5"]) == 0
    done = subprocess.run(
        ["rerun", "rrd", "verify", str(out)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    # Sanity of the numbers: every logged estimate endpoint is finite.
    lines = timeline_points(out, viz.LINES_ESTIMATE, "LineStrips3D:strips", "frame")
    assert lines and all(np.all(np.isfinite(np.array(v, dtype=float))) for v in lines.values())
