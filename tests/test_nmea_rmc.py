"""The optional RMC (`--rmc`, session 12): beyond the Lassen SQ's GGA + VTG, for consumers that
need the date (gpsd reports no time, speed or track from GGA + VTG alone; its test with the RMC
is tests/test_gpsd_peer.py). pynmea2 is the independent parser here."""

from __future__ import annotations

import dataclasses
import datetime
import math

import pynmea2
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.nmea import KNOT_MPS, GgaVtgPairer, NmeaConfig, NmeaParser, UnknownSentence, render_rmc, render_second
from quadsitl.nodes.nmea_out import _WORST_FIX, NmeaOutput, check_budget, worst_case_second_bytes
from test_nmea import NAN, fixes, make_fix

DATE = datetime.date(2026, 6, 1)


@settings(max_examples=200, deadline=None)
# RMC's year has two digits: readers pivot it (pynmea2 reads 69 as 1969), so dates 2000-2068
@given(fixes, st.dates(datetime.date(2000, 1, 1), datetime.date(2068, 12, 31)), st.booleans())
def test_pynmea2_reads_our_rmc_with_the_values_we_sent(fix, date, with_decl):
    cfg = NmeaConfig(declination_deg=-3.3 if with_decl else None, rmc_date=date)
    rmc_b, gga_b, vtg_b = render_second(fix, cfg).splitlines()
    rmc = pynmea2.parse(rmc_b.decode(), check=True)
    assert rmc.sentence_type == "RMC" and rmc.status == "A" and rmc.mode_indicator == "A"
    assert rmc.datestamp == date
    # the same printed precision as GGA: 1e-4 arc-minute, half of it after rounding
    assert abs(rmc.latitude - fix.lat_deg) <= 0.5e-4 / 60 + 1e-12
    assert abs(rmc.longitude - fix.lon_deg) <= 0.5e-4 / 60 + 1e-12
    t = rmc.timestamp
    utc = t.hour * 3600 + t.minute * 60 + t.second + t.microsecond * 1e-6
    assert abs((utc - fix.utc_s + 43200) % 86400 - 43200) <= 0.005 + 1e-9
    assert abs(float(rmc.spd_over_grnd) * KNOT_MPS - fix.ground_speed) <= 0.005 * KNOT_MPS + 1e-9
    d = (float(rmc.true_course) - math.degrees(fix.course_rad) + 180) % 360 - 180
    assert abs(d) <= 0.05 + 1e-9
    if with_decl:
        assert float(rmc.mag_variation) == 3.3 and rmc.mag_var_dir == "W"
    else:
        assert rmc.mag_variation == "" and rmc.mag_var_dir == ""
    # what follows is the Lassen SQ's second as before, and our own pairer ignores the RMC
    assert rmc_b + b"\r\n" + gga_b + b"\r\n" + vtg_b + b"\r\n" == render_second(fix, cfg)
    assert gga_b + b"\r\n" + vtg_b + b"\r\n" == render_second(fix, NmeaConfig(declination_deg=cfg.declination_deg))
    items = NmeaParser().feed(render_second(fix, cfg))
    assert isinstance(items[0], UnknownSentence)
    pairer = GgaVtgPairer()
    assert [pairer.push(i) is not None for i in items] == [False, False, True]


def test_no_fix_rmc_keeps_time_and_date_and_says_void():
    rmc_b = render_second(make_fix(lat=NAN, lon=NAN, alt=NAN, fix_type=1), NmeaConfig(rmc_date=DATE)).splitlines()[0]
    rmc = pynmea2.parse(rmc_b.decode(), check=True)
    assert rmc.status == "V" and rmc.mode_indicator == "N" and rmc.datestamp == DATE
    assert rmc.lat == "" and rmc.spd_over_grnd is None and rmc.true_course is None


class _Line:
    baud, paced = 4800, False

    def __init__(self):
        self.data = b""

    def write(self, b):
        self.data += b

    def drain(self):
        pass


def test_the_date_rolls_over_at_midnight_and_the_budget_counts_the_rmc():
    # a flight through midnight: 23:59:58.5 .. 00:00:01.5 UTC, one fix a second
    out = NmeaOutput(_Line(), NmeaConfig(rmc_date=DATE))
    for k in range(4):
        fix = make_fix(utc=(86398.5 + k) % 86400)
        out.on_gps(dataclasses.replace(fix, t_s=float(k)))
    dates = [pynmea2.parse(x.decode()).datestamp for x in out.line.data.splitlines() if x.startswith(b"$GPRMC")]
    assert dates == [DATE, DATE, DATE + datetime.timedelta(days=1), DATE + datetime.timedelta(days=1)]
    # the budget's worst second carries the worst RMC too (the longest position and speed, a
    # magnetic variation): 191 B with the defaults, 205 B at most, 40-43 % of 4800 baud; 1200
    # baud (120 B/s) can no longer carry it
    for cfg in (NmeaConfig(rmc_date=DATE), NmeaConfig(rmc_date=DATE, declination_deg=-179.9, geoid_sep_m=-200.0)):
        plain = dataclasses.replace(cfg, rmc_date=None)
        assert worst_case_second_bytes(cfg) == worst_case_second_bytes(plain) + len(render_rmc(_WORST_FIX, DATE, cfg))
    assert check_budget(4800, NmeaConfig(rmc_date=DATE)) == pytest.approx(worst_case_second_bytes(
        NmeaConfig(rmc_date=DATE)) / 480)
    assert worst_case_second_bytes(NmeaConfig(rmc_date=DATE)) > 120
    with pytest.raises(Exception, match="RMC\\+GGA\\+VTG"):
        check_budget(1200, NmeaConfig(rmc_date=DATE))
