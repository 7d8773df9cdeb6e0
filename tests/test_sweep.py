"""linebackend sweep: grid specs, stable case keys, the durable results file, resuming, the report,
and interrupting the command (SIGINT, SIGKILL) then running it again."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from linebackend import sweep
from linebackend.cli import main
from linebackend.errors import InputError, LineBackendError
from linebackend.executors import LocalExecutor
from linebackend.regression import CaseResult, RegressionCase
from linebackend.sweep import (
    ResultsFile,
    SweepSpec,
    case_key,
    comparable,
    latest_rows,
    load_spec_file,
    read_rows,
    run_sweep,
)
from linebackend.sweep_report import SweepSummary, write_sweep_report


def fake_runner(case: RegressionCase) -> CaseResult:
    """Metrics from the knobs and the seed; outlier rate 0.5 raises, seed 66 dies."""
    if case.outlier_rate == 0.5:
        raise RuntimeError("deliberate failure")
    if case.seed == 66:
        os._exit(3)
    miss = dict(case.observation_overrides).get("miss_rate", 0.1)
    base = {"room": 1.0, "corridor": 2.0}.get(case.scene, 3.0)
    value = base * (1 + case.pixel_sigma) * (1 + miss) + 0.01 * case.seed
    return CaseResult(case, metrics={"ate_rmse_m": value, "line_angle_deg_median": 10 * value,
                                     "estimable_coverage": math.nan if case.seed == 2 else 0.5},
                      seconds=0.01)


# -- the spec --------------------------------------------------------------------------------------

def test_grid_cases_names_and_order():
    spec = SweepSpec.build({"scene": ["room", "corridor"], "pixel_sigma": ["0.5", 2],
                            "frames": "12", "miss_rate": [0.0, 0.2]}, seeds=3, seed_start=4)
    assert spec.swept == ["scene", "pixel_sigma", "miss_rate"]
    assert spec.seeds == (4, 5, 6)
    cases = spec.cases()
    assert len(cases) == 2 * 2 * 2 * 3
    assert [c.seed for c in cases[:8]] == [4] * 8  # seeds are the outer loop
    first = cases[0]
    assert first.name == "scene=room,pixel_sigma=0.5,miss_rate=0.0,seed=4"
    assert (first.scene, first.pixel_sigma, first.frames, first.repeats) == ("room", 0.5, 12, 1)
    assert first.observation_overrides == (("miss_rate", 0.0),)
    assert len({case_key(c) for c in cases}) == len(cases)


def test_values_are_checked_with_the_place_named():
    with pytest.raises(InputError, match="unknown knob 'pixel_noise'"):
        SweepSpec.build({"pixel_noise": [1]})
    with pytest.raises(InputError, match="knob scene: unknown value 'moon'"):
        SweepSpec.build({"scene": ["room", "moon"]})
    with pytest.raises(InputError, match=r"f.toml: outlier_rate must be in \[0, 1\]"):
        SweepSpec.build({"outlier_rate": [0.1, 1.5]}, where="f.toml")
    with pytest.raises(InputError, match="not an integer"):
        SweepSpec.build({"frames": [12.5]})
    with pytest.raises(InputError, match="at least one seed"):
        SweepSpec.build({}, seeds=0)
    assert SweepSpec.build({"trajectory": ["default", "forward"]}).grid["trajectory"] == (
        None, "forward")


def test_toml_and_json_files(tmp_path):
    toml = tmp_path / "s.toml"
    toml.write_text('seeds = 2\n[grid]\nscene = ["room", "corridor"]\npixel_sigma = [0.5, 2.0]\n'
                    'frames = 12\n')
    as_json = tmp_path / "s.json"
    as_json.write_text(json.dumps({"seeds": 2, "grid": {"scene": ["room", "corridor"],
                                                        "pixel_sigma": [0.5, 2.0],
                                                        "frames": 12}}))
    a, b = (SweepSpec.build(**load_spec_file(p)) for p in (toml, as_json))
    assert [case_key(c) for c in a.cases()] == [case_key(c) for c in b.cases()]
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid]\nscene = [\n")
    with pytest.raises(InputError, match="bad.toml: not valid TOML"):
        load_spec_file(bad)
    extra = tmp_path / "extra.json"
    extra.write_text('{"grid": {}, "sedes": 3}')
    with pytest.raises(InputError, match="unknown keys sedes"):
        load_spec_file(extra)


def test_case_key_is_stable_and_ignores_the_name():
    case = RegressionCase("x", scene="room", frames=12, pixel_sigma=0.5, seed=3,
                          observation_overrides=(("miss_rate", 0.2),))
    assert case_key(case) == case_key(RegressionCase("another name", scene="room", frames=12,
                                                     pixel_sigma=0.5, seed=3,
                                                     observation_overrides=(("miss_rate", 0.2),)))
    # pinned: a change of this value makes every existing results file run again
    assert case_key(case) == "0c921e4ee17dc020"
    for changed in (dict(seed=4), dict(frames=13), dict(pixel_sigma=0.50001), dict(mode="batch"),
                    dict(observation_overrides=(("miss_rate", 0.3),))):
        other = RegressionCase("x", **{**dict(scene="room", frames=12, pixel_sigma=0.5, seed=3,
                                              observation_overrides=(("miss_rate", 0.2),)),
                                       **changed})
        assert case_key(other) != case_key(case), changed


def test_observation_overrides_reach_the_simulator(monkeypatch):
    import linebackend.datasets.synthetic as synthetic
    from linebackend.regression import run_case

    seen = []

    def fake_simulate(*args, config, **kwargs):
        seen.append(config)
        raise RuntimeError("stop here")

    monkeypatch.setattr(synthetic, "simulate", fake_simulate)
    with pytest.raises(RuntimeError, match="stop here"):
        run_case(sweep.case_for({"miss_rate": 0.35, "fragment_rate": 0.0, "pixel_sigma": 2.0},
                                seed=0))
    assert (seen[0].miss_rate, seen[0].fragment_rate, seen[0].pixel_sigma) == (0.35, 0.0, 2.0)


# -- the results file ------------------------------------------------------------------------------

def row(key: str, **extra) -> dict:
    return {"format": sweep.ROW_FORMAT, "key": key, "metrics": {"a": 1.0}, "error": None,
            **extra}


def test_torn_last_line_is_dropped_and_cut_off(tmp_path):
    path = tmp_path / "r.jsonl"
    with ResultsFile(path) as results:
        results.append(row("k1"))
        results.append(row("k2", metrics={"a": math.nan}) | {"metrics": {"a": None}})
    good = path.read_bytes()
    path.write_bytes(good + b'{"format": "linebackend.sweep.v1", "key": "k3", "met')
    assert [r["key"] for r in read_rows(path)] == ["k1", "k2"]  # readers skip it
    with ResultsFile(path) as results:
        assert "torn last line 3" in results.dropped
        assert [r["key"] for r in results.rows] == ["k1", "k2"]
        assert path.read_bytes() == good  # cut off at once
        results.append(row("k3"))
    assert [r["key"] for r in read_rows(path)] == ["k1", "k2", "k3"]
    assert read_rows(path)[1]["metrics"] == {"a": None}


def test_a_damaged_middle_line_is_an_input_error_and_a_bad_last_line_is_dropped(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps(row("k1")) + "\n" + "\0\0\0\n" + json.dumps(row("k2")) + "\n")
    with pytest.raises(InputError, match=r"r.jsonl:2: not a results row"):
        ResultsFile(path).open()
    path.write_text(json.dumps(row("k1")) + "\n" + "\0\0\0\n")
    with ResultsFile(path) as results:
        assert "unreadable last line 2" in results.dropped
    assert path.read_text() == json.dumps(row("k1")) + "\n"


def test_one_writer_at_a_time(tmp_path):
    path = tmp_path / "r.jsonl"
    with ResultsFile(path):
        with pytest.raises(LineBackendError, match="another sweep is writing"):
            ResultsFile(path).open()
    with ResultsFile(path):  # released
        pass


# -- running and resuming --------------------------------------------------------------------------

def test_sweep_appends_rows_resumes_and_records_failures(tmp_path):
    path = tmp_path / "r.jsonl"
    spec = SweepSpec.build({"scene": ["room", "corridor"], "outlier_rate": [0.0, 0.5]},
                           seeds=[0, 66, 1])
    progress = []
    outcome = run_sweep(spec, path, executor=LocalExecutor(2), runner=fake_runner,
                        progress=lambda done, todo, r: progress.append((done, todo)))
    assert (outcome.total, outcome.skipped, outcome.ran) == (12, 0, 12)
    assert progress[-1] == (12, 12)
    rows = latest_rows(read_rows(path))
    assert len(rows) == 12
    failed = {r["name"]: r["error"] for r in rows.values() if r["error"]}
    assert len(failed) == 8  # outlier 0.5: 2 scenes x 3 seeds; seed 66 at outlier 0: 2 scenes
    assert "deliberate failure" in failed["scene=room,outlier_rate=0.5,seed=0"]
    assert "exit code 3" in failed["scene=room,outlier_rate=0.0,seed=66"]
    ok = rows[case_key(sweep.case_for({"scene": "corridor", "outlier_rate": 0.0}, 1))]
    assert ok["metrics"]["ate_rmse_m"] == pytest.approx(2.0 * 2 * 1.1 + 0.01)
    assert ok["case"]["scene"] == "corridor" and ok["executor"] == "local"
    before = path.read_bytes()
    again = run_sweep(spec, path, executor=LocalExecutor(2), runner=fake_runner)
    assert (again.skipped, again.ran) == (12, 0) and path.read_bytes() == before
    # a bigger grid runs only the new cases; --retry-failed only the failed ones
    bigger = SweepSpec.build({"scene": ["room", "corridor"], "outlier_rate": [0.0, 0.5]},
                             seeds=[0, 66, 1, 2])
    assert run_sweep(bigger, path, runner=fake_runner).ran == 4
    retried = run_sweep(bigger, path, runner=fake_runner, retry_failed=True)
    assert (retried.ran, retried.skipped) == (10, 6)  # the failed ones again
    assert path.read_bytes().startswith(before)


def test_report_bands_tables_and_failures(tmp_path):
    pytest.importorskip("matplotlib")
    path = tmp_path / "r.jsonl"
    spec = SweepSpec.build({"scene": ["room", "corridor"], "pixel_sigma": [0.5, 1.0, 2.0],
                            "outlier_rate": [0.0, 0.5]}, seeds=[0, 1, 2, 3])
    run_sweep(spec, path, executor=LocalExecutor(2), runner=fake_runner)
    summary = SweepSummary(read_rows(path))
    assert summary.knobs == ["pixel_sigma", "scene"]  # outlier 0.5 always failed: not swept
    assert len(summary.failed) == 24
    by_family = summary.against("pixel_sigma", "ate_rmse_m")
    room = dict(by_family[("room",)])
    # seeds 0..3 add 0.00..0.03: median +0.015, p10 +0.003, p90 +0.027
    assert room[0.5]["median"] == pytest.approx(1.65 + 0.015)
    assert room[0.5]["p10"] == pytest.approx(1.65 + 0.003)
    assert room[0.5]["p90"] == pytest.approx(1.65 + 0.027)
    assert dict(summary.against("pixel_sigma", "estimable_coverage")[("room",)])[0.5]["n"] == 3
    report = write_sweep_report(read_rows(path), tmp_path / "rep")
    text = report.read_text()
    assert "| pixel_sigma | scene | seeds | estimable_coverage | line_angle_deg_median |" in text
    assert "| 0.5 | room | 4 | 0.5 [0.5, 0.5] | 16.65 [16.53, 16.77] |" in text
    assert "## Failed cases" in text and "deliberate failure" in text
    for knob in ("pixel_sigma", "scene"):
        png = tmp_path / "rep" / f"sweep_{knob}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({png.name})" in text
    summary_json = json.loads((tmp_path / "rep" / "sweep_summary.json").read_text())
    assert len(summary_json["points"]) == 6


def test_many_families_are_pooled():
    rows = [{"key": f"{i}-{s}", "error": None, "seconds": 1.0, "metrics": {"m": float(s)},
             "case": {"scene": "room", "frames": 10 + i, "pixel_sigma": float(s % 2)}}
            for i in range(8) for s in range(4)]
    families = SweepSummary(rows).against("pixel_sigma", "m")
    assert list(families) == [()]
    assert dict(families[()])[0.0]["n"] == 16


# -- the command -----------------------------------------------------------------------------------

def test_command_dry_run_and_input_errors(tmp_path, capsys):
    out = tmp_path / "r.jsonl"
    assert main(["sweep", "--out", str(out), "--scene", "room", "corridor", "--pixel-sigma",
                 "0.5,1", "--knob", "miss_rate=0,0.2", "--seeds", "3", "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert ("24 cases (8 grid points x 3 seeds; swept: scene, pixel_sigma, miss_rate): 0 in"
            in printed)
    assert main(["sweep", "--out", str(out), "--knob", "pixel_noise=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown knob 'pixel_noise'" in err
    assert main(["sweep", "--out", str(out), "--report-only", "--report", str(tmp_path)]) == 2
    assert "no such results file" in capsys.readouterr().err


ROOT = Path(__file__).resolve().parent.parent
#: six tiny real cases (about a second each on this machine)
TINY_SWEEP = ["sweep", "--scene", "room", "--pixel-sigma", "0.5", "1", "--frames", "10",
              "--knob", "scene_size=40", "--seeds", "3", "--jobs", "1"]


def run_cli(args, **kwargs):
    return subprocess.run([sys.executable, "-m", "linebackend", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=600, **kwargs)


def _default_sigint() -> None:
    """In the sweep's process before exec: SIGINT's default action, as in a terminal.

    A test run started in the background of a non-interactive shell (``nohup … &``) inherits
    SIGINT ignored, and Python then installs no KeyboardInterrupt handler: the sweep would run
    on through the Ctrl-C these tests send (seen: exit code 0 instead of 130).
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_mid_sweep(out: Path, sig: int) -> int:
    """Start the tiny sweep, send ``sig`` to its process group once two rows are on disk."""
    process = subprocess.Popen([sys.executable, "-m", "linebackend", *TINY_SWEEP, "--out",
                                str(out)], cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, start_new_session=True,
                               preexec_fn=_default_sigint)
    deadline = time.monotonic() + 300
    try:
        while len(read_rows(out)) < 2:
            assert process.poll() is None, "the sweep ended before it was interrupted"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.killpg(process.pid, sig)  # like Ctrl-C in a terminal: the whole group
        return process.wait(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def no_orphans(out: Path) -> None:
    """No process of the interrupted sweep is left (the case processes die with it)."""
    time.sleep(0.5)
    listing = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(out) not in listing


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_interrupted_sweep_resumes_without_redoing_cases(tmp_path, sig):
    out = tmp_path / "r.jsonl"
    code = interrupt_mid_sweep(out, sig)
    assert code == (130 if sig == signal.SIGINT else -signal.SIGKILL)
    no_orphans(out)
    first = read_rows(out)
    assert 2 <= len(first) < 6
    kept = out.read_bytes()
    if sig == signal.SIGKILL:  # as if killed in the middle of a write
        out.write_bytes(kept + b'{"format": "linebackend.sweep.v1", "key": "00')
    again = run_cli([*TINY_SWEEP, "--out", str(out)])
    assert again.returncode == 0, again.stderr
    assert f"6 cases: {len(first)} already in" in again.stdout
    if sig == signal.SIGKILL:
        assert "dropped a torn last line" in again.stderr
    rows = read_rows(out)
    assert out.read_bytes().startswith(kept)  # finished rows untouched, none redone
    assert len(rows) == 6 and len({r["key"] for r in rows}) == 6
    assert all(r["error"] is None for r in rows)


@pytest.mark.slow
def test_sweep_on_a_local_dask_cluster_matches_the_local_executor(tmp_path):
    pytest.importorskip("distributed")
    local, dask = tmp_path / "local.jsonl", tmp_path / "dask.jsonl"
    args = ["sweep", "--scene", "room", "corridor", "--frames", "10", "--knob", "scene_size=40",
            "--seeds", "2"]
    first = run_cli([*args, "--jobs", "2", "--out", str(local)])
    second = run_cli([*args, "--executor", "dask", "--scheduler", "local:2", "--out", str(dask)])
    assert first.returncode == 0 and second.returncode == 0, (first.stderr, second.stderr)
    assert "dask executor (local cluster): 2 workers" in second.stderr
    assert {r["executor"] for r in read_rows(dask)} == {"dask"}
    assert comparable(read_rows(local)) == comparable(read_rows(dask))
    assert len(comparable(read_rows(local))) == 4


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGINT to the group", "SIGKILL to the client alone"])
def test_interrupted_dask_sweep_leaves_no_process_and_resumes(tmp_path, how):
    """On a LocalCluster: Ctrl-C (the whole group), or kill -9 of the client alone (its Dask
    workers and the case processes must end by themselves); the re-run completes the sweep."""
    pytest.importorskip("distributed")
    import psutil

    out = tmp_path / "r.jsonl"
    process = subprocess.Popen([sys.executable, "-m", "linebackend", *TINY_SWEEP, "--out",
                                str(out), "--executor", "dask", "--scheduler", "local:2"],
                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True, preexec_fn=_default_sigint)
    deadline = time.monotonic() + 300
    try:
        while len(read_rows(out)) < 2:
            assert process.poll() is None, "the sweep ended before it was interrupted"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        family = psutil.Process(process.pid).children(recursive=True)
        assert len(family) >= 2  # the Dask workers (and the cases they run)
        if how.startswith("SIGINT"):
            os.killpg(process.pid, signal.SIGINT)
            assert process.wait(timeout=60) == 130
        else:
            os.kill(process.pid, signal.SIGKILL)
            process.wait(timeout=60)
        gone, alive = psutil.wait_procs(family, timeout=30)
        assert not alive, [p.cmdline() for p in alive]
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    first = read_rows(out)
    kept = out.read_bytes()
    again = run_cli([*TINY_SWEEP, "--out", str(out)])
    assert again.returncode == 0, again.stderr
    assert f"6 cases: {len(first)} already in" in again.stdout
    assert out.read_bytes().startswith(kept)
    rows = read_rows(out)
    assert len(rows) == 6 and len({r["key"] for r in rows}) == 6
