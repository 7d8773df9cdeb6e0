"""Sweeps: a grid over the simulator's knobs × seeds, one durable JSON row per case.

A :class:`SweepSpec` is a grid — knob → values — and a list of seeds; its cases are every
combination of the values for every seed (seeds the outer loop, so an interrupted sweep already
has a few seeds of every grid point). Knobs are the fields of
:class:`~linebackend.regression.RegressionCase` (``scene``, ``trajectory``, ``frames``,
``pixel_sigma``, ``outlier_rate``, ``mode``, ``observations``, ``noise_free``, ``scene_size``) and
the further fields of :class:`~linebackend.datasets.observation.ObservationConfig` (``miss_rate``,
``fragment_rate``, ``false_positives_per_frame``, ``unassociated_rate``, ``truncation_px``, …),
given on the command line or in a TOML/JSON file::

    seeds = 25              # or a list of seeds; seed_start = 0 shifts a count
    [grid]
    scene = ["room", "corridor"]
    pixel_sigma = [0.5, 2.0]
    outlier_rate = [0.0, 0.1]
    frames = 12             # a single value fixes a knob

Each case runs :func:`linebackend.regression.run_case` for one seed (whatever metrics it
returns are stored) on an executor (:mod:`linebackend.executors`). Its row is appended to the
results file (JSON Lines) as soon as it finishes, flushed and fsynced, so an interruption
(Ctrl-C, SIGKILL, power loss) loses at most the cases that were running. On the next run of the
same sweep with the same file, a torn last line is detected and dropped and the cases whose
rows are there are skipped: each row carries a stable hash of its case (:func:`case_key`: every
input that decides the result, not the name). Failed cases count as finished (their row holds
the reason) unless ``retry_failed``; the last row of a key wins. One writer at a time: the file
is locked while a sweep appends.

The rows hold no code version: a results file is one study of one backend; after changing the
backend, sweep into a new file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import itertools
import json
import math
import os
import time
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from linebackend.errors import InputError, LineBackendError
from linebackend.regression import CaseResult, ObservationKind, RegressionCase, run_case

#: Format tag of a results row.
ROW_FORMAT = "linebackend.sweep.v1"

#: Knobs that are fields of :class:`RegressionCase`, with their value types. ``None`` for
#: ``trajectory`` is the scene's default trajectory, for ``scene_size`` the scene's default size.
CASE_KNOBS: dict[str, str] = {
    "scene": "str", "trajectory": "str?", "frames": "int", "pixel_sigma": "float",
    "outlier_rate": "float", "observations": "observations", "noise_free": "bool",
    "mode": "str", "scene_size": "int?",
}

#: Fields of ObservationConfig that are not knobs here (set through the case, or not scalar).
_NOT_OBSERVATION_KNOBS = {"mode", "pixel_sigma", "outlier_rate", "render", "odometry_sigma"}

#: Fields of RegressionCase that are always part of the case key (later fields only when they
#: differ from their default, so adding a field keeps the keys of existing rows).
_KEY_FIELDS = ("scene", "trajectory", "frames", "pixel_sigma", "outlier_rate", "observations",
               "noise_free", "seed", "repeats", "mode", "scene_size", "observation_overrides")


def observation_knobs() -> dict[str, str]:
    """Knobs that are further ObservationConfig fields (``miss_rate``, …) and their types."""
    from linebackend.datasets.observation import ObservationConfig

    out = {}
    for item in dataclasses.fields(ObservationConfig):
        if item.name in _NOT_OBSERVATION_KNOBS:
            continue
        default = getattr(ObservationConfig(), item.name)
        if isinstance(default, bool) or not isinstance(default, int | float):
            continue
        out[item.name] = "int" if isinstance(default, int) else "float"
    return out


def knob_types() -> dict[str, str]:
    """Every knob of a sweep and its value type."""
    return {**CASE_KNOBS, **observation_knobs()}


# -- the specification -----------------------------------------------------------------------------

def _coerce(knob: str, kind: str, value: Any, where: str) -> Any:
    """Turn a value from a file or the command line into the knob's type (or raise)."""
    def bad(why: str = "") -> InputError:
        return InputError(f"{where}: knob {knob}: bad value {value!r}{why}")

    text = value.strip() if isinstance(value, str) else None
    if kind.endswith("?"):
        if value is None or (text is not None and text.lower() in ("none", "null", "default")):
            return None
        kind = kind[:-1]
    if kind == "float":
        if isinstance(value, bool):
            raise bad()
        try:
            number = float(text if text is not None else value)
        except (TypeError, ValueError):
            raise bad() from None
        if not math.isfinite(number):
            raise bad(" (not finite)")
        return number
    if kind == "int":
        if isinstance(value, bool):
            raise bad()
        try:
            number = float(text if text is not None else value)
        except (TypeError, ValueError):
            raise bad() from None
        if not number.is_integer():
            raise bad(" (not an integer)")
        return int(number)
    if kind == "bool":
        if isinstance(value, bool):
            return value
        if text is not None and text.lower() in ("true", "yes", "1", "false", "no", "0"):
            return text.lower() in ("true", "yes", "1")
        raise bad(" (true or false)")
    if kind == "observations":
        try:
            return ObservationKind(text if text is not None else value).value
        except ValueError:
            raise bad(f" (one of {', '.join(k.value for k in ObservationKind)})") from None
    if not isinstance(value, str) or not text:
        raise bad()
    return text


def _validate_names(knob: str, values: Sequence[Any], where: str) -> None:
    if knob == "scene":
        from linebackend.datasets.scenes import SCENES

        known = SCENES
    elif knob == "trajectory":
        from linebackend.datasets.synthetic import TRAJECTORIES

        known = TRAJECTORIES
    elif knob == "mode":
        known = {"isam2": None, "batch": None}
    else:
        return
    for value in values:
        if value is not None and value not in known:
            raise InputError(f"{where}: knob {knob}: unknown value {value!r}; known: "
                             f"{', '.join(known)}")


@dataclass(frozen=True)
class SweepSpec:
    """A grid over knobs (knob → values, in order) and the seeds every grid point runs."""

    grid: dict[str, tuple[Any, ...]]
    seeds: tuple[int, ...]

    @classmethod
    def build(cls, grid: dict[str, Any], seeds: int | Sequence[int] = 1, seed_start: int = 0,
              where: str = "sweep") -> SweepSpec:
        """Check and normalise a grid (scalars become one-value axes) and the seeds."""
        types = knob_types()
        normal: dict[str, tuple[Any, ...]] = {}
        for knob, raw in grid.items():
            if knob not in types:
                raise InputError(f"{where}: unknown knob {knob!r}; knobs: {', '.join(types)}")
            values = list(raw) if isinstance(raw, list | tuple) else [raw]
            if not values:
                raise InputError(f"{where}: knob {knob}: no values")
            coerced = [_coerce(knob, types[knob], v, where) for v in values]
            _validate_names(knob, coerced, where)
            normal[knob] = tuple(dict.fromkeys(coerced))  # repeated values once
        if isinstance(seeds, bool):
            raise InputError(f"{where}: seeds: a count or a list of seeds")
        if isinstance(seeds, int):
            if seeds < 1:
                raise InputError(f"{where}: seeds: need at least one seed, got {seeds}")
            seed_list = tuple(range(int(seed_start), int(seed_start) + seeds))
        else:
            try:
                seed_list = tuple(dict.fromkeys(_coerce("seeds", "int", s, where)
                                                for s in seeds))
            except TypeError:
                raise InputError(f"{where}: seeds: a count or a list of seeds") from None
            if not seed_list:
                raise InputError(f"{where}: seeds: empty list")
        spec = cls(normal, seed_list)
        spec._check_observation_configs(where)
        return spec

    @property
    def swept(self) -> list[str]:
        """The knobs with more than one value."""
        return [knob for knob, values in self.grid.items() if len(values) > 1]

    def points(self) -> list[dict[str, Any]]:
        """Every combination of the knob values (the grid points), in grid order."""
        knobs = list(self.grid)
        return [dict(zip(knobs, combo)) for combo in itertools.product(*self.grid.values())]

    def cases(self) -> list[RegressionCase]:
        """Every grid point for every seed (seeds the outer loop), one seed per case."""
        return [case_for(point, seed, self.swept) for seed in self.seeds
                for point in self.points()]

    def _check_observation_configs(self, where: str) -> None:
        from linebackend.datasets.observation import ObservationConfig

        observation = observation_knobs()
        knobs = [k for k in self.grid if k in observation or k in ("pixel_sigma", "outlier_rate")]
        for combo in itertools.product(*(self.grid[k] for k in knobs)):
            try:
                ObservationConfig(**dict(zip(knobs, combo)))
            except (TypeError, ValueError) as exc:
                raise InputError(f"{where}: {exc}") from None


def case_for(point: dict[str, Any], seed: int, swept: Sequence[str] = ()) -> RegressionCase:
    """Return the single-seed case of a grid point, named by its swept knobs and seed."""
    observation = observation_knobs()
    fields = {k: v for k, v in point.items() if k in CASE_KNOBS}
    if "observations" in fields:
        fields["observations"] = ObservationKind(fields["observations"])
    overrides = tuple(sorted((k, v) for k, v in point.items() if k in observation))
    label = ",".join(f"{k}={point[k]}" for k in swept if k in point)
    name = f"{label},seed={seed}" if label else f"seed={seed}"
    return RegressionCase(name, seed=seed, repeats=1, observation_overrides=overrides, **fields)


def case_key(case: RegressionCase) -> str:
    """Hash everything that decides a case's result (not its name): 16 stable hex digits."""
    data = case.to_json()
    data.pop("name", None)
    defaults = RegressionCase("").to_json()
    canonical = {k: v for k, v in data.items() if k in _KEY_FIELDS or v != defaults.get(k)}
    canonical.setdefault("observation_overrides", {})
    text = json.dumps(canonical, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_spec_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read a sweep file (TOML, or JSON by its ``.json`` suffix): ``{grid, seeds, seed_start}``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text ({exc})") from None
    try:
        document = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    if not isinstance(document, dict):
        raise InputError(f"{path}: a table/object with grid and seeds expected")
    unknown = set(document) - {"grid", "seeds", "seed_start"}
    if unknown:
        raise InputError(f"{path}: unknown keys {', '.join(sorted(unknown))} (allowed: grid, "
                         "seeds, seed_start)")
    grid = document.get("grid", {})
    if not isinstance(grid, dict):
        raise InputError(f"{path}: grid must be a table of knob = value or [values]")
    return {"grid": grid, "seeds": document.get("seeds", 1),
            "seed_start": document.get("seed_start", 0)}


# -- the results file ------------------------------------------------------------------------------

def _json_safe(metrics: dict[str, float]) -> dict[str, float | None]:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in metrics.items()}


def result_row(result: CaseResult, executor: str) -> dict[str, Any]:
    """Return the JSON row of one finished case (NaN metrics as null)."""
    return {
        "format": ROW_FORMAT,
        "key": case_key(result.case),
        "name": result.case.name,
        "case": result.case.to_json(),
        "metrics": _json_safe(result.metrics),
        "seconds": round(float(result.seconds), 4),
        "error": result.error,
        "executor": executor,
        "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _parse_rows(data: bytes, path: Path) -> tuple[list[dict[str, Any]], int, str | None]:
    """Rows of a results file, the byte length of its good part and what was dropped."""
    rows, good_end, position = [], 0, 0
    lines = data.split(b"\n")
    complete = lines[:-1]  # the part after the last newline is torn (or empty)
    for number, line in enumerate(complete, start=1):
        position += len(line) + 1
        if not line.strip():
            good_end = position
            continue
        try:
            row = json.loads(line)
            if not isinstance(row, dict) or "key" not in row:
                raise ValueError("not a results row")
        except (ValueError, UnicodeDecodeError) as exc:
            if number == len(complete) and not lines[-1]:
                return rows, good_end, f"unreadable last line {number} ({exc})"
            raise InputError(f"{path}:{number}: not a results row ({exc}); the file is "
                             "damaged (fix or remove that line)") from None
        rows.append(row)
        good_end = position
    if lines[-1]:
        return rows, good_end, f"torn last line {len(lines)} ({len(lines[-1])} bytes)"
    return rows, good_end, None


def read_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Every complete row of a results file (a torn last line is left out); [] if absent."""
    path = Path(path)
    if not path.exists():
        return []
    rows, _, _ = _parse_rows(path.read_bytes(), path)
    return rows


def latest_rows(rows: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Key → the last row of that key."""
    out: dict[str, dict[str, Any]] = {}
    for row in rows:
        out[row["key"]] = row
    return out


class ResultsFile:
    """A results file open for appending: locked, its torn tail dropped, rows fsynced."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.rows: list[dict[str, Any]] = []
        self.dropped: str | None = None
        self._fd: int | None = None

    def __enter__(self) -> ResultsFile:
        self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def open(self) -> None:
        """Lock the file (create it), read its rows and cut a torn last line off."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        created = not self.path.exists()
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o666)
        try:
            try:
                import fcntl

                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except ImportError:  # pragma: no cover - not POSIX: no lock
                pass
            except OSError:
                raise LineBackendError(f"{self.path}: another sweep is writing this results "
                                       "file") from None
            size = os.fstat(fd).st_size
            data = os.pread(fd, size, 0) if size else b""
            self.rows, good_end, self.dropped = _parse_rows(data, self.path)
            if good_end < size:
                os.ftruncate(fd, good_end)
                os.fsync(fd)
            if created:
                with contextlib.suppress(OSError):  # make the new file's name durable too
                    directory = os.open(self.path.parent, os.O_RDONLY)
                    try:
                        os.fsync(directory)
                    finally:
                        os.close(directory)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    def append(self, row: dict[str, Any]) -> None:
        """Append one row as a line, then flush it to the disk (fsync) before returning."""
        if self._fd is None:
            raise LineBackendError(f"{self.path}: not open")
        data = memoryview((json.dumps(row, sort_keys=True, allow_nan=False) + "\n").encode())
        while data:
            data = data[os.write(self._fd, data):]
        os.fsync(self._fd)
        self.rows.append(row)

    def close(self) -> None:
        """Unlock and close."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


# -- running ---------------------------------------------------------------------------------------

def run_sweep_case(case: RegressionCase) -> CaseResult:
    """Run one sweep case: :func:`run_case` without the plot series (rows hold metrics)."""
    result = run_case(case)
    result.series = {}
    return result


@dataclass
class SweepOutcome:
    """What a sweep run did."""

    results_path: Path
    total: int
    skipped: int
    ran: int = 0
    failed: int = 0
    seconds: float = 0.0
    dropped: str | None = None
    failed_names: list[str] = dataclasses.field(default_factory=list)

    @property
    def complete(self) -> bool:
        """Every case of the grid has a row."""
        return self.skipped + self.ran == self.total


def plan(spec: SweepSpec, rows: Iterable[dict[str, Any]],
         retry_failed: bool = False) -> tuple[list[RegressionCase], int]:
    """Return the cases still to run (unique by key) and how many are finished already."""
    done = latest_rows(rows)
    todo, seen, finished = [], set(), 0
    for case in spec.cases():
        key = case_key(case)
        if key in seen:
            continue
        seen.add(key)
        row = done.get(key)
        if row is not None and (row.get("error") is None or not retry_failed):
            finished += 1
        else:
            todo.append(case)
    return todo, finished


def run_sweep(
    spec: SweepSpec,
    results_path: str | os.PathLike,
    executor: Any = None,
    runner: Callable[[RegressionCase], CaseResult] = run_sweep_case,
    progress: Callable[[int, int, CaseResult], None] | None = None,
    retry_failed: bool = False,
) -> SweepOutcome:
    """Run the cases of ``spec`` not yet in ``results_path``, appending a row as each finishes.

    ``executor`` defaults to one local worker process; ``progress(done, to_do, result)`` is
    called after each row is on disk.
    """
    from linebackend.executors import LocalExecutor

    executor = executor if executor is not None else LocalExecutor(1)
    start = time.perf_counter()
    with ResultsFile(results_path) as results:
        todo, finished = plan(spec, results.rows, retry_failed)
        outcome = SweepOutcome(Path(results_path), total=len(todo) + finished,
                               skipped=finished, dropped=results.dropped)
        for _, result in executor.as_completed(todo, runner):
            result.series = {}
            results.append(result_row(result, getattr(executor, "name", "local")))
            outcome.ran += 1
            if result.failed:
                outcome.failed += 1
                outcome.failed_names.append(result.case.name)
            if progress is not None:
                progress(outcome.ran, len(todo), result)
    outcome.seconds = time.perf_counter() - start
    return outcome


def comparable(rows: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Key → what must agree between two runs of a sweep (case, metrics, error or not)."""
    return {key: {"case": row["case"], "metrics": row["metrics"],
                  "failed": row.get("error") is not None}
            for key, row in latest_rows(rows).items()}
