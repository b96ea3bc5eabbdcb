"""testbed.atmosphere against the ICAO 1993 table and JSBSim's pressure/density altitudes."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from testbed import atmosphere as A

ORACLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "oracle_vectors"
FT = 0.3048
RANKINE = 1 / 1.8  # K per degree Rankine


def _icao_rows():
    with open(ORACLES / "icao1993_std_atmosphere_table.csv", newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


ICAO = _icao_rows()


@pytest.mark.parametrize("row", ICAO, ids=lambda r: f"h{r['h_geometric_m']:g}")
def test_icao_table(row):
    # Each row was tabulated at a round geometric altitude h (multiple of 500 m) or at a
    # round geopotential H, the other column being rounded to the metre (check_vectors.json
    # note). Key on the exact one, so the comparison measures the table's printed digits
    # (5-6 significant: <= 1e-5 relative), not the key's rounding (1 m ~ 1.2e-4 in p).
    H = row["H_geopotential_m"]
    h = row["h_geometric_m"] if row["h_geometric_m"] % 500 == 0 else A.geometric_altitude(H)
    T, p, rho, a = A.isa(h)
    np.testing.assert_allclose(T, row["T_K"], rtol=1e-5)
    np.testing.assert_allclose(p, row["p_Pa"], rtol=1e-5)
    np.testing.assert_allclose(rho, row["rho_kg_m3"], rtol=1e-5)
    np.testing.assert_allclose(a, row["a_m_s"], rtol=1e-5)


def test_sea_level_constants():
    T, p, rho, a = A.isa(0.0)
    assert (T, p) == (288.15, 101325.0)
    assert rho == pytest.approx(1.225, abs=5e-5)  # ICAO: 1.2250 kg m-3
    assert a == pytest.approx(340.294, abs=5e-4)


def test_geopotential_conversion_round_trip_and_size():
    h = np.array([-5000.0, 0.0, 11000.0, 20000.0, 80000.0])
    np.testing.assert_allclose(A.geometric_altitude(A.geopotential_altitude(h)), h, atol=1e-8)
    # H = r0 h / (r0 + h): 11 km geometric is 19 m lower in geopotential terms (table: 10981).
    assert A.geopotential_altitude(11000.0) == pytest.approx(10981.0, abs=0.5)


def test_continuity_at_layer_bases():
    for H in (11000.0, 20000.0, 32000.0, 47000.0, 51000.0, 71000.0):
        h = A.geometric_altitude(H)
        lo, hi = A.isa(h - 1e-6), A.isa(h + 1e-6)
        for x, y in zip(lo, hi):
            assert y == pytest.approx(x, rel=1e-9)


def test_pressure_and_density_altitude_invert_the_standard_day():
    h = np.linspace(-4000.0, 80000.0, 400)
    H = A.geopotential_altitude(h)
    # Inverting the closed forms: rounding only, ~1e-12 relative of p -> < 1e-6 m.
    np.testing.assert_allclose(A.pressure_altitude(A.isa_pressure(h)), H, atol=1e-6)
    np.testing.assert_allclose(A.pressure_altitude(A.isa_pressure(h), kind="geometric"), h, atol=1e-6)
    np.testing.assert_allclose(A.density_altitude(A.isa_density(h), kind="geometric"), h, atol=1e-6)
    with pytest.raises(ValueError, match="kind"):
        A.pressure_altitude(1e5, kind="barometric")


CHECK = json.loads((ORACLES / "check_vectors.json").read_text())["atmosphere"]


@pytest.mark.parametrize("row", CHECK["jsbsim_pressure_altitude_ft"]["rows"], ids=str)
def test_jsbsim_pressure_altitude(row):
    h_ft, dT_R, hp_ft = row
    p = A.isa_pressure(h_ft * FT, delta_T=dT_R * RANKINE)
    # JSBSim reports geometric pressure altitude. Same model (hydrostatic, T_std + dT,
    # sea-level p fixed), so only rounding remains: 1e-5 ft.
    assert A.pressure_altitude(p, kind="geometric") / FT == pytest.approx(hp_ft, abs=1e-5)


@pytest.mark.parametrize("row", CHECK["jsbsim_density_altitude_ft"]["rows"], ids=str)
def test_jsbsim_density_altitude(row):
    h_ft, dT_R, hd_ft = row
    rho = A.isa_density(h_ft * FT, delta_T=dT_R * RANKINE)
    # JSBSim takes R = R*/M = 8.31432/0.0289645 = 287.0531, 8e-7 above ICAO's 287.05287;
    # with a non-standard temperature that shifts density altitude by ~0.006 ft (2 mm)
    # (it cancels for pressure altitude and on a standard day). Allow 0.01 ft.
    assert A.density_altitude(rho, kind="geometric") / FT == pytest.approx(hd_ft, abs=0.01)


def test_temperature_offset():
    assert A.isa_temperature(0.0, delta_T=10.0) == pytest.approx(298.15)
    assert A.isa_pressure(0.0, delta_T=10.0) == 101325.0
    # A hot day has higher pressure aloft (thicker layers).
    assert A.isa_pressure(5000.0, delta_T=10.0) > A.isa_pressure(5000.0)
