"""Executors: local processes and a Dask LocalCluster run the same cases to the same metrics;
crashes (exceptions, os._exit, segfaults, a dying Dask worker) fail their case alone."""

from __future__ import annotations

import ctypes
import math
import os
import signal
import sys

import pytest

from linebackend import executors
from linebackend.cli import main
from linebackend.errors import LineBackendError
from linebackend.executors import LocalExecutor, make_executor, parse_scheduler
from linebackend.regression import CaseResult, RegressionCase, run_case, run_cases


def crash_runner(case: RegressionCase) -> CaseResult:
    """Seed 13 raises, 66 leaves with os._exit(3), 11 segfaults, 99 kills its parent (the Dask
    worker or the local client's fork); any other seed gives metrics from the seed."""
    if case.seed == 13:
        raise RuntimeError("deliberate failure")
    if case.seed == 66:
        os._exit(3)
    if case.seed == 11:
        ctypes.string_at(0)  # SIGSEGV
    if case.seed == 99:
        os.kill(os.getppid(), signal.SIGKILL)
        os._exit(0)
    return CaseResult(case, metrics={"ate_rmse_m": 0.01 * (1 + case.seed)})


def by_name(results: list[CaseResult]) -> dict[str, CaseResult]:
    return {r.case.name: r for r in results}


def same_metrics(a: dict[str, float], b: dict[str, float]) -> bool:
    return a.keys() == b.keys() and all(
        (math.isnan(a[k]) and math.isnan(b[k])) or a[k] == b[k] for k in a)


@pytest.fixture(scope="module")
def dask_executor():
    pytest.importorskip("distributed")
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import tests/
    with make_executor("dask", "local:2") as executor:
        yield executor


TINY = [RegressionCase("room_s0", scene="room", frames=10, seed=0, scene_size=60),
        RegressionCase("corridor_s1_batch", scene="corridor", frames=10, seed=1, outlier_rate=0.1,
                       mode="batch", scene_size=60)]


def test_local_and_dask_give_identical_metrics(dask_executor):
    local = run_cases(TINY, runner=run_case, executor=LocalExecutor(2))
    dask = run_cases(TINY, runner=run_case, executor=dask_executor)
    for a, b in zip(local, dask):
        assert not a.failed and not b.failed, (a.error, b.error)
        assert same_metrics(a.metrics, b.metrics), (a.case.name, a.metrics, b.metrics)


def test_crashes_fail_their_case_alone_on_the_cluster(dask_executor):
    cases = [RegressionCase("a", seed=0), RegressionCase("raises", seed=13),
             RegressionCase("exits", seed=66), RegressionCase("segfaults", seed=11),
             RegressionCase("b", seed=1)]
    seen = []
    results = by_name(run_cases(cases, runner=crash_runner, executor=dask_executor,
                                progress=lambda r: seen.append(r.case.name)))
    assert sorted(seen) == sorted(c.name for c in cases)  # progress once per finished case
    assert results["a"].metrics == {"ate_rmse_m": 0.01}
    assert results["b"].metrics == {"ate_rmse_m": 0.02}
    assert "deliberate failure" in results["raises"].error
    assert "Traceback" in results["raises"].error
    assert "exit code 3" in results["exits"].error
    assert "SIGSEGV" in results["segfaults"].error


def test_a_dying_dask_worker_fails_its_task_instead_of_hanging(dask_executor):
    cases = [RegressionCase("kills_worker", seed=99), RegressionCase("a", seed=0),
             RegressionCase("b", seed=1), RegressionCase("c", seed=2)]
    results = by_name(run_cases(cases, runner=crash_runner, executor=dask_executor))
    assert "Dask worker running this case died" in results["kills_worker"].error
    assert "KilledWorker" in results["kills_worker"].error
    for name in "abc":
        assert not results[name].failed, results[name].error


def test_local_executor_reports_signals_and_exit_codes():
    cases = [RegressionCase("segfaults", seed=11), RegressionCase("exits", seed=66),
             RegressionCase("a", seed=0)]
    results = by_name(run_cases(cases, jobs=2, runner=crash_runner))
    assert "exit code -11 (SIGSEGV)" in results["segfaults"].error
    assert "exit code 3" in results["exits"].error
    assert results["a"].metrics == {"ate_rmse_m": 0.01}


def test_scheduler_parsing_and_executor_choice():
    assert parse_scheduler("local") == ("local", None)
    assert parse_scheduler("local:3") == ("local", 3)
    assert parse_scheduler("tcp://10.0.0.1:8786") == ("tcp://10.0.0.1:8786", None)
    for bad in ("local:0", "local:x", " "):
        with pytest.raises(LineBackendError):
            parse_scheduler(bad)
    with pytest.raises(LineBackendError, match="--scheduler needs --executor dask"):
        make_executor("local", "local:2")
    assert isinstance(make_executor("local", None, jobs=3), LocalExecutor)


@pytest.mark.parametrize("command", [["regress"], ["sweep", "--out", "x.jsonl", "--seeds", "1"]])
def test_without_dask_the_dask_executor_is_a_one_line_error(monkeypatch, capsys, command):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    code = main([*command, "--executor", "dask", "--scheduler", "local:1"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert 'pip install "linebackend[distributed]"' in err
    assert executors.DASK_INSTALL_HINT in err
