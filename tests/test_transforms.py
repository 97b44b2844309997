"""kpam_bt.transforms: the closed-form quaternion conversion against SciPy's."""

import numpy as np
from scipy.spatial.transform import Rotation

from kpam_bt.transforms import from_pos_quat, make_X, to_pos_quat


def test_from_pos_quat_matches_scipy_for_unnormalised_quaternions():
    rng = np.random.default_rng(7)
    for _ in range(500):
        q_xyzw = rng.normal(size=4) * rng.uniform(0.2, 3.0)
        p = rng.normal(size=3)
        expected = make_X(Rotation.from_quat(q_xyzw).as_matrix(), p)
        np.testing.assert_allclose(from_pos_quat(p, q_xyzw), expected, atol=1e-14)


def test_from_pos_quat_round_trips_through_to_pos_quat():
    X = make_X(Rotation.from_euler("xyz", [0.3, -1.2, 2.5]).as_matrix(), [0.1, -0.2, 0.3])
    np.testing.assert_allclose(from_pos_quat(*to_pos_quat(X)), X, atol=1e-14)
