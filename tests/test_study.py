"""Study files, grid expansion, chunk store and report tables (no dask cluster, no JSBSim)."""
from __future__ import annotations

import argparse
import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from testbed.config import ConfigError
from testbed.sensors import load_suite
from testbed.study import store
from testbed.study.engine import _auto_batch, _contiguous_batches, pending_tasks
from testbed.study.report import is_sweep, sensitivity_rows, sensitivity_table
from testbed.study.spec import apply_settings, expand, load_study, parse_study
from testbed.study.tasks import TruthRef, score_estimate, tune_process
from testbed.synthetic import kinematic_truth
from testbed.units import KNOT

ROOT = Path(__file__).resolve().parents[1]

STUDY = """
name = "t"
examples = [1]
methods = ["smack"]
seeds = 3

[[axis]]
name = "radar_rate"
channels = ["range", "bearing"]
field = "rate"
values = [1.0, 0.1]

[[axis]]
name = "noise_scale"
channels = "all"
field = "sigma"
mode = "scale"
values = [1.0, 2.0, 4.0]

[[axis]]
name = "alpha_bias"
channels = ["alpha"]
field = "bias"
units = "deg"
values = [0.0, 0.5]
"""


def study(text=STUDY, source="t.toml"):
    return parse_study(tomllib.loads(text), text=text, source=source)


def points(s):
    return expand(s, {m: "truthkey" for m in s.maneuvers})


def test_dims_and_grid_size():
    s = study()
    assert s.dims == ("maneuver", "radar_rate", "noise_scale", "alpha_bias", "example", "method", "seed")
    pts = points(s)
    assert len(pts) == 1 * 2 * 3 * 2 * 1
    assert len({p.key for p in pts}) == len(pts)  # every point has its own content key
    assert pts[0].index == (0, 0, 0, 0, 0) and pts[-1].index == (0, 1, 2, 1, 0)


def test_settings_are_applied_in_si():
    s = study()
    base = load_suite("example1")
    suite = apply_settings(base, s, {"radar_rate": 0.1, "noise_scale": 2.0, "alpha_bias": 0.5})
    assert suite.channel("range").rate == 0.1 and suite.channel("bearing").rate == 0.1
    assert suite.channel("h").rate == 1.0  # not on the axis
    for ch in base.channels:  # noise scale: every channel's sigma doubled
        assert suite.channel(ch.name).sigma == pytest.approx(2.0 * ch.sigma, rel=1e-15)
    # 0.5 deg = 0.5 * pi / 180 rad, written by hand
    assert suite.channel("alpha").bias == pytest.approx(0.5 * math.pi / 180.0, rel=1e-15)
    assert base.channel("alpha").bias == 0.0  # the base suite is untouched


def test_measurement_set_axis_switches_channels_off():
    s = study("""
seeds = 1
[[axis]]
name = "mset"
[axis.sets]
full = []
no_radar = ["range", "bearing"]
""")
    base = load_suite("example1")
    full, no_radar = (p.suite for p in points(s))
    assert full.names == base.names
    assert no_radar.names == tuple(n for n in base.names if n not in ("range", "bearing"))


def test_point_key_follows_content():
    a = points(study())
    b = points(study(STUDY.replace("[1.0, 2.0, 4.0]", "[1.0, 2.0, 3.0]")))
    # points with noise 1 and 2 are the same content; noise 4 -> 3 changes the key
    same = {p.key for p in a} & {p.key for p in b}
    assert len(same) == 2 * 2 * 2
    c = expand(study(), {"rising_turn_180": "othertruth"})
    assert not ({p.key for p in a} & {p.key for p in c})


@pytest.mark.parametrize("text, key, words", [
    ("seeds = 2\ncolour = 1", "colour", "unknown key"),
    ("examples = [1]", "seeds", "missing"),
    ("seeds = 2\nexamples = [7]", "examples[0]", "1..5"),
    ("seeds = 2\nmethods = ['kalman']", "methods[0]", "smack"),
    ("seeds = 2\n[[axis]]\nname = 'seed'\nchannels = 'all'\nfield = 'sigma'\nvalues = [1]", "axis[0].name", "reserved"),
    # result variables: the coordinate would collide with the variable when the result is combined
    ("seeds = 2\n[[axis]]\nname = 'status'\nchannels = 'all'\nfield = 'sigma'\nvalues = [1]", "axis[0].name",
     "per-estimate variable"),
    ("seeds = 2\n[[axis]]\nname = 'converged'\nchannels = 'all'\nfield = 'sigma'\nvalues = [1]", "axis[0].name",
     "per-estimate variable"),
    ("seeds = 2\n[[axis]]\nname = 'message'\n[axis.sets]\nfull = []", "axis[0].name", "per-estimate variable"),
    ("seeds = 2\n[[axis]]\nname = 'wind_speed_error_mean'\nchannels = 'all'\nfield = 'sigma'\nvalues = [1]",
     "axis[0].name", "scored variable"),
    ("seeds = 2\n[[axis]]\nname = 'x'\nchannels = 'all'\nfield = 'sigma'\nvalues = [1]\n"
     "[[axis]]\nname = 'alpha_bias_sigma'\nchannels = 'all'\nfield = 'sigma'\nvalues = [1]", "axis[1].name",
     "scored variable"),
    ("seeds = 2\n[[axis]]\nname = 'x'\nchannels = ['range']\nfield = 'colour'\nvalues = [1]", "axis[0].field", "expected one of"),
    ("seeds = 2\n[[axis]]\nname = 'x'\nchannels = ['range']\nfield = 'rate'\nvalues = [1, 1]", "axis[0].values", "distinct"),
    ("seeds = 2\n[[axis]]\nname = 'x'\nchannels = ['range']\nfield = 'rate'\nmode='scale'\nunits='deg'\nvalues = [1]", "axis[0].units", "factor"),
    ("seeds = 2\n[[axis]]\nname = 'x'\nchannels = ['rnge']\nfield = 'rate'\nvalues = [1]", "axis[0].channels[0]", "flight-data contract"),
])
def test_bad_study_names_file_and_key(text, key, words):
    with pytest.raises(ConfigError) as e:
        study(text, source="bad.toml")
    assert e.value.source == "bad.toml" and e.value.key == key and words in e.value.problem


def test_refused_settings_name_the_axis():
    # p, q, r are not in example 1's suite
    s = study("seeds = 1\n[[axis]]\nname = 'x'\nchannels = ['p']\nfield = 'sigma'\nvalues = [1]")
    with pytest.raises(ConfigError, match=r"axis\[0\]\.channels: channel 'p' is not in the sensors"):
        points(s)
    # a phase of 0.5 s is refused at 4 Hz (phase must stay below the 0.25 s period)
    text = "seeds = 1\nsensors = 'PHASED'\n[[axis]]\nname = 'x'\nchannels = ['range']\nfield = 'rate'\nvalues = [1, 4]"
    s = study(text)
    base = load_suite("example1")
    phased = dataclasses.replace(base, channels=tuple(dataclasses.replace(c, phase=0.5) if c.name == "range"
                                                      else c for c in base.channels))
    with pytest.raises(ConfigError, match=r"axis\[0\]\.values: x = 4 is refused for channel 'range'"):
        apply_settings(phased, s, {"x": 4.0})


def test_shipped_studies_parse_and_expand():
    for path in sorted((ROOT / "studies").glob("*.toml")):
        s = load_study(path)
        assert s.axes and s.seeds >= 1
        assert len(points(s)) == math.prod(len(a.values) for a in s.axes) * len(s.examples) * len(s.maneuvers)


def test_contiguous_batches_and_pending():
    assert _contiguous_batches([0, 1, 2, 3, 4], 2) == [[0, 1], [2, 3], [4]]
    assert _contiguous_batches([0, 1, 3, 4, 5], 5) == [[0, 1], [3, 4, 5]]
    s = study()
    pts = points(s)
    ref = TruthRef("rising_turn_180", "file", "truthkey", "/nonexistent")
    truths = {"rising_turn_180": ref}
    done = {(pts[0].key, "smack"): {0, 1, 2}, (pts[1].key, "smack"): {1}}
    tasks = pending_tasks(s, pts, truths, done, ["smack"], 2)
    assert not any(t.point_key == pts[0].key for t in tasks)
    assert [t.seeds for t in tasks if t.point_key == pts[1].key] == [(0,), (2,)]
    assert sum(len(t.seeds) for t in tasks) == 3 * len(pts) - 3 - 1


def test_tapered_batches_cover_every_seed_once():
    s = study(STUDY.replace("seeds = 3", "seeds = 40"))
    pts = points(s)[:2]
    truths = {"rising_turn_180": TruthRef("rising_turn_180", "file", "truthkey", "/nonexistent")}
    done = {(pts[1].key, "smack"): {5}}
    size = _auto_batch(s, len(pts), 2)
    tasks = pending_tasks(s, pts, truths, done, ["smack"], size, taper=2)
    for p in pts:
        got = sorted(x for t in tasks if t.point_key == p.key for x in t.seeds)
        assert got == sorted(set(range(40)) - done.get((p.key, "smack"), set()))
    for t in tasks:  # consecutive seeds, never more than asked
        assert list(t.seeds) == list(range(t.seeds[0], t.seeds[0] + len(t.seeds))) and len(t.seeds) <= size
    sizes = [len(t.seeds) for t in tasks]
    assert sizes[0] == size and sizes[-1] == 1  # full batches first, the tail shrinks
    untapered = pending_tasks(s, pts, truths, done, ["smack"], size)
    assert max(len(t.seeds) for t in untapered) == size and len(untapered) < len(tasks)


def test_ctrl_c_during_a_chunk_write_arrives_after_it(tmp_path, monkeypatch):
    import os
    import signal

    s = study()
    p = points(s)[0]
    ds = store.chunk_dataset(_fake_record([0, 1], 1.0), p, "smack", "t")
    real = store.write_netcdf_atomic

    def interrupted_write(ds, path):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C in the middle of the write
        return real(ds, path)

    monkeypatch.setattr(store, "write_netcdf_atomic", interrupted_write)
    with pytest.raises(KeyboardInterrupt):
        store.write_chunk(tmp_path, ds)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert store.scan_done(tmp_path)[(p.key, "smack")] == {0, 1}  # the chunk was finished first


def test_tune_process_runs_once():
    tune_process()
    assert tune_process() is False  # already done: never touched twice


@pytest.mark.parametrize("example", [1, 2])
def test_lean_estimate_scores_like_the_full_one(example):
    """The sweep's lean output (no per-instant sigmas, the constants' sigma from one
    backward pass) scores exactly like the full estimate file."""
    from testbed.estimation.api import estimate
    from testbed.metrics import TABLE2_ROWS
    from testbed.sensors import sense

    truth = kinematic_truth(duration=180.0, rate=10.0)
    meas = sense(truth, load_suite(f"example{example}"), seed=3)
    full = estimate(meas, example=example)
    lean = estimate(meas, example=example, lean=True)
    assert lean.success == full.success and lean.message == full.message
    assert set(lean.dataset.data_vars) < set(full.dataset.data_vars)
    assert not any(str(v).startswith("residual_") or (str(v).endswith("_sigma") and lean.dataset[v].ndim)
                   for v in lean.dataset.data_vars)
    a, ua = score_estimate(full.dataset, meas, truth, TABLE2_ROWS[example])
    b, ub = score_estimate(lean.dataset, meas, truth, TABLE2_ROWS[example])
    nees = {k for k in a if k.endswith("_nees")}     # the full file's sigmas are scored as well
    assert nees == {f"{q}_nees" for q in TABLE2_ROWS[example]} and all(0 < a[k] < 10 for k in nees)
    a = {k: v for k, v in a.items() if k not in nees}
    ua = {k: v for k, v in ua.items() if k not in nees}
    assert a.keys() == b.keys() and ua == ub
    if example == 2:  # estimated constants: their sigmas come the other way, same numbers
        assert {"alpha_bias_sigma", "beta_bias_sigma", "tas_scale_factor_sigma"} <= a.keys()
    for k in a:
        assert b[k] == pytest.approx(a[k], rel=1e-10, abs=1e-300), k
    assert 0 < lean.extra["solve_time_s"] <= lean.wall_time_s


def test_chunk_names_round_trip():
    name = store.chunk_name("abc123", "ekf-rts", [4, 5, 6])
    assert name == "abc123.ekf-rts.s4-6.nc"
    assert store.parse_chunk_name(name) == ("abc123", "ekf-rts", range(4, 7))
    assert store.parse_chunk_name(".abc123.smack.s0-1.nc.x.tmp") is None  # a temporary file is not done
    with pytest.raises(ValueError):
        store.chunk_name("abc", "smack", [0, 2])


def test_score_estimate_hand_values():
    truth = kinematic_truth(duration=180.0, rate=2.0)
    est = truth.copy(deep=True)
    est["tas"] = est["tas"] + 2.0 * KNOT  # a constant 2 kt error
    est["alpha_bias"] = xr.DataArray(0.01)
    est["alpha_bias_sigma"] = xr.DataArray(0.001)
    meas = xr.Dataset({"alpha": ("time", np.zeros(truth.sizes["time"]), {"sensor_bias": 0.008})})
    values, units = score_estimate(est, meas, truth, ("tas", "phi"))
    assert values["tas_error_mean"] == pytest.approx(2.0, rel=1e-12) and units["tas_error_mean"] == "kt"
    assert values["tas_error_dev"] == pytest.approx(0.0, abs=1e-9)
    assert values["tas_error_max"] == pytest.approx(2.0, rel=1e-12)
    assert values["phi_error_max"] == pytest.approx(0.0, abs=1e-12)
    # 0.002 rad = 0.002 * 180 / pi deg
    assert values["alpha_bias_error"] == pytest.approx(0.002 * 180.0 / math.pi, rel=1e-9)
    assert values["alpha_bias_true"] == pytest.approx(0.008 * 180.0 / math.pi, rel=1e-12)
    assert values["alpha_bias_sigma"] == pytest.approx(0.001 * 180.0 / math.pi, rel=1e-12)


def test_score_estimate_normalized_errors_by_hand():
    """``q_nees`` = mean over the record of (error / sigma)^2, from the estimate's own sigma;
    instants without a finite positive sigma are left out; a lean estimate (no sigma) has none."""
    truth = kinematic_truth(duration=180.0, rate=0.1)
    est = truth.copy(deep=True)
    n = truth.sizes["time"]
    est["tas"] = est["tas"] + 0.3                                   # 0.3 m/s everywhere
    sig = np.full(n, 0.1)
    sig[0], sig[1] = np.nan, 0.0                                     # left out
    sig[2:6] = 0.3                                                   # (0.3/0.3)^2 = 1 at 4 instants
    est["tas_sigma"] = ("time", sig)                                 # (0.3/0.1)^2 = 9 at n - 6
    est["wind_d"] = est["wind_d"] - 0.2                              # wind_up = -wind_d: +0.2
    est["wind_d_sigma"] = ("time", np.full(n, 0.4))                  # (0.2/0.4)^2 = 0.25
    meas = xr.Dataset({"tas": ("time", np.zeros(n))})
    values, units = score_estimate(est, meas, truth, ("tas", "wind_up", "phi"))
    assert values["tas_nees"] == pytest.approx((4 * 1.0 + (n - 6) * 9.0) / (n - 2), rel=1e-12)
    assert units["tas_nees"] == "1"
    assert values["wind_up_nees"] == pytest.approx(0.25, rel=1e-12)
    assert "phi_nees" not in values                                  # no phi_sigma in the file


def test_score_sigmas_key_and_point_keys():
    base = study()
    assert base.score_sigmas is False
    on = study(STUDY.replace('seeds = 3', 'seeds = 3\nscore_sigmas = true'))
    assert on.score_sigmas is True
    # a scored-sigmas point is other content than a lean one; a lean one keeps the old key
    assert {p.key for p in points(on)}.isdisjoint(p.key for p in points(base))
    with pytest.raises(ConfigError, match=r"t.toml.*score_sigmas.*expected"):
        study(STUDY.replace('seeds = 3', 'seeds = 3\nscore_sigmas = "yes"'))


def _fake_record(seeds, scale):
    n = len(seeds)
    return {"seed": list(seeds), "status": [1] * n, "iterations": [4] * n, "wall_time_s": [0.1] * n,
            "message": ["ok"] * n, "values": {"wind_speed_error_dev": [scale * (1 + 0.01 * s) for s in seeds]},
            "units": {"wind_speed_error_dev": "kt"}}


def test_combine_places_chunks_and_marks_missing(tmp_path):
    s = study()
    pts = points(s)
    for p in pts[:-1]:  # the last point is missing entirely
        store.write_chunk(tmp_path, store.chunk_dataset(_fake_record([0, 1], p.index[2] + 1), p, "smack", "t"))
    store.write_chunk(tmp_path, store.chunk_dataset(_fake_record([2], 7.0), pts[0], "smack", "t"))
    ds = store.combine(s, pts, tmp_path)
    assert ds.attrs["estimates_total"] == len(pts) * 3
    assert ds.attrs["estimates_done"] == (len(pts) - 1) * 2 + 1 and ds.attrs["complete"] == 0
    v = ds["wind_speed_error_dev"].isel(maneuver=0, example=0, method=0)
    assert float(v.isel(radar_rate=1, noise_scale=2, alpha_bias=0, seed=1)) == pytest.approx(3 * 1.01)
    assert float(v.isel(radar_rate=0, noise_scale=0, alpha_bias=0, seed=2)) == pytest.approx(7.0 * 1.02)
    assert np.isnan(v.isel(radar_rate=1, noise_scale=2, alpha_bias=1).values).all()
    assert (ds["status"].isel(radar_rate=1, noise_scale=2, alpha_bias=1) == store.STATUS_NOT_RUN).all()
    assert (ds["status"].isel(radar_rate=0, noise_scale=0, alpha_bias=0) == 1).all()
    store.write_result(ds, tmp_path)
    assert is_sweep(tmp_path) and not is_sweep(tmp_path / "chunks")


def _synthetic_result(tmp_path):
    """A result where the wind error dev is exactly 0.3 * noise_scale (no radar-rate effect)."""
    s = study(STUDY.replace('methods = ["smack"]', 'methods = ["smack", "ekf-rts"]'))
    pts = points(s)
    for p in pts:
        noise = s.axes[1].values[p.index[2]]
        for m, extra in (("smack", 1.0), ("ekf-rts", 1.5)):
            rec = _fake_record([0, 1, 2], 0.0)
            rec["values"] = {"wind_speed_error_dev": [0.3 * noise * extra] * 3}
            store.write_chunk(tmp_path, store.chunk_dataset(rec, p, m, "t"))
    return store.combine(s, pts, tmp_path)


def test_reserved_axis_names_cover_every_result_variable(tmp_path):
    # with score_sigmas-style and constant scores too: every variable a combined result holds
    ds = _synthetic_result(tmp_path)
    assert set(ds.data_vars) <= store.result_variable_names()
    for name in ("phi_nees", "iterations", "wall_time_s", "alpha_bias_error", "tas_scale_factor_true"):
        assert name in store.result_variable_names()
    # the shipped axis names (alpha_bias, tas_scale_factor) are constants, not variables: allowed
    assert "alpha_bias" not in store.result_variable_names()


def test_sensitivity_table_hand_values(tmp_path):
    ds = _synthetic_result(tmp_path)
    rows = {(r["axis"], r["method"]): r for r in sensitivity_rows(ds) if r["quantity"] == "wind_speed_error_dev"}
    noise = rows[("noise_scale", "smack")]
    # error = 0.3 x scale: from 0.3 at x1 to 1.2 at x4, ratio 4, log-log slope exactly 1
    assert noise["error_first"] == pytest.approx(0.3) and noise["error_last"] == pytest.approx(1.2)
    assert noise["ratio"] == pytest.approx(4.0) and noise["loglog_slope"] == pytest.approx(1.0)
    rate = rows[("radar_rate", "ekf-rts")]
    # radar rate changes nothing here: ratio 1, slope 0; the level is the mean over noise
    # scales (1, 2, 4) of 0.45 x scale = 0.45 * 7 / 3
    assert rate["ratio"] == pytest.approx(1.0) and rate["loglog_slope"] == pytest.approx(0.0, abs=1e-12)
    assert rate["error_first"] == pytest.approx(0.45 * 7 / 3)
    table = sensitivity_table(list(rows.values()))
    assert [r[0] for r in table.rows].count("noise_scale") == 2  # one row per method


def test_sensitivity_ends_average_the_same_points(tmp_path):
    """On an incomplete sweep the two ends of an axis must average the same points of the
    other axes: with noise_scale 4 missing at the last radar rate, radar_rate's high end
    would average the lower noise scales only and show a fall that is not there."""
    ds = _synthetic_result(tmp_path)
    rate_axis = ds["radar_rate"].values
    last = {"radar_rate": rate_axis[np.argmax(rate_axis.astype(float))], "noise_scale": ds["noise_scale"].values.max()}
    ds["status"].loc[last] = store.STATUS_NOT_RUN
    rows = {(r["axis"], r["method"]): r for r in sensitivity_rows(ds) if r["quantity"] == "wind_speed_error_dev"}
    rate = rows[("radar_rate", "smack")]
    # both ends over noise scales 1 and 2 only: 0.3 * 3 / 2 each, ratio exactly 1
    assert rate["error_first"] == pytest.approx(0.45) and rate["error_last"] == pytest.approx(0.45)
    assert rate["ratio"] == pytest.approx(1.0)


def test_no_slope_where_a_setting_has_no_result(tmp_path):
    """An interrupted sweep with 2 of 4 settings done printed a slope of -0.17 over them under
    the full range "0.1 -> 1.0" (the complete sweep's: -0.06); the slope is of every setting or
    none."""
    ds = _synthetic_result(tmp_path)
    noise = ds["noise_scale"].values
    ds["status"].loc[{"noise_scale": noise[np.argsort(noise.astype(float))[1]]}] = store.STATUS_NOT_RUN
    rows = {(r["axis"], r["method"]): r for r in sensitivity_rows(ds) if r["quantity"] == "wind_speed_error_dev"}
    r = rows[("noise_scale", "smack")]
    assert np.isfinite(r["error_first"]) and np.isfinite(r["error_last"]) and not np.isfinite(r["loglog_slope"])


def test_cli_parser_and_bad_study(tmp_path):
    from testbed.study.cli import add_parser, run

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    bad = tmp_path / "bad.toml"
    bad.write_text("seeds = 0\n")
    args = parser.parse_args(["sweep", str(bad), "-o", str(tmp_path / "out"), "--seeds", "2"])
    assert args.run is run and args.seeds == 2 and args.scheduler is None
    with pytest.raises(ConfigError, match=r"bad.toml: seeds: expected a positive value"):
        run(args)


def _silent_server():
    """A loopback TCP server that accepts connections and never answers (a plain TCP or HTTP
    server where a dask scheduler was expected). Returns (address, close)."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    accepted = []

    def serve():
        while True:
            try:
                accepted.append(srv.accept()[0])
            except OSError:          # closed
                return

    threading.Thread(target=serve, daemon=True).start()

    def close():
        for c in accepted:
            c.close()
        srv.close()

    return f"tcp://127.0.0.1:{srv.getsockname()[1]}", close


def test_scheduler_that_never_answers_is_refused_within_the_timeout():
    import time

    from testbed.study.engine import open_client

    address, close = _silent_server()
    try:
        t0 = time.monotonic()
        with pytest.raises(ConfigError) as e:
            open_client(address, connect_timeout_s=1.0)
        # 1 s asked; the deadline is 1 s past dask's own timeout: 10 s is generous on 2 busy cores
        assert time.monotonic() - t0 < 10.0
    finally:
        close()
    assert e.value.key == "--scheduler" and address in e.value.problem and "1 s" in e.value.problem


def test_interrupt_while_connecting_writes_nothing(tmp_path, monkeypatch):
    from testbed.io import write_flight_data
    from testbed.study import engine

    truth = tmp_path / "truth.nc"
    write_flight_data(kinematic_truth(duration=60.0, rate=10.0, turn_deg=45.0), truth)
    text = f'maneuvers = ["{truth}"]\nseeds = 1\nexamples = [1]\n' + STUDY.split("seeds = 3", 1)[1]

    def interrupted(scheduler=None, n_workers=None, connect_timeout_s=None):
        raise KeyboardInterrupt  # a Ctrl-C while the client waits for the scheduler

    monkeypatch.setattr(engine, "open_client", interrupted)
    with pytest.raises(KeyboardInterrupt):
        engine.run_sweep(study(text), tmp_path / "out", scheduler="tcp://127.0.0.1:1",
                         cache_dir=tmp_path / "cache", progress=False)
    assert not (tmp_path / "out").exists()  # the sweep never started: no study.toml, no result.nc


@pytest.mark.parametrize("holds, words", [
    ({"run.json": "{}"}, "holds a `testbed run` (run.json)"),
    ({"study.toml": 'name = "other"\nseeds = 1\n'}, "another study, 'other'"),
    ({"study.toml": "name = \n"}, "cannot be read as a study"),
])
def test_output_directory_of_something_else_is_refused(tmp_path, holds, words):
    from testbed import cli

    out = tmp_path / "out"
    out.mkdir()
    for name, text in holds.items():
        (out / name).write_text(text)
    before = sorted(p.name for p in out.iterdir())
    src = tmp_path / "t.toml"
    src.write_text(STUDY)
    # refused at once, before any truth is flown or scheduler asked
    with pytest.raises(ConfigError) as e:
        from testbed.study.engine import run_sweep
        run_sweep(study(), out, scheduler="tcp://127.0.0.1:1", cache_dir=tmp_path / "cache")
    assert e.value.key == "-o" and str(out) in e.value.problem and words in e.value.problem
    assert cli.main(["sweep", str(src), "-o", str(out), "--no-progress"]) == 2
    assert sorted(p.name for p in out.iterdir()) == before and not (tmp_path / "cache").exists()


def test_output_directory_of_the_same_study_is_resumed(tmp_path):
    from testbed.study.engine import check_sweep_directory

    out = tmp_path / "out"
    out.mkdir()
    # the same study with an axis value added: resumed (its chunks that still apply are reused)
    (out / "study.toml").write_text(STUDY.replace("[1.0, 2.0, 4.0]", "[1.0, 2.0]"))
    check_sweep_directory(study(), out)
    # a study named after its file (no `name`): the result's `study` attribute says which it was
    (out / "study.toml").write_text(STUDY.replace('name = "t"\n', ""))
    store.write_result(xr.Dataset(attrs={"study": "t"}), out)
    check_sweep_directory(study(), out)
    store.write_result(xr.Dataset(attrs={"study": "u"}), out)
    with pytest.raises(ConfigError, match="another study, 'u'"):
        check_sweep_directory(study(), out)


def test_set_axis_coordinates_get_the_channels_si_unit(tmp_path):
    axis = "[[axis]]\nname = '{n}'\nchannels = {c}\nfield = '{f}'\n{u}values = [1, 2]\n"
    text = "seeds = 1\n" + "".join(axis.format(n=n, c=c, f=f, u=u) for n, c, f, u in [
        ("alpha_sigma", "['alpha', 'beta']", "sigma", ""),      # both angles: rad
        ("range_bias", "['range']", "bias", ""),                # a length: m
        ("tas_drift", "['tas']", "drift", ""),                  # a speed: m s-1
        ("alpha_deg", "['alpha']", "bias", "units = 'deg'\n"),  # as written
        ("mixed", "['alpha', 'range']", "quantization", ""),    # rad and m: no single unit
        ("every", "'all'", "sigma", ""),                        # every channel of the suite: none either
    ])
    ds = store.combine(study(text), [], tmp_path)  # no chunks needed: the coordinates only
    units = {a: ds[a].attrs.get("units") for a in ds.attrs["axes"].split()}
    assert units == {"alpha_sigma": "rad", "range_bias": "m", "tas_drift": "m s-1", "alpha_deg": "deg",
                     "mixed": None, "every": None}
    assert "SI unit of each channel" in ds["mixed"].attrs["comment"]
    assert "SI unit of each channel" in ds["every"].attrs["long_name"]  # the label says so too


def test_a_rate_above_the_truth_rate_is_refused_before_the_sweep(tmp_path):
    """A rate axis reaching 100 Hz on a 20 Hz truth: the sensor models refuse it, and found
    only when the sweep ran it was a permanent failed case (status -1) of a sweep that
    exited 0. It is refused at plan time, naming the axis."""
    from testbed.study.engine import _check_rates

    path = tmp_path / "truth.nc"
    kinematic_truth(rate=20.0).isel(time=slice(0, 200)).to_netcdf(path)
    text = "seeds = 1\n[[axis]]\nname = 'radar_rate'\nchannels = ['range']\nfield = 'rate'\nvalues = [1.0, 100.0]"
    s = study(text)
    truths = {m: TruthRef(label=m, kind="file", key="k", path=str(path), maneuver=None, cache_dir=None)
              for m in s.maneuvers}
    with pytest.raises(ConfigError, match=r"axis\[0\]\.values: range at 100 Hz .* above the truth rate 20 Hz"):
        _check_rates(s, points(s), truths)
    ok = study(text.replace("100.0", "20.0"))
    _check_rates(ok, points(ok), truths)
    # a delay of the whole record (1e6 s was accepted: every sample read the first instant)
    late = study("seeds = 1\n[[axis]]\nname = 'lag'\nchannels = ['range']\nfield = 'delay'\nvalues = [0.5, 1e6]")
    with pytest.raises(ConfigError, match=r"axis\[0\]\.values: range delayed by 1e\+06 s .* not shorter than the "
                                          r"9\.95-s record"):
        _check_rates(late, points(late), truths)


def test_a_sweep_estimates_as_the_maneuver_asks(monkeypatch):
    """``f16_loop``'s ``[estimation]`` table asks for the quaternion model (pitch through +-90
    deg) and its own forcing: a sweep estimates it so, as ``testbed run`` does (it used the Euler
    model and advised "--attitude quaternion", an option a sweep did not have); a study's own
    ``attitude`` overrides it and is part of the point key."""
    from testbed.sim.maneuver import load_maneuver
    from testbed.study import tasks

    est = tasks._estimation_of(load_maneuver("f16_loop"))
    assert est["attitude"] == "quaternion" and dict(est["forcing"])
    assert tasks._estimation_of(load_maneuver("rising_turn_180"))["attitude"] is None
    seen = {}

    def fake_estimate(meas, cfg, attitude=None, lean=False):
        seen.update(attitude=attitude, forcing=dict(cfg.forcing))
        raise RuntimeError("stop here")

    monkeypatch.setattr("testbed.estimation.api.estimate", fake_estimate)
    row = tasks._one_estimate(None, None, 1, "smack", (), False, "quaternion", est["forcing"])
    assert row[2] == tasks.STATUS_ERROR and seen["attitude"] == "quaternion"
    assert all(seen["forcing"][k] == v for k, v in est["forcing"])
    s = study(STUDY.replace('seeds = 3', 'seeds = 3\nattitude = "quaternion"'))
    assert s.attitude == "quaternion"
    assert {p.key for p in points(s)}.isdisjoint(p.key for p in points(study()))
    with pytest.raises(ConfigError, match=r"t\.toml: attitude: expected one of"):
        study(STUDY.replace('seeds = 3', 'seeds = 3\nattitude = "dcm"'))


def test_one_sweep_per_directory_and_unreadable_chunks_set_aside(tmp_path):
    """Two sweeps into one directory would both compute everything: the second is refused
    while the first holds the lock. A chunk cut short by a crash (a valid name, no content)
    used to count as done and then block every resume: it is set aside and recomputed."""
    from testbed.study.engine import sweep_lock

    with sweep_lock(tmp_path / "sweep"):
        with pytest.raises(ConfigError, match=r"-o: another `testbed sweep` \(pid \d+\) is running into"):
            with sweep_lock(tmp_path / "sweep"):
                pass
    with sweep_lock(tmp_path / "sweep"):   # released: free again
        pass
    import glob
    import hashlib
    import tempfile

    where = str((tmp_path / "sweep").resolve())
    lock = Path(tempfile.gettempdir()) / f"testbed-sweep-{hashlib.sha1(where.encode()).hexdigest()[:16]}.lock"
    assert not lock.exists(), glob.glob(str(lock))   # removed by its holder (490 were left in /tmp)
    s = study()
    pts = points(s)
    rec = _fake_record([0, 1, 2], 0.0)
    rec["values"] = {"wind_speed_error_dev": [0.1] * 3}
    good = store.write_chunk(tmp_path, store.chunk_dataset(rec, pts[0], "smack", "t"))
    cut = good.with_name(store.chunk_name(pts[1].key, "smack", [0, 1, 2]))
    cut.write_bytes(good.read_bytes()[:200])
    other = good.with_name(store.chunk_name("feedbeef", "smack", [0]))
    other.write_bytes(b"")
    # a chunk copied over another point's name was merged as that point's (wind errors 0.30 kt off)
    swapped = good.with_name(store.chunk_name(pts[2].key, "smack", [0, 1, 2]))
    swapped.write_bytes(good.read_bytes())
    assert store.set_aside_unreadable(tmp_path, {p.key for p in pts}) == sorted([cut.name, swapped.name])
    assert not cut.exists() and cut.with_name(cut.name + ".unreadable").exists()
    assert not swapped.exists() and swapped.with_name(swapped.name + ".mismatched").exists()
    assert good.exists()
    assert other.exists()                      # not this study's: left alone
    done = store.scan_done(tmp_path)
    assert done[(pts[0].key, "smack")] == {0, 1, 2} and (pts[1].key, "smack") not in done


def test_study_checks_of_seeds_sets_and_scaling():
    with pytest.raises(ConfigError, match=r"t\.toml: first_seed: .*beyond the largest seed"):
        study(STUDY.replace("seeds = 3", f"seeds = 3\nfirst_seed = {2 ** 63 - 2}"))
    with pytest.raises(ConfigError, match=r"seeds: first_seed .* beyond the largest seed"):
        study(STUDY.replace("seeds = 3", f"seeds = 3\nfirst_seed = {2 ** 63 - 4}")).with_seeds(10)
    sets = STUDY.split("[[axis]]")[0] + '[[axis]]\nname = "mset"\n[axis.sets]\na = []\nb = ["range", "range"]\n'
    with pytest.raises(ConfigError, match=r"axis\[0\]\.sets\.b\[1\]: channel 'range' is listed twice"):
        study(sets)
    zero = STUDY.split("[[axis]]")[0] + ('[[axis]]\nname = "tas_bias_x"\nchannels = ["tas"]\nfield = "bias"\n'
                                         'mode = "scale"\nvalues = [1.0, 2.0]\n')
    s = study(zero)
    with pytest.raises(ConfigError, match=r"axis\[0\]\.mode: the bias of tas is 0 .* scaling it changes nothing"):
        points(s)


def test_a_new_result_removes_the_report_of_the_old(tmp_path):
    """The report of a partial sweep ("INCOMPLETE SWEEP") stayed beside the complete result
    of the resume: a new result.nc removes it, as ``testbed run`` does."""
    from testbed.study.engine import SweepOutcome, _finish

    s = study()
    for name in ("report.html", "report.pdf"):
        (tmp_path / name).write_text("old")
    _finish(s, points(s), tmp_path, SweepOutcome(out_dir=tmp_path, result_path=tmp_path / store.RESULT_NAME), ())
    assert (tmp_path / store.RESULT_NAME).is_file()
    assert not (tmp_path / "report.html").exists() and not (tmp_path / "report.pdf").exists()


def test_a_scheduler_address_is_checked_when_nothing_is_left_to_compute():
    from testbed.study.engine import check_scheduler_address

    check_scheduler_address("tcp://127.0.0.1:8786")
    for bad in ("foo", "http://host:1"):
        with pytest.raises(ConfigError, match=r"--scheduler: .* is not a dask scheduler's address"):
            check_scheduler_address(bad)


def test_a_sweep_where_every_estimate_raised_is_counted(tmp_path):
    """Every estimate with status -1 (a suite without a channel the example fits) exited 0
    with "wrote ...: 1 of 1 estimates"; the CLI now counts them and exits 1 when all raised."""
    import xarray as xr

    from testbed.study.cli import _errors_in

    msg = np.array([["FlightDataError: variable 'range' is missing", "ok"]], dtype=object)
    ds = xr.Dataset({"status": (("a", "seed"), np.array([[-1, 1]], dtype=np.int8)),
                     "message": (("a", "seed"), msg)})
    ds.to_netcdf(tmp_path / "r.nc")
    assert _errors_in(tmp_path / "r.nc") == (1, 2, "FlightDataError: variable 'range' is missing")
    ds["status"][:] = -1
    ds.to_netcdf(tmp_path / "all.nc")
    assert _errors_in(tmp_path / "all.nc")[:2] == (2, 2)
