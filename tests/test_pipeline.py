"""`testbed run`: the pipeline's stages, files, manifest and exit codes.

Most tests run the pipeline on the analytic truth (60 s, a 45-deg turn) given as a truth
file, one example, SMACK only: a second or two each. The end-to-end run on the default
JSBSim maneuver is marked slow.
"""
from __future__ import annotations

import json

import pytest

from testbed import pipeline
from testbed.estimation import api
from testbed.io import read_flight_data, write_flight_data
from testbed.synthetic import kinematic_truth


@pytest.fixture(scope="module")
def truth_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("truth") / "truth.nc"
    write_flight_data(kinematic_truth(duration=60.0, rate=20.0, turn_deg=45.0), path)
    return path


def test_cli_run_writes_datasets_and_manifest(truth_file, tmp_path, capsys):
    out = tmp_path / "r"
    rc = pipeline.main(["--truth", str(truth_file), "-o", str(out), "--example", "3", "--method", "smack",
                        "--seed", "7", "--no-report"])
    assert rc == 0
    man = json.loads((out / "run.json").read_text())
    assert man["status"] == "complete" and man["seed"] == 7 and man["examples"] == [3]
    assert man["methods"] == ["smack"] and man["command_line"].startswith("testbed run -o ")
    assert f"--truth {truth_file}" in man["command_line"] and "--example 3" in man["command_line"]
    e = man["estimates"]["example3_smack"]
    assert e["status"] == "converged" and e["file"] == "estimates/example3_smack.nc" and e["iterations"] >= 1
    assert {"python", "numpy", "matplotlib", "testbed", "jsbsim"} <= set(man["versions"])
    meas = read_flight_data(out / "measurements" / "example3.nc", kind="measurements")
    assert int(meas.attrs["seed"]) == 7 and "[channels.phi]" in meas.attrs["sensors_config"]
    est = read_flight_data(out / "estimates" / "example3_smack.nc", kind="estimate")
    assert est.attrs["method"] == "smack" and int(est.attrs["converged"]) == 1
    truth = read_flight_data(out / "truth.nc", kind="truth")
    assert truth.sizes["time"] == 1201
    assert not (out / "report.html").exists()
    assert "example3_smack: converged" in capsys.readouterr().out


def test_nonconverged_run_exit_code_is_1(truth_file, tmp_path):
    rc = pipeline.main(["--truth", str(truth_file), "-o", str(tmp_path / "r"), "--example", "3", "--method",
                        "smack", "--max-iterations", "1", "--no-report"])
    assert rc == 1
    man = pipeline.read_manifest(tmp_path / "r")
    assert man["estimates"]["example3_smack"]["status"] == "not converged"
    assert man["max_iterations_override"] == 1
    # the non-converged estimate is still written: the report shows what it reached
    assert (tmp_path / "r" / "estimates" / "example3_smack.nc").is_file()


def test_unknown_method_on_the_command_line_is_bad_input(truth_file, tmp_path, capsys):
    """A method name the registry does not have is refused before anything runs (exit 2, no
    run directory); from Python, run_pipeline still records it as unavailable (the report's
    tests rely on that)."""
    rc = pipeline.main(["--truth", str(truth_file), "-o", str(tmp_path / "r"), "--example", "3", "--method",
                        "smack", "--method", "no-such-method", "--no-report"])
    assert rc == 2 and "no-such-method" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_bad_maneuver_is_exit_2_naming_the_input(tmp_path, capsys):
    rc = pipeline.main(["no_such_maneuver_xyz", "-o", str(tmp_path / "r")])
    assert rc == 2
    assert "no_such_maneuver_xyz" in capsys.readouterr().err


def test_interrupted_run_keeps_finished_stages(truth_file, tmp_path, monkeypatch):
    """A run stopped during example 4 keeps example 3's files; its report says it is incomplete."""
    real = api.estimate

    def interrupt_on_4(meas, config=None, **kw):
        if config.example == 4:
            raise KeyboardInterrupt
        return real(meas, config, **kw)

    monkeypatch.setattr(api, "estimate", interrupt_on_4)
    out = tmp_path / "r"
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_pipeline(truth=read_flight_data(truth_file), out_dir=out, examples=(3, 4),
                              methods=("smack",), progress=False)
    man = pipeline.read_manifest(out)
    assert man["status"] == "running"
    assert man["estimates"]["example3_smack"]["status"] == "converged"
    assert (out / "estimates" / "example3_smack.nc").is_file()
    assert (out / "measurements" / "example4.nc").is_file()  # sensed before the interrupt
    assert "example4_smack" not in man["estimates"]
    assert not list(out.rglob("*.tmp"))  # no half-written file left behind
    monkeypatch.undo()
    from testbed.report import main as report_main

    assert report_main([str(out)]) == 0
    html = (out / "report.html").read_text()
    assert "INCOMPLETE RUN" in html.split('<section id="maneuver"')[0]


def test_rerun_overwrites_and_drops_the_old_report(truth_file, tmp_path):
    out = tmp_path / "r"
    args = ["--truth", str(truth_file), "-o", str(out), "--example", "3", "--method", "smack", "--no-report"]
    assert pipeline.main(args) == 0
    (out / "report.html").write_text("stale")
    first = pipeline.read_manifest(out)["started"]
    assert pipeline.main(args + ["--seed", "1"]) == 0
    assert not (out / "report.html").exists()  # an old report never describes new data
    man = pipeline.read_manifest(out)
    assert man["seed"] == 1 and man["started"] >= first
    assert int(read_flight_data(out / "measurements" / "example3.nc").attrs["seed"]) == 1


def test_default_out_dir_is_reports_maneuver():
    from pathlib import Path

    assert pipeline.default_out_dir("rising_turn_180") == Path("reports") / "rising_turn_180"


@pytest.mark.slow
def test_default_maneuver_end_to_end(tmp_path):
    """The README's main job: the paper's turn, five sets, both methods, both report files."""
    out = pipeline.run_pipeline(out_dir=tmp_path / "rising_turn_180", progress=False)
    man = pipeline.read_manifest(out)
    assert man["status"] == "complete" and man["maneuver"] == "rising_turn_180"
    for n in pipeline.EXAMPLES:
        assert man["estimates"][f"example{n}_smack"]["status"] == "converged", n
        if "ekf-rts" not in api.METHODS:
            assert man["estimates"][f"example{n}_ekf-rts"]["status"] == "unavailable"
    assert (out / "report.html").stat().st_size > 100_000 and (out / "report.pdf").stat().st_size > 100_000


def test_maneuver_and_truth_together_is_exit_2(truth_file, tmp_path, capsys):
    assert pipeline.main(["rising_turn_180", "--truth", str(truth_file), "-o", str(tmp_path / "r")]) == 2
    assert "--truth" in capsys.readouterr().err


def test_verbs_attach_to_a_parser():
    """What testbed/cli.py wires: `run` and `report` as subcommands with their run functions."""
    import argparse

    from testbed import report

    parser = argparse.ArgumentParser(prog="testbed")
    sub = parser.add_subparsers(dest="command", required=True)
    pipeline.add_parser(sub)
    report.add_parser(sub)
    a = parser.parse_args(["run", "f16_loop", "-o", "out", "--method", "smack"])
    assert a.run is pipeline.run and a.maneuver == "f16_loop" and a.methods == ["smack"]
    assert pipeline._command_line(a) == "testbed run f16_loop -o out --seed 0 --method smack"
    b = parser.parse_args(["report", "reports/x"])
    assert b.run is report.run and str(b.run_dir) == "reports/x"


def test_exit_code_follows_the_testbeds_own_method(tmp_path):
    """A comparison method's estimate that fails (EKF-RTS) is a finding shown in the report,
    not a failure of the run; a SMACK estimate that fails, or an estimator that raises, is."""
    def status(estimates):
        d = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
        d.mkdir()
        (d / "run.json").write_text(json.dumps({"estimates": {
            f"example{i}_{m}": {"method": m, "status": s} for i, (m, s) in enumerate(estimates)}}))
        return pipeline.run_status(d)

    assert status([("smack", "converged"), ("ekf-rts", "not converged")]) == 0
    assert status([("smack", "not converged"), ("ekf-rts", "converged")]) == 1
    assert status([("smack", "converged"), ("ekf-rts", "error")]) == 1
    assert status([("ekf-rts", "not converged")]) == 1           # no SMACK in the run: any failure counts
    assert status([("smack", "converged"), ("iekf-rts", "unavailable")]) == 0


@pytest.mark.slow
def test_a_maneuvers_estimation_table_is_applied(tmp_path):
    """`testbed run f16_loop`: the maneuver asks for the quaternion model and its own forcing
    weights, so every estimate gets them (the Euler model is refused through the vertical,
    and the default weights fit the 4 g loop with 2J'/m of about 150). The truth file carries
    its maneuver's text, so a run from --truth does the same."""
    from testbed.estimation.quaternion import LOOP_FORCING
    from testbed.sim.fly import fly_cached

    truth = fly_cached("f16_loop")
    out = pipeline.run_pipeline(truth=truth, out_dir=tmp_path / "r", examples=(3,), methods=("smack",),
                                progress=False, report=False)
    man = pipeline.read_manifest(out)
    assert man["attitude"] == "quaternion" and man["forcing_overrides"] == LOOP_FORCING
    e = man["estimates"]["example3_smack"]
    assert e["status"] == "converged", e["message"]
    ds = read_flight_data(out / e["file"], kind="estimate")
    assert ds.attrs["attitude"] == "quaternion" and ds.attrs["reduced_chi2"] < api.MAX_REDUCED_CHI2

