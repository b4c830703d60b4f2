"""vsgate.planner.vs.bounds: the closed-form bound of one inequality in ṡ."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vsgate.planner.vs.bounds import max_x


@pytest.mark.parametrize("rho,gamma,delta", [(2.0, 0.5, 0.0), (2.0, 0.5, 0.3), (2.0, 0.5, -0.3), (1.0, -0.2, 1.5),
                                             (3.0, 0.0, 0.7)])
def test_max_x_is_the_first_root(rho, gamma, delta):
    x = float(max_x(rho, gamma, delta))
    y = math.sqrt(x)
    h = lambda y: rho - delta * y - gamma * y * y  # noqa: E731
    assert abs(h(y)) < 1e-9
    ys = np.linspace(0, y, 200)
    assert np.all(h(ys) >= -1e-9)


def test_max_x_unbounded_cases():
    assert np.isinf(max_x(1.0, -1.0, 0.0))  # convex, never crosses zero
    assert np.isinf(max_x(1.0, 0.0, -1.0))
    assert max_x(0.0, 1.0, 0.0) == 0.0
