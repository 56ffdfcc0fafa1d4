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
from quadsitl.nodes.nmea_out import _WORST_FIX, NmeaBudgetError, NmeaOutput, check_budget, worst_case_second_bytes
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
    with pytest.raises(NmeaBudgetError, match="RMC\\+GGA\\+VTG.*at least 2400"):
        check_budget(1200, NmeaConfig(rmc_date=DATE))


def test_a_fix_printed_as_midnight_carries_the_next_days_date():
    # 86399.996 s prints 00:00:00.00 (the time field keeps 0.01 s): its RMC must carry the next
    # day, as the following second's does; the day turns on the printed time, not the raw one
    out = NmeaOutput(_Line(), NmeaConfig(rmc_date=DATE))
    for k, utc in enumerate((86398.996, 86399.996, 0.996)):
        out.on_gps(dataclasses.replace(make_fix(utc=utc), t_s=float(k)))
    rmc = [pynmea2.parse(x.decode()) for x in out.line.data.splitlines() if x.startswith(b"$GPRMC")]
    assert [(str(r.timestamp)[:8], r.datestamp) for r in rmc] == [
        ("23:59:59", DATE), ("00:00:00", DATE + datetime.timedelta(days=1)),
        ("00:00:01", DATE + datetime.timedelta(days=1))]


@settings(max_examples=200, deadline=None)
@given(fixes, st.floats(-179.9, 179.9))
def test_rmc_variation_agrees_with_vtg_magnetic_course_and_stays_in_the_budget(fix, decl):
    # NMEA: an easterly variation is subtracted from the true course; our VTG magnetic course is
    # true - declination (east positive), so the RMC's variation is the declination, E when > 0,
    # and true course - signed variation = VTG's magnetic course (to the printed 0.1 deg twice)
    cfg = NmeaConfig(declination_deg=decl, rmc_date=DATE)
    rmc_b, _, vtg_b = render_second(fix, cfg).splitlines()
    rmc, vtg = pynmea2.parse(rmc_b.decode()), pynmea2.parse(vtg_b.decode())
    signed = float(rmc.mag_variation) * (1 if rmc.mag_var_dir == "E" else -1)
    assert abs(signed - decl) <= 0.05 + 1e-9
    d = (float(rmc.true_course) - signed - float(vtg.mag_track) + 180) % 360 - 180
    assert abs(d) <= 0.1 + 1e-6
    # no fix renders a longer RMC than the budget's worst one
    assert len(rmc_b) + 2 <= len(render_rmc(_WORST_FIX, DATE, NmeaConfig(declination_deg=-179.9, rmc_date=DATE)))


def test_the_cli_says_when_date_or_rmc_cannot_take_effect(tmp_path):
    import subprocess
    import sys

    def nmea(*args):
        return subprocess.run([sys.executable, "-m", "quadsitl.cli", "nmea", "--port", "pty", "--speed", "max",
                               "--linger", "0", "--duration", "1", *args], capture_output=True, text=True, timeout=60)

    r = nmea("--date", "2020-01-01")  # no --rmc: nothing is dated
    assert r.returncode == 0 and "ignored: --date" in r.stderr
    r = nmea("--rmc", "--date", "2014-01-01")  # gpsd would read it as 2033
    assert r.returncode == 0 and "warning: --date 2014-01-01" in r.stderr
    # a replay sends the capture as it is: --rmc is ignored, and does not count in the budget
    # (the capture's own bytes are what the line carries)
    cap = tmp_path / "cap.log"
    cap.write_bytes(render_second(make_fix(), NmeaConfig()))
    r = nmea("--replay", str(cap), "--rmc", "--baud", "1200")
    assert r.returncode == 0 and "--rmc: ignored with --replay" in r.stderr, r.stderr
