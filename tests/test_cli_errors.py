"""Bad input, refused reruns, exit codes and stop signals across the ``testbed`` verbs.

The rules (``README.md``, "Commands"): 0 success; 1 the work ran but did not succeed; 2 bad
input, with a message naming the file or option, the key and what was expected, and nothing
written; a failure that can only happen later (a stage of ``testbed run``) is recorded in
the manifest as failed, so that ``testbed report`` never credits old files to a new command.
Most tests use the analytic truth (60 s at 20 Hz) as a truth file: no flight, a second or
two each; the trim failure flies JSBSim up to the trim (about a second).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import xarray as xr

from testbed import cli, pipeline
from testbed.config import ConfigError
from testbed.estimation import api
from testbed.io import read_flight_data, write_flight_data
from testbed.synthetic import kinematic_truth

MANEUVERS = Path(__file__).resolve().parents[1] / "maneuvers"


@pytest.fixture(scope="module")
def truth_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("truth") / "truth.nc"
    write_flight_data(kinematic_truth(duration=60.0, rate=20.0, turn_deg=45.0), path)
    return path


@pytest.fixture(scope="module")
def meas_file(truth_file):
    from testbed.sensors import load_suite, sense

    path = truth_file.parent / "meas3.nc"
    write_flight_data(sense(read_flight_data(truth_file), load_suite("example3"), seed=0), path)
    return path


@pytest.fixture
def trim_fails(tmp_path):
    """The default maneuver 100 m below sea level: JSBSim's trim fails (FlightError)."""
    text = (MANEUVERS / "rising_turn_180.toml").read_text()
    lines = [("altitude_m = -100.0" if ln.split("=")[0].strip() == "altitude_m" else ln)
             for ln in text.splitlines()]
    assert lines != text.splitlines()  # the [initial] altitude was there to change
    path = tmp_path / "m_alt.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _tree(d: Path) -> dict:
    """{relative path: bytes} of every file under ``d``."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _run_args(truth_file, out, *extra):
    return ["run", "--truth", str(truth_file), "-o", str(out), "--method", "smack", "--no-report", *extra]


# -- D1, D3: `testbed run` touches nothing until the inputs are good and the flight is flown --
def test_failed_rerun_leaves_the_earlier_run_as_it_was(truth_file, trim_fails, tmp_path, capsys):
    out = tmp_path / "r"
    assert cli.main(_run_args(truth_file, out, "--example", "3")) == 0
    (out / "report.html").write_text("the report of the first run")
    before = _tree(out)
    capsys.readouterr()
    assert cli.main(["run", str(trim_fails), "-o", str(out), "--example", "1", "--method", "smack",
                     "--cache-dir", str(tmp_path / "cache")]) == 2
    err = capsys.readouterr().err
    assert "m_alt.toml" in err and "trim failed" in err.lower()
    assert _tree(out) == before  # manifest, report and data of the first run, byte for byte


def test_refused_run_makes_no_directory(truth_file, trim_fails, tmp_path):
    assert cli.main(["run", str(trim_fails), "-o", str(tmp_path / "new"), "--example", "1",
                     "--cache-dir", str(tmp_path / "cache")]) == 2
    assert not (tmp_path / "new").exists() and not (tmp_path / "cache").exists()


def test_stage_that_fails_later_marks_the_manifest_failed(truth_file, tmp_path, monkeypatch):
    """A stage failing after the run started: manifest `failed` with the stage and message;
    the report says so and shows this run's files only, not the earlier run's."""
    import testbed.sensors
    from testbed.report import load_run, run_document
    from testbed.report.document import render_html

    out = tmp_path / "r"
    assert cli.main(_run_args(truth_file, out, "--example", "3", "--example", "4")) == 0
    real = testbed.sensors.sense

    def broken_on_4(truth, suite, **kw):
        if suite.name == "example4":
            raise RuntimeError("synthetic sensor failure")
        return real(truth, suite, **kw)

    monkeypatch.setattr(testbed.sensors, "sense", broken_on_4)
    with pytest.raises(RuntimeError):
        pipeline.run_pipeline(truth=read_flight_data(truth_file), out_dir=out, examples=(3, 4), seed=5,
                              methods=("smack",), progress=False, report=False)
    man = pipeline.read_manifest(out)
    assert man["status"] == "failed" and man["seed"] == 5
    assert man["error"]["stage"] == "sense example4"
    assert "synthetic sensor failure" in man["error"]["message"]
    rf = load_run(out)
    # the first run's example-4 files are still on disk, but are not this run's
    assert (out / "measurements" / "example4.nc").is_file() and (out / "estimates" / "example4_smack.nc").is_file()
    assert set(rf.measurements) == {3} and set(rf.estimates) == {(3, "smack")}
    first = render_html(run_document(rf)).split('<section id="maneuver"')[0]
    assert "FAILED RUN" in first and "sense example4" in first and "synthetic sensor failure" in first


def test_report_refuses_a_manifest_whose_run_wrote_no_truth(truth_file, tmp_path, capsys):
    """truth.nc of an earlier run beside a manifest that never reached the truth stage."""
    out = tmp_path / "r"
    assert cli.main(_run_args(truth_file, out, "--example", "3")) == 0
    man = pipeline.read_manifest(out)
    man.update(status="failed", truth=None, measurements={}, estimates={},
               error={"stage": "truth", "message": "OSError: disk full"})
    pipeline.write_json_atomic(man, out / "run.json")
    capsys.readouterr()
    assert cli.main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert "run.json" in err and "disk full" in err
    assert not (out / "report.html").exists()


# -- D2: bad paths and options are exit 2 with a message, before any work --------------------
def test_run_output_that_is_a_file(truth_file, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("mine")
    assert cli.main(_run_args(truth_file, afile, "--example", "3")) == 2
    err = capsys.readouterr().err
    assert "-o" in err and str(afile) in err and "not a directory" in err
    assert afile.read_text() == "mine"


@pytest.mark.parametrize("argv", [["--seed", "-1"], ["--max-iterations", "0"], ["--max-iterations", "-3"]])
def test_run_refuses_bad_numbers_at_the_command_line(truth_file, tmp_path, argv, capsys):
    out = tmp_path / "r"
    with pytest.raises(SystemExit) as e:  # argparse's usage error, as `testbed sense --seed -1`
        cli.main(_run_args(truth_file, out, "--example", "3", *argv))
    assert e.value.code == 2
    assert argv[0] in capsys.readouterr().err
    assert not out.exists()


def test_run_pipeline_refuses_bad_numbers_before_writing(truth_file, tmp_path):
    truth = read_flight_data(truth_file)
    for kw, key in (({"seed": -1}, "seed"), ({"max_iterations": 0}, "max_iterations"),
                    ({"attitude": "matrix"}, "attitude"), ({"examples": (6,)}, "examples")):
        with pytest.raises(ConfigError) as e:
            pipeline.run_pipeline(truth=truth, out_dir=tmp_path / "r", methods=("smack",), progress=False, **kw)
        assert e.value.key == key
    assert not (tmp_path / "r").exists()


def test_fly_output_under_a_file_is_refused_before_flying(tmp_path, monkeypatch, capsys):
    import testbed.sim.fly as fly_mod

    def no_flight(*a, **k):
        raise AssertionError("flew before checking the output")

    monkeypatch.setattr(fly_mod, "fly", no_flight)
    monkeypatch.setattr(fly_mod, "fly_cached", no_flight)
    (tmp_path / "afile").write_text("")
    assert cli.main(["fly", "-o", str(tmp_path / "afile" / "truth.nc")]) == 2
    assert "-o" in capsys.readouterr().err


def test_fly_creates_missing_parents(tmp_path):
    """As `run -o a/b` and `sweep -o a/b` do; checked, and the flight cached, in tmp_path."""
    out = tmp_path / "newdir" / "sub" / "truth.nc"
    assert cli.main(["fly", "rising_turn_180", "-o", str(out), "--cache-dir", str(tmp_path / "cache")]) == 0
    assert read_flight_data(out, kind="truth").sizes["time"] > 100


def test_cache_dir_that_is_a_file(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("")
    assert cli.main(["fly", "rising_turn_180", "--cache-dir", str(afile), "-o", str(tmp_path / "t.nc")]) == 2
    err = capsys.readouterr().err
    assert str(afile) in err and "cache" in err and "not a directory" in err
    assert not (tmp_path / "t.nc").exists()


@pytest.mark.parametrize("where", ["/proc/x.nc", "afile/est.nc", "."])
def test_estimate_output_checked_before_computing(meas_file, tmp_path, monkeypatch, where, capsys):
    (tmp_path / "afile").write_text("")
    target = where if where.startswith("/") else str(tmp_path / where)

    def no_estimate(*a, **k):
        raise AssertionError("estimated before checking the output")

    monkeypatch.setattr(api, "estimate", no_estimate)
    assert cli.main(["estimate", str(meas_file), "--example", "3", "-o", target]) == 2
    assert "-o" in capsys.readouterr().err


def test_estimate_and_sense_create_missing_parents(truth_file, meas_file, tmp_path):
    est = tmp_path / "nodir" / "est.nc"
    assert cli.main(["estimate", str(meas_file), "--example", "3", "-o", str(est)]) == 0
    assert int(read_flight_data(est, kind="estimate").attrs["converged"]) == 1
    meas = tmp_path / "a" / "b" / "m.nc"
    assert cli.main(["sense", str(truth_file), "--sensors", "example3", "-o", str(meas)]) == 0
    assert meas.is_file()


def test_sense_output_under_a_file(truth_file, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    assert cli.main(["sense", str(truth_file), "--sensors", "example3", "-o",
                     str(tmp_path / "afile" / "m.nc")]) == 2
    assert "-o" in capsys.readouterr().err


# -- sweeps: every refusal before the sweep directory is written ------------------------------
SWEEP = """
name = "tiny"
maneuvers = ["{truth}"]
examples = [1]
methods = ["{method}"]
seeds = 2
{extra}
[[axis]]
name = "radar_rate"
channels = ["range", "bearing"]
field = "{field}"
{units}
values = [{values}]
"""


def _study(tmp_path, truth_file, *, extra="", field="rate", units="", values="1.0, 0.5", maneuver=None,
           method="smack"):
    path = tmp_path / "tiny.toml"
    path.write_text(SWEEP.format(truth=maneuver or truth_file, extra=extra, field=field, units=units,
                                 values=values, method=method))
    return path


@pytest.mark.parametrize("kind,change,key", [
    ("maneuver", {"maneuver": "no_such_maneuver_xyz"}, "maneuvers"),
    ("sensors", {"extra": 'sensors = "example9"'}, "sensors"),
    ("refused value", {"values": "1.0, -0.2"}, "axis[0].values"),
    ("units", {"field": "sigma", "units": 'units = "furlong"'}, "axis[0].units"),
    ("method", {"method": "bogus"}, "methods[0]"),
])
def test_bad_study_writes_nothing(truth_file, tmp_path, kind, change, key, capsys):
    study = _study(tmp_path, truth_file, **change)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(study), "-o", str(out), "--workers", "1", "--no-progress"]) == 2
    assert f"{study}: {key}:" in capsys.readouterr().err
    assert not out.exists()


def test_sweep_bad_scheduler_writes_nothing(truth_file, tmp_path, capsys):
    study = _study(tmp_path, truth_file)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(study), "-o", str(out), "--scheduler", "notaurl", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--scheduler" in err and "notaurl" in err
    assert not out.exists()


def test_unreachable_scheduler_names_the_address(monkeypatch):
    """What a port that accepts the connection but never answers as a scheduler gives (the
    real client waits its 30 s timeout)."""
    import distributed

    from testbed.study import engine

    def unreachable(address, timeout=None):
        raise OSError(f"Timed out trying to connect to {address} after 30 s")

    monkeypatch.setattr(engine, "_probe_scheduler", lambda address: None)    # something listens
    monkeypatch.setattr(distributed, "Client", unreachable)
    with pytest.raises(ConfigError) as e:
        engine.open_client("tcp://127.0.0.1:1")
    assert e.value.key == "--scheduler" and "tcp://127.0.0.1:1" in e.value.problem


@pytest.mark.parametrize("form", ["tcp://127.0.0.1:{port}", "127.0.0.1:{port}"])
def test_scheduler_address_where_nothing_listens_is_refused_before_dask_retries(form):
    """A refused connection is an error at once (dask's client would retry it for 30 s)."""
    import socket

    from testbed.study.engine import open_client

    with socket.socket() as s:           # a port that was free a moment ago: nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = form.format(port=port)
    with pytest.raises(ConfigError) as e:
        open_client(address)
    assert e.value.key == "--scheduler" and address in e.value.problem and "refused" in e.value.problem.lower()


@pytest.mark.parametrize("option", ["-o", "--cache-dir"])
def test_sweep_paths_that_are_files(truth_file, tmp_path, option, capsys):
    afile = tmp_path / "afile"
    afile.write_text("")
    study = _study(tmp_path, truth_file, maneuver="rising_turn_180")
    out = afile if option == "-o" else tmp_path / "out"
    argv = ["sweep", str(study), "-o", str(out), "--workers", "1", "--no-progress"]
    if option == "--cache-dir":
        argv += ["--cache-dir", str(afile)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert str(afile) in err and "not a directory" in err
    if option == "-o":
        assert afile.is_file() and afile.read_text() == ""     # left as it was
    else:
        assert not (tmp_path / "out").exists()


# -- D4: 1 = ran but did not succeed, 2 = bad input --------------------------------------------
def test_estimate_not_converged_is_exit_1_and_still_written(meas_file, tmp_path, capsys):
    from testbed.estimation.config import config_to_toml
    from testbed.estimation.examples import example_config

    cfg = tmp_path / "e.toml"
    cfg.write_text(config_to_toml(example_config(3).with_(max_iterations=1)))
    est = tmp_path / "e.nc"
    assert cli.main(["estimate", str(meas_file), "--config", str(cfg), "-o", str(est)]) == 1
    assert "NOT converged" in capsys.readouterr().out
    ds = read_flight_data(est, kind="estimate")
    assert int(ds.attrs["converged"]) == 0 and "not converged" in ds.attrs["message"]
    assert cli.main(["estimate", str(tmp_path / "none.nc"), "--example", "3", "-o", str(est)]) == 2


# -- D5: an unknown method is bad input, named against the registry ----------------------------
def test_run_unknown_method_is_exit_2_listing_the_registry(truth_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(api.METHODS, "extra-method", api.METHODS["smack"])  # the registry is read, not a list
    out = tmp_path / "r"
    assert cli.main(_run_args(truth_file, out, "--example", "3", "--method", "bogus")) == 2
    err = capsys.readouterr().err
    assert "--method" in err and "'bogus'" in err
    assert all(m in err for m in api.METHODS)
    assert not out.exists()
    assert cli.main(_run_args(truth_file, out, "--example", "3", "--method", "extra-method")) == 0


def test_study_methods_are_checked_against_the_registry(monkeypatch):
    from testbed.study.spec import parse_study

    with pytest.raises(ConfigError) as e:
        parse_study({"seeds": 1, "methods": ["bogus"]}, source="s.toml")
    assert e.value.key == "methods[0]" and all(m in e.value.problem for m in api.METHODS)
    monkeypatch.setitem(api.METHODS, "extra-method", api.METHODS["smack"])
    assert parse_study({"seeds": 1, "methods": ["extra-method"]}, source="s.toml").methods == ("extra-method",)


# -- D8: `testbed run --attitude` ----------------------------------------------------------------
def test_run_attitude_is_passed_to_every_estimate(truth_file, tmp_path):
    out = tmp_path / "r"
    rc = cli.main(["run", "--truth", str(truth_file), "-o", str(out), "--example", "3", "--method", "smack",
                   "--method", "iekf-rts", "--attitude", "quaternion", "--no-report"])
    man = pipeline.read_manifest(out)
    assert man["attitude"] == "quaternion" and "--attitude quaternion" in man["command_line"]
    e = man["estimates"]["example3_smack"]
    assert e["status"] == "converged", e["message"]
    assert read_flight_data(out / e["file"], kind="estimate").attrs["attitude"] == "quaternion"
    # the quaternion model does not take the iterated EKF-RTS: recorded, like any refused estimate
    refused = man["estimates"]["example3_iekf-rts"]
    assert refused["status"] == "error" and "quaternion" in refused["message"] and refused["file"] is None
    assert rc == 1


# -- D6: SIGTERM is a Ctrl-C; a sweep directory without result.nc is named as such --------------
DRIVER = """
import os, signal, sys
if __name__ == "__main__":
    from testbed.study import store
    real = store.write_netcdf_atomic
    def write(ds, path):
        if path.parent.name == "chunks" and not list(path.parent.glob("*.nc")):
            os.kill(os.getpid(), signal.SIGTERM)  # during the first chunk's write: held until it is done
        return real(ds, path)
    store.write_netcdf_atomic = write
    from testbed.cli import main
    sys.exit(main(sys.argv[1:]))
"""


def test_sigterm_stops_a_sweep_like_ctrl_c(truth_file, tmp_path):
    study = _study(tmp_path, truth_file, extra="seeds_per_task = 1")
    (tmp_path / "driver.py").write_text(textwrap.dedent(DRIVER))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(tmp_path / "driver.py"), "sweep", str(study), "-o", str(out),
                           "--workers", "1", "--seeds", "6", "--no-progress"],
                          capture_output=True, text=True, timeout=300, env=dict(os.environ))
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr
    assert "SIGTERM" in proc.stderr and "result.nc" in proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    chunks = list((out / "chunks").glob("*.nc"))
    assert 1 <= len(chunks) < 12  # the chunk being written when the signal came is complete, and kept
    for c in chunks:
        xr.open_dataset(c).close()
    partial = xr.open_dataset(out / "result.nc").load()
    assert partial.attrs["complete"] == 0 and partial.attrs["estimates_done"] == len(chunks)


def test_signals_held_during_a_write_arrive_after_it():
    from testbed.study import store

    got = []

    def handler(signum, frame):
        got.append(signum)
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with store.interrupts_held():
                os.kill(os.getpid(), signal.SIGTERM)
                got.append("write finished")
        assert got == ["write finished", signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, old)


def test_report_names_a_sweep_directory_without_its_result(tmp_path, capsys):
    sweep = tmp_path / "sw"
    (sweep / "chunks").mkdir(parents=True)
    (sweep / "study.toml").write_text("seeds = 1\n")
    (sweep / "chunks" / "0123abcd.smack.s0-0.nc").write_bytes(b"")
    assert cli.main(["report", str(sweep)]) == 2
    err = capsys.readouterr().err
    assert "sweep directory" in err and "result.nc" in err and "truth.nc" not in err
    assert "testbed sweep" in err  # what to do about it


def test_ctrl_c_while_the_cluster_starts_is_held_until_it_can_be_closed(truth_file, tmp_path, monkeypatch):
    """A Ctrl-C half-way through the embedded cluster's start: the cluster is still closed
    (dask's exit hook would otherwise fail with "AssertionError: Status.init")."""
    from distributed import Client, LocalCluster

    from testbed.study import engine
    from testbed.study.spec import load_study

    made = []

    def start_and_interrupt(scheduler=None, n_workers=None):
        cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address="127.0.0.1:0")
        made.append(cluster)
        os.kill(os.getpid(), signal.SIGINT)  # the Ctrl-C comes while the client is not there yet
        return Client(cluster), cluster

    monkeypatch.setattr(engine, "open_client", start_and_interrupt)
    with pytest.raises(KeyboardInterrupt):
        engine.run_sweep(load_study(_study(tmp_path, truth_file)), tmp_path / "out", progress=False)
    assert made and made[0].status.name == "closed"
    partial = xr.open_dataset(tmp_path / "out" / "result.nc").load()  # the interrupt's partial result
    assert partial.attrs["estimates_done"] == 0


def test_missing_inputs_are_exit_2_naming_the_file(tmp_path, capsys):
    missing = tmp_path / "none.nc"
    for argv in (["estimate", str(missing), "--example", "1"],
                 ["sense", str(missing), "--sensors", "example1", "-o", str(tmp_path / "m.nc")],
                 ["run", "--truth", str(missing), "-o", str(tmp_path / "r")]):
        assert cli.main(argv) == 2, argv
        assert "none.nc" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_a_stage_that_fails_after_writing_is_exit_1_not_2(truth_file, tmp_path, monkeypatch, capsys):
    """Exit 2 means refused input with nothing written; a run that failed half way (here the
    sensor models on example 4, after example 3's files were written) exits 1, and its
    manifest says failed."""
    import testbed.sensors

    real = testbed.sensors.sense

    def broken_on_4(truth, suite, **kw):
        if suite.name == "example4":
            raise OSError(28, "No space left on device")
        return real(truth, suite, **kw)

    monkeypatch.setattr(testbed.sensors, "sense", broken_on_4)
    out = tmp_path / "r"
    assert cli.main(_run_args(truth_file, out, "--example", "3", "--example", "4")) == 1
    assert "failed at stage 'sense example4'" in capsys.readouterr().err
    assert pipeline.read_manifest(out)["status"] == "failed"
    assert (out / "measurements").is_dir() and any((out / "measurements").iterdir())


def test_a_report_that_cannot_be_built_is_exit_1(truth_file, tmp_path, monkeypatch, capsys):
    """The report stage runs after everything else is written: its failure is a failed run
    (exit 1, manifest failed at 'report'), not refused input (2)."""
    import testbed.report

    def full_disk(run_dir, *a, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(testbed.report, "build_report", full_disk)
    out = tmp_path / "r"
    args = [a for a in _run_args(truth_file, out, "--example", "3") if a != "--no-report"]
    assert cli.main(args) == 1
    assert "failed at stage 'report'" in capsys.readouterr().err
    man = pipeline.read_manifest(out)
    assert man["status"] == "failed" and man["error"]["stage"] == "report"


def test_output_over_the_input_file_is_refused(truth_file, tmp_path, capsys):
    """`-o` naming the file the command reads (the measurement file, the truth) is refused
    before any work: the record would be replaced by the estimate."""
    meas = tmp_path / "meas.nc"
    assert cli.main(["sense", str(truth_file), "--sensors", "example3", "--seed", "1", "-o", str(meas)]) == 0
    before = meas.read_bytes()
    assert cli.main(["estimate", str(meas), "--example", "3", "-o", str(meas)]) == 2
    err = capsys.readouterr().err
    assert "-o" in err and "is the input file" in err
    assert meas.read_bytes() == before
    copy = tmp_path / "truth.nc"
    copy.write_bytes(truth_file.read_bytes())
    assert cli.main(["sense", str(copy), "--sensors", "example3", "-o", str(copy)]) == 2
    assert "is the input file" in capsys.readouterr().err


def test_tune_writes_an_estimation_file_that_estimate_reads(tmp_path, capsys):
    """``testbed tune`` runs the Q rule on records and writes the estimation file with the
    tuned weights (and where they came from); `estimate --config` reads it. A bad head is
    refused by name, and nothing is written."""
    from testbed.estimation.config import load_config
    from testbed.io import write_flight_data
    from testbed.sensors import load_suite, sense
    from testbed.synthetic import kinematic_truth

    truth = kinematic_truth(duration=60.0, rate=5.0, turn_deg=45.0)
    paths = []
    for seed in (1, 2):
        p = tmp_path / f"m{seed}.nc"
        write_flight_data(sense(truth, load_suite("example4"), seed=seed), p)
        paths.append(str(p))
    out = tmp_path / "tuned.toml"
    assert cli.main(["tune", *paths, "--example", "4", "--heads", "yaw", "-o", str(out)]) == 2
    assert "--heads: ['yaw'] are not chain heads" in capsys.readouterr().err and not out.exists()
    assert cli.main(["tune", *paths, "--example", "4", "--heads", "north", "east", "-o", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# forcing weights (Q) tuned by `testbed tune`") and "m1.nc" in text
    cfg = load_config(out)
    assert cfg.forcing["north"] == cfg.forcing["east"] != 3.3e-2
    assert cli.main(["estimate", paths[0], "--config", str(out), "-o", str(tmp_path / "e.nc")]) == 0
