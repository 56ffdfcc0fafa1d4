"""The flat-earth longitude scale of quadsitl.frames (cos of the origin's latitude, in degrees)
and the floor of the millisecond wire times (protocol.units against protocol.hil)."""

import math

import numpy as np
import pytest

from protocol import hil, units
from quadsitl import frames as F

# origin latitudes of both hemispheres away from the equator (where cos 0 hides the unit)
LATITUDES = [44.22, -33.87, 51.5, 60.0, 12.5]


@pytest.mark.parametrize("lat0", LATITUDES)
def test_one_degree_of_longitude_is_the_parallel_arc(lat0):
    # on the sphere of radius R (frames.EARTH_RADIUS_M) one degree of longitude at latitude
    # lat0 is an arc of the parallel of radius R cos(lat0): 2 pi R / 360 cos(lat0) metres east;
    # one degree of latitude is 2 pi R / 360 north; the flat-earth map is linear, so to rounding
    origin = (lat0, 12.04, 30.0)
    deg_m = 2 * math.pi * F.EARTH_RADIUS_M / 360
    east_m = deg_m * math.cos(math.radians(lat0))
    p = F.geodetic_to_ned(lat0, 12.04 + 1.0, 30.0, origin)
    assert p[1] == pytest.approx(east_m, rel=1e-9)
    assert p[0] == 0.0 and p[2] == 0.0
    p = F.geodetic_to_ned(lat0 + 1.0, 12.04 - 2.0, 25.0, origin)
    np.testing.assert_allclose(p, [deg_m, -2 * east_m, 5.0], rtol=1e-9)


@pytest.mark.parametrize("lat0", LATITUDES)
def test_ned_to_geodetic_inverts_the_parallel_arc(lat0):
    # the inverse on its own (not only a round trip, which a wrong scale shared by both
    # directions would pass): east_m metres east is one degree of longitude, deg_m north one
    # degree of latitude, down -5 m is 5 m above the origin
    origin = (lat0, 12.04, 30.0)
    deg_m = 2 * math.pi * F.EARTH_RADIUS_M / 360
    east_m = deg_m * math.cos(math.radians(lat0))
    lat, lon, alt = F.ned_to_geodetic(np.array([0.0, east_m, 0.0]), origin)
    assert lon - 12.04 == pytest.approx(1.0, rel=1e-9) and lat == lat0 and alt == 30.0
    lat, lon, alt = F.ned_to_geodetic(np.array([deg_m, -2 * east_m, -5.0]), origin)
    assert lat - lat0 == pytest.approx(1.0, rel=1e-9)
    assert lon - 12.04 == pytest.approx(-2.0, rel=1e-9)
    assert alt == pytest.approx(35.0, abs=1e-12)


TIME_MS_FIELDS = [(m, f) for m, fs in units.FIELDS.items() for f, c in fs.items() if c is units.TIME_MS]


@pytest.mark.parametrize("time_usec", [0, 999, 1000, 1499, 1500, 1999, 2500, 4000 * 12345 + 1999])
def test_time_boot_ms_on_the_wire_is_the_frame_key_floor(time_usec):
    # time_boot_ms is whole milliseconds by floor (units.usec_to_ms; docs: "time_boot_ms of a
    # frame"), the same key hil.time_boot_ms_of_frame gives the answers to a frame: 1999 us and
    # 1500 us are in millisecond 1, not 2 (rounding would put an answer on the next frame's key)
    key = hil.time_boot_ms_of_frame(time_usec)
    assert key == time_usec // 1000
    assert units.usec_to_ms(time_usec) == key
    t_s = units.usec_to_s(time_usec)
    assert TIME_MS_FIELDS  # the table does carry millisecond times
    for msg, field in TIME_MS_FIELDS:
        assert units.FIELDS[msg][field].to_wire(t_s) == key, (msg, field)
