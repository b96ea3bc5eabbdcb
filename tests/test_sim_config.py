"""Maneuver files, pilot settings and the wind script: parsing, refusals, hand values."""
import math
import tomllib

import numpy as np
import pytest

from testbed.config import ConfigError
from testbed.frames import geodetic_from_ned
from testbed.sim.maneuver import (DEFAULT_MANEUVER, MANEUVER_DIR, Gust, WindScript, load_maneuver,
                                  parse_maneuver, phase_at)
from testbed.sim.pilot import load_pilot_gains
from testbed.sim.wind import gust_profile, scripted_wind_ned, wind_at
from testbed import frames
from testbed.units import KNOT

DEG = math.pi / 180


def default_table():
    return tomllib.loads(DEFAULT_MANEUVER.read_text())


def test_default_maneuver_parses_to_si():
    m = load_maneuver()
    assert m.aircraft == "737"
    assert m.duration == 180.0 and m.output_rate == 20.0
    assert m.tas == pytest.approx(390 * KNOT)
    assert m.wind.speed == pytest.approx(40 * KNOT)
    assert m.wind.wind_from == pytest.approx(260 * DEG)
    assert m.phases[1].lateral == ("turn", pytest.approx(180 * DEG))
    assert m.phases[1].bank == pytest.approx(30 * DEG)
    assert m.phases[1].vertical == ("climb_rate", 4.0)
    assert len(m.digest) == 64


def test_the_loop_says_how_its_flights_are_estimated():
    """f16_loop's [estimation] table: the quaternion model, and the Q rule's weights on that
    loop (quaternion.LOOP_FORCING): groups then heads, as in an estimation file's [forcing]."""
    from testbed.estimation.quaternion import LOOP_FORCING

    m = load_maneuver("f16_loop")
    assert m.estimation_attitude == "quaternion" and m.estimation_forcing == LOOP_FORCING
    d = default_table()
    d["estimation"] = {"forcing": {"attitude": 1e-4, "psi": 2e-6}}
    f = parse_maneuver(d).estimation_forcing
    assert f == {"phi": 1e-4, "theta": 1e-4, "psi": 2e-6}
    assert load_maneuver().estimation_attitude is None and load_maneuver().estimation_forcing == {}


def test_shipped_names_resolve():
    for path in MANEUVER_DIR.glob("*.toml"):
        m = load_maneuver(path.stem)
        assert m.name == path.stem


@pytest.mark.parametrize("edit, key, words", [
    (lambda d: d.update(colour="red"), "colour", "unknown key"),
    (lambda d: d["initial"].update(altitude_m="high"), "initial.altitude_m", "expected a number"),
    (lambda d: d["initial"].pop("airspeed_kt"), "initial.airspeed_kt", "missing"),
    (lambda d: d.pop("aircraft"), "aircraft", "missing"),
    (lambda d: d["wind"].update(speed_knots=3), "wind.speed_knots", "unknown key"),
    (lambda d: d["wind"].setdefault("turbulence", {}).update(model="gale"), "wind.turbulence.model", "one of"),
    (lambda d: d["phase"][0].update(pitch_deg=2.0), "phase[0].pitch_deg", "only one vertical"),
    (lambda d: d["phase"][0].pop("airspeed_kt"), "phase[0]", "missing a speed target"),
    (lambda d: d["phase"][1].update(duration_s=-1.0), "phase[1].duration_s", "positive"),
    (lambda d: d.update(output_rate_hz=7.0), "output_rate_hz", "whole fraction"),
    (lambda d: d.update(phase=[]), "phase", "at least one"),
    (lambda d: d.update(estimation={"attitude": "matrix"}), "estimation.attitude", "one of"),
    (lambda d: d.update(estimation={"forcing": {"phi": -1.0}}), "estimation.forcing.phi", "positive"),
    (lambda d: d.update(estimation={"forcing": {"yaw": 1.0}}), "estimation.forcing.yaw", "unknown key"),
    (lambda d: d.update(estimation={"Q": 1.0}), "estimation.Q", "unknown key"),
    (lambda d: d.update(duration_s=0.15), "duration_s", "expected at least 1 s"),
    (lambda d: d.setdefault("limits", {}).update(alpha_max_deg=-20.0, alpha_min_deg=10.0), "limits.alpha_max_deg",
     "expected above limits.alpha_min_deg (10)"),
    (lambda d: d["phase"][0].update(bank_deg=89.0) if not any(k in d["phase"][0] for k in ("turn_deg", "heading_deg"))
     else d["phase"].insert(0, {"duration_s": 5.0, "bank_deg": 89.0, "climb_rate_m_s": 0.0, "airspeed_kt": 390.0}),
     "phase[0].bank_deg", "at most 80 deg"),
])
def test_bad_maneuver_names_file_and_key(edit, key, words):
    d = default_table()
    edit(d)
    with pytest.raises(ConfigError) as err:
        parse_maneuver(d, source="maneuvers/bad.toml")
    msg = str(err.value)
    assert msg.startswith("maneuvers/bad.toml: ")
    assert err.value.key == key
    assert words in msg


def test_unknown_maneuver_lists_shipped(tmp_path):
    with pytest.raises(ConfigError, match="shipped maneuvers are"):
        load_maneuver("no_such_maneuver")
    bad = tmp_path / "broken.toml"
    bad.write_text("title = [unclosed")
    with pytest.raises(ConfigError, match="broken.toml: not valid TOML"):
        load_maneuver(bad)


def test_pilot_settings_exist_and_are_strict(tmp_path):
    for path in MANEUVER_DIR.glob("*.toml"):
        load_pilot_gains(load_maneuver(path).aircraft)
    (tmp_path / "x.toml").write_text('aircraft = "x"\n[pilot]\nbank_kp = 1.0\nbank_gain = 2.0\n')
    with pytest.raises(ConfigError, match=r"pilot.bank_gain: unknown key"):
        load_pilot_gains("x", tmp_path)
    with pytest.raises(ConfigError, match="no pilot settings for aircraft 'y'"):
        load_pilot_gains("y", tmp_path)
    # flown, the maneuver file and its key are named (it named only the missing settings file)
    from testbed.sim.fly import fly_raw

    d = default_table()
    d["aircraft"] = "A320"
    with pytest.raises(ConfigError, match=r"^maneuvers/a320\.toml: aircraft: 'A320' has no pilot settings"):
        fly_raw(parse_maneuver(d, source="maneuvers/a320.toml"))


def test_phase_at_boundaries():
    m = load_maneuver()
    assert phase_at(m, 0.0) == 0
    assert phase_at(m, 14.99) == 0
    assert phase_at(m, 15.0) == 1
    assert phase_at(m, 1e6) == len(m.phases) - 1


def test_wind_from_convention_hand_values():
    # 20 m/s FROM due west blows TOWARD the east: wind_e = +20
    w = WindScript(speed=20.0, wind_from=270 * DEG, up=1.0)
    n, e, d = wind_at(0.0, 0.0, w)
    assert (n, e, d) == pytest.approx((0.0, 20.0, -1.0), abs=1e-12)
    speed, direction = frames.wind_speed_direction(n, e, convention="from")
    assert speed == pytest.approx(20.0) and direction % (2 * math.pi) == pytest.approx(270 * DEG)


def test_wind_shear_and_drift_hand_values():
    # 10 m/s from north at 1000 m, +2 m/s and +10 deg per km of altitude, +0.1 m/s per s
    w = WindScript(speed=10.0, wind_from=0.0, reference_altitude=1000.0, speed_shear=2e-3,
                   from_shear=10 * DEG / 1000, speed_rate=0.1)
    n, e, _ = wind_at(10.0, 2000.0, w)
    speed = 10.0 + 2.0 + 1.0
    assert (n, e) == pytest.approx((-speed * math.cos(10 * DEG), -speed * math.sin(10 * DEG)))
    # never a negative speed far below the reference
    n, e, _ = wind_at(0.0, -1e6, w)
    assert (n, e) == (pytest.approx(0.0), pytest.approx(0.0))


def test_gust_is_one_minus_cosine():
    assert gust_profile(4.99, 5.0, 10.0) == 0.0
    assert gust_profile(10.0, 5.0, 10.0) == pytest.approx(1.0)
    assert gust_profile(7.5, 5.0, 10.0) == pytest.approx(0.5)
    assert gust_profile(15.01, 5.0, 10.0) == 0.0
    w = WindScript(gusts=(Gust(start=5.0, length=10.0, north=2.0, east=-1.0, up=3.0),))
    n, e, d = scripted_wind_ned(np.array([0.0, 10.0]), np.array([0.0, 0.0]), w)
    np.testing.assert_allclose(n, [0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(e, [0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(d, [0.0, -3.0], atol=1e-12)


def test_geodetic_from_ned_round_trip():
    lat0, lon0, alt0 = 37 * DEG, -120 * DEG, 100.0
    for n, e, up in [(-26000.0, 14000.0, 5900.0), (40000.0, -30000.0, 12000.0), (0.0, 0.0, 0.0)]:
        lat, lon, alt = geodetic_from_ned(n, e, up, lat0, lon0, alt0)
        back = frames.ned_from_geodetic(lat, lon, alt, lat0, lon0, alt0)
        # 1 mm: far below any sensor's resolution, and what three iterations reach
        np.testing.assert_allclose(back, [n, e, -up], atol=1e-3)
