"""vsgate.planner.constraint.rnea: the C sweep of the torque path coefficients against Pinocchio's rnea (the reference)."""
from __future__ import annotations

import numpy as np
import pytest

from vsgate.planner.vs import kernel
from vsgate.planner.constraint.dynamics import InverseDynamics
from vsgate.planner.planning import cached_profile
from vsgate.planner.constraint.rnea import RneaKernel

pytestmark = pytest.mark.skipif(not kernel.AVAILABLE, reason="C kernel not built")


@pytest.mark.parametrize("name", ["ur10", "paper-arm"])
def test_coefficients_match_pinocchio(name):
    import pinocchio as pin

    model = cached_profile(name).model
    k = RneaKernel.of(model)
    assert k is not None
    rng = np.random.default_rng(7)
    q, dq, ddq = rng.uniform(-3, 3, (50, 6)), rng.uniform(-2, 2, (50, 6)), rng.uniform(-5, 5, (50, 6))
    d, c, g = k(q, dq, ddq)
    data = model.createData()
    zero = np.zeros(6)
    for i in range(len(q)):
        g_ref = pin.rnea(model, data, q[i], zero, zero).copy()
        np.testing.assert_allclose(g[i], g_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(d[i], pin.rnea(model, data, q[i], zero, dq[i]) - g_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(c[i], pin.rnea(model, data, q[i], dq[i], ddq[i]) - g_ref, rtol=0, atol=1e-10)


def test_inverse_dynamics_uses_the_kernel_on_one_thread_only():
    model = cached_profile("ur10").model
    assert InverseDynamics(model)._coefficients is not None
    assert InverseDynamics(model, threads=2)._coefficients is None


def test_uncovered_models_keep_pinocchio():
    import pinocchio as pin

    model = pin.Model()
    j = model.addJoint(0, pin.JointModelPZ(), pin.SE3.Identity(), "slide")
    model.appendBodyToJoint(j, pin.Inertia.Random(), pin.SE3.Identity())
    assert RneaKernel.of(model) is None
    assert InverseDynamics(model)._coefficients is None
