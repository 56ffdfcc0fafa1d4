"""SI <-> wire conversions, held against pymavlink's own unit declarations."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import units
from protocol.mavlink import message_class
from quadsitl.frames import GRAVITY

MESSAGES = [
    "HIL_SENSOR",
    "HIL_GPS",
    "HIL_STATE_QUATERNION",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT",
    "GPS_RAW_INT",
    "VFR_HUD",
    "SCALED_IMU",
    "RAW_IMU",
    "SCALED_PRESSURE",
]

# Fields the dialect declares no unit for, and the unit we document for each.  Listed here so
# that a dialect update which starts declaring one makes the table test fail and gets reviewed.
UNDECLARED = {
    ("HIL_SENSOR", "pressure_alt"): "m",
    ("HIL_GPS", "eph"): "cm",
    ("HIL_GPS", "epv"): "cm",
    ("HIL_GPS", "satellites_visible"): "count",
    ("GPS_RAW_INT", "eph"): "DOP x 100",
    ("GPS_RAW_INT", "epv"): "DOP x 100",
    ("GPS_RAW_INT", "satellites_visible"): "count",
    ("HIL_STATE_QUATERNION", "attitude_quaternion"): "1",
    **{("ATTITUDE_QUATERNION", f"q{i}"): "1" for i in range(1, 5)},
}

# SI value of one wire unit, written from the unit definitions (not from our code): the oracle
# for the scale of every linear conversion.  Angles are in the SI unit the conversion names.
SI_PER_WIRE = {
    "us": 1e-6,
    "ms": 1e-3,
    "m/s/s": 1.0,
    "mG": 9.80665e-3,  # 1 g_n = 9.80665 m/s^2 (CGPM 1901)
    "rad/s": 1.0,
    "mrad/s": 1e-3,
    "gauss": 1e-4,  # 1 G = 1e-4 T
    "mgauss": 1e-7,
    "hPa": 100.0,
    "degE7": 1e-7,  # in degrees
    "mm": 1e-3,
    "m": 1.0,
    "cm/s": 1e-2,
    "m/s": 1.0,
    "rad": 1.0,
    "cm": 1e-2,
}


def test_every_message_is_in_the_table():
    assert sorted(units.FIELDS) == sorted(MESSAGES)


@pytest.mark.parametrize("msg_name", MESSAGES)
def test_table_units_equal_the_dialect_declaration(msg_name):
    declared = message_class(msg_name).fieldunits_by_name
    for field_name, conv in units.FIELDS[msg_name].items():
        assert conv.wire_unit == declared.get(field_name), (msg_name, field_name)
        if conv.wire_unit is None:
            assert UNDECLARED[(msg_name, field_name)] == conv.doc_unit, (msg_name, field_name)


def test_undeclared_list_is_exact():
    found = {(m, f) for m, fs in units.FIELDS.items() for f, c in fs.items() if c.wire_unit is None}
    assert found == set(UNDECLARED)


def test_hil_sensor_and_state_units_match_architecture():
    # the contract of ARCHITECTURE.md, spelt as the dialect spells it
    s = units.FIELDS["HIL_SENSOR"]
    assert (s["xacc"].unit, s["xgyro"].unit, s["xmag"].unit, s["abs_pressure"].unit, s["temperature"].unit) == (
        "m/s/s",
        "rad/s",
        "gauss",
        "hPa",
        "degC",
    )
    assert units.FIELDS["HIL_STATE_QUATERNION"]["xacc"].unit == "mG"
    assert units.FIELDS["HIL_STATE_QUATERNION"]["alt"].unit == "mm"


@pytest.mark.parametrize("msg_name", MESSAGES)
def test_linear_scales_against_unit_definitions(msg_name):
    # every linear conversion: from_wire(x) == x * (SI value of one wire unit)
    for field_name, conv in units.FIELDS[msg_name].items():
        unit = conv.unit
        if unit not in SI_PER_WIRE or field_name in ("cog", "hdg", "eph", "epv"):
            continue
        expected = 1000 * SI_PER_WIRE[unit]
        assert conv.from_wire(1000) == pytest.approx(expected, rel=1e-12), (msg_name, field_name)
        back = conv.to_wire(expected)
        assert back == pytest.approx(1000, rel=1e-12), (msg_name, field_name)


def test_temperature_offsets():
    assert units.kelvin_to_celsius(273.15) == 0.0
    assert units.celsius_to_kelvin(-40.0) == pytest.approx(233.15, abs=1e-12)
    assert units.kelvin_to_cdegc(298.157) == 2501  # 25.007 degC rounds to 2501 (truncation gives 2500)
    assert units.cdegc_to_kelvin(2500) == pytest.approx(298.15, abs=1e-12)


def test_milli_g_uses_the_one_gravity():
    assert units.mss_to_mg(GRAVITY) == 1000
    assert units.mss_to_mg(-GRAVITY) == -1000
    assert units.mg_to_mss(1000) == pytest.approx(GRAVITY, rel=1e-15)
    # 10 m/s^2 is 1019.716 mG: rounding gives 1020, truncation 1019, and g = 9.81 gives 1019.37
    assert units.mss_to_mg(10.0) == 1020


def test_accuracy_is_in_cm_not_m():
    # pitfall: a simulator sending eph = 1 meant 1 cm; 1 m of accuracy is 100
    assert units.accuracy_m_to_cm(1.0) == 100
    assert units.accuracy_m_to_cm(math.nan) == units.UINT16_UNKNOWN
    assert math.isnan(units.accuracy_cm_to_m(65535))
    assert units.accuracy_cm_to_m(250) == 2.5
    assert units.accuracy_m_to_cm(1e6) == 65534  # huge but known: saturates below "unknown"
    with pytest.raises(ValueError, match="eph/epv"):
        units.accuracy_m_to_cm(-1.0)


def test_gps_raw_int_carries_dilution_not_accuracy():
    # common.xml: GPS_RAW_INT eph is HDOP x 100 (unitless), which ArduPilot sends; HIL_GPS's
    # eph is our accuracy in cm (docs/protocol.md): the same field name, two meanings
    raw = units.FIELDS["GPS_RAW_INT"]["eph"]
    assert raw.to_wire(1.21) == 121 and raw.from_wire(121) == 1.21
    assert raw.to_wire(math.nan) == units.UINT16_UNKNOWN and math.isnan(raw.from_wire(65535))
    assert raw.to_wire(1e6) == 65534
    with pytest.raises(ValueError, match="dilution"):
        raw.to_wire(-0.5)
    assert units.FIELDS["HIL_GPS"]["eph"].to_wire(1.21) == 121  # 1.21 m, in cm


def test_course_centidegrees_round_and_wrap():
    # pitfall: cog in centidegrees, never truncated to whole degrees
    # 12.347 deg: 1235 cdeg; truncating the cdeg gives 1234, truncating to whole degrees 1200
    assert units.course_rad_to_cdeg(math.radians(12.347)) == 1235
    assert units.course_rad_to_cdeg(math.radians(359.994)) == 35999
    assert units.course_rad_to_cdeg(math.radians(359.996)) == 0  # 35999.6 -> 36000 -> wraps to 0
    assert units.course_rad_to_cdeg(math.radians(-90.0)) == 27000
    assert units.course_rad_to_cdeg(None) == 65535
    assert units.course_rad_to_cdeg(math.nan) == 65535
    assert units.cdeg_to_course_rad(65535) is None
    assert units.cdeg_to_course_rad(9000) == pytest.approx(math.pi / 2, rel=1e-15)
    with pytest.raises(ValueError, match="35999"):
        units.cdeg_to_course_rad(36000)


def test_heading_whole_degrees():
    assert units.rad_to_heading_deg(math.radians(359.6)) == 0
    assert units.rad_to_heading_deg(math.radians(-1.0)) == 359


def test_time_usec_rounds_not_truncates():
    # 1.001 * 1e6 is 1000999.9999999999 in binary floating point: int() would give 1000999
    assert units.s_to_usec(1.001) == 1_001_000
    assert units.s_to_usec(0.004 * 3) == 12_000


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=0, max_value=2**52 - 1))
def test_time_usec_round_trip_is_exact(n):
    assert units.s_to_usec(units.usec_to_s(n)) == n


def test_time_usec_round_trip_near_2_52():
    # the counterexample hypothesis found (two roundings adding up to more than half a
    # microsecond), and a dense sweep of the top of the range, where it is most likely
    assert units.s_to_usec(units.usec_to_s(4_326_067_252_586_881)) == 4_326_067_252_586_881
    rng = np.random.default_rng(1)
    for n in rng.integers(2**51, 2**52, 20000):
        assert units.s_to_usec(units.usec_to_s(int(n))) == int(n)


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-180.0, max_value=180.0, allow_nan=False))
def test_dege7_round_trip_within_half_lsb(deg):
    assert abs(units.e7_to_deg(units.deg_to_e7(deg)) - deg) <= 0.5e-7 + 1e-15


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-300.0, max_value=300.0, allow_nan=False))
def test_cm_per_s_round_trip_within_half_lsb(v):
    assert abs(units.cms_to_mps(units.mps_to_cms(v)) - v) <= 0.005 + 1e-12


def test_integer_fields_are_range_checked():
    # HIL_GPS.vn is int16 cm/s: 327.67 m/s fits, 400 m/s does not
    assert units.to_wire("HIL_GPS", "vn", 327.67) == 32767
    with pytest.raises(ValueError, match=r"HIL_GPS\.vn.*int16_t"):
        units.to_wire("HIL_GPS", "vn", 400.0)
    with pytest.raises(ValueError, match=r"HIL_GPS\.vel.*uint16_t"):
        units.to_wire("HIL_GPS", "vel", -1.0)
    with pytest.raises(ValueError, match="finite"):
        units.to_wire("HIL_GPS", "lat", math.nan)


def test_gauss_tesla_and_hpa():
    assert units.tesla_to_gauss(48e-6) == pytest.approx(0.48, rel=1e-15)  # Earth field ~48 uT = 0.48 G
    assert units.gauss_to_tesla(0.48) == pytest.approx(48e-6, rel=1e-15)
    assert units.pa_to_hpa(101325.0) == 1013.25
    assert units.hpa_to_pa(1013.25) == 101325.0
    assert units.tesla_to_mgauss(48e-6) == pytest.approx(480.0, rel=1e-15)
