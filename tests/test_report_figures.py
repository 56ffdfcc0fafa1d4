"""The report's comparison tables: each table is built from the replay it names, the Suh row's
columns are what they say, the targets' verdicts and the calibrated tables' standard errors are
right, the error figure's legend scores from the mission start, and the thesis's published
figures (thesis_tables / report constants) are the ones in THESIS.md, cell by cell."""

from __future__ import annotations

import math
import os
import re

import numpy as np
import pytest

THESIS_MD = "/work/shared/design/THESIS.md"


@pytest.fixture(scope="module")
def flight():
    """One short report flight (thesis, seed 1, 16 s, no compass dance, 2 s at-rest gyro
    calibration) with every replay fly_one runs kept: (its output, [(CoreConfig, FlightResult)])."""
    from quadsitl import evaluation as ev
    from quadsitl.commands.report import fly_one

    calls = []
    real = ev.replay

    def spy(rec, core_config=None, *a, **k):
        res = real(rec, core_config, *a, **k)
        calls.append((core_config, res))
        return res

    mp = pytest.MonkeyPatch()
    mp.setattr(ev, "replay", spy)
    try:
        out = fly_one(("thesis", 1, 16.0, False, False, 2.0))
    finally:
        mp.undo()
    return out, calls


def _one(calls, pred):
    found = [(c, r) for c, r in calls if pred(c)]
    assert len(found) == 1, [c for c, _ in calls]  # exactly one replay of that configuration
    return found[0]


def _all_filters(c):
    from quadsitl.commands.report import FILTERS

    return tuple(c.attitude) == FILTERS


def test_gps_accel_table_is_scored_on_the_gps_accel_replay(flight):
    # survivor 1: "+GPS accel" table = attitude RMSE of the replay with gps_accel=True, no rest
    # calibration; exactly equal (same computation), and not the base table (different replays)
    from quadsitl import evaluation as ev
    from quadsitl.commands.report import FILTERS

    out, calls = flight
    _, acc = _one(calls, lambda c: _all_filters(c) and c.gps_accel and c.rest_calibration_s == 0.0)
    assert out["attitude_gps_accel"] == {n: ev.attitude_rmse_deg(acc, n) for n in FILTERS}
    assert out["attitude_gps_accel"] != out["attitude"]  # bound: any difference in any cell


def test_calibrated_tables_use_the_rest_calibration(flight):
    # survivor 7: with gyro_cal_s = 2 the two calibrated cores get rest_calibration_s = 2 exactly
    # (the uncalibrated ones 0), and the calibrated table is scored on that replay
    from quadsitl import evaluation as ev
    from quadsitl.commands.report import FILTERS

    out, calls = flight
    assert out["calibrated"] is True
    cal = [(c, r) for c, r in calls if _all_filters(c) and c.rest_calibration_s == 2.0]
    assert sorted(c.gps_accel for c, _ in cal) == [False, True]  # bound: one each, exactly 2.0 s
    (cb,) = [r for c, r in cal if not c.gps_accel]
    assert out["attitude_calibrated"] == {n: ev.attitude_rmse_deg(cb, n) for n in FILTERS}
    assert out["attitude_calibrated"] != out["attitude"]  # bound: the calibration changes some cell


def _suh_replay(calls, preset):
    return _one(calls, lambda c: tuple(c.attitude) == ("suh",) and c.params.get("suh") == preset)[1]


def test_suh_table_rows_come_from_their_presets(flight):
    # survivor 11: "original" row = the SuhParams.original() replay, "monte_carlo" row = the
    # thesis_monte_carlo() replay (exact equality of the attitude RMSE dicts), and they differ
    from estimators.suh import SuhParams
    from quadsitl import evaluation as ev

    out, calls = flight
    orig = _suh_replay(calls, SuhParams.original())
    mc = _suh_replay(calls, SuhParams.thesis_monte_carlo())
    assert out["suh"]["original"]["attitude_rmse_deg"] == ev.attitude_rmse_deg(orig, "suh")
    assert out["suh"]["monte_carlo"]["attitude_rmse_deg"] == ev.attitude_rmse_deg(mc, "suh")
    assert out["suh"]["original"] != out["suh"]["monte_carlo"]  # bound: any difference


def test_suh_row_bias_columns_are_norms_and_cost_is_eq_3_21(flight):
    # survivors 15, 10: accel/gyro bias columns = Euclidean norm of the per-axis RMSE vector
    # (rel 1e-12), cost = 5 |att| + |b_a| + 20 |b_g| (eq. 3.21) from the row's own numbers (rel 1e-9)
    from estimators.suh import SuhParams
    from quadsitl import evaluation as ev
    from quadsitl.commands.report import AXES

    out, calls = flight
    for key, preset in (("original", SuhParams.original()), ("monte_carlo", SuhParams.thesis_monte_carlo())):
        row = out["suh"][key]
        b = ev.bias_rmse(_suh_replay(calls, preset), "suh")
        assert b["accel"] is not None and np.all(np.asarray(b["accel"]) > 0)  # Suh estimates b_a
        assert row["accel_bias_rmse"] == pytest.approx(float(np.linalg.norm(b["accel"])), rel=1e-12)
        assert row["gyro_bias_rmse"] == pytest.approx(float(np.linalg.norm(b["gyro"])), rel=1e-12)
        att = math.sqrt(sum(row["attitude_rmse_deg"][a] ** 2 for a in AXES))
        want = 5.0 * att + row["accel_bias_rmse"] + 20.0 * row["gyro_bias_rmse"]
        assert row["cost"] == pytest.approx(want, rel=1e-9)


def _pos_summary(kalman, gps):
    from quadsitl.commands.report import PAXES
    from quadsitl.thesis_tables import THESIS_ATTITUDE_RMSE_DEG

    return {"attitude_rmse_deg": {"thesis": THESIS_ATTITUDE_RMSE_DEG["thesis"]},
            "position_rmse_m": {"thesis": {"kalman": {a: kalman for a in PAXES},
                                           "gps": {a: gps for a in PAXES}}}}


def test_kalman_position_target_verdict():
    # survivors 3, 4: target kalman <= 0.8 x GPS per axis: ratio 0.5 is MET, 0.9 MISSED, and
    # the line prints the ratio kalman/gps (0.50, 0.90)
    from quadsitl.commands.report import _targets

    def pos_line(summary):
        (line,) = [(ok, s) for ok, s in _targets(summary) if "kalman position" in s]
        return line

    ok, s = pos_line(_pos_summary(0.5, 1.0))
    assert ok and ": MET (" in s and "0.50/1.00 = 0.50" in s, s
    ok, s = pos_line(_pos_summary(0.9, 1.0))
    assert not ok and ": MISSED (" in s and "0.90/1.00 = 0.90" in s, s


def test_calibrated_tables_standard_error_is_the_se_of_the_seed_mean():
    # survivor 14: two seeds with values 1 and 3 in every cell: SE = std(ddof=1)/sqrt(2) = 1.0
    # exactly (the mean would be 2.0), in every table
    from quadsitl.commands.report import AXES, FILTERS, PAXES, summarize

    def res(seed, v):
        att = {n: {a: v for a in AXES} for n in FILTERS}
        return {"scenario": "thesis-bias10", "seed": seed, "attitude": att, "attitude_gps_accel": att,
                "calibrated": True, "attitude_calibrated": att, "attitude_calibrated_gps_accel": att,
                "position": {m: {a: v for a in PAXES} for m in ("gps", "ardupilot", "kalman")},
                "velocity": {m: {a: v for a in PAXES} for m in ("ardupilot", "kalman")}}

    s = summarize([res(1, 1.0), res(2, 3.0)], 16.0)
    want = float(np.std([1.0, 3.0], ddof=1) / math.sqrt(2))
    assert want == pytest.approx(1.0)
    for key in ("attitude_rmse_deg", "attitude_rmse_deg_gps_accel", "attitude_rmse_deg_calibrated",
                "attitude_rmse_deg_calibrated_gps_accel"):
        assert s[key]["thesis-bias10"]["dcm"]["roll"] == pytest.approx(2.0)  # the mean
        for n in FILTERS:
            for a in AXES:
                assert s[key + "_se"]["thesis-bias10"][n][a] == pytest.approx(want, rel=1e-12), key


# ------------------------------------------------------------------- the thesis's own figures


def _thesis_md() -> str:
    if not os.path.exists(THESIS_MD):
        pytest.skip(f"{THESIS_MD} absent (the thesis digest lives in /work/shared/design)")
    with open(THESIS_MD, encoding="utf-8") as fh:
        return fh.read()


def _nums(s: str) -> list:
    return [float(x) for x in re.findall(r"\d+\.\d+", s)]


def test_attitude_tables_3_2_and_3_3_match_thesis_md_cell_by_cell():
    # survivors 8, 9: every one of the 24 cells (4 filters x 2 tables x pitch, roll, yaw in the
    # thesis's printed order) equals thesis_tables' constant of that axis name exactly
    from quadsitl.thesis_tables import THESIS_ATTITUDE_RMSE_DEG as T

    text = _thesis_md()
    rows = {"ArduPilot DCM": "dcm", "Madgwick": "madgwick", "Suh": "suh", "Ferrarese": "ferrarese"}
    assert "| filter | table 3.2 (nominal bias) | table 3.3 (bias x 10) |" in text
    seen = 0
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0] in rows:
            f = rows[cells[0]]
            for col, sc in ((1, "thesis"), (2, "thesis-bias10")):
                vals = _nums(cells[col])
                assert len(vals) == 3, line
                got = [T[sc][f][a] for a in ("pitch", "roll", "yaw")]
                assert got == vals, (sc, f, got, vals)
            seen += 1
    assert seen == 4  # bound: all four filter rows found
    assert sorted(T) == ["thesis", "thesis-bias10"] and all(sorted(T[s]) == sorted(rows.values()) for s in T)


def test_suh_table_3_1_and_position_table_3_4_match_thesis_md():
    # table 3.1 (x, y, z read as roll, pitch, yaw) and 3.4 (x, y, z = north, east, down): every
    # number in THESIS.md equals report's constant exactly
    from quadsitl.commands.report import THESIS_POS, THESIS_SUH

    text = _thesis_md()
    i = text.index("Table 3.1 (Suh")
    block = text[i:text.index("\n\n", i)]
    orig_line = block[block.index("original"):block.index(";\nMonte Carlo")]
    mc_line = block[block.index("Monte Carlo 0"):]
    for key, line in (("original", orig_line), ("monte_carlo", mc_line)):
        vals = _nums(line)
        assert len(vals) == 6, line  # x, y, z, acc bias, gyro bias, cost
        row = THESIS_SUH[key]
        got = [row["attitude_rmse_deg"][a] for a in ("roll", "pitch", "yaw")]
        got += [row["accel_bias_rmse"], row["gyro_bias_rmse"], row["cost"]]
        assert got == vals, (key, got, vals)
    i = text.index("Table 3.4")
    rows = {"GPS alone": "gps", "ArduPilot": "ardupilot", "Kalman": "kalman"}
    seen = 0
    for line in text[i:].splitlines()[:12]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0] in rows:
            got = [THESIS_POS[rows[cells[0]]][a] for a in ("north", "east", "down")]
            assert got == [float(c) for c in cells[1:]], line
            seen += 1
    assert seen == 3  # bound: all three method rows found
