"""Random operations on a LineReprojectionBatch against factors of brand-new batches.

The shared cache has several layers (levels and exact checks, the fresh path, frozen sessions,
Jacobians kept in C++); each must be invisible. A seeded random walk over legal operations —
making factors that share poses and lines, evaluating single factors and graphs (linearize,
unwhitenedError, error) at several Values missing some keys, changing Values in place (new,
1e-15 / 1e-9 retracted, copied, erased, wrong-typed, ``update``), replacing them, deactivating
factors, clearing the cache, entering and leaving frozen sessions (never changing the frozen
Values inside one) — compares every result bit for bit with a factor of a new batch at the same
Values (the independent reference: nothing cached).
"""

from __future__ import annotations

import contextlib

import gtsam
import numpy as np
import pytest

from linebackend.factors.line_reprojection import LineReprojectionBatch

CALIBRATION = gtsam.Cal3_S2(500, 480, 0, 320, 240)
NOISE = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
ROBUST = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.0), NOISE)
KINDS = ("x", "u", "w")


def _key(kind: int, index: int) -> int:
    return gtsam.symbol(KINDS[kind], index)


def _random_value(kind: int, rng: np.random.Generator):
    if kind == 0:
        return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.2), rng.normal(size=3))
    if kind == 1:
        return gtsam.Rot3.Expmap(rng.normal(size=3))
    return gtsam.Rot2(rng.uniform(0.2, 1.3))


def _read(values: gtsam.Values, kind: int, key: int):
    return (values.atPose3, values.atRot3, values.atRot2)[kind](key)


def _evaluate(factor: gtsam.CustomFactor, values: gtsam.Values, op: str) -> list:
    """Copied results, or ["raise"] (keys absent or of another type)."""
    try:
        if op == "linearize":
            linear = factor.linearize(values)  # getA() views its memory: keep it alive, copy
            return [np.array(linear.getA()), np.array(linear.getb())]
        if op == "unwhitened":
            return [np.array(factor.unwhitenedError(values))]
        return [np.array([factor.error(values)])]
    except RuntimeError:
        return ["raise"]


def _same(a: list, b: list) -> bool:
    raised_a, raised_b = isinstance(a[0], str), isinstance(b[0], str)
    if raised_a or raised_b:
        return raised_a and raised_b
    return len(a) == len(b) and all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b))


class _Walk:
    def __init__(self, seed: int, poses: int, lines: int, n_values: int = 4):
        self.rng = np.random.default_rng(seed)
        self.counts = (poses, lines + 2, lines + 2)  # a few line keys never observed
        self.lines = lines
        self.batch = LineReprojectionBatch()
        self.specs: list[tuple] = []
        self.factors: list[gtsam.CustomFactor] = []
        self.values = [self._random_values(full=i == 0) for i in range(n_values)]
        self.session: contextlib.ExitStack | None = None
        self.frozen: int | None = None

    def _random_values(self, full: bool) -> gtsam.Values:
        values = gtsam.Values()
        for kind, count in enumerate(self.counts):
            for index in range(count):
                if full or self.rng.random() < 0.85:
                    values.insert(_key(kind, index), _random_value(kind, self.rng))
        return values

    def _fresh(self, spec) -> gtsam.CustomFactor:
        return LineReprojectionBatch().factor(*spec[:3], CALIBRATION, *spec[3:])

    def add_factor(self) -> None:
        rng = self.rng
        line = int(rng.integers(self.lines))
        w_line = line if rng.random() < 0.85 else int(rng.integers(self.counts[2]))
        spec = (_key(0, int(rng.integers(self.counts[0]))), _key(1, line), _key(2, w_line),
                rng.uniform(0, 640, 2), rng.uniform(0, 640, 2),
                NOISE if rng.random() < 0.8 else ROBUST)
        self.specs.append(spec)
        self.factors.append(self.batch.factor(*spec[:3], CALIBRATION, *spec[3:]))

    def _some_values(self) -> int:
        if self.frozen is not None and self.rng.random() < 0.6:
            return self.frozen
        return int(self.rng.integers(len(self.values)))

    def check_factor(self) -> None:
        i = int(self.rng.integers(len(self.factors)))
        v = self._some_values()
        op = str(self.rng.choice(["linearize", "unwhitened", "error", "linearize"]))
        got = _evaluate(self.factors[i], self.values[v], op)
        expected = _evaluate(self._fresh(self.specs[i]), self.values[v], op)
        assert _same(got, expected), (i, v, op)

    def check_graph(self) -> None:
        rng = self.rng
        if rng.random() < 0.3:
            chosen = range(len(self.factors))
        else:
            chosen = sorted(set(rng.integers(len(self.factors), size=int(rng.integers(1, 12)))))
        graph, reference = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
        for i in chosen:
            graph.add(self.factors[i])
            reference.add(self._fresh(self.specs[i]))
        values = self.values[self._some_values()]
        linearize = rng.random() < 0.67

        def run(g):
            try:
                if linearize:
                    linear = g.linearize(values)
                    return [np.array(linear.at(k).getA()) for k in range(linear.size())]
                return [np.array([g.error(values)])]
            except RuntimeError:
                return ["raise"]

        assert _same(run(graph), run(reference))

    def modify(self) -> None:
        rng = self.rng
        v = int(rng.choice([k for k in range(len(self.values)) if k != self.frozen]))
        values = self.values[v]
        kind = int(rng.integers(3))
        key = _key(kind, int(rng.integers(self.counts[kind])))
        r = rng.random()
        try:
            if r < 0.15:
                new = _random_value(kind, rng)
            elif r < 0.3 and values.exists(key):
                step = rng.normal(size=(6, 3, 1)[kind]) * (1e-15 if rng.random() < 0.5 else 1e-9)
                new = _read(values, kind, key).retract(step)
            elif r < 0.4:
                other = self.values[int(rng.integers(len(self.values)))]
                if not other.exists(key):
                    return
                new = _read(other, kind, key)
            elif r < 0.5:
                if values.exists(key):
                    values.erase(key)
                return
            elif r < 0.6:
                new = _random_value((kind + 1) % 3, rng)  # another type at this key
            elif r < 0.8:
                if values.exists(key):
                    old = _read(values, kind, key)
                    values.update(key, old.retract(rng.normal(size=(6, 3, 1)[kind]) * 0.01))
                return
            else:
                # a new object (v is never the frozen one): a copy, or new random values
                self.values[v] = (gtsam.Values(self.values[int(rng.integers(len(self.values)))])
                                  if rng.random() < 0.5 else self._random_values(full=False))
                return
        except RuntimeError:  # the key holds another type: nothing to retract
            return
        if values.exists(key):
            values.erase(key)
        values.insert(key, new)

    def toggle_session(self) -> None:
        if self.session is None:
            self.frozen = int(self.rng.integers(len(self.values)))
            self.session = contextlib.ExitStack()
            self.session.enter_context(self.batch.frozen(self.values[self.frozen]))
            return
        with pytest.raises(RuntimeError, match="nest"), self.batch.frozen(self.values[0]):
            pass
        self.session.close()
        self.session, self.frozen = None, None

    def run(self, steps: int) -> None:
        rng = self.rng
        try:
            for _ in range(steps):
                if not self.factors or (rng.random() < 0.06 and len(self.factors) < 150):
                    self.add_factor()
                    continue
                r = rng.random()
                if r < 0.5:
                    self.check_factor()
                elif r < 0.62:
                    self.check_graph()
                elif r < 0.8:
                    self.modify()
                elif r < 0.84:
                    self.batch.deactivate(int(rng.integers(len(self.factors))))
                elif r < 0.86:
                    self.batch.clear_cache()
                else:
                    self.toggle_session()
        finally:
            if self.session is not None:
                self.session.close()


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("poses, lines", [(2, 2), (5, 5), (25, 45)])
def test_random_operations_match_brand_new_batches(seed, poses, lines):
    _Walk(1000 * poses + seed, poses, lines).run(1500)
