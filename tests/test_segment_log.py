"""Segment log and ground truth IO: round trips, malformed input, skips, atomic writes."""

from __future__ import annotations

import gzip
import json
import math
import os
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest

from linebackend.errors import InputError
from linebackend.segment_log import (
    SegmentLogReader,
    SegmentLogWarning,
    read_groundtruth,
    read_segment_log,
    write_groundtruth,
    write_segment_log,
)
from linebackend.types import EUROC_LIKE_CAMERA, Frame, GroundTruth, SegmentLogHeader

HEADER_OBJ = {
    "format": "linebackend.segments",
    "version": 1,
    "camera": {
        "model": "pinhole",
        "width": 752,
        "height": 480,
        "fx": 458.6,
        "fy": 457.3,
        "cx": 367.2,
        "cy": 248.4,
    },
    "pixel_sigma": 1.0,
    "odometry_sigma": [0.002, 0.002, 0.002, 0.01, 0.01, 0.01],
}
POSE = {"t": [1.0, -2.0, 0.5], "q": [0.0, 0.0, 0.0, 1.0]}


def frame_obj(number, segments=None, pose=POSE, odometry=None, **extra):
    obj = {"frame": number, "stamp": 0.05 * number}
    if pose is not None:
        obj["pose"] = pose
    if odometry is not None:
        obj["odometry"] = odometry
    obj["segments"] = [[3, 10.0, 20.0, 100.0, 120.0]] if segments is None else segments
    obj.update(extra)
    return obj


def write_lines(path: Path, lines: list) -> Path:
    text = "".join((line if isinstance(line, str) else json.dumps(line)) + "\n" for line in lines)
    path.write_text(text)
    return path


def random_pose(rng) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 5)


def sample_frames(rng) -> list[Frame]:
    frames = []
    for k in range(4):
        n = [5, 0, 3, 7][k]
        frames.append(
            Frame(
                frame=2 * k + 1,
                stamp=0.1 * k + 1e-7,
                world_T_camera=random_pose(rng) if k != 2 else None,
                previous_T_current=random_pose(rng) if k > 0 else None,
                track_ids=rng.integers(-1, 50, size=n).astype(np.int64),
                segments_px=rng.uniform(0.0, 470.0, size=(n, 4)),
            )
        )
    return frames


@pytest.mark.parametrize("name", ["log.jsonl", "log.jsonl.gz"])
def test_round_trip_is_exact(tmp_path, name):
    rng = np.random.default_rng(1)
    header = SegmentLogHeader(
        camera=EUROC_LIKE_CAMERA,
        pixel_sigma=0.7,
        odometry_sigma=(0.001, 0.002, 0.003, 0.01, 0.02, 0.03),
        pose_sigma=(0.1, 0.1, 0.1, 1.0, 1.0, 1.0),
        extra={"recorder": {"name": "test", "n": 3}},
    )
    frames = sample_frames(rng)
    path = tmp_path / name
    write_segment_log(path, header, frames)
    header2, frames2, skipped = read_segment_log(path)
    assert header2 == header
    assert skipped.total == 0
    assert len(frames2) == len(frames)
    for a, b in zip(frames, frames2, strict=True):
        assert a.frame == b.frame and a.stamp == b.stamp
        assert b.track_ids.dtype == np.int64 and b.segments_px.dtype == np.float64
        assert b.segments_px.shape == (len(a.track_ids), 4)
        np.testing.assert_array_equal(a.track_ids, b.track_ids)
        np.testing.assert_array_equal(a.segments_px, b.segments_px)  # bit-exact
        for pa, pb in (
            (a.world_T_camera, b.world_T_camera),
            (a.previous_T_current, b.previous_T_current),
        ):
            assert (pa is None) == (pb is None)
            if pa is not None:
                np.testing.assert_allclose(pa.matrix(), pb.matrix(), atol=1e-14)
    # Poses go through a rotation matrix (gtsam.Rot3), so their quaternions come back to within
    # rounding, not bit for bit: a second generation differs by at most a few ulp.
    path2 = tmp_path / ("again_" + name)
    write_segment_log(path2, header2, frames2)
    _, frames3, _ = read_segment_log(path2)
    for a, b in zip(frames2, frames3, strict=True):
        np.testing.assert_array_equal(a.segments_px, b.segments_px)
        if a.world_T_camera is not None:
            np.testing.assert_allclose(
                a.world_T_camera.matrix(), b.world_T_camera.matrix(), rtol=0, atol=1e-15
            )


@pytest.mark.parametrize(
    ("pose_guess", "pose_sigma", "pose_step_sigma"),
    [
        ("dead_reckoning", None, (0.002, 0.002, 0.003, 0.01, 0.01, 0.02)),
        ("independent", (0.01, 0.01, 0.01, 0.05, 0.05, 0.5), None),
        ("independent", (0.01,) * 6, (0.02,) * 6),
    ],
)
def test_pose_guess_header_round_trip(tmp_path, pose_guess, pose_sigma, pose_step_sigma):
    header = SegmentLogHeader(
        camera=EUROC_LIKE_CAMERA,
        pose_sigma=pose_sigma,
        pose_guess=pose_guess,
        pose_step_sigma=pose_step_sigma,
        extra={"vendor": 1},
    )
    frames = [replace(f, previous_T_current=None) for f in sample_frames(np.random.default_rng(4))]
    frames = [f for f in frames if f.world_T_camera is not None]
    path = tmp_path / "log.jsonl"
    write_segment_log(path, header, frames)
    first = json.loads(path.read_text().splitlines()[0])
    assert first["pose_guess"] == pose_guess
    assert ("pose_step_sigma" in first) == (pose_step_sigma is not None)
    assert "odometry_sigma" not in first
    header2, frames2, _ = read_segment_log(path)
    assert header2 == header
    assert header2.pose_guess_kind == pose_guess and header2.extra == {"vendor": 1}
    assert all(f.previous_T_current is None for f in frames2)


def test_pose_guess_defaults_to_dead_reckoning_when_absent(tmp_path):
    path = write_lines(tmp_path / "log.jsonl", [HEADER_OBJ, frame_obj(0)])
    header, _, _ = read_segment_log(path)
    assert header.pose_guess is None and header.pose_step_sigma is None
    assert header.pose_guess_kind == "dead_reckoning"
    write_segment_log(tmp_path / "again.jsonl", header, [])
    first = json.loads((tmp_path / "again.jsonl").read_text().splitlines()[0])
    assert "pose_guess" not in first and "pose_step_sigma" not in first
    with pytest.raises(ValueError, match="pose_guess must be one of"):
        SegmentLogHeader(camera=EUROC_LIKE_CAMERA, pose_guess="gps")


def test_gzip_file_is_gzip_and_reproducible(tmp_path):
    header = SegmentLogHeader(camera=EUROC_LIKE_CAMERA)
    frames = sample_frames(np.random.default_rng(2))
    write_segment_log(tmp_path / "a.jsonl.gz", header, frames)
    write_segment_log(tmp_path / "b.jsonl.gz", header, frames)
    raw = (tmp_path / "a.jsonl.gz").read_bytes()
    assert raw[:2] == b"\x1f\x8b"
    assert raw == (tmp_path / "b.jsonl.gz").read_bytes()
    first = gzip.decompress(raw).decode().splitlines()[0]
    assert json.loads(first)["format"] == "linebackend.segments"


def test_groundtruth_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    gt = GroundTruth(
        poses={k: random_pose(rng) for k in (0, 1, 5)},
        lines={i: rng.normal(size=(2, 3)) for i in (0, 3, 17)},
    )
    for name in ("gt.json", "gt.json.gz"):
        write_groundtruth(tmp_path / name, gt)
        gt2 = read_groundtruth(tmp_path / name)
        assert sorted(gt2.poses) == [0, 1, 5] and sorted(gt2.lines) == [0, 3, 17]
        for k in gt.poses:
            np.testing.assert_allclose(gt.poses[k].matrix(), gt2.poses[k].matrix(), atol=1e-14)
        for i in gt.lines:
            np.testing.assert_array_equal(gt.lines[i], gt2.lines[i])
    doc = json.loads((tmp_path / "gt.json").read_text())
    assert doc["format"] == "linebackend.groundtruth" and doc["version"] == 1
    assert set(doc["lines"][0]) == {"id", "p", "q"}


def test_reads_the_documented_example_with_unknown_keys(tmp_path):
    header = dict(HEADER_OBJ, vendor_note="hello", pose_sigma=[0.1] * 3 + [0.5] * 3)
    lines = [
        header,
        frame_obj(0, quality=0.9),
        frame_obj(1, pose=None, odometry=POSE, segments=[[-1, 1.0, 2.0, 30.0, 4.0]]),
    ]
    path = write_lines(tmp_path / "log.jsonl", lines)
    with SegmentLogReader(path) as reader:
        assert reader.header.extra == {"vendor_note": "hello"}
        assert reader.header.pose_sigma == (0.1, 0.1, 0.1, 0.5, 0.5, 0.5)
        frames = list(reader)
    assert [f.frame for f in frames] == [0, 1]
    assert frames[1].world_T_camera is None
    np.testing.assert_allclose(frames[1].previous_T_current.translation(), [1.0, -2.0, 0.5])
    np.testing.assert_array_equal(frames[1].track_ids, [-1])


# Each case: the lines of the file, the line number the message must name, a fragment of it.
MALFORMED = {
    "unknown format": ([dict(HEADER_OBJ, format="other.segments")], 1, "unknown format"),
    "unknown version": ([dict(HEADER_OBJ, version=2)], 1, "unsupported version 2"),
    "bool version": ([dict(HEADER_OBJ, version=True)], 1, "unsupported version"),
    "missing camera": (
        [{k: v for k, v in HEADER_OBJ.items() if k != "camera"}],
        1,
        "missing field 'camera'",
    ),
    "missing fx": (
        [dict(HEADER_OBJ, camera={k: v for k, v in HEADER_OBJ["camera"].items() if k != "fx"})],
        1,
        "missing field 'fx'",
    ),
    "header not json": (["{not json"], 1, "not valid JSON"),
    "bad odometry sigma": ([dict(HEADER_OBJ, odometry_sigma=[0.1, 0.1])], 1, "odometry_sigma"),
    "unknown pose guess": (
        [dict(HEADER_OBJ, pose_guess="gps")],
        1,
        "pose_guess must be one of 'dead_reckoning', 'independent', got \"gps\"",
    ),
    "pose guess not a string": ([dict(HEADER_OBJ, pose_guess=["independent"])], 1, "pose_guess"),
    "short pose step sigma": (
        [dict(HEADER_OBJ, pose_step_sigma=[0.1] * 5)],
        1,
        "pose_step_sigma must be a list of 6 numbers",
    ),
    "negative pose step sigma": (
        [dict(HEADER_OBJ, pose_step_sigma=[0.1] * 5 + [-0.1])],
        1,
        "pose_step_sigma must not be negative",
    ),
    "pose step sigma not a number": (
        [dict(HEADER_OBJ, pose_step_sigma=[0.1] * 5 + ["x"])],
        1,
        "pose_step_sigma[5] must be a number",
    ),
    "nan in segment": (
        [
            HEADER_OBJ,
            frame_obj(0),
            '{"frame": 1, "stamp": 0.1, "pose": '
            + json.dumps(POSE)
            + ', "segments": [[1, NaN, 2.0, 3.0, 4.0]]}',
            frame_obj(2),
        ],
        3,
        "non-finite",
    ),
    "infinity in stamp": (
        [
            HEADER_OBJ,
            '{"frame": 0, "stamp": Infinity, "pose": ' + json.dumps(POSE) + ', "segments": []}',
            frame_obj(1),
        ],
        2,
        "non-finite",
    ),
    "overflow to inf": (
        [
            HEADER_OBJ,
            json.dumps(frame_obj(0, segments=[[1, 7.5, 2.0, 3.0, 4.0]])).replace("7.5", "1e999"),
            frame_obj(1),
        ],
        2,
        "not finite",
    ),
    "float track id": (
        [HEADER_OBJ, frame_obj(0), frame_obj(1, segments=[[3.0, 1.0, 2.0, 30.0, 4.0]])],
        3,
        "track id must be an integer",
    ),
    "string track id": (
        [HEADER_OBJ, frame_obj(0, segments=[["7", 1.0, 2.0, 30.0, 4.0]])],
        2,
        "track id must be an integer",
    ),
    "track id below -1": (
        [HEADER_OBJ, frame_obj(0, segments=[[-2, 1.0, 2.0, 30.0, 4.0]])],
        2,
        "track id -2",
    ),
    "short segment row": (
        [HEADER_OBJ, frame_obj(0, segments=[[1, 1.0, 2.0, 30.0]])],
        2,
        "segments[0]",
    ),
    "frame out of order": (
        [HEADER_OBJ, frame_obj(5), frame_obj(7), frame_obj(6)],
        4,
        "frame 6 out of order (after 7)",
    ),
    "frame repeated": ([HEADER_OBJ, frame_obj(0), frame_obj(0)], 3, "frame 0 repeated"),
    "non-integer frame": ([HEADER_OBJ, frame_obj(1.5)], 2, "frame must be an integer"),
    "missing segments": (
        [HEADER_OBJ, {"frame": 0, "stamp": 0.0, "pose": POSE}],
        2,
        "missing field 'segments'",
    ),
    "missing stamp": (
        [HEADER_OBJ, {"frame": 0, "pose": POSE, "segments": []}],
        2,
        "missing field 'stamp'",
    ),
    "first frame without pose": (
        [HEADER_OBJ, frame_obj(0, pose=None, odometry=POSE)],
        2,
        "missing field 'pose'",
    ),
    "neither pose nor odometry": (
        [HEADER_OBJ, frame_obj(0), frame_obj(1, pose=None)],
        3,
        "neither 'pose' nor 'odometry'",
    ),
    "pose without q": ([HEADER_OBJ, frame_obj(0, pose={"t": [0, 0, 0]})], 2, "missing field 'q'"),
    "non-unit quaternion": (
        [HEADER_OBJ, frame_obj(0, pose={"t": [0, 0, 0], "q": [0, 0, 0, 2]})],
        2,
        "not a unit quaternion",
    ),
    "broken line in the middle": (
        [HEADER_OBJ, frame_obj(0), '{"frame": 1, "st', frame_obj(2)],
        3,
        "invalid JSON",
    ),
    "empty line in the middle": ([HEADER_OBJ, frame_obj(0), "", frame_obj(2)], 3, "empty line"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_input_names_file_and_line(tmp_path, case):
    lines, line_number, fragment = MALFORMED[case]
    path = write_lines(tmp_path / "bad.jsonl", lines)
    with pytest.raises(InputError) as info:
        read_segment_log(path)
    message = str(info.value)
    assert message.startswith(f"bad.jsonl:{line_number}: "), message
    assert fragment in message, message


def test_empty_file_is_an_error(tmp_path):
    path = tmp_path / "empty.jsonl"
    path.write_text("")
    with pytest.raises(InputError, match=r"empty.jsonl:1: empty file"):
        read_segment_log(path)


def test_truncated_last_line_is_a_warning_and_keeps_frames(tmp_path):
    path = tmp_path / "crash.jsonl"
    text = "".join(json.dumps(x) + "\n" for x in [HEADER_OBJ, frame_obj(0), frame_obj(1)])
    path.write_text(text + '{"frame": 2, "stamp": 0.1, "segm')
    with pytest.warns(SegmentLogWarning, match=r"crash.jsonl:4: truncated last line"):
        with SegmentLogReader(path) as reader:
            frames = list(reader)
    assert [f.frame for f in frames] == [0, 1]
    assert len(reader.warnings) == 1 and "crash.jsonl:4" in reader.warnings[0]


def test_truncated_gzip_is_a_warning(tmp_path):
    header = SegmentLogHeader(camera=EUROC_LIKE_CAMERA)
    rng = np.random.default_rng(4)
    frames = [
        Frame(
            k,
            0.1 * k,
            random_pose(rng),
            None,
            np.arange(200, dtype=np.int64),
            rng.uniform(0, 400, size=(200, 4)),
        )
        for k in range(20)
    ]
    full = tmp_path / "full.jsonl.gz"
    write_segment_log(full, header, frames)
    cut = tmp_path / "cut.jsonl.gz"
    cut.write_bytes(full.read_bytes()[: len(full.read_bytes()) // 2])
    with pytest.warns(SegmentLogWarning):
        _, kept, _ = read_segment_log(cut)
    assert 0 < len(kept) < 20
    assert [f.frame for f in kept] == list(range(len(kept)))


def test_per_segment_problems_are_skipped_and_counted(tmp_path):
    segments = [
        [1, 10.0, 10.0, 10.0, 10.0],  # zero length
        [2, 10.0, 10.0, 2000.0, 10.0],  # far outside the image
        [3, -10.0, 10.0, 100.0, 10.0],  # slightly outside: kept
        [4, 10.0, 10.0, 100.0, 10.0],
        [5, 10.0, -500.0, 100.0, 10.0],  # far outside (above)
    ]
    path = write_lines(tmp_path / "log.jsonl", [HEADER_OBJ, frame_obj(0, segments=segments)])
    _, frames, skipped = read_segment_log(path)
    np.testing.assert_array_equal(frames[0].track_ids, [3, 4])
    assert skipped.zero_length == 1 and skipped.outside_image == 2 and skipped.total == 3
    np.testing.assert_array_equal(frames[0].segments_px[1], [10.0, 10.0, 100.0, 10.0])


def test_odometry_on_first_frame_is_dropped_with_warning(tmp_path):
    path = write_lines(tmp_path / "log.jsonl", [HEADER_OBJ, frame_obj(0, odometry=POSE)])
    with pytest.warns(SegmentLogWarning, match="odometry of the first frame"):
        _, frames, _ = read_segment_log(path)
    assert frames[0].previous_T_current is None


def test_reader_streams_frames_before_an_error(tmp_path):
    path = write_lines(
        tmp_path / "log.jsonl", [HEADER_OBJ, frame_obj(0), frame_obj(1), frame_obj(1)]
    )
    seen = []
    with pytest.raises(InputError, match="log.jsonl:4: frame 1 repeated"):
        with SegmentLogReader(path) as reader:
            for frame in reader:
                seen.append(frame.frame)
    assert seen == [0, 1]


def test_quaternion_is_xyzw(tmp_path):
    # 90° about z: q = [0, 0, sin 45°, cos 45°] in [qx, qy, qz, qw] order.
    s = math.sqrt(0.5)
    path = write_lines(
        tmp_path / "log.jsonl",
        [HEADER_OBJ, frame_obj(0, pose={"t": [0.0, 0.0, 0.0], "q": [0.0, 0.0, s, s]})],
    )
    _, frames, _ = read_segment_log(path)
    np.testing.assert_allclose(
        frames[0].world_T_camera.rotation().matrix(), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12
    )


def test_write_is_atomic(tmp_path):
    header = SegmentLogHeader(camera=EUROC_LIKE_CAMERA)
    path = tmp_path / "log.jsonl"
    good = sample_frames(np.random.default_rng(5))
    write_segment_log(path, header, good)
    before = path.read_bytes()
    bad = [Frame(0, 0.0, gtsam.Pose3(), None, np.array([1]), np.array([[0.0, np.nan, 1.0, 1.0]]))]
    with pytest.raises(ValueError):
        write_segment_log(path, header, bad)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["log.jsonl"]  # no temp file left behind


GT_GOOD = {
    "format": "linebackend.groundtruth",
    "version": 1,
    "poses": [{"frame": 0, "t": [0, 0, 0], "q": [0, 0, 0, 1]}],
    "lines": [{"id": 3, "p": [0, 0, 0], "q": [1, 0, 0]}],
}


@pytest.mark.parametrize(
    ("doc", "fragment"),
    [
        (dict(GT_GOOD, format="x"), "unknown format"),
        (dict(GT_GOOD, version=2), "unsupported version 2"),
        (dict(GT_GOOD, lines=GT_GOOD["lines"] * 2), "line id 3 repeated"),
        (dict(GT_GOOD, poses=GT_GOOD["poses"] * 2), "frame 0 repeated"),
        (dict(GT_GOOD, lines=[{"id": 3, "p": [0, 0, 0]}]), "missing field 'q'"),
        (dict(GT_GOOD, lines=[{"id": 1.0, "p": [0, 0, 0], "q": [1, 0, 0]}]), "must be an integer"),
        ({k: v for k, v in GT_GOOD.items() if k != "poses"}, "missing field 'poses'"),
    ],
)
def test_malformed_groundtruth(tmp_path, doc, fragment):
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="gt.json") as info:
        read_groundtruth(path)
    assert fragment in str(info.value)


def test_groundtruth_json_error_names_line(tmp_path):
    path = tmp_path / "gt.json"
    path.write_text('{"format": "linebackend.groundtruth",\n "version": 1,\n "poses": [,]}')
    with pytest.raises(InputError, match=r"gt.json:3: invalid JSON"):
        read_groundtruth(path)
    path.write_text(json.dumps(GT_GOOD).replace("[1, 0, 0]", "[NaN, 0, 0]"))
    with pytest.raises(InputError, match="non-finite"):
        read_groundtruth(path)
