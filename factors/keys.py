"""The key scheme: one GTSAM key per camera pose and two per line landmark.

* ``pose_key(frame)``   = ``gtsam.symbol('x', frame)``: ``gtsam.Pose3`` T_world_camera of a frame.
* ``line_u_key(id)``    = ``gtsam.symbol('u', id)``: ``gtsam.Rot3`` U of the line's orthonormal
  representation (tangent θ, 3-D, update U·Exp(θ)).
* ``line_w_key(id)``    = ``gtsam.symbol('w', id)``: ``gtsam.Rot2`` W of the same line (tangent φ,
  1-D, update W·R(φ)).

Frame numbers and line ids must lie in ``[0, 2**56)`` (the index part of a GTSAM symbol).
"""

from __future__ import annotations

import gtsam
import numpy as np

POSE_SYMBOL = "x"
LINE_U_SYMBOL = "u"
LINE_W_SYMBOL = "w"

_INDEX_BITS = 56
_MAX_INDEX = 2**_INDEX_BITS
#: A key is ``(ord(symbol) << INDEX_BITS) | index``: for vectorised reads of key arrays.
INDEX_BITS = _INDEX_BITS
INDEX_MASK = _MAX_INDEX - 1
# gtsam.symbol(c, j) is (ord(c) << 56) | j: the keys are made in Python (0.15 µs per key instead
# of 0.35 with gtsam.symbol and the old range check; about a million keys in a 2000-frame
# refine); tests/test_keys.py checks the bits
_POSE_BASE = ord(POSE_SYMBOL) << _INDEX_BITS
_LINE_U_BASE = ord(LINE_U_SYMBOL) << _INDEX_BITS
_LINE_W_BASE = ord(LINE_W_SYMBOL) << _INDEX_BITS


def _index(value: int, what: str) -> int:
    if type(value) is int and 0 <= value < _MAX_INDEX:
        return value
    try:
        index = int(value)
    except (TypeError, ValueError, OverflowError):  # NaN, ∞, not a number
        index = -1
    if index != value or not 0 <= index < _MAX_INDEX:
        raise ValueError(f"{what} must be an integer in [0, 2**56), got {value!r}")
    return index


def pose_key(frame: int) -> int:
    """Key of the ``gtsam.Pose3`` T_world_camera of ``frame`` (``gtsam.symbol('x', frame)``)."""
    return _POSE_BASE | _index(frame, "frame")


def line_u_key(line_id: int) -> int:
    """Key of the ``gtsam.Rot3`` U of line ``line_id`` (``gtsam.symbol('u', line_id)``)."""
    return _LINE_U_BASE | _index(line_id, "line id")


def line_w_key(line_id: int) -> int:
    """Key of the ``gtsam.Rot2`` W of line ``line_id`` (``gtsam.symbol('w', line_id)``)."""
    return _LINE_W_BASE | _index(line_id, "line id")


def key_symbol(key: int) -> str:
    """Return the symbol character of a key (``'x'``, ``'u'``, ``'w'`` in the key scheme)."""
    return chr((int(key) >> _INDEX_BITS) & 0xFF)


def value_indices(values: gtsam.Values) -> dict[str, np.ndarray]:
    """Return the indices (frames, line ids) of the keys of ``values`` per key-scheme symbol.

    ``{'x': frames, 'u': line ids, 'w': line ids}``, each ascending (``gtsam.Values`` keeps
    its keys in order, as ``gtsam.utilities.extractPose3`` its rows), from one
    ``values.keys()`` instead of one ``exists`` per key; keys of other symbols are left out.
    """
    keys = np.array(values.keys(), dtype=np.uint64).reshape(-1)
    symbols = keys >> np.uint64(INDEX_BITS)
    indices = (keys & np.uint64(INDEX_MASK)).astype(np.int64)
    return {symbol: indices[symbols == np.uint64(ord(symbol))]
            for symbol in (POSE_SYMBOL, LINE_U_SYMBOL, LINE_W_SYMBOL)}


def copy_value(values: gtsam.Values, key: int, source: gtsam.Values) -> None:
    """Insert into ``values`` the value of ``key`` in ``source``, typed by the key's symbol.

    ``x``: ``gtsam.Pose3`` (T_world_camera), ``u``: ``gtsam.Rot3``, ``w``: ``gtsam.Rot2``.
    """
    symbol = key_symbol(key)
    if symbol == POSE_SYMBOL:
        values.insert(key, source.atPose3(key))
    elif symbol == LINE_U_SYMBOL:
        values.insert(key, source.atRot3(key))
    elif symbol == LINE_W_SYMBOL:
        values.insert(key, source.atRot2(key))
    else:
        raise ValueError(f"key {gtsam.DefaultKeyFormatter(key)} is not of the key scheme")


def values_subset(source: gtsam.Values, keys) -> gtsam.Values:
    """Return a new ``gtsam.Values`` holding the values of ``keys`` (key scheme) from ``source``."""
    values = gtsam.Values()
    for key in keys:
        copy_value(values, key, source)
    return values
