"""Sensors files: presets, parsing, and every kind of bad input (clear errors naming the
file and the dotted key)."""

import math

import numpy as np
import pytest

from testbed.config import ConfigError
from testbed.sensors import PRESETS, ChannelSpec, SensorConfigError, SensorSuite, load_suite, sense
from testbed.synthetic import kinematic_truth
from testbed.units import G0, KNOT

DEG = math.pi / 180


def write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def error_of(tmp_path, text):
    path = write(tmp_path, text)
    with pytest.raises(SensorConfigError) as exc:
        load_suite(path)
    return str(exc.value), str(path)


# ---------------------------------------------------------------------------- presets
TABLE1 = {  # the paper's Table 1: measured channels of each example
    1: "ax ay az phi theta psi tas alpha beta range bearing h",
    2: "ax ay az p q r tas alpha beta wind_n wind_e wind_d",
    3: "phi theta psi range bearing h wind_n wind_e wind_d",
    4: "ax ay az phi theta psi range bearing h wind_n wind_e wind_d",
    5: "ax ay az p q r range bearing h wind_n wind_e wind_d",
}
DEFAULT_SIGMA = {  # issue 3's default 1-sigma noise, SI
    "ax": 0.01 * G0, "ay": 0.01 * G0, "az": 0.01 * G0, "p": 0.1 * DEG, "q": 0.1 * DEG, "r": 0.1 * DEG,
    "phi": 0.1 * DEG, "theta": 0.1 * DEG, "psi": 0.1 * DEG, "tas": 1.0 * KNOT, "alpha": 0.1 * DEG,
    "beta": 0.1 * DEG, "range": 10.0, "bearing": 0.01 * DEG, "h": 3.0, "wind_n": 0.5, "wind_e": 0.5,
    "wind_d": 0.5,
}


@pytest.mark.parametrize("example", [1, 2, 3, 4, 5])
def test_presets_are_table1_at_the_papers_conditions(example):
    suite = load_suite(f"example{example}")
    assert suite.example == example and suite.name == f"example{example}"
    assert sorted(suite.names) == sorted(TABLE1[example].split())
    for ch in suite.channels:
        assert ch.rate == 1.0 and ch.phase == 0.0  # "all measurements once per second"
        assert ch.sigma == pytest.approx(DEFAULT_SIGMA[ch.name], rel=1e-12)
        assert ch.location is None and ch.delay == 0 and ch.time_constant == 0 and ch.drift == 0
    assert suite.site.at_origin  # the truth's origin is the radar site
    assert suite.text.lstrip().startswith("#")  # documented: noise levels and their source
    assert "noise" in suite.text.lower()


def test_example2_applies_the_air_data_errors_it_asks_to_estimate():
    suite = load_suite("example2")
    assert suite.channel("alpha").bias == pytest.approx(0.5 * DEG)
    assert suite.channel("beta").bias == pytest.approx(-0.5 * DEG)
    assert suite.channel("tas").scale_factor == pytest.approx(0.02)
    others = [c for c in suite.channels if c.name not in ("alpha", "beta", "tas")]
    assert all(c.bias == 0 and c.scale_factor == 0 for c in others)


def test_presets_put_the_synthetic_turn_20_to_40_km_from_the_radar():
    meas = sense(kinematic_truth(), load_suite("example1"))
    rng = meas["range"].values
    # kinematic_truth's turn spans 19.5 to 40.9 km from its origin; allow the 1.5 km slack.
    assert 18e3 < np.nanmin(rng) and np.nanmax(rng) < 42e3


def test_a_local_file_named_like_a_preset_wins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path, '[channels.p]\nunits = "rad s-1"\nsigma = 0.5\n', name="example1")
    assert load_suite("example1").names == ("p",)


# ---------------------------------------------------------------------------- parsing
def test_units_defaults_and_all_keys_parse_to_si(tmp_path):
    text = """
name = "full"
example = -1
[site]
north = 100.0
east = -50
up = 10
[defaults]
rate = 2.0
sigma_percent = 1.0
[channels.alpha]
units = "deg"
sigma = 0.2
bias = 0.5
drift = 0.01
scale_factor = 0.03
time_constant = 0.1
delay = 0.05
quantization = 0.05
phase = 0.25
hold = true
dropout_probability = 0.1
dropout_mean_gap = 2.5
location = [10, 0.0, -0.5]
[channels.tas]
units = "kt"
[channels.h]
units = "ft"
quantization = 100
"""
    s = load_suite(write(tmp_path, text))
    a = s.channel("alpha")
    assert (a.sigma, a.bias, a.drift, a.quantization) == pytest.approx((0.2 * DEG, 0.5 * DEG, 0.01 * DEG, 0.05 * DEG))
    assert a.sigma_percent is None  # the channel's own sigma overrides the default percent
    assert (a.scale_factor, a.time_constant, a.delay, a.rate, a.phase) == (0.03, 0.1, 0.05, 2.0, 0.25)
    assert a.hold is True and a.location == (10.0, 0.0, -0.5)
    assert (a.dropout_probability, a.dropout_mean_gap) == (0.1, 2.5)
    assert a.key("rate") == "defaults.rate" and a.key("sigma") == "channels.alpha.sigma"
    assert s.channel("tas").sigma_percent == 1.0 and s.channel("tas").rate == 2.0
    assert s.channel("h").quantization == pytest.approx(30.48)
    assert (s.site.north, s.site.east, s.site.up) == (100.0, -50.0, 10.0)
    assert s.name == "full" and s.text == text


def test_channel_spec_in_code_is_validated_too():
    with pytest.raises(SensorConfigError, match=r"channels\.q\.sigma: expected a value >= 0"):
        ChannelSpec("q", sigma=-1.0)
    with pytest.raises(SensorConfigError, match="listed twice"):
        SensorSuite(channels=(ChannelSpec("q"), ChannelSpec("q")))


# ---------------------------------------------------------------------------- bad input
BAD = [
    ('[channels.alpha]\nsigma = -0.1\n', "channels.alpha.sigma", ">= 0"),
    ('[channels.alpha]\nsigma = "small"\n', "channels.alpha.sigma", "expected a number"),
    ('[channels.alpha]\nsigmaa = 0.1\n', "channels.alpha.sigmaa", "unknown key"),
    ('[channels.alpha]\nsigma = 0.1\nsigma_percent = 1\n', "channels.alpha.sigma_percent", "not both"),
    ('[channels.alpha]\nunits = "kt"\nsigma = 1\n', "channels.alpha.units", "angle"),
    ('[channels.alpha]\nunits = "furlongs"\nsigma = 1\n', "channels.alpha.units", "not a known unit"),
    ('[channels.alfa]\nsigma = 0.1\n', "channels.alfa", "not a variable of the flight-data contract"),
    ('[channels.time]\nsigma = 0.1\n', "channels.time", "not a variable"),
    ('[channels.alpha]\nrate = 0\n', "channels.alpha.rate", "positive"),
    ('[channels.alpha]\nrate = 1\nphase = 1.0\n', "channels.alpha.phase", "below the sampling period"),
    ('[channels.alpha]\nphase = 0.1\n', "channels.alpha.phase", "needs a rate"),
    ('[channels.alpha]\ndelay = -0.1\n', "channels.alpha.delay", ">= 0"),
    ('[channels.alpha]\ntime_constant = -1\n', "channels.alpha.time_constant", ">= 0"),
    ('[channels.alpha]\ndrift = -1\n', "channels.alpha.drift", ">= 0"),
    ('[channels.alpha]\nquantization = -1\n', "channels.alpha.quantization", ">= 0"),
    ('[channels.alpha]\nscale_factor = -1.5\n', "channels.alpha.scale_factor", "> -1"),
    ('[channels.alpha]\ndropout_probability = 1.0\n', "channels.alpha.dropout_probability", "[0, 1)"),
    ('[channels.alpha]\ndropout_mean_gap = 0.5\n', "channels.alpha.dropout_mean_gap", "at least 1"),
    ('[channels.alpha]\nhold = 1\n', "channels.alpha.hold", "true or false"),
    ('[channels.alpha]\nlocation = [1, 2]\n', "channels.alpha.location", "[x, y, z]"),
    ('[channels.wind_n]\nlocation = [1, 2, 3]\n', "channels.wind_n.location", "air mass"),
    ('[defaults]\nsigma = 0.1\n[channels.alpha]\n', "defaults.sigma", "per channel"),
    ('[defaults]\nrat = 1\n[channels.alpha]\n', "defaults.rat", "unknown key"),
    ('[defaults]\nrate = -1\n[channels.alpha]\n', "defaults.rate", "positive"),
    ('[site]\nnorth = 1\nrelative = "origin"\n[channels.alpha]\n', "site.relative", "unknown key"),
    ('[site]\nrelative_to = "moon"\n[channels.alpha]\n', "site.relative_to", "expected one of"),
    ('colour = "red"\n[channels.alpha]\n', "colour", "unknown key"),
    ('example = 7\n[channels.alpha]\n', "example", "expected one of"),
    ('name = "x"\n', "channels", "missing"),
    ('[channels]\n', "channels", "at least one channel"),
    ('[channels.alpha\n', "", "not valid TOML"),
]


@pytest.mark.parametrize("text, key, problem", BAD, ids=[b[1] or "toml" for b in BAD])
def test_bad_sensors_file_names_file_and_key(tmp_path, text, key, problem):
    message, path = error_of(tmp_path, text)
    assert message.startswith(f"{path}: {key}: " if key else f"{path}: "), message
    assert problem in message, message


def test_errors_are_config_errors_and_value_errors(tmp_path):
    with pytest.raises(ConfigError):
        load_suite(write(tmp_path, '[channels.p]\nsigma = -1\n'))
    assert issubclass(SensorConfigError, ValueError)


def test_missing_sensors_file_or_unknown_preset():
    with pytest.raises(SensorConfigError, match=r"nowhere\.toml: no such sensors file.*example1"):
        load_suite("nowhere.toml")
    with pytest.raises(SensorConfigError, match="example6: no such sensors file, and not a preset"):
        load_suite("example6")
    assert len(PRESETS) == 5


def test_truth_mismatches_name_sensors_file_key_and_truth(tmp_path):
    truth = kinematic_truth(duration=60.0, rate=10.0, turn_deg=45.0)
    too_fast = load_suite(write(tmp_path, '[defaults]\nrate = 25\n[channels.p]\n', name="fast.toml"))
    with pytest.raises(SensorConfigError, match=r"fast\.toml: defaults\.rate: 25 Hz is above the truth rate 10 Hz of truth\.nc"):
        sense(truth, too_fast, truth_source="truth.nc")
    late = load_suite(write(tmp_path, '[channels.p]\ndelay = 60\n', name="late.toml"))
    with pytest.raises(SensorConfigError, match=r"late\.toml: channels\.p\.delay: 60 s is not shorter than the "
                                                r"60-s record of truth\.nc"):
        sense(truth, late, truth_source="truth.nc")
    lacking = load_suite(write(tmp_path, '[channels.p]\n[channels.q]\n', name="lack.toml"))
    with pytest.raises(SensorConfigError, match=r"lack\.toml: channels\.q: the truth truth\.nc has no variable 'q'"):
        sense(truth.drop_vars("q"), lacking, truth_source="truth.nc")
    lever = load_suite(write(tmp_path, '[channels.ax]\nlocation = [5, 0, 0]\n', name="lever.toml"))
    with pytest.raises(SensorConfigError, match=r"channels\.ax: the truth truth\.nc has no variable 'r' \(needed for the lever arm\)"):
        sense(truth.drop_vars("r"), lever, truth_source="truth.nc")
    radar = load_suite(write(tmp_path, '[site]\nnorth = 5\n[channels.range]\n', name="radar.toml"))
    with pytest.raises(SensorConfigError, match=r"channels\.range: the truth truth\.nc has no variable 'north'"):
        sense(truth.drop_vars("north"), radar, truth_source="truth.nc")


def test_bad_seed_or_runs():
    truth = kinematic_truth(duration=60.0, rate=10.0, turn_deg=45.0)
    suite = load_suite("example2")
    for kw in ({"seed": -1}, {"seed": 1.5}, {"runs": 0}, {"runs": True}):
        with pytest.raises(ValueError):
            sense(truth, suite, **kw)


def test_messages_quote_the_value_as_written(tmp_path):
    """A negative sigma in g was quoted in SI ("got -0.0980665"); a unit of the wrong kind
    read "'deg' is a angle unit"."""
    with pytest.raises(SensorConfigError, match=r"channels\.ax\.sigma: expected a value >= 0, got -0\.01 g$"):
        load_suite(write(tmp_path, '[channels.ax]\nunits = "g"\nsigma = -0.01\n'))
    with pytest.raises(SensorConfigError, match=r"channels\.h\.units: 'deg' is an angle unit; expected a length unit"):
        load_suite(write(tmp_path, '[channels.h]\nunits = "deg"\nsigma = 1.0\n'))
