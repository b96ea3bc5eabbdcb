"""What real records do to `estimate` (found by an exploratory review with hand-written files):
a radar whose range and bearing never share a time stamp, a single radar plot, an array
where a sigma belongs, inf in an estimation file, a misspelt key, sigmas that understate
the noise, a file that does not say where on Earth it is, and an absolute time axis."""
from __future__ import annotations

import netCDF4
import numpy as np
import pytest

from test_handwritten import _write  # the hand-written record (pytest puts tests/ on sys.path)
from testbed.config import ConfigError, Table
from testbed.errors import FlightDataError
from testbed.estimation import api, build_problem, estimate, example_config
from testbed.estimation.config import load_config
from testbed.io import read_flight_data
from testbed.metrics import table2
from testbed.sensors import load_suite, sense
from testbed.synthetic import kinematic_truth


@pytest.fixture(scope="module")
def flat_truth():
    tr = kinematic_truth(duration=130.0, rate=20.0, turn_deg=90.0)
    for a in ("origin_lat", "origin_lon", "origin_alt"):
        tr.attrs.pop(a, None)
    return tr


def _radar(path, truth, keep_range, keep_bearing):
    """The hand-written record with its radar columns replaced: range where ``keep_range``,
    bearing (taken from the truth at its own instants) where ``keep_bearing``."""
    _write(path, truth, np.random.default_rng(5))
    with netCDF4.Dataset(path, "a") as nc:
        t = nc["time"][:]
        rng = np.random.default_rng(6)
        r = truth["range"].interp(time=t).values / 0.3048 + rng.normal(0, 30, len(t))
        b = np.degrees(truth["bearing"].interp(time=t).values) + rng.normal(0, 0.05, len(t))
        nc["range"][:] = np.where(keep_range, r, np.nan)
        nc["bearing"][:] = np.where(keep_bearing, b, np.nan)


def test_range_and_bearing_on_different_clocks_are_estimated(tmp_path, flat_truth):
    """Range every 10 s, bearing every 10 s but 5 s later: no instant has both. The initial
    guess used to put every position at the radar (0/0 in the bearing partial) and the
    solve crashed; each is now interpolated at the other's instants for the guess (the fit
    itself takes each at its own time)."""
    n = 120
    rows = np.arange(n)
    path = tmp_path / "radar.nc"
    _radar(path, flat_truth, rows % 10 == 0, rows % 10 == 5)
    res = estimate(read_flight_data(path), example=4)
    assert res.success, res.message
    err = table2(res.dataset, flat_truth, 4)
    # the same bounds as the co-sampled radar of test_handwritten (tas 0.7 kt, alpha 0.06 deg)
    assert abs(err["tas"][0]) < 0.8 and err["tas"][1] < 1.5 and err["alpha"][1] < 0.2


def test_a_single_radar_plot_is_reported_not_determined(tmp_path, flat_truth):
    """One plot and no air data (example 4): the track's offset trades with its velocity.
    The estimate used to crash, then (once the guess was anchored at the plot) "converged"
    with airspeed 165 kt off; now it is not a success and names the undetermined directions."""
    rows = np.arange(120)
    path = tmp_path / "one.nc"
    _radar(path, flat_truth, rows == 50, rows == 50)
    res = estimate(read_flight_data(path), example=4)
    assert not res.success
    assert res.message.startswith("not determined") and "north" in res.message and "east" in res.message
    assert res.dataset.attrs["converged"] == 0


def test_an_array_sigma_is_refused_naming_the_variable(tmp_path, flat_truth):
    path = tmp_path / "s.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    with netCDF4.Dataset(path, "a") as nc:
        nc["theta"].sigma = np.array([0.1, 0.2])
    with pytest.raises(FlightDataError, match=r"s\.nc: variable 'theta' has sigma \[0\.1, 0\.2\] .*expected one positive "
                                              r"number"):      # as written, in the file's unit
        estimate(read_flight_data(path), example=4)


def test_a_sigma_written_as_text_is_refused_naming_the_variable(tmp_path, flat_truth):
    """``sigma = "0.5"`` (a string attribute) is a writer's mistake: refused on reading."""
    path = tmp_path / "s.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    with netCDF4.Dataset(path, "a") as nc:
        nc["theta"].sigma = "0.1"
    with pytest.raises(FlightDataError, match=r"s\.nc: attribute theta\.sigma = '0\.1' is text; expected a number"):
        read_flight_data(path)


@pytest.mark.parametrize("name, value", [("origin_lat", "37N"), ("gravity", "9.81"), ("origin_alt", np.nan)])
def test_a_numeric_global_attribute_written_as_text_is_refused(tmp_path, flat_truth, name, value):
    """``origin_lat = "37N"`` crashed the Earth model with a ValueError; a text gravity was
    read as a number. Both are refused on reading (and by the in-memory API), naming the
    file and attribute."""
    path = tmp_path / "s.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    ds = read_flight_data(path)
    with netCDF4.Dataset(path, "a") as nc:
        setattr(nc, name, value)
    with pytest.raises(FlightDataError, match=rf"s\.nc: global attribute {name} = .*expected a finite number"):
        read_flight_data(path)
    ds.attrs[name] = value
    if name == "origin_alt":
        ds.attrs["origin_lat"] = 37.0          # the site's altitude is read with its latitude
    with pytest.raises(FlightDataError, match=rf"global attribute {name} = .*expected a finite number"):
        estimate(ds, example=4)


def test_values_outside_the_cf_valid_range_are_missing(tmp_path, flat_truth):
    """CF's ``valid_min`` / ``valid_max`` (in the variable's unit): a recorder's -9999
    sentinel inside a declared 0-50,000 ft range is a missing sample, not data to fit."""
    path = tmp_path / "s.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    with netCDF4.Dataset(path, "a") as nc:
        v = nc["h"]
        data = v[:]
        data[10] = -9999.0
        v[:] = data
        v.valid_min, v.valid_max = 0.0, 50000.0
    ds = read_flight_data(path)
    assert np.isnan(ds["h"].values[10]) and np.isfinite(ds["h"].values[9])
    res = estimate(ds, example=4)
    assert res.success, res.message
    # also on a dataset the reader has not seen (in memory, in the file's units)
    import xarray as xr
    with xr.open_dataset(path, decode_times=False) as raw:
        mem = raw.load()
    assert mem["h"].values[10] == -9999.0
    mem_res = estimate(mem, example=4)
    assert mem_res.success, mem_res.message
    assert np.isnan(mem_res.dataset["residual_h"].values[10])


def test_non_finite_numbers_in_an_estimation_file_are_refused(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text('[channels]\nfit = ["phi", "theta", "psi"]\n[forcing]\nattitude = inf\n')
    with pytest.raises(ConfigError, match=r"forcing\.attitude: expected a finite number, got inf"):
        load_config(p)


def test_a_misspelt_key_is_named_with_its_likely_meaning():
    t = Table({"altitude_ft": 3000.0}, "m.toml", "initial")
    with pytest.raises(ConfigError, match=r"initial\.altitude_m: missing.*'altitude_ft': a misspelling of 'altitude_m'"):
        t.get("altitude_m", float)
    # optional keys probed with has() are known keys: they are offered for an unknown one
    t = Table({"wnd": 1e-2}, "e.toml", "forcing")
    for k in ("wind", "phi", "theta"):
        t.has(k)
    with pytest.raises(ConfigError, match=r"forcing\.wnd: unknown key \(did you mean 'wind'\?\); "
                                          r"expected one of \['phi', 'theta', 'wind'\]"):
        t.done()


def test_sigmas_that_understate_the_noise_fail_the_fit_check():
    """The goodness-of-fit limit is 2J'/m = 4 (residuals twice their stated sigmas). Noise
    at 3x the stated sigmas gives 6.7 (the forcing takes up part of it: 2.5x gives 4.8): a
    misfit, not a converged answer; at the stated sigmas the same record fits (1.17)."""
    tr = kinematic_truth(duration=180.0, rate=20.0)
    meas = sense(tr, load_suite("example4"), seed=3)
    ok = estimate(meas, example=4)
    assert ok.success and ok.dataset.attrs["reduced_chi2"] < 1.5
    loud = meas.copy(deep=True)
    rng = np.random.default_rng(4)
    for c in ok.problem.channels:      # the winds too: they are fitted (measured, with a sigma)
        s = loud[c].attrs["sigma"]
        loud[c] = loud[c] + rng.normal(0.0, np.sqrt(3.0 ** 2 - 1.0) * s, loud.sizes["time"])
        loud[c].attrs.update(meas[c].attrs)
    bad = estimate(loud, example=4)
    assert not bad.success and "does not describe the data" in bad.message
    assert api.MAX_REDUCED_CHI2 < bad.dataset.attrs["reduced_chi2"] < 10


def test_a_file_that_does_not_say_where_it_is_gets_a_note(tmp_path, flat_truth):
    """No origin_lat: the accelerometers are modelled on a flat Earth, and the estimate says
    so (a real record then carries Earth rotation as an unmodelled error); a file that
    declares earth_model = "flat" is flat by its own word and gets no note."""
    path = tmp_path / "h.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    res = estimate(read_flight_data(path), example=4)
    assert res.success and "note: flat Earth taken" in res.message and "origin_lat" in res.dataset.attrs["notes"]
    with netCDF4.Dataset(path, "a") as nc:
        nc.earth_model = "flat"
    res = estimate(read_flight_data(path), example=4)
    # (this record's roll-out, 30 deg in 4 s, does get a local-misfit note: phi 5-6 sigmas off there)
    assert res.success and "flat Earth" not in res.message and "flat Earth" not in res.dataset.attrs.get("notes", "")


def test_an_absolute_time_axis_keeps_its_epoch(tmp_path, flat_truth):
    """``seconds since <epoch>`` (CF) is read as seconds; the epoch used to be dropped, and
    the estimate called 52000 s "time from the start of the record"."""
    path = tmp_path / "t.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    with netCDF4.Dataset(path, "a") as nc:
        nc["time"][:] = nc["time"][:] + 52000.0
        nc["time"].units = "seconds since 2024-05-01 00:00:00"
    ds = read_flight_data(path)
    assert ds["time"].attrs["units"] == "s" and ds["time"].attrs["time_origin"] == "2024-05-01 00:00:00"
    res = estimate(ds, example=4)
    tc = res.dataset["time"]
    assert float(tc[0]) == pytest.approx(52000.0)
    assert tc.attrs["time_origin"] == "2024-05-01 00:00:00" and tc.attrs["long_name"] == "time since 2024-05-01 00:00:00"


def test_a_decoded_time_in_memory_estimates_as_seconds(flat_truth):
    """``xarray.open_dataset`` decodes a CF time into datetime64: estimate() on that dataset,
    or on one whose time is in ms or ``seconds since`` an epoch, gives the estimate of the
    same record in seconds (it raised a singular matrix, ran 1000x too long or refused the
    epoch unit in memory); a time without units is refused (it was taken as seconds)."""
    meas = sense(flat_truth, load_suite("example4"), seed=3)
    ref = estimate(meas, example=4)
    t = meas["time"].values
    epoch = np.datetime64("2026-01-01T00:00:00", "ns")
    as_dt = meas.assign_coords(time=("time", epoch + (t * 1e9).astype("timedelta64[ns]")))
    as_ms = meas.assign_coords(time=("time", t * 1e3, {"units": "ms"}))
    since = meas.assign_coords(time=("time", t + 100.0, {"units": "seconds since 2026-01-01 00:00:00"}))
    for ds, offset in ((as_dt, 0.0), (as_ms, 0.0), (since, 100.0)):
        res = estimate(ds, example=4)
        assert res.success and res.iterations == ref.iterations
        np.testing.assert_allclose(res.dataset["time"].values, ref.dataset["time"].values + offset, atol=1e-9)
        np.testing.assert_allclose(res.dataset["tas"].values, ref.dataset["tas"].values, rtol=1e-9)
    assert res.dataset["time"].attrs["time_origin"] == "2026-01-01 00:00:00"
    unitless = meas.assign_coords(time=("time", t))
    with pytest.raises(FlightDataError, match="variable 'time' has no 'units' attribute"):
        estimate(unitless, example=4)


def test_the_site_vertical_without_position_is_noted():
    """Round Earth (the sensor files carry origin_lat) but no position channel (example 2):
    the accelerometers' vertical is the site's, and the estimate says that its tilt along the
    track is an unmodelled error; with radar (example 5) there is no such note."""
    from testbed.synthetic import kinematic_truth as kt

    tr = kt(duration=180.0, rate=20.0)
    tr.attrs.pop("earth_model", None)          # the analytic truth declares itself flat
    tr.attrs["origin_lat"] = 37.0
    for ex, noted in ((2, True), (5, False)):
        res = estimate(sense(tr, load_suite(f"example{ex}"), seed=1), example=ex)
        assert ("the accelerometers' local vertical is the site's" in res.message) is noted, (ex, res.message)


def test_a_local_misfit_is_noted_where_the_global_check_passes():
    """A 10-s stretch where theta reads 1 deg high (the sensor slipped, or a transient the
    stiff forcing will not follow): 2J'/m over the record stays near 1, but over that
    stretch the mean squared residual of theta is many times its variance, and the
    estimate says where. On the clean record theta is not named (its roll-out at 150-160 s,
    which the roll forcing does not follow, can get phi named on some seeds: a true misfit)."""
    tr = kinematic_truth(duration=180.0, rate=20.0)
    meas = sense(tr, load_suite("example4"), seed=2)
    clean = estimate(meas, example=4)
    assert clean.success and "theta at" not in clean.dataset.attrs.get("local_misfit", "")
    bad = meas.copy(deep=True)
    t = bad.time.values
    stretch = (t >= 60.0) & (t < 70.0)
    bad["theta"] = bad["theta"] + np.where(stretch, np.radians(1.0), 0.0)
    bad["theta"].attrs.update(meas["theta"].attrs)
    res = estimate(bad, example=4)
    assert res.dataset.attrs["reduced_chi2"] < api.MAX_REDUCED_CHI2      # the global check passes
    note = res.dataset.attrs["local_misfit"]
    assert "theta at" in note and "local misfit" in res.message
    start = float(note.split("theta at ")[1].split("-")[0])
    assert 50.0 <= start <= 65.0                                        # a window holding the stretch
    assert "constants" not in note                                      # example 4 estimates none
    # with a constant estimated the note says it may carry the misfit over the whole record
    cfg = res.config.with_(bias=("theta",))
    note_b = estimate(bad, cfg).dataset.attrs["local_misfit"]
    assert "the constants (theta_bias) are fitted to the whole record" in note_b, note_b
    # a stretch the model does not describe at all (theta 6 deg off for 10 s, residuals ~15
    # sigma there) fails the verdict, though 2J'/m over the record stays under its limit
    gross = meas.copy(deep=True)
    gross["theta"] = gross["theta"] + np.where(stretch, np.radians(6.0), 0.0)
    gross["theta"].attrs.update(meas["theta"].attrs)
    res_g = estimate(gross, example=4)
    assert res_g.dataset.attrs["reduced_chi2"] < api.MAX_REDUCED_CHI2
    assert not res_g.success and res_g.message.startswith("misfit: the fit misses theta at"), res_g.message
    assert res_g.dataset.attrs["converged"] == 0
    # on times from an epoch the window is given into the record, not in epoch seconds
    epoch = bad.assign_coords(time=bad.time + 1.7e9)
    epoch.time.attrs = {"units": "s", "time_origin": "1970-01-01 00:00:00"}
    note_e = estimate(epoch, example=4).dataset.attrs["local_misfit"]
    start_e = float(note_e.split("theta at ")[1].split("-")[0])
    assert start_e == start and "s into the record (its first sample 1700000000 s since 1970" in note_e, note_e


@pytest.mark.parametrize("method", ["ekf-rts", "iekf-rts"])
def test_undetermined_directions_also_fail_the_ekf_methods(tmp_path, flat_truth, method):
    """The EKF-RTS methods start from a diffuse prior whose finite variance hid the single
    radar plot's undetermined track (north sigma 500 m, airspeed 160 kt off, 'converged')."""
    rows = np.arange(120)
    path = tmp_path / "one.nc"
    _radar(path, flat_truth, rows == 50, rows == 50)
    res = estimate(read_flight_data(path), example=4, method=method)
    assert not res.success and res.message.startswith("not determined") and "north" in res.message
    assert "north" in res.dataset.attrs["weakly_determined"]      # the file names them too


def test_a_parameter_of_a_channel_not_fitted_is_refused():
    from testbed.estimation import example_config
    from testbed.estimation.config import EstimationConfigError

    meas = sense(kinematic_truth(), load_suite("example5"), seed=1)
    with pytest.raises(EstimationConfigError, match=r"parameters\.bias: \['alpha'\] not fitted"):
        estimate(meas, example_config(5).with_(bias=("alpha",)))


def test_a_dataset_in_degrees_is_weighted_by_its_sigma_in_si():
    """estimate() on a dataset not read through read_flight_data: the values and the sigma
    are converted alike (the raw attribute used to overwrite the converted sigma, so a
    0.1 deg sigma weighed as 0.1 rad)."""
    meas = sense(kinematic_truth(), load_suite("example4"), seed=1)
    deg = meas.copy(deep=True)
    for c in ("phi", "theta", "psi"):
        deg[c] = np.degrees(meas[c])
        deg[c].attrs.update(meas[c].attrs, units="degree", sigma=float(np.degrees(meas[c].attrs["sigma"])))
    a, b = estimate(meas, example=4), estimate(deg, example=4)
    assert b.problem.sigma[b.problem.channels.index("theta")] == pytest.approx(meas["theta"].attrs["sigma"])
    assert b.cost_history[-1] == pytest.approx(a.cost_history[-1], rel=1e-9)


def test_a_non_finite_sensor_position_is_refused(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text('[channels]\nfit = ["ax", "ay", "az", "phi", "theta", "psi"]\n'
                 '[geometry]\naccelerometer_position = [nan, 0.0, 0.0]\n')
    with pytest.raises(ConfigError, match=r"geometry\.accelerometer_position: expected 3 finite numbers"):
        load_config(p)


def test_a_multi_run_file_reports_each_runs_fit_and_notes():
    tr = kinematic_truth(duration=180.0, rate=20.0)
    tr.attrs.pop("earth_model", None)          # no origin either: each run gets the flat-Earth note
    tr.attrs.pop("origin_lat", None)
    meas = sense(tr, load_suite("example4"), seed=1, runs=2).assign_coords(run=[101, 202])
    res = estimate(meas, example=4)
    chi = res.dataset.attrs["reduced_chi2"]
    assert len(chi) == 2 and chi[0] != chi[1] and chi.dtype == float
    assert list(res.dataset["run"].values) == [101, 202]                  # the record's labels
    assert list(res.dataset.attrs["iterations"]) == res.iterations
    assert res.success and "notes: run 101:" in res.message and "run 202:" in res.message
    assert res.dataset.attrs["notes"].startswith("run 101: ")


def test_the_local_misfit_windows_fit_each_channels_rate():
    """A channel sampled every 10 s (an ATC radar) is judged over 10 of its samples, not
    over 10 s, where it never has 10; the last sample is in a window."""
    from types import SimpleNamespace

    from testbed.estimation.problem import RecordProblem

    t = np.arange(0.0, 2000.0, 1.0)
    mask = np.zeros((len(t), 2), bool)
    mask[:, 0] = True                      # 1 Hz
    mask[::10, 1] = True                   # every 10 s
    r = np.where(mask, np.random.default_rng(0).normal(size=mask.shape), 0.0)
    r[(t >= 500) & (t < 700) & mask[:, 1], 1] = 30.0     # 20 radar plots 30 sigmas off
    r[-1, 0] = 12.0                                       # the last 1 Hz sample
    pb = SimpleNamespace(t=t, mask=mask, channels=["ax", "range"])
    found = {c: (a, b) for _, c, a, b, _ in RecordProblem.local_misfit(pb, r)}
    assert set(found) == {"ax", "range"}
    assert found["range"][1] - found["range"][0] == pytest.approx(100.0) and 400 <= found["range"][0] <= 700
    assert found["ax"][1] == pytest.approx(t[-1])


def test_heading_cause_only_where_the_iteration_ran_out_and_nothing_pins_the_heading():
    """The verdict's "only the wind's variation determines the heading" cause: on an
    example-2 record whose iteration ran out, not on a stop for another reason (here the
    delay search's message), and a record that fits vn, ve is not such a record."""
    import dataclasses

    from testbed.estimation import build_problem, example_config, smack

    truth = kinematic_truth()
    meas = sense(truth, load_suite("example2"), seed=2)
    res = estimate(meas, example_config(2).with_(max_iterations=2))
    assert res.message.startswith(smack.RAN_OUT) and "only the wind's variation" in res.message
    other = dataclasses.replace(res.solution, message="not converged: the delay of tas (2.5 s) does not settle")
    ok, msg = api.verdict(res.problem, other, res.dataset.copy(), "euler")
    assert not ok and "wind's variation" not in msg
    assert res.problem.heading_seen_by_wind_only
    vel = sense(truth, load_suite("example2"), seed=2)
    for c in ("vn", "ve"):
        vel[c] = truth[c].interp(time=vel.time)
        vel[c].attrs.update(units="m s-1", sigma=0.5)
    pb = build_problem(vel, example_config(2).with_(fit=example_config(2).fit + ("vn", "ve")))
    assert not pb.heading_seen_by_wind_only


def test_a_prior_on_a_parameter_that_is_not_estimated_says_what_to_add(tmp_path):
    from testbed.estimation.config import EstimationConfigError

    p = tmp_path / "e.toml"
    p.write_text('[channels]\nfit = ["phi", "theta", "psi"]\nknown_inputs = ["wind_n", "wind_e", "wind_d"]\n'
                 '[prior]\nsigma = {psi_bias = 0.1}\n')
    with pytest.raises(EstimationConfigError, match=r"prior\.sigma\.psi_bias: psi_bias is not estimated.*"
                       r"list 'psi' in parameters\.bias"):
        load_config(p)
    p.write_text(p.read_text().replace("[prior]", '[parameters]\nbias = ["psi"]\n[prior]'))
    assert load_config(p).prior_sigma == {"psi_bias": 0.1}


@pytest.mark.parametrize("text, key", [('example = 7\n', "example"),
                                       ('[channels]\nfit = ["phi"]\nestimated = ["banana", 3]\n', r"channels\.estimated\[0\]")])
def test_an_unknown_example_or_estimated_quantity_is_refused(tmp_path, text, key):
    """Both were taken unchecked and written to the estimate file's configuration."""
    p = tmp_path / "e.toml"
    body = text if "[channels]" in text else text + '[channels]\nfit = ["phi"]\n'
    p.write_text(body)
    with pytest.raises(ConfigError, match=rf"e\.toml: {key}: expected"):
        load_config(p)


def test_measurement_sigma_of_the_estimation_file_overrides_the_files(tmp_path, flat_truth):
    """An analyst's ``[measurement_sigma]`` was silently ignored where the file has a
    ``sigma``; it is the estimation file's explicit statement, so it wins (and the
    residual records the sigma used)."""
    path = tmp_path / "s.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    ds = read_flight_data(path)
    cfg = api.example_config(4).with_(measurement_sigma={"theta": 0.01})
    res = estimate(ds, cfg)
    assert res.dataset["residual_theta"].attrs["sigma"] == pytest.approx(0.01)
    assert res.dataset["residual_phi"].attrs["sigma"] == pytest.approx(ds["phi"].attrs["sigma"])


def test_a_recorder_dropout_gets_estimate_rows_with_growing_sigmas():
    """Every channel silent for 40 s (a recorder dropout): the record has no rows there, so
    the estimate had none exactly where an investigator needs it. Rows without
    measurements are inserted at the median step (problem.fill_gaps, with a note); the
    smoother carries the state across under its forcing model, and the sigmas grow (theta
    0.0008 -> 0.02 rad, north 1.6 -> 8.7 m measured). Errors in the gap stay within 3 of
    those sigmas for attitude, position and altitude (measured max |z| 0.7-1.7; the known
    limit: the wind's random walk is too stiff for this flight's wind change over 40 s,
    |z| up to 4.7, docs/estimation.md)."""
    tr = kinematic_truth(duration=180.0, rate=20.0)
    meas = sense(tr, load_suite("example4"), seed=2)
    t = meas.time.values
    cut = meas.isel(time=np.nonzero((t < 60.0) | (t >= 100.0))[0])
    res = estimate(cut, example=4)
    assert res.success, res.message
    assert "40 row(s) without measurements inserted in 1 dropout(s)" in res.message
    e = res.dataset
    te = e.time.values
    gap = (te > 60.0) & (te < 100.0)
    assert gap.sum() == 39 and e.sizes["time"] == cut.sizes["time"] + 40
    truth = tr.interp(time=e.time)
    for q in ("theta", "psi", "north", "h"):
        sig = e[f"{q}_sigma"].values
        assert sig[gap].mean() > 3.0 * sig[~gap].mean(), q
        z = (e[q].values - truth[q].values)[gap] / sig[gap]
        assert np.abs(z).max() < 3.0, (q, np.abs(z).max())
    assert np.isnan(e["residual_theta"].values[gap]).all()
    # judged by the channels the estimate uses: an unfitted two-sample event marker in the
    # file (its own step ~100 s) must not veto the dropout (user test: 142 rows, no note)
    marked = cut.copy()
    marked["event"] = ("time", np.where(np.isin(np.arange(cut.sizes["time"]), [5, 120]), 1.0, np.nan))
    assert estimate(marked, example=4).dataset.sizes["time"] == e.sizes["time"]
    # the EKF-RTS comparison methods get no such rows (their filter crosses a long dropout
    # with an attitude uncertainty beyond +-180 deg: a barrel roll in the rows, user test)
    assert estimate(cut, example=4, method="ekf-rts").dataset.sizes["time"] == cut.sizes["time"]


def test_fill_gaps_finds_dropouts_where_every_channel_is_silent():
    """A dropout is where every channel is in one of its own (its samples more than 3 of its
    own steps apart). Filled on the record's grid: a 20 s dropout of a jittered 1 Hz record
    gets its missing grid points, and the record stays on its grid (review: filling at a
    median step knocked a jittered record off it, and its delays lost their re-indexing).
    Not dropouts: a 100 Hz channel that stops after 10 s while 1 Hz air data go on; three
    10 Hz channels 1 ms apart (a median row step of 1 ms made every 0.1 s a "gap")."""
    import xarray as xr

    from testbed.estimation.problem import _regular_grid, fill_gaps

    def record(**channels):
        t = np.unique(np.concatenate(list(channels.values())))
        return xr.Dataset({c: ("time", np.where(np.isin(t, tc), 1.0, np.nan)) for c, tc in channels.items()},
                          coords={"time": ("time", t, {"units": "s"})})

    rng = np.random.default_rng(1)
    t = np.delete(np.arange(100.0), np.arange(40, 60)) + rng.uniform(-0.2, 0.2, 80)
    out, note = fill_gaps(record(tas=t))
    assert out.sizes["time"] == 100 and np.isnan(out.tas.values[40:60]).all() and out.time.attrs["units"] == "s"
    step, grid = _regular_grid(out.time.values)
    assert step == pytest.approx(1.0, rel=1e-2) and np.array_equal(grid, np.arange(100))
    assert note.startswith("20 row(s) without measurements inserted in 1 dropout(s)")
    assert fill_gaps(record(ax=np.arange(0.0, 10.0, 0.01), tas=np.arange(0.0, 180.0, 1.0)))[1] is None
    base = np.arange(0.0, 60.0, 0.1)
    assert fill_gaps(record(phi=base, theta=base + 0.001, psi=base + 0.002))[1] is None
    # a recorder's dropout (every channel sampled at 1 Hz or faster silent for 25 s) while a
    # radar goes on every 4.7 s: a dropout (a user's FDR estimate had only the 2 radar instants)
    fdr = np.delete(np.arange(0.0, 180.0, 0.5), np.arange(170, 220))
    out, note = fill_gaps(record(az=fdr, h=fdr[::2], range=np.arange(0.3, 180.0, 4.7)))
    inside = out.time.values[(out.time.values > 85.0) & (out.time.values < 110.0)]
    assert note is not None and inside.size >= 45, inside


def test_the_valid_range_of_a_packed_variable_is_in_packed_units(tmp_path):
    """CF: a packed variable (int16 with scale_factor) states valid_range in packed units.
    Applied to the unpacked values, readings of 40,000-59,000 ft fell outside a range of
    [-500, 30000] counts and became missing (review)."""
    path = tmp_path / "p.nc"
    with netCDF4.Dataset(path, "w") as nc:
        nc.createDimension("time", 5)
        v = nc.createVariable("time", "f8", ("time",))
        v.units = "s"
        v[:] = np.arange(5.0)
        h = nc.createVariable("h", "i2", ("time",))
        h.units, h.scale_factor, h.valid_range = "ft", 2.0, np.array([-500, 30000], np.int16)
        h[:] = np.array([1000.0, 40000.0, 59000.0, 61000.0, 20000.0])      # 61000 ft: 30500 counts, invalid
    ds = read_flight_data(path)
    ft = 0.3048
    np.testing.assert_allclose(ds["h"].values[[0, 1, 2, 4]], np.array([1000.0, 40000.0, 59000.0, 20000.0]) * ft)
    assert np.isnan(ds["h"].values[3])
    # a bound of a floating type on integer packed data is in physical units (netCDF-Java,
    # the NUG): the same readings with valid_range [-500, 60000] ft as doubles
    import xarray as xr

    path2 = tmp_path / "p2.nc"
    xr.Dataset({"h": ("time", np.array([1000.0, 40000.0, 59000.0, 61000.0, 20000.0]),
                      {"units": "ft", "valid_range": np.array([-500.0, 60000.0])})},
               coords={"time": ("time", np.arange(5.0), {"units": "s"})}).to_netcdf(
        path2, encoding={"h": {"dtype": "i2", "scale_factor": 2.0, "_FillValue": np.int16(-32767)}})
    with netCDF4.Dataset(path2) as nc:      # as written: doubles on int16 data
        assert nc["h"].getncattr("valid_range").dtype == np.float64 and nc["h"].dtype == np.int16
    ds2 = read_flight_data(path2)
    np.testing.assert_allclose(ds2["h"].values[[0, 1, 2, 4]], np.array([1000.0, 40000.0, 59000.0, 20000.0]) * ft)
    assert np.isnan(ds2["h"].values[3])


def _round_earth_example2_record():
    """Example 2's channels of the analytic turn, with a site (origin_lat) and no 'gravity'."""
    tr = kinematic_truth(duration=60.0, rate=1.0, turn_deg=30.0)
    tr.attrs.pop("earth_model", None)
    tr.attrs.pop("gravity", None)
    meas = sense(tr, load_suite("example2"), seed=3)
    for a in ("gravity", "earth_model"):
        meas.attrs.pop(a, None)
    meas.attrs.update(origin_lat=37.0, origin_alt=100.0)
    meas["h"] = tr["h"].copy()               # an altitude record, not fitted by example 2
    meas["h"].attrs.update(units="m", sigma=5.0)
    return tr, meas


def test_round_earth_without_a_stated_gravity_takes_normal_gravity():
    """No 'gravity' attribute on the round Earth: a model without a height state (example 2)
    takes WGS-84 normal gravity at the record's mean altitude (its 'h' channel), else at the
    site with a note; before, 9.80665 (a user's example-2 record: tas scale factor 0.94 %
    off, 5.6 sigmas)."""
    from testbed.estimation import build_problem, example_config
    from testbed.estimation.measurement import EarthModel

    tr, meas = _round_earth_example2_record()
    site = EarthModel.at_site(np.radians(37.0), 100.0)
    pb = build_problem(meas, example_config(2))
    h_mean = float(np.nanmean(tr["h"].values))
    assert "h" in meas and pb.geometry.gravity == pytest.approx(float(site.gravity(h_mean)[0]), rel=1e-9)
    assert not any("states no 'gravity'" in n for n in pb.notes)
    pb = build_problem(meas.drop_vars("h"), example_config(2))
    assert pb.geometry.gravity == pytest.approx(float(site.gravity(0.0)[0]), rel=1e-9)
    assert any("states no 'gravity' and has no altitude 'h'" in n for n in pb.notes)
    # a stated gravity is the record's, as the contract says
    pb = build_problem(meas.assign_attrs(gravity=9.79), example_config(2))
    assert pb.geometry.gravity == 9.79


def test_known_winds_with_a_sigma_on_some_only_are_refused():
    """Some wind channels with a sigma and some without: refused, naming them (before, all
    three were then taken as exact inputs: the tas sigma fell from 0.22 to 0.094 m/s, z 2.7)."""
    _, meas = _round_earth_example2_record()
    meas["wind_d"].attrs.pop("sigma")
    with pytest.raises(FlightDataError, match=r"of the known winds, wind_n, wind_e have a sigma \(a 'sigma' attribute or \[measurement_sigma\].*and wind_d has none"):
        estimate(meas, example=2)
    for w in ("wind_n", "wind_e"):
        meas[w].attrs.pop("sigma")
    assert estimate(meas, example=2).dataset is not None       # none with a sigma: exact inputs


def test_an_unknown_earth_model_attribute_is_refused():
    _, meas = _round_earth_example2_record()
    with pytest.raises(FlightDataError, match=r"earth_model = 'spherical'; expected one of"):
        estimate(meas.assign_attrs(earth_model="spherical"), example=2)


def test_a_channel_whose_sigma_is_understated_fails_where_the_record_average_passes():
    """The record-wide 2J'/m averages the channels: one channel's sigma understated 5x (a
    user's tas, robust scale 19.4) passed at 1.88 with tas z 2.9. Per channel, a robust scale of the squared
    residuals above 16 fails; and every sigma 10x too large gets a note (0.059, no word)."""
    tr = kinematic_truth()
    for a in ("origin_lat", "origin_lon", "origin_alt"):
        tr.attrs.pop(a, None)
    meas = sense(tr, load_suite("example1"), seed=4)
    good = estimate(meas, example=1)
    assert good.success and "over the whole record" not in good.message
    bad = meas.copy(deep=True)
    # the altitude's sigma understated 5x (measured: scale 23.6, 2J'/m 2.84); where the model
    # can follow the channel's noise the residuals stay small and the forcing takes the excess
    # (tas of this record: 2J'/m 1.81, scale under 4) -- not found by this check
    bad["h"].attrs["sigma"] = meas["h"].attrs["sigma"] / 5.0
    res = estimate(bad, example=1)
    assert res.dataset.attrs["reduced_chi2"] < api.MAX_REDUCED_CHI2          # the average passes
    assert not res.success and "over the whole record the fit does not follow h" in res.message, res.message
    loose = meas.copy(deep=True)
    for c in loose.data_vars:
        if "sigma" in loose[c].attrs:
            loose[c].attrs["sigma"] = loose[c].attrs["sigma"] * 10.0
    res = estimate(loose, example=1)
    assert res.success and "the sigmas look overstated" in res.message, res.message


def test_an_unestimated_constant_error_is_found_by_its_score():
    """A 2 deg heading offset (magnetic against true) with no psi bias estimated passed as a
    success (a user's record: heading 61 sigmas off, winds 22-33). The score test of a bias
    per channel (smack.bias_score) finds it and gives its size; a clean record has none.
    Measured on this record: score 23, bias 1.96 deg, psi moved by 27 sigmas; with theta
    nearly absent (a review) the bias is less well determined (1.3 sample sigmas), still found."""
    tr = kinematic_truth()
    for a in ("origin_lat", "origin_lon", "origin_alt"):
        tr.attrs.pop(a, None)
    meas = sense(tr, load_suite("example1"), seed=4)
    good = estimate(meas, example=1)
    assert good.success and "unestimated constant error" not in good.message, good.message
    assert good.dataset.attrs["bias_score"].startswith("largest score of a determined unestimated bias")
    quat = estimate(meas, example=1, attitude="quaternion")
    assert quat.dataset.attrs["bias_score"].startswith("largest score of a determined unestimated bias")
    bad = meas.copy(deep=True)
    bad["psi"] = bad["psi"] + np.radians(2.0)
    bad["psi"].attrs.update(meas["psi"].attrs)
    res = estimate(bad, example=1)
    assert not res.success and "unestimated constant error: a bias of psi" in res.message, res.message
    shown = float(res.message.split("a bias of psi ")[1].split(" deg")[0])
    assert shown == pytest.approx(2.0, abs=0.15)                # the bias's own sigma is ~0.09 deg
    # estimated, the bias comes back and the verdict passes
    fixed = estimate(bad, res.config.with_(bias=("psi",)))
    assert fixed.success, fixed.message
    assert float(np.degrees(fixed.dataset["psi_bias"])) == pytest.approx(2.0, abs=0.15)
    # the quaternion model's test only notes it (its clean-data scores run closer to the limit);
    # its psi bias is the channel's alone, not the model's heading-reference bias (score 7.9)
    quat = estimate(bad, example=1, attitude="quaternion")
    assert quat.success and "unestimated constant error: a bias of" in quat.message, quat.message
    # theta nearly absent: the psi bias is determined to only ~1.3 sample sigmas, still named
    sparse = bad.copy(deep=True)
    theta = sparse["theta"].values.copy()
    theta[np.r_[:5, 8:theta.size]] = np.nan
    sparse["theta"] = ("time", theta, sparse["theta"].attrs)
    res = estimate(sparse, example=1)
    assert not res.success and "a bias of psi" in res.message, res.message


@pytest.mark.parametrize("example", [1, 2, 5])
def test_the_bias_score_from_the_kept_filter_is_the_full_augmented_sweeps(example):
    """smack.bias_score with the solver's kept backward filter computes only the biases' rows
    (smack._bias_rows); at the same linearization it must give the full augmented sweep's
    statistics to rounding (measured: equal to 7-9 digits, 1e-9 of a sigma)."""
    from testbed.estimation import smack

    meas = sense(kinematic_truth(), load_suite(f"example{example}"), seed=3)
    res = estimate(meas, example=example)
    pb, sol = res.problem, res.solution
    disc, inv = smack._intervals(pb)
    _, _, ck, _ = smack._backward_checkpoints(pb, sol.X, sol.d, disc, inv)   # the filter at sol.X itself
    lin = pb.linearize(sol.X)
    cand = [c for c in pb.channels if f"{c}_bias" not in pb.names]
    full = smack.bias_score(pb, sol.X, sol.d, cand, lin=lin)
    rows = smack.bias_score(pb, sol.X, sol.d, cand, lin=lin, backward=ck["info"])
    assert [e["channel"] for e in rows] == [e["channel"] for e in full] and len(full) >= 6
    for a, b in zip(full, rows):
        assert b["z"] == pytest.approx(a["z"], rel=1e-7, abs=1e-6)      # in sigmas
        assert b["bias_sigmas"] == pytest.approx(a["bias_sigmas"], rel=1e-7, abs=1e-6)
        assert b["shift"] == pytest.approx(a["shift"], rel=1e-6, abs=1e-6) and b["state"] == a["state"]


def test_a_bias_score_that_explains_little_of_the_misfit_is_only_a_note(monkeypatch):
    """A score test is only as good as the model: on the MD-11 turbulence turn at 10-20 Hz az
    and tas "biases" scored 6-9.6 while explaining 0.3 % of J' above a consistent fit's, and
    estimating them made the estimate worse (review). A failure needs a share of at least
    BIAS_SHARE_FAIL; below it the finding is a note that says why."""
    from testbed.estimation import smack

    tr = kinematic_truth(duration=60.0, rate=1.0, turn_deg=30.0)
    for a in ("origin_lat", "origin_lon", "origin_alt"):
        tr.attrs.pop(a, None)
    res = estimate(sense(tr, load_suite("example1"), seed=2), example=1)
    pb, sol = res.problem, res.solution
    m = int(np.count_nonzero(pb.mask))
    fake = [{"channel": "tas", "z": 8.0, "bias_sigmas": 4.0, "shift": 10.0, "state": "wind_n"}]
    monkeypatch.setattr(smack, "bias_score", lambda *a, **k: [dict(e) for e in fake])
    resid = pb.whitened_residuals(sol)
    monkeypatch.setattr(api, "_score_outside_worst_window", lambda problem, r, e: e["z"])
    # J' far above a consistent fit's: the bias's fall of 32 is a sliver of it
    sol.cost_history = list(sol.cost_history) + [0.5 * m + 32.0 / 0.003]
    fail, note = api._bias_score_verdict(pb, sol, "euler", resid)
    assert fail is None and "would explain under 5 % of the misfit" in note, note
    # J' about a consistent fit's plus the bias's own fall: it is the misfit, and fails
    sol.cost_history[-1] = 0.5 * m + 40.0
    fail, note = api._bias_score_verdict(pb, sol, "euler", resid)
    assert note is None and "unestimated constant error: a bias of tas" in fail, fail


def test_sigma_messages_name_the_source_and_the_file_units(tmp_path, flat_truth):
    """A sigma for a channel the fit does not use is a typo (it weighs nothing): refused,
    naming the key. A zero sigma is reported in the file's own unit, and on a known wind the
    message says how to make it an exact input."""
    from testbed.estimation import EstimationConfig, build_problem
    from testbed.estimation.config import config_from_dict

    with pytest.raises(ConfigError, match=r"e\.toml: measurement_sigma\.beta: 'beta' is neither fitted nor a known "
                                          r"input, so its sigma would weigh nothing"):
        config_from_dict({"channels": {"fit": ["phi", "tas"]}, "measurement_sigma": {"beta": 0.1}}, "e.toml")
    config_from_dict({"channels": {"fit": ["phi"], "known_inputs": ["wind_n", "wind_e", "wind_d"]},
                      "measurement_sigma": {"wind_n": 0.5, "wind_e": 0.5, "wind_d": 0.5}}, "e.toml")
    ds = flat_truth[["phi", "theta", "psi", "range", "bearing", "h", "wind_n", "wind_e", "wind_d"]].copy()
    for c in ("phi", "theta", "psi", "range", "bearing", "h"):
        ds[c].attrs["sigma"] = 0.01
    ds["theta"] = ds["theta"] * 180 / np.pi
    ds["theta"].attrs.update(units="deg", sigma=0.0)
    cfg = EstimationConfig(fit=("phi", "theta", "psi", "range", "bearing", "h"), known_inputs=("wind_n", "wind_e", "wind_d"))
    with pytest.raises(FlightDataError, match=r"rec: variable 'theta' has sigma 0\.0 deg \(0 rad\); expected a positive "
                                              r"number \(sigma 0 says the record has no error"):
        build_problem(ds, cfg, "rec")
    ds["theta"].attrs["sigma"] = 0.1
    for w in ("wind_n", "wind_e", "wind_d"):
        ds[w].attrs["sigma"] = 0.0
    with pytest.raises(FlightDataError, match=r"variable 'wind_n' has sigma 0\.0 m s-1; expected a positive number "
                                              r"\(a known wind without noise is an exact input: remove its 'sigma'"):
        build_problem(ds, cfg, "rec")


def test_a_negative_file_sigma_and_samples_outside_the_valid_range_are_reported(tmp_path, flat_truth):
    """A negative sigma is named in the file's own unit (not "-0.00523599 rad" for -0.3 deg);
    samples a valid range takes out are counted in the estimate's notes (a range too tight
    for the flight drops data without a word otherwise)."""
    from testbed.estimation import EstimationConfig, build_problem

    ds = flat_truth[["phi", "theta", "psi", "range", "bearing", "h", "wind_n", "wind_e", "wind_d"]].copy()
    for c in ("phi", "theta", "psi", "range", "bearing", "h"):
        ds[c].attrs["sigma"] = 0.01
    ds["psi"] = np.degrees(ds["psi"])
    ds["psi"].attrs.update(units="degree", sigma=-0.3)
    path = tmp_path / "neg.nc"
    ds.to_netcdf(path)
    with pytest.raises(FlightDataError, match=r"neg\.nc: variable 'psi' has sigma -0\.3 degree; expected a positive"):
        read_flight_data(path)
    ds["psi"].attrs.update(sigma=0.3, valid_max=float(np.nanmax(ds["psi"].values)) - 1.0)
    ds.to_netcdf(path)
    n_out = int(np.count_nonzero(ds["psi"].values > ds["psi"].attrs["valid_max"]))
    assert n_out > 0
    cfg = EstimationConfig(fit=("phi", "theta", "psi", "range", "bearing", "h"), known_inputs=("wind_n", "wind_e", "wind_d"))
    for meas in (read_flight_data(path), ds):           # read from the file, or built in memory
        notes = build_problem(meas, cfg, "rec").notes
        assert any(f"taken as missing: {n_out} of psi" in n for n in notes), notes


def test_messages_of_a_run_away_pitch_and_of_an_option_override(flat_truth):
    """A pitch beyond 180 deg on a flight whose measured pitch stays small is a diverged
    estimate, not the Euler model's singularity (a user was told to use the quaternion model
    for a 4-deg flight); a value that came from --method is named as such when refused."""
    from testbed.estimation import EstimationConfig, build_problem
    from testbed.estimation.api import euler_singularity, resolve_config
    from testbed.estimation.init import initial_guess

    ds = flat_truth[["phi", "theta", "psi", "range", "bearing", "h", "wind_n", "wind_e", "wind_d"]].copy()
    for c in ("phi", "theta", "psi", "range", "bearing", "h"):
        ds[c].attrs["sigma"] = 0.01
    pb = build_problem(ds, EstimationConfig(fit=("phi", "theta", "psi", "range", "bearing", "h"),
                                            known_inputs=("wind_n", "wind_e", "wind_d")), "rec")
    X = initial_guess(pb)[2].copy()
    check = euler_singularity(pb)
    assert check(X) is None
    X[50, pb.names.index("theta")] = 4.0e4
    msg = check(X)
    assert msg.startswith("not converged: the solution diverged") and "quaternion" not in msg
    X[50, pb.names.index("theta")] = np.radians(89.0)
    assert "singular" in check(X) and "--attitude quaternion" in check(X)
    cfg = resolve_config(api.example_config(1), method="ekf-rts", attitude="quaternion")
    assert cfg.source == "--example 1 with --attitude quaternion with --method ekf-rts"
    assert resolve_config(api.example_config(1), method="smack").source == "--example 1"


def test_a_sigma_beyond_any_physical_value_is_not_determined():
    """An FDR record without position had wind_n at 1.3e15 m/s in --check's "rank 19/19,
    condition 278" (the Jacobi scaling hides a state with almost no information): such a
    state is named as not determined, whatever the rank."""
    from testbed.estimation import smack

    assert smack._state_kind("psi") == "angle" and smack._state_kind("theta_dot") == "angular_rate"
    assert smack._state_kind("north_ddot") == "acceleration" and smack._state_kind("wind_e") == "wind"
    assert smack._state_kind("wind_from_bias") == "angle" and smack._state_kind("wind_speed_scale_factor") == "scale_factor"
    assert smack._state_kind("rot_z") == "angle" and smack._state_kind("q_dot") == "angular_acceleration"
    assert smack._state_kind("alpha_bias") == "angle" and smack._state_kind("tas_scale_factor") == "scale_factor"
    assert smack._state_kind("range_bias") == "length" and smack._state_kind("qw") is None
    # review: a 165 m/s wind sigma (wind_n 833 m/s off, "converged") is no wind knowledge either
    assert smack.implausible_sigmas(np.diag([1.0, 1.0 / 165.0 ** 2]), ["psi", "wind_e"])[0][0] == "wind_e"
    names = ["psi", "wind_n", "north_dot"]
    A = np.diag([1e4, 1e-30, 1.0])          # wind_n: sigma 1e15 m/s; the others fine
    assert [nm for nm, _ in smack.implausible_sigmas(A, names)] == ["wind_n"]
    assert any("wind_n (1-sigma 1e+15" in d for d in smack.undetermined_descriptions(A, names))
    assert smack.implausible_sigmas(np.diag([1e4, 1e-2, 1.0]), names) == []


def test_a_sparse_track_without_accelerometers_gets_the_forcing_note(flat_truth):
    """Where a sparse radar (every 4.7 s) alone fixes the horizontal track, the default
    position weights decide the velocities (a C172: errors 3x their sigmas, "converged"):
    said in a note; not with accelerometers, a 1 Hz track or weights the analyst chose."""
    from testbed.estimation import EstimationConfig, build_problem

    ds = flat_truth[["phi", "theta", "psi", "range", "bearing", "h", "ax", "ay", "az", "wind_n", "wind_e", "wind_d"]].copy()
    for c in ("phi", "theta", "psi", "range", "bearing", "h", "ax", "ay", "az"):
        ds[c].attrs["sigma"] = 0.01
    radar = np.zeros(ds.sizes["time"], bool)
    radar[::94] = True                                   # every 4.7 s of the 20 Hz record
    for c in ("range", "bearing"):
        ds[c] = ds[c].where(radar).assign_attrs(ds[c].attrs)
    winds = ("wind_n", "wind_e", "wind_d")
    cfg = EstimationConfig(fit=("phi", "theta", "psi", "range", "bearing", "h", "az"), known_inputs=winds)
    assert any("sampled every 4.7 s" in n for n in build_problem(ds, cfg, "rec").notes)
    for quiet in (cfg.with_(fit=cfg.fit + ("ax", "ay")), cfg.with_(forcing={**cfg.forcing, "north": 0.3, "east": 0.3})):
        assert not any("forcing weights" in n for n in build_problem(ds, quiet, "rec").notes)
    dense = ds.copy()
    for c in ("range", "bearing"):
        dense[c] = flat_truth[c].assign_attrs(ds[c].attrs)
    assert not any("forcing weights" in n for n in build_problem(dense, cfg, "rec").notes)


def test_recorded_quantization_enters_the_weights(flat_truth):
    """A Mode C altitude in 100-ft steps over 10-ft noise: the file's ``sigma`` is the white
    noise the sensor models applied (3.05 m), the error 9.3 m. Weighted by the noise alone the
    estimate's h was 2.8 sigmas off (RMS) and "converged"; the recorded step now adds
    step^2/12 of variance, with a note, unless the estimation file states the sigma itself."""
    meas = sense(flat_truth, load_suite("example4"), seed=3)
    step = 100 * 0.3048
    meas["h"] = ("time", np.round(meas["h"].values / step) * step,
                 dict(meas["h"].attrs, sigma=3.048, sensor_quantization=step))
    pb = build_problem(meas, example_config(4))
    j = pb.channels.index("h")
    assert pb.sigma[j] == pytest.approx(np.hypot(3.048, step / np.sqrt(12.0)))
    assert any("h 3.05 -> 9.31 m (step 30.5)" in n for n in pb.notes)
    stated = example_config(4).with_(measurement_sigma={"h": 5.0})
    pb = build_problem(meas, stated)
    assert pb.sigma[pb.channels.index("h")] == 5.0 and not any("quantization" in n for n in pb.notes)


def test_a_state_undetermined_at_the_solution_is_named(flat_truth):
    """SMACK asked whether the data determine every state only at its first nominal; an alpha
    scale factor with estimated winds (a helper's JSBSim record) was determined there (1-sigma
    0.02) and converged to 317 +- 354 with the vertical wind taking up the air-relative motion,
    "converged". The information at the solution is asked too: here a solution's information
    with the scale factor's row made weak (as at that solution) names it."""
    meas = sense(flat_truth, load_suite("example1"), seed=5)
    res = estimate(meas, example_config(1).with_(scale_factor=("alpha",)))
    assert res.success and api._undetermined_directions(res.problem, res.solution, "euler") == []
    Y, M, S, K = res.solution.backward_info
    j = res.problem.names.index("alpha_scale_factor")
    weak = M.copy()
    weak[0, j, :] *= 1e-7
    weak[0, :, j] *= 1e-7
    res.solution.backward_info = (Y, weak, S, K)
    found = api._undetermined_directions(res.problem, res.solution, "euler")
    assert len(found) == 1 and found[0].startswith("alpha_scale_factor (1-sigma") and "at the solution" in found[0]


def test_a_misfit_blames_the_euler_model_only_near_the_vertical(flat_truth):
    """A 60-deg bank at 5 deg pitch, its 2J'/m high because the forcing was too stiff, was told
    "near the vertical, use --attitude quaternion": the attitude model is named first only where
    the measured pitch comes within 30 deg of the vertical."""
    pb = build_problem(sense(flat_truth, load_suite("example4"), seed=1), example_config(4))
    m = int(np.count_nonzero(pb.mask))
    _, msg = api.goodness_of_fit(pb, 10.0 * m)
    assert "Q) too stiff" in msg and "--attitude quaternion" not in msg
    pb.z[:, pb.channels.index("theta")] = np.radians(75.0)
    _, msg = api.goodness_of_fit(pb, 10.0 * m)
    assert "the Euler model near the vertical (measured pitch up to 75 deg: use --attitude quaternion)" in msg


def test_the_front_door_refuses_arguments_it_would_have_misread(flat_truth):
    """A path for meas raised "'str' object has no attribute 'encoding'"; a number for the
    config a pathlib TypeError; example=5.7 ran as 5 and True as 1; attitude='quat' named the
    Euler model's builder. A dict of an estimation file's tables is a config."""
    meas = sense(flat_truth, load_suite("example4"), seed=1)
    with pytest.raises(TypeError, match="meas must be an xarray.Dataset .*read_flight_data"):
        estimate("meas.nc", example=4)
    with pytest.raises(ConfigError, match=r"config: expected an estimation file's path, an EstimationConfig or a dict"):
        estimate(meas, 5)
    for bad in (5.7, True, 6):
        with pytest.raises(ConfigError, match=rf"example: expected a paper example 1\.\.5, got {bad!r}"):
            estimate(meas, example=bad)
    with pytest.raises(ConfigError, match=r"attitude: expected one of \['euler', 'quaternion'\], got 'quat'"):
        estimate(meas, example=4, attitude="quat")
    res = estimate(meas, {"channels": {"fit": list(example_config(4).fit),
                                       "known_inputs": ["wind_n", "wind_e", "wind_d"]}})
    assert res.success


def test_a_variable_the_estimate_does_not_use_is_ignored(flat_truth):
    """An unfitted tas without units refused an example-4 record once the contract's checks ran
    at the front door; only what the estimate reads is checked."""
    meas = sense(flat_truth, load_suite("example4"), seed=2)
    meas["tas"] = ("time", flat_truth["tas"].interp(time=meas["time"]).values, {"sigma": 0.5})   # no units
    assert estimate(meas, example=4).success
    with pytest.raises(FlightDataError, match="variable 'tas' has no 'units' attribute"):
        estimate(meas, example_config(4).with_(fit=example_config(4).fit + ("tas",)))


def test_check_of_a_multi_run_file_says_it_is_run_0():
    """--check of a file with K realizations returned run 0's report without saying so (and
    computed all K); it checks run 0 and says that it is, and why that stands for all."""
    tr = kinematic_truth(duration=180.0, rate=20.0)
    meas = sense(tr, load_suite("example4"), seed=1, runs=3)
    rep = estimate(meas, example=4, check_only=True)
    assert rep.message.startswith("run 0 of 3 (the runs share the record's channels and instants")


@pytest.mark.parametrize("channel,attitude", [("alpha", "euler"), ("h", "euler"), ("psi", "euler"),
                                              ("alpha", "quaternion")])
def test_a_frozen_channel_fails_the_estimate_by_name(channel, attitude):
    """A channel stuck at one value for the last 60 s "converged" (a user's logger: alpha at
    2.0 deg, wind_d 6.8 sigmas off, no note at all); it now fails, naming it. The same values
    declared as a recorder's resolution (sensor_quantization) are data, not a fault."""
    meas = sense(kinematic_truth(), load_suite("example1"), seed=2)
    v = meas[channel].values.copy()
    v[120:] = v[120]
    stuck = meas.copy(deep=True)
    stuck[channel] = ("time", v, dict(meas[channel].attrs))
    res = estimate(stuck, example=1, attitude=attitude)
    assert not res.success and res.message.startswith(f"frozen data: {channel} repeats one value"), res.message
    assert "over 60 samples" in res.message or "over 61 samples" in res.message
    assert estimate(meas, example=1, attitude=attitude).success     # the record before it froze
    declared = stuck.copy(deep=True)
    declared[channel].attrs["sensor_quantization"] = 1e-6
    msg = estimate(declared, example=1, attitude=attitude).message
    if channel == "psi":
        # a step of 1e-6 rad does not explain a heading held through the turn: the fit of the
        # other channels leaves it by degrees (the quantized channels' check, api._stuck_quantized)
        assert "frozen data: psi repeats one value" in msg and "stuck sensor on a quantized record" in msg
    else:
        # declared a recorder's resolution, the repeats are data where the fit stays near them
        assert "frozen" not in msg
    if channel == "alpha" and attitude == "euler":
        # an FDR's alpha in 0.35 deg steps (sigma 0.1 deg) repeats by rounding: not frozen
        fdr = meas.copy(deep=True)
        step = np.radians(0.35)
        fdr["alpha"] = ("time", np.round(meas["alpha"].values / step) * step, dict(meas["alpha"].attrs))
        assert "frozen" not in estimate(fdr, example=1).message


def test_instants_written_twice_are_refused_by_name():
    """Clocks merged by np.unique left a step of 4e-15 s: a LinAlgError in the initial guess."""
    meas = sense(kinematic_truth(), load_suite("example1"), seed=2)
    t = meas["time"].values.astype(float).copy()
    t[50] = t[49] + 4e-15
    bad = meas.assign_coords(time=("time", t, dict(meas["time"].attrs)))
    with pytest.raises(FlightDataError, match=r"'time': samples [0-9.]+e-15 s apart at index 50 \(t = 49 s\).*merge the samples"):
        estimate(bad, example=1)


def test_a_heading_prior_is_taken_on_the_records_branch():
    """A heading prior of -1 deg on a record logged 0..360 cost J' its 2 pi offset (J' 18821
    against 2636) and failed the fit; a prior on another branch than either logging now gives
    the same estimate for both."""
    meas = sense(kinematic_truth(), load_suite("example1"), seed=2)
    psi = meas["psi"].values
    cfg = example_config(1)
    cfg = cfg.with_(prior_sigma={"psi": np.radians(20.0)}, prior_mean={"psi": float(np.angle(np.exp(1j * psi[0]))) - 2 * np.pi})
    results = []
    for wrapped in (np.angle(np.exp(1j * psi)), np.mod(psi, 2 * np.pi)):
        m = meas.copy(deep=True)
        m["psi"] = ("time", wrapped, dict(meas["psi"].attrs))
        res = estimate(m, cfg)
        assert res.success, res.message
        results.append(res.cost_history[-1])
    assert results[1] == pytest.approx(results[0], rel=1e-6)


def test_sigmas_written_in_degrees_are_noted_as_overstated():
    """[measurement_sigma] angles of 0.1 meant as degrees are read as 0.1 rad (57x): it
    "converged" with no note, phi 0.89 deg off RMS against 0.04. The residuals' scale names
    them (the shipped maneuvers' least is 0.05; here 1e-3-2e-2); a clean estimate has no such note."""
    meas = sense(kinematic_truth(), load_suite("example1"), seed=2)
    res = estimate(meas, example_config(1).with_(measurement_sigma={"phi": 0.1, "theta": 0.1, "psi": 0.1}))
    assert "the residuals of phi" in res.message and "theta" in res.message and "overstated" in res.message
    assert "overstated" not in estimate(meas, example=1).message


def test_a_missing_channel_is_named_with_what_the_file_holds():
    meas = sense(kinematic_truth(), load_suite("example1"), seed=2).drop_vars("beta")
    with pytest.raises(FlightDataError, match=r"'beta' is missing.*the file has: \['alpha'.*'theta'\]"):
        estimate(meas, example=1)
    nosig = sense(kinematic_truth(), load_suite("example1"), seed=2)
    del nosig["tas"].attrs["sigma"]
    with pytest.raises(FlightDataError, match=r"no 'sigma' attribute.*--config EST.toml"):
        estimate(nosig, example=1)


def test_an_az_of_plus_one_g_is_asked_about_its_sign():
    meas = sense(kinematic_truth(), load_suite("example1"), seed=2)
    flipped = meas.copy(deep=True)
    flipped["az"] = ("time", -meas["az"].values, dict(meas["az"].attrs))
    res = estimate(flipped, example=1)
    assert not res.success and "is its sign flipped?" in res.message
    assert "sign flipped" not in estimate(meas, example=1).message


def test_a_loggers_no_sample_value_is_named():
    """A raw -9999 in tas (no _FillValue declared) ended as a bare Gauss-Newton failure."""
    meas = sense(kinematic_truth(), load_suite("example1"), seed=2)
    bad = meas.copy(deep=True)
    v = bad["tas"].values.copy()
    v[50:53] = -9999.0
    bad["tas"] = ("time", v, dict(meas["tas"].attrs))
    res = estimate(bad, example=1)
    assert not res.success and "tas holds -9999 in 3 sample(s): a logger's no-sample value" in res.message


# ---------------------------------------------------------------------------- audit of 2026-12-15
def _example3(seed=1):
    return sense(kinematic_truth(duration=130.0, rate=20.0, turn_deg=90.0), load_suite("example3"), seed=seed)


def test_a_quantized_channel_without_noise_is_weighted_by_its_step():
    """sigma 0 with a recording step (a noiseless Mode C altitude) was refused; the step's
    step / sqrt(12) is its weight. Without a step, sigma 0 says how to give one."""
    meas = _example3()
    step = 30.48
    meas["h"] = np.round(meas["h"] / step) * step
    meas["h"].attrs.update(units="m", sigma=0.0, sensor_quantization=step)
    pb = build_problem(meas, example_config(3))
    assert pb.sigma[pb.channels.index("h")] == pytest.approx(step / np.sqrt(12.0))
    meas["h"].attrs.pop("sensor_quantization")
    with pytest.raises(FlightDataError, match=r"'h' has sigma 0\.0 m; expected a positive number \(sigma 0 says "
                                              r"the record has no error.*\[measurement_sigma\] h"):
        build_problem(meas, example_config(3))


def test_a_python_config_takes_numpy_values_and_tuples():
    """np.array of names, np.float32 weights, np.int64 limits and tuples were refused
    ("expected an array, got array([...])")."""
    from testbed.estimation.config import config_from_dict

    cfg = config_from_dict({"channels": {"fit": np.array(["range", "bearing", "h"]),
                                         "known_inputs": ("wind_n", "wind_e", "wind_d")},
                            "forcing": {"phi": np.float32(1e-6)},
                            "geometry": {"air_data_position": np.array([1.0, 0.0, 0.0])},
                            "stopping": {"max_iterations": np.int64(50)}})
    assert cfg.fit == ("range", "bearing", "h") and cfg.max_iterations == 50
    assert cfg.forcing["phi"] == pytest.approx(1e-6) and cfg.air_data_position == (1.0, 0.0, 0.0)


def test_a_method_registered_in_methods_is_accepted_by_a_config(monkeypatch):
    from testbed.estimation.config import EstimationConfigError, config_from_dict

    monkeypatch.setitem(api.METHODS, "mine", api.METHODS["smack"])
    assert config_from_dict({"method": "mine", "channels": {"fit": ["h"]}}).method == "mine"
    with pytest.raises(EstimationConfigError, match="method"):
        config_from_dict({"method": "yours", "channels": {"fit": ["h"]}})


def test_parameters_of_unfitted_channels_are_refused_plainly():
    from testbed.estimation.config import EstimationConfigError, config_from_dict

    with pytest.raises(EstimationConfigError, match=r"parameters\.bias\[0\]: 'alpha' is not in channels\.fit"):
        config_from_dict({"channels": {"fit": ["h"]}, "parameters": {"bias": ["alpha"]}})


def test_the_estimation_file_example_in_the_docs_is_a_valid_file():
    """docs/estimation.md points to config.py's docstring for the format: it must load."""
    import re
    import tomllib

    from testbed.estimation import config as config_module
    from testbed.estimation.config import config_from_dict

    block = config_module.__doc__.split("::", 1)[1].split("All values SI.")[0]
    text = "\n".join(line[4:] for line in block.splitlines())
    text = re.sub(r"#[^\n\"]*$", "", text, flags=re.M)
    cfg = config_from_dict(tomllib.loads(text), "config.py docstring")
    assert cfg.bias == ("alpha", "beta") and cfg.scale_factor == ("tas",)


def test_a_sentinel_in_the_files_own_units_is_noted(tmp_path):
    """-9999 ft is -3047.75 m once read: the note looked only at SI values."""
    from testbed.io import write_flight_data

    meas = _example3()
    h = meas["h"].values / 0.3048
    h[[10, 20, 30]] = -9999.0
    meas["h"] = ("time", h, {"units": "ft", "sigma": float(meas["h"].attrs["sigma"]) / 0.3048})
    path = write_flight_data(meas, tmp_path / "m.nc")
    res = estimate(read_flight_data(path), example=3)
    assert "h holds -9999 in 3 sample(s)" in res.message
    # the unit it was read from is not the unit of a file written from it (its values are SI):
    # a -9999 m there would have been read back as -9999 ft's worth
    again = read_flight_data(write_flight_data(read_flight_data(path), tmp_path / "si.nc"))
    assert "units_in_file" not in again["h"].attrs and "units_in_file" in read_flight_data(path)["h"].attrs


def test_multi_run_attributes_are_per_run():
    """Run 0's heading profile sigma (22.4 deg) stood for runs whose own were 15.5 and 15.2."""
    meas = sense(kinematic_truth(), load_suite("example2"), seed=7, runs=2)
    res = estimate(meas, example=2)
    single = [estimate(meas.isel(run=i), example=2).dataset.attrs for i in range(2)]
    got = res.dataset.attrs["heading_profile_sigma_deg"]
    assert np.shape(got) == (2,)
    np.testing.assert_allclose(got, [a["heading_profile_sigma_deg"] for a in single], rtol=1e-9)
    assert res.dataset.attrs["method"] == "smack"       # the same in every run: kept as it is


def test_the_estimate_keeps_the_position_reference_and_standard_names():
    meas = _example3()
    meas.attrs.update(origin_lat=37.4, origin_lon=-122.1, origin_alt=10.0)
    ds = estimate(meas, example=3).dataset
    assert (ds.attrs["origin_lat"], ds.attrs["origin_lon"], ds.attrs["origin_alt"]) == (37.4, -122.1, 10.0)
    assert ds["phi"].attrs["standard_name"] == "platform_roll"


def test_the_quaternion_result_reports_its_solve_time():
    res = estimate(_example3(), example=3, attitude="quaternion")
    assert 0 < res.extra["solve_time_s"] <= res.wall_time_s
    chk = estimate(_example3(), example=3, check_only=True)
    assert chk.wall_time_s > 0


def test_a_stuck_quantized_channel_fails_where_a_steady_one_does_not():
    """Quantized channels repeat by rounding, so their repeats are judged against the fit: a
    stuck FDR alpha or altimeter "converged" with the alpha bias and the winds 3 sigmas off, or
    h 25 sigmas off. Here (the default flight, example 4's channels with the air data) alpha on
    0.1-deg steps with 0.1 deg of noise, stuck over the climb onset, fails; the same record
    unstuck passes."""
    from testbed.sim.fly import fly_cached

    truth = fly_cached()
    meas = sense(truth, load_suite("example4"), seed=2)
    air = sense(truth, load_suite("example1"), seed=2)
    step = np.radians(0.1)
    for c in ("tas", "beta"):
        meas[c] = air[c]
    alpha = np.round(air["alpha"].values / step) * step
    meas["alpha"] = ("time", alpha, {"units": "rad", "sigma": float(np.radians(0.1)), "sensor_quantization": step})
    cfg = example_config(4)
    cfg = cfg.with_(fit=cfg.fit + ("tas", "alpha", "beta"))      # example 4's channels and the air data
    ok = estimate(meas, cfg)
    assert ok.success, ok.message
    stuck = alpha.copy()
    t = meas.time.values
    w = (t >= 10.0) & (t <= 30.0)
    stuck[w] = stuck[np.argmax(w)]
    meas["alpha"] = ("time", stuck, meas["alpha"].attrs)
    bad = estimate(meas, cfg)
    assert not bad.success and "alpha repeats one value" in bad.message and "stuck sensor on a quantized" in bad.message
    # held over steady flight (60-80 s: alpha moves 0.03 deg) it is within a step of the fit: passes
    steady = alpha.copy()
    w = (t >= 60.0) & (t <= 80.0)
    steady[w] = steady[np.argmax(w)]
    meas["alpha"] = ("time", steady, meas["alpha"].attrs)
    assert estimate(meas, cfg).success
