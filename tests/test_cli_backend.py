import json

import pytest

from linebackend.cli import main
from linebackend.datasets.synthetic import ObservationConfig, simulate
from linebackend.errors import InputError
from linebackend.segment_log import write_groundtruth, write_segment_log


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    directory = tmp_path_factory.mktemp("cli")
    log = simulate("room", frames=15, seed=5, config=ObservationConfig())
    write_segment_log(directory / "log.jsonl", log.header, log.frames)
    write_groundtruth(directory / "gt.json", log.groundtruth)
    return directory


def test_refine_then_evaluate_json(small_log, capsys):
    out = small_log / "map.json"
    traj = small_log / "traj.txt"
    assert main(["refine", str(small_log / "log.jsonl"), "--out", str(out),
                 "--trajectory", str(traj), "--quiet"]) == 0
    m = json.loads(out.read_text())
    assert m["format"] == "linebackend.map" and m["version"] == 1
    assert len(m["poses"]) == 15 and m["stats"]["frames"] == 15
    rows = [r for r in traj.read_text().splitlines() if not r.startswith("#")]
    assert len(rows) == 15 and all(len(r.split()) == 8 for r in rows)
    capsys.readouterr()
    assert main(["evaluate", str(out), "--gt", str(small_log / "gt.json"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("ate_rmse_m", "line_angle_deg_median", "line_dist_m_median",
                "lines_estimated", "lines_observed"):
        assert key in report
    assert report["ate_rmse_m"] < 0.2


def test_batch_with_covariances(small_log):
    out = small_log / "map_batch.json"
    assert main(["refine", str(small_log / "log.jsonl"), "--out", str(out), "--mode", "batch",
                 "--covariances", "--quiet"]) == 0
    lines = json.loads(out.read_text())["lines"]
    assert lines and all(len(line["covariance"]) == 4 for line in lines)


def test_online_update_every_reaches_the_batch_and_zero_is_an_error(small_log, capsys,
                                                                     monkeypatch):
    import linebackend.pipeline as pipeline

    seen = []
    original = pipeline.IsamRunner

    def runner(builder, config):
        seen.append(config.update_every)
        return original(builder, config)

    monkeypatch.setattr(pipeline, "IsamRunner", runner)
    out = small_log / "map_k3.json"
    assert main(["refine", str(small_log / "log.jsonl"), "--out", str(out), "--mode", "batch",
                 "--online-update-every", "3", "--quiet"]) == 0
    assert main(["refine", str(small_log / "log.jsonl"), "--out", str(out), "--quiet"]) == 0
    assert seen == [3, 1]  # the batch's online pass; the isam2 mode one update per frame
    assert json.loads(out.read_text())["stats"]["frames"] == 15
    capsys.readouterr()
    assert main(["refine", str(small_log / "log.jsonl"), "--out", str(small_log / "m0.json"),
                 "--mode", "batch", "--online-update-every", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--online-update-every must be >= 1" in err
    assert not (small_log / "m0.json").exists()


def test_bad_input_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"format": "nope"}\n')
    assert main(["refine", str(bad), "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.jsonl:1" in err
    assert not (tmp_path / "m.json").exists()
    assert main(["evaluate", str(bad), "--gt", str(bad)]) == 2
    with pytest.raises(InputError):
        main(["--debug", "refine", str(bad), "--out", str(tmp_path / "m.json")])


def test_demo_prints_before_after_table(capsys):
    assert main(["demo", "--frames", "20"]) == 0
    out = capsys.readouterr().out
    assert "odometry alone" in out and "refined (iSAM2)" in out and "ATE RMSE" in out


def test_a_command_imports_only_its_own_module(small_log, tmp_path):
    """`linebackend refine` builds only refine's parser: the other commands' modules (and the
    regression suite, the simulator) stay unimported; `--help` lists all."""
    import subprocess
    import sys

    from linebackend.cli import SUBCOMMAND_MODULES

    code = (
        "import sys\n"
        "from linebackend.cli import main\n"
        f"assert main(['--debug', 'refine', {str(small_log / 'log.jsonl')!r}, '--out', "
        f"{str(tmp_path / 'm.json')!r}, '--quiet']) == 0\n"
        "print(sorted(m for m in sys.modules if m.startswith('linebackend')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    loaded = set(eval(done.stdout.strip().splitlines()[-1]))  # noqa: S307 - our own output
    assert "linebackend.commands.refine" in loaded
    others = [m for m in SUBCOMMAND_MODULES if not m.endswith(".refine")]
    assert not loaded & set(others)
    assert not loaded & {"linebackend.regression", "linebackend.datasets.synthetic"}
    listing = subprocess.run([sys.executable, "-m", "linebackend", "--help"],
                             capture_output=True, text=True)
    assert listing.returncode == 0
    for module in SUBCOMMAND_MODULES:
        assert module.rsplit(".", 1)[-1] in listing.stdout
    wrong = subprocess.run([sys.executable, "-m", "linebackend", "refin"],
                           capture_output=True, text=True)
    assert wrong.returncode == 2 and "invalid choice" in wrong.stderr and "regress" in wrong.stderr
