"""The key scheme (factors/keys.py) against GTSAM's own symbols, bit for bit."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from linebackend.factors.keys import (
    copy_value,
    key_symbol,
    line_u_key,
    line_w_key,
    pose_key,
    values_subset,
)


@pytest.mark.parametrize("index", [0, 1, 7, 12345, 2**31, 2**40 + 3, 2**56 - 1])
def test_keys_are_gtsams_symbols(index):
    assert pose_key(index) == gtsam.symbol("x", index)
    assert line_u_key(index) == gtsam.symbol("u", index)
    assert line_w_key(index) == gtsam.symbol("w", index)
    # numpy integers and integral floats give the same key
    assert pose_key(np.int64(index)) == gtsam.symbol("x", index)
    symbol = gtsam.Symbol(line_w_key(index))
    assert chr(symbol.chr()) == "w" and symbol.index() == index
    assert [key_symbol(k(index)) for k in (pose_key, line_u_key, line_w_key)] == ["x", "u", "w"]
    assert key_symbol(gtsam.symbol("l", index)) == "l"


@pytest.mark.parametrize("bad", [-1, 2**56, 1.5, float("nan")])
def test_keys_out_of_the_index_range_are_a_clear_error(bad):
    for make in (pose_key, line_u_key, line_w_key):
        with pytest.raises(ValueError, match=r"must be an integer in \[0, 2\*\*56\)"):
            make(bad)


def test_values_subset_types_by_the_symbol_and_rejects_foreign_keys():
    source = gtsam.Values()
    source.insert(pose_key(3), gtsam.Pose3(gtsam.Rot3.Yaw(0.2), np.array([1.0, 2.0, 3.0])))
    source.insert(line_u_key(5), gtsam.Rot3.Roll(0.3))
    source.insert(line_w_key(5), gtsam.Rot2(0.4))
    subset = values_subset(source, [line_w_key(5), pose_key(3)])
    assert subset.size() == 2
    assert subset.atRot2(line_w_key(5)).theta() == pytest.approx(0.4)
    assert subset.atPose3(pose_key(3)).equals(source.atPose3(pose_key(3)), 0.0)
    with pytest.raises(ValueError, match="not of the key scheme"):
        copy_value(gtsam.Values(), gtsam.symbol("l", 5), source)


def test_index_bits_and_mask_split_gtsams_symbols():
    from linebackend.factors.keys import INDEX_BITS, INDEX_MASK

    for c, j in (("x", 0), ("u", 17), ("w", 2**56 - 1)):
        key = gtsam.symbol(c, j)
        assert key >> INDEX_BITS == ord(c) and key & INDEX_MASK == j


def test_value_indices_against_gtsams_symbols_one_key_at_a_time():
    from linebackend.factors.keys import value_indices

    rng = np.random.default_rng(7)
    values = gtsam.Values()
    frames = sorted(set(rng.integers(0, 2**40, 30).tolist()) | {0, 2**56 - 1})
    lines_u = sorted(set(rng.integers(0, 1000, 12).tolist()))
    lines_w = lines_u[::2] + [5000]  # some lines with U only, one W without U
    for f in reversed(frames):  # inserted out of order: Values keeps its keys sorted
        values.insert(gtsam.symbol("x", f), gtsam.Pose3())
    for j in lines_u:
        values.insert(gtsam.symbol("u", j), gtsam.Rot3())
    for j in lines_w:
        values.insert(gtsam.symbol("w", j), gtsam.Rot2(0.1))
    values.insert(gtsam.symbol("l", 3), gtsam.Point3(0, 0, 0))  # a foreign symbol: left out
    indices = value_indices(values)
    assert set(indices) == {"x", "u", "w"}
    for symbol, expected in (("x", frames), ("u", lines_u), ("w", sorted(lines_w))):
        assert indices[symbol].dtype == np.int64
        assert indices[symbol].tolist() == expected
        assert all(values.exists(gtsam.symbol(symbol, j)) for j in expected)
    empty = value_indices(gtsam.Values())
    assert [len(empty[s]) for s in "xuw"] == [0, 0, 0]
