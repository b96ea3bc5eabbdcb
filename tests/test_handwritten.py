"""`estimate` accepts a file written by hand from real data: plain netCDF4, the units people
use (degree, kt, ft, g), jittered sample instants, gaps, a radar that reports every 10 s,
and none of the testbed's own attributes."""
import netCDF4
import numpy as np
import pytest

from testbed.cli import main as cli_main
from testbed.io import read_flight_data
from testbed.metrics import table2
from testbed.synthetic import kinematic_truth
from testbed.units import FOOT, KNOT

G = 9.80665


def _write(path, truth, rng):
    t = np.arange(0.0, 120.0, 1.0) + rng.uniform(-0.2, 0.2, 120)
    t[0] = 0.0
    tr = truth.interp(time=t)
    n = len(t)
    with netCDF4.Dataset(path, "w") as nc:
        nc.Conventions = "CF-1.8"
        nc.title = "record typed in from a flight recorder and an ATC radar"
        nc.createDimension("time", n)
        v = nc.createVariable("time", "f8", ("time",))
        v.units = "s"
        v[:] = t

        def put(name, values, units, sigma):
            x = nc.createVariable(name, "f8", ("time",), fill_value=np.nan)
            x.units, x.sigma = units, sigma
            x[:] = values

        deg = np.degrees
        phi = deg(tr["phi"].values) + rng.normal(0, 0.1, n)
        phi[rng.random(n) < 0.05] = np.nan  # recorder dropouts
        put("phi", phi, "degree", 0.1)
        put("theta", deg(tr["theta"].values) + rng.normal(0, 0.1, n), "degree", 0.1)
        put("psi", deg(tr["psi"].values) + rng.normal(0, 0.1, n), "degree", 0.1)
        every10 = np.zeros(n, bool)
        every10[::10] = True
        rng_ft = np.where(every10, tr["range"].values / FOOT + rng.normal(0, 30, n), np.nan)
        put("range", rng_ft, "ft", 30.0)
        put("bearing", np.where(every10, deg(tr["bearing"].values) + rng.normal(0, 0.05, n), np.nan), "deg", 0.05)
        put("h", tr["h"].values / FOOT + rng.normal(0, 10, n), "ft", 10.0)
        for c in ("wind_n", "wind_e", "wind_d"):
            put(c, tr[c].values / KNOT + rng.normal(0, 1.0, n), "kt", 1.0)
        for c in ("ax", "ay", "az"):
            put(c, tr[c].values / G + rng.normal(0, 0.01, n), "g", 0.01)


@pytest.fixture(scope="module")
def flat_truth():
    tr = kinematic_truth(duration=130.0, rate=20.0, turn_deg=90.0)
    for a in ("origin_lat", "origin_lon", "origin_alt"):  # analytic, flat: no Earth terms
        tr.attrs.pop(a, None)
    return tr


def test_hand_written_record_is_read_in_si(tmp_path, flat_truth):
    path = tmp_path / "hand.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    ds = read_flight_data(path)
    assert ds["range"].attrs["units"] == "m" and ds["ax"].attrs["units"] == "m s-2"
    assert ds["range"].attrs["sigma"] == pytest.approx(30 * FOOT)
    assert ds["wind_n"].attrs["sigma"] == pytest.approx(KNOT)
    assert np.isnan(ds["range"].values).sum() == 120 - 12


def test_hand_written_record_is_estimated(tmp_path, flat_truth):
    path = tmp_path / "hand.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    out = tmp_path / "est.nc"
    assert cli_main(["estimate", str(path), "--example", "4", "-o", str(out)]) == 0
    est = read_flight_data(out, kind="estimate")
    errors = table2(est, flat_truth, 4)
    # air data from Euler angles + a 0.1 Hz radar + accelerations + 1 kt measured winds:
    # over seeds 5-7 the deviations were tas 0.64-0.91 kt (the wind noise is the floor),
    # alpha 0.06-0.08 deg, beta 0.08-0.12 deg; the bounds are about twice those
    assert abs(errors["tas"][0]) < 0.8 and errors["tas"][1] < 1.5
    assert errors["alpha"][1] < 0.2 and errors["beta"][1] < 0.25


def test_hand_written_record_with_a_wrong_unit_is_refused(tmp_path, flat_truth, capsys):
    path = tmp_path / "bad.nc"
    _write(path, flat_truth, np.random.default_rng(5))
    with netCDF4.Dataset(path, "a") as nc:
        nc["h"].units = "kt"  # a speed where a length belongs
    assert cli_main(["estimate", str(path), "--example", "4", "-o", str(tmp_path / "e.nc")]) == 2
    err = capsys.readouterr().err
    assert "bad.nc" in err and "h" in err
    assert not (tmp_path / "e.nc").exists()


def test_metrics_read_units_and_refuse_a_truth_that_does_not_cover_the_estimate():
    """Table 2 of a truth in degrees and knots equals that of the SI truth (it was read as
    radians: phi 72.9 deg, tas -422 kt); a truth covering half the estimate is refused (np.interp
    held its last value: psi 29 deg); ``wind_up``'s sigma is ``wind_d_sigma``; example 6 is
    named as not a paper example."""
    from testbed import metrics
    from testbed.estimation import estimate
    from testbed.sensors import load_suite, sense
    from testbed.synthetic import kinematic_truth
    from testbed.units import KNOT

    truth = kinematic_truth(duration=180.0, rate=10.0)
    est = estimate(sense(truth, load_suite("example5"), seed=2), example=5).dataset
    ref = metrics.table2(est, truth, 5)
    other = truth.copy()
    for name in ("phi", "theta", "psi", "alpha", "beta"):
        other[name] = ("time", np.degrees(truth[name].values), {"units": "deg"})
    other["tas"] = ("time", truth["tas"].values / KNOT, {"units": "kt"})
    got = metrics.table2(est, other, 5)
    for q, (m, s) in ref.items():
        assert got[q] == pytest.approx((m, s), rel=1e-9, abs=1e-12), q
    with pytest.raises(ValueError, match=r"covers 0-90 s and the estimate .* 0-180 s; expected a truth that covers"):
        metrics.table2(est, truth.sel(time=slice(0.0, 90.0)), 5)
    z = metrics.normalized_errors(est, truth, "wind_up")
    assert np.all(np.isfinite(z))
    with pytest.raises(ValueError, match="example must be a paper example 1..5"):
        metrics.table2(est, truth, 6)


def test_metrics_put_estimate_and_truth_on_one_clock():
    """Estimate and truth with time origins of their own (a datetime64 estimate from 10 s into
    the truth; two 'seconds since' epochs 5 s apart) are compared on the truth's clock: they
    were compared at the same offsets from their own origins (psi 14 deg off for a copy of the
    truth)."""
    from testbed import metrics
    from testbed.synthetic import kinematic_truth

    truth = kinematic_truth(duration=60.0, rate=10.0, turn_deg=45.0)
    t = truth["time"].values
    epoch = np.datetime64("2026-01-01T00:00:00", "ns")
    tr_dt = truth.assign_coords(time=("time", epoch + (t * 1e9).astype("timedelta64[ns]")))
    est = tr_dt.isel(time=slice(100, None))                      # the truth itself, from 10 s on
    assert np.max(np.abs(metrics.error_series(est, tr_dt, "psi"))) < 1e-9
    a = truth.assign_coords(time=("time", t, {"units": "seconds since 2026-01-01 00:00:00"}))
    b = truth.assign_coords(time=("time", t - 5.0, {"units": "seconds since 2026-01-01 00:00:05"}))
    assert np.max(np.abs(metrics.error_series(b, a, "psi"))) < 1e-9
    # one clock absolute and the other not: where they start relative to each other is unknown
    with pytest.raises(ValueError, match="counts from 2026-01-01T00:00:10 and the time of .* from its own start"):
        metrics.error_series(est, truth, "psi")


def test_a_truth_on_an_absolute_clock_scores_its_own_estimates():
    """A truth whose time counts from an epoch: the sensor models dropped its time_origin, so
    its estimates counted from their own start and the metrics (rightly) refused the pair,
    failing `testbed run --truth` at its report and every sweep point. The record keeps the
    truth's clock, its estimate too, and Table 2 is scored."""
    from testbed import metrics
    from testbed.estimation import estimate
    from testbed.sensors import load_suite, sense

    truth = kinematic_truth(duration=60.0, rate=10.0, turn_deg=45.0)
    truth["time"].attrs["time_origin"] = "2026-01-01 00:00:00"
    meas = sense(truth, load_suite("example4"), seed=1)
    assert meas["time"].attrs["time_origin"] == "2026-01-01 00:00:00"
    est = estimate(meas, example=4).dataset
    assert est["time"].attrs["time_origin"] == "2026-01-01 00:00:00"
    assert all(np.isfinite(v).all() for v in metrics.table2(est, truth, 4).values())
