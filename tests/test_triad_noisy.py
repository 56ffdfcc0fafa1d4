"""TRIAD (estimators/triad.py) on noisy readings: gravity is the primary vector.

On exact readings both orderings of TRIAD give the true attitude, so tests/test_frames.py cannot
tell which vector is primary. With noise the measured angle between down and the field differs
from the reference angle by some delta, and the two orderings differ by at least |delta|: the
primary is mapped exactly onto its reference, the secondary only into the reference plane, so
with the field primary the estimated down is |delta| off the measured one (a rotation moves no
vector by more than its angle, so the two solutions are >= |delta| apart).

Oracle: scipy's Rotation.align_vectors with weights [inf, 1], which aligns the primary exactly
and then turns about it to best align the secondary, i.e. puts the secondary in the plane of the
references: the same solution as gravity-primary TRIAD for any noise, so the two agree to
float64 rounding whatever the noise level.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from estimators.triad import triad_quat
from quadsitl import frames as F

SEED = 20141213
M_N = F.mag_field_ned(1.0, np.radians(60.7), np.radians(2.5))
DOWN_N = np.array([0.0, 0.0, 1.0])
ACCEL_SIGMA = 0.05  # m/s^2 per axis: 0.05 / 9.8 = 5 mrad of direction noise on the down vector
MAG_SIGMA = 0.01  # of a unit field per axis: 10 mrad on the field direction
# rounding: each solution is a few cross products and a 3x3 product of unit vectors (a few
# ulp per entry), scipy's by another route (measured 4e-15 apart): 1e-12 leaves room
ROUND = 1e-12


def _angle(u, v):
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    return np.arctan2(np.linalg.norm(np.cross(u, v)), u @ v)


def _noisy_cases(n=100):
    rng = np.random.default_rng(SEED)
    rots = Rotation.random(n, random_state=SEED)
    for r in rots:
        accel_b = r.inv().apply(-F.G_N) + ACCEL_SIGMA * rng.standard_normal(3)
        mag_b = 0.47 * (r.inv().apply(M_N) + MAG_SIGMA * rng.standard_normal(3))
        yield r, accel_b, mag_b


def test_noisy_triad_is_the_gravity_primary_wahba_solution():
    deltas = []
    for r, accel_b, mag_b in _noisy_cases():
        down_b = -accel_b / np.linalg.norm(accel_b)
        R = F.quat_to_dcm(triad_quat(accel_b, mag_b, M_N))
        est, _ = Rotation.align_vectors([DOWN_N, M_N], [down_b, mag_b], weights=[np.inf, 1.0])
        # agreement with the oracle to rounding (noise does not enter: same problem, same answer)
        np.testing.assert_allclose(R, est.as_matrix(), rtol=0, atol=ROUND)
        # the primary is exact: the estimated attitude maps the measured down onto NED down
        np.testing.assert_allclose(R @ down_b, DOWN_N, rtol=0, atol=ROUND)
        # ... so the tilt error is the accelerometer's noise angle, exactly
        true_down_b = r.inv().apply(DOWN_N)
        est_down_b = R.T @ DOWN_N
        assert abs(_angle(est_down_b, true_down_b) - _angle(down_b, true_down_b)) < 1e-9
        # the secondary is only in the plane: the field is not mapped exactly (it is |delta| off)
        delta = _angle(down_b, mag_b) - _angle(DOWN_N, M_N)
        assert abs(_angle(R @ mag_b, M_N) - abs(delta)) < 1e-9
        deltas.append(abs(delta))
    # the noise makes the two orderings distinguishable on every sample: |delta| (std ~11 mrad
    # from 5 and 10 mrad of direction noise) is far above ROUND, so a field-primary TRIAD would
    # miss the oracle by >= |delta| and the measured down by |delta|
    assert min(deltas) > 1e6 * ROUND
    assert 3e-3 < np.sqrt(np.mean(np.square(deltas))) < 3e-2
