"""GPS latency off the half-frame: the late receiver's interpolation weight (sitl/sensors/gps.py,
``_truth_at``) puts each epoch at its own place between two frames, not its mirror image
(tests/test_gps_latency.py's 0.302 s latency sits half-way, where the two coincide)."""

import numpy as np
import pytest
from test_gps_latency import ORIGIN, SEED, _truth

from quadsitl.frames import geodetic_to_ned
from sitl.sensors.gps import Gps, GpsParams

DT = 0.004  # s, 250 Hz frames
LATENCY = 0.301  # s: 75.25 frames, so each epoch t - 0.301 lies 3/4 of the way between frames


def test_a_late_fix_a_quarter_frame_off_describes_the_truth_of_its_epoch():
    # GIVEN the same seed with and without a 0.301 s latency, 250 Hz frames of a constantly
    # accelerating vehicle (p = a t^2 / 2). THEN every fix of the late receiver is the truth at
    # t - 0.301 s plus exactly the prompt receiver's errors at t: position to the error of
    # linear interpolation of a parabola at fraction w = 3/4 of a frame,
    # |a| / 2 w (1 - w) dt^2 = 3/32 |a| dt^2 per axis (1.2e-6 m north; plus 1e-7 for the
    # geodetic round trip), velocity to 1e-12 m/s (linear in t: interpolation is exact); the weight's
    # mirror (w = 1/4 for 3/4) would be off by (1 - 2w)|v| dt = 0.5 |v| dt, millimetres.
    a = np.array([0.8, -0.5, 0.1])
    w = 0.75
    tol_p = np.abs(a) / 2 * w * (1 - w) * DT * DT + 1e-7
    out = {}
    for lat in (0.0, LATENCY):
        gps = Gps(GpsParams(latency_s=lat), ORIGIN, np.random.default_rng(SEED))
        fixes = []
        for k in range(int(6 / DT) + 1):
            t = k * DT
            f = gps.update(t, _truth(t))
            if f is not None:
                fixes.append((k, t, f))
        out[lat] = fixes
    assert [k for k, _, _ in out[0.0]] == [k for k, _, _ in out[LATENCY]]
    assert len(out[0.0]) == 7  # 1 Hz epochs at 0..6 s
    worst = np.zeros(3)
    for (_, t, f0), (_, _, f1) in zip(out[0.0], out[LATENCY]):
        p0 = geodetic_to_ned(f0.lat_deg, f0.lon_deg, f0.alt_m, ORIGIN)
        p1 = geodetic_to_ned(f1.lat_deg, f1.lon_deg, f1.alt_m, ORIGIN)
        te = max(t - LATENCY, 0.0)  # the first epoch: the oldest frame seen
        d = np.abs((p1 - _truth(te).p_n) - (p0 - _truth(t).p_n))
        assert np.all(d <= tol_p), (t, d, tol_p)
        worst = np.maximum(worst, d)
        np.testing.assert_allclose(f1.v_n - _truth(te).v_n, f0.v_n - _truth(t).v_n, rtol=0, atol=1e-12)
        assert f1.t_s == f0.t_s == t
        assert f1.utc_s == pytest.approx((f0.utc_s - LATENCY) % 86400.0, abs=1e-9)
    assert worst[0] > 0.5 * tol_p[0]  # the epochs do fall between frames: the bound is reached
