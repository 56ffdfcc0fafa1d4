"""Conventions, stated once (docs/conventions.md explains them).

* Earth frame NED, body frame FRD.
* Quaternions are scalar-first Hamilton ``[w, x, y, z]``; ``q_nb`` rotates a body vector into
  NED: ``v_n = q_nb (x) [0, v_b] (x) conj(q_nb)``, equivalently ``v_n = R_nb @ v_b``.
* Euler angles are the aerospace ZYX sequence (yaw, then pitch, then roll), radians.
* Gravity is ``[0, 0, +GRAVITY]`` in NED; an accelerometer reads specific force
  ``f_b = R_nb.T @ (a_n - g_n)``, so a level vehicle at rest reads ``[0, 0, -GRAVITY]``.

This module is the shared-types layer: ``sitl``, ``estimators`` and ``protocol`` may all import
it; it imports only numpy.  Functions accept a single quaternion of shape (4,) or a stack of
shape (..., 4) unless noted.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY = 9.80665
"""Standard gravity, m/s^2 (the only place the number is typed)."""

G_N = np.array([0.0, 0.0, GRAVITY])
"""Gravity vector in NED, m/s^2."""

EARTH_RADIUS_M = 6378137.0
"""WGS-84 equatorial radius, m; used for the flat-earth NED origin conversion."""

R_AIR = 287.05287
"""Specific gas constant of dry air, J/(kg K) (ICAO standard atmosphere)."""

P0_PA = 101325.0
"""Sea-level standard pressure, Pa."""

T0_K = 288.15
"""Sea-level standard temperature, K."""

LAPSE_K_PER_M = 0.0065
"""Troposphere temperature lapse rate, K/m."""

ZERO_CELSIUS_K = 273.15

IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])


def _as_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape[-1] != 4:
        raise ValueError(f"expected a quaternion with last dimension 4, got shape {q.shape}")
    return q


def quat_mul(p, q) -> np.ndarray:
    """Hamilton product ``p (x) q``."""
    p = _as_q(p)
    q = _as_q(q)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_conj(q) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = _as_q(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q) -> np.ndarray:
    """Unit quaternion with non-negative scalar part (the canonical sign)."""
    q = _as_q(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("cannot normalise a zero quaternion")
    q = q / n
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_dcm(q) -> np.ndarray:
    """Rotation matrix ``R_nb`` (body to NED) of a unit quaternion ``q_nb``."""
    q = _as_q(q)
    if q.ndim == 1:
        # one quaternion (twice a simulator frame): the same expressions on Python floats, the
        # same IEEE doubles (bit-identical, tested), at a quarter of the array path's 6.6 us
        w, x, y, z = q.tolist()
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def dcm_to_quat(r) -> np.ndarray:
    """Unit quaternion (scalar part >= 0) of a rotation matrix ``R_nb`` (Shepperd's method)."""
    r = np.asarray(r, dtype=float)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"expected a rotation matrix of shape (..., 3, 3), got {r.shape}")
    flat = r.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        cand = (tr, m[0, 0], m[1, 1], m[2, 2])
        k = int(np.argmax(cand))
        if k == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
            q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
        elif k == 1:
            s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
            q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
        elif k == 2:
            s = 2.0 * math.sqrt(max(1.0 - m[0, 0] + m[1, 1] - m[2, 2], 0.0))
            q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
        else:
            s = 2.0 * math.sqrt(max(1.0 - m[0, 0] - m[1, 1] + m[2, 2], 0.0))
            q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
        out[i] = q
    return quat_normalize(out).reshape(r.shape[:-2] + (4,))


def quat_rotate(q, v) -> np.ndarray:
    """Rotate vector(s) ``v`` by ``q``: ``R(q) @ v`` (body to NED for ``q_nb``)."""
    return np.einsum("...ij,...j->...i", quat_to_dcm(q), np.asarray(v, dtype=float))


def quat_from_euler(roll, pitch, yaw) -> np.ndarray:
    """``q_nb`` from aerospace ZYX Euler angles (rad)."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def quat_to_euler(q) -> np.ndarray:
    """Aerospace ZYX Euler angles ``[roll, pitch, yaw]`` (rad) of ``q_nb``; yaw in (-pi, pi]."""
    q = _as_q(q)
    if q.ndim == 1:  # one quaternion: plain floats (this runs several times per frame)
        w, x, y, z = q.tolist()
        return np.array([
            math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(min(1.0, max(-1.0, 2 * (w * y - z * x)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
        ])
    w, x, y, z = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_from_rotvec(rv) -> np.ndarray:
    """Quaternion of a rotation vector (axis times angle, rad)."""
    rv = np.asarray(rv, dtype=float)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 near zero
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5 - angle**2 / 48)
    return np.concatenate([np.cos(half), k * rv], axis=-1)


def quat_to_rotvec(q) -> np.ndarray:
    """Rotation vector (rad) of a unit quaternion, angle in [0, pi]."""
    q = quat_normalize(q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return k * q[..., 1:]


def quat_angle(p, q) -> np.ndarray:
    """Angle (rad, in [0, pi]) of the rotation taking ``q`` to ``p``, sign-invariant."""
    d = np.abs(np.sum(_as_q(p) * _as_q(q), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def skew(v) -> np.ndarray:
    """Cross-product matrix ``[v x]`` so that ``skew(a) @ b == cross(a, b)``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def wrap_pi(a):
    """Wrap angle(s) to (-pi, pi]."""
    return -((-np.asarray(a) + np.pi) % (2 * np.pi) - np.pi)


def euler_error(q_est, q_true) -> np.ndarray:
    """Per-axis Euler-angle error ``[roll, pitch, yaw]`` (rad), each wrapped to (-pi, pi]."""
    return wrap_pi(quat_to_euler(q_est) - quat_to_euler(q_true))


def mag_field_ned(intensity, inclination_rad, declination_rad) -> np.ndarray:
    """Earth magnetic field vector in NED from intensity, dip (positive down) and declination
    (positive east of true north), in the unit of ``intensity``."""
    h = intensity * math.cos(inclination_rad)
    return np.array(
        [h * math.cos(declination_rad), h * math.sin(declination_rad), intensity * math.sin(inclination_rad)]
    )


def geodetic_to_ned(lat_deg, lon_deg, alt_m, origin) -> np.ndarray:
    """Flat-earth NED position (m) of a geodetic point relative to ``origin`` = (lat, lon, alt)
    (degrees, degrees, metres above MSL); longitude scaled by cos(origin latitude)."""
    lat0, lon0, alt0 = origin
    d = EARTH_RADIUS_M * math.pi / 180.0
    lat = np.asarray(lat_deg, dtype=float)
    lon = np.asarray(lon_deg, dtype=float)
    north = (lat - lat0) * d
    dlon = lon - lon0
    # across the antimeridian (-179.99 east of 179.99): the short way round; a difference
    # already within +-180 deg is used as it is, bit for bit (and costs one comparison)
    if dlon.ndim == 0:  # one point (the per-frame call): plain floats
        dl = float(dlon)
        dlon = (dl + 180.0) % 360.0 - 180.0 if abs(dl) > 180.0 else dl
    elif np.any(np.abs(dlon) > 180.0):
        dlon = np.where(np.abs(dlon) > 180.0, (dlon + 180.0) % 360.0 - 180.0, dlon)
    east = dlon * d * math.cos(math.radians(lat0))
    down = -(np.asarray(alt_m, dtype=float) - alt0)
    return np.stack([north, east, down], axis=-1)


def ned_to_geodetic(p_n, origin) -> tuple:
    """Inverse of :func:`geodetic_to_ned`: ``(lat_deg, lon_deg, alt_m)``."""
    lat0, lon0, alt0 = origin
    p_n = np.asarray(p_n, dtype=float)
    d = EARTH_RADIUS_M * math.pi / 180.0
    lat = lat0 + p_n[..., 0] / d
    lon = lon0 + p_n[..., 1] / (d * math.cos(math.radians(lat0)))
    alt = alt0 - p_n[..., 2]
    return lat, lon, alt


def isa_pressure(alt_m, p_ground_pa=P0_PA, t_ground_k=T0_K, alt_ground_m=0.0):
    """Static pressure (Pa) at ``alt_m`` in a standard troposphere whose base conditions are
    ``p_ground_pa`` and ``t_ground_k`` at ``alt_ground_m`` (THESIS.md eq. 1.1, with its g)."""
    h = np.asarray(alt_m, dtype=float) - alt_ground_m
    expo = GRAVITY / (LAPSE_K_PER_M * R_AIR)
    return p_ground_pa * (1.0 - LAPSE_K_PER_M * h / t_ground_k) ** expo


def isa_altitude(p_pa, p_ground_pa=P0_PA, t_ground_k=T0_K, alt_ground_m=0.0):
    """Altitude (m) of pressure ``p_pa``: the exact inverse of :func:`isa_pressure`."""
    expo = (LAPSE_K_PER_M * R_AIR) / GRAVITY
    ratio = np.asarray(p_pa, dtype=float) / p_ground_pa
    return alt_ground_m + t_ground_k / LAPSE_K_PER_M * (1.0 - ratio**expo)
