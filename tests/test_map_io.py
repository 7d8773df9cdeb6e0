import json
import os

import gtsam
import numpy as np
import pytest

from linebackend.errors import InputError
from linebackend.map_io import (
    LineMap,
    MapLine,
    MapPose,
    read_map,
    read_tum,
    write_map,
    write_tum,
)


def _map(rng, with_cov=True):
    poses = tuple(
        MapPose(
            f,
            0.05 * f,
            gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3)),
            np.eye(6) * 1e-4 if with_cov and f == 1 else None,
        )
        for f in range(4)
    )
    lines = []
    for j in range(3):
        p, q = rng.normal(size=(2, 3))
        d = (q - p) / np.linalg.norm(q - p)
        a = rng.normal(size=(4, 4))
        lines.append(
            MapLine(
                10 + j, d, np.cross(p, d), np.array([p, q]), 7, 6, a @ a.T if with_cov else None
            )
        )
    return LineMap(poses, tuple(lines), {"frames": 4, "final_cost": 1.5})


def test_map_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    lm = _map(rng)
    path = tmp_path / "map.json"
    write_map(path, lm)
    obj = json.loads(path.read_text())
    assert obj["format"] == "linebackend.map" and obj["version"] == 1
    assert set(obj["lines"][0]) >= {"id", "d", "m", "endpoints", "observations", "inliers"}
    back = read_map(path)
    assert back.stats == lm.stats
    for a, b in zip(lm.poses, back.poses, strict=True):
        assert a.frame == b.frame and a.stamp == b.stamp
        assert a.world_T_camera.equals(b.world_T_camera, 1e-12)
    assert back.poses[1].covariance is not None and back.poses[0].covariance is None
    for a, b in zip(lm.lines, back.lines, strict=True):
        assert a.id == b.id and a.observations == b.observations and a.inliers == b.inliers
        assert np.allclose(a.direction, b.direction, atol=1e-15)
        assert np.allclose(a.moment, b.moment, atol=1e-15)
        assert np.array_equal(a.endpoints_world, b.endpoints_world)
        assert np.array_equal(a.covariance, b.covariance)


def test_quaternion_order_in_the_file_is_xyzw(tmp_path):
    # rotation of 90° about z: q = (0, 0, sin45, cos45) in [qx, qy, qz, qw]
    pose = gtsam.Pose3(gtsam.Rot3.Rz(np.pi / 2), np.array([1.0, 2.0, 3.0]))
    lm = LineMap((MapPose(0, 0.0, pose),), ())
    write_map(tmp_path / "m.json", lm)
    q = json.loads((tmp_path / "m.json").read_text())["poses"][0]["q"]
    assert np.allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    write_tum(tmp_path / "t.txt", lm.poses)
    row = [ln for ln in (tmp_path / "t.txt").read_text().splitlines() if not ln.startswith("#")]
    assert np.allclose(
        [float(v) for v in row[0].split()], [0, 1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)]
    )


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    lm = _map(rng, with_cov=False)
    write_tum(tmp_path / "traj.txt", lm.poses)
    back = read_tum(tmp_path / "traj.txt")
    assert [s for s, _ in back] == [p.stamp for p in lm.poses]
    for (_, pose), ref in zip(back, lm.poses, strict=True):
        assert pose.equals(ref.world_T_camera, 1e-12)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("0 1 2 3 0 0 0\n", ":1:"),
        ("# c\n0 1 2 3 0 0 0 x\n", ":2:"),
        ("0 1 2 3 0 0 0 0\n", ":1:"),
        ("0 nan 2 3 0 0 0 1\n", ":1:"),
    ],
)
def test_malformed_tum_names_the_line(tmp_path, text, fragment):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(InputError, match=fragment):
        read_tum(path)


@pytest.mark.parametrize(
    "obj, fragment",
    [
        ({"format": "other"}, "not a linebackend.map"),
        ({"format": "linebackend.map", "version": 2}, "version"),
        (
            {
                "format": "linebackend.map",
                "version": 1,
                "poses": [{"frame": 0, "t": [0, 0], "q": [0, 0, 0, 1]}],
            },
            r"poses\[0\]\.t",
        ),
        (
            {
                "format": "linebackend.map",
                "version": 1,
                "lines": [{"id": 1, "d": [0, 0, 0], "m": [0, 0, 0]}],
            },
            r"lines\[0\]\.d",
        ),
    ],
)
def test_malformed_map_names_the_entry(tmp_path, obj, fragment):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(InputError, match=fragment):
        read_map(path)


def test_invalid_json_names_the_line(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"format":\n  oops}')
    with pytest.raises(InputError, match="bad.json:2"):
        read_map(path)


def test_write_is_atomic_and_refuses_nan(tmp_path):
    rng = np.random.default_rng(2)
    lm = _map(rng)
    path = tmp_path / "map.json"
    write_map(path, lm)
    before = path.read_text()
    bad_line = MapLine(1, np.array([np.nan, 0, 0]), np.zeros(3), np.zeros((2, 3)), 1, 1)
    with pytest.raises(ValueError):
        write_map(path, LineMap(lm.poses, (bad_line,)))
    assert path.read_text() == before
    assert os.listdir(tmp_path) == ["map.json"]  # no temporary left behind
