import math

import numpy as np
import pytest

from controller.errors import ConfigError
from controller.linkage import Linkage

LK = Linkage()


def test_jacobian_matches_finite_difference_of_eq12_over_working_range():
    h = 1e-6
    for q in np.linspace(-1.4, 1.4, 281):
        fd = (LK.position(q + h) - LK.position(q - h)) / (2 * h)
        assert LK.jacobian(q) == pytest.approx(fd, abs=1e-8)
        assert LK.position_and_jacobian(q) == pytest.approx((LK.position(q), LK.jacobian(q)), abs=1e-15)


def test_printed_eq13_is_not_the_derivative():
    # The paper's form divides l1 cos q by the root too; it disagrees with the true derivative.
    q = 0.5
    c, s = math.cos(q), math.sin(q)
    printed = (LK.l1 * c + LK.l1 ** 2 * c * s) / math.sqrt(LK.l2 ** 2 - LK.l1 ** 2 * c * c)
    assert abs(printed - LK.jacobian(q)) > 0.1


def test_jacobian_derivative_matches_finite_difference():
    h = 1e-6
    for q in np.linspace(-1.3, 1.3, 53):
        fd = (LK.jacobian(q + h) - LK.jacobian(q - h)) / (2 * h)
        assert LK.jacobian_dot_coeff(q) == pytest.approx(fd, abs=1e-6)


def test_known_values_and_inverse():
    assert LK.position(0.0) == pytest.approx(math.sqrt(0.8 ** 2 - 0.77 ** 2))
    assert LK.jacobian(0.0) == pytest.approx(0.77)
    for x in (0.1, 0.3, 1.0, 1.5):
        assert LK.position(LK.crank_angle(x)) == pytest.approx(x, abs=1e-12)
    with pytest.raises(ConfigError, match="trolley_position"):
        LK.crank_angle(1.6)


def test_bad_geometry_names_the_field():
    with pytest.raises(ConfigError, match="l2"):
        Linkage(0.8, 0.77)
