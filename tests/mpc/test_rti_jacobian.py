"""The RTI's constraint Jacobian: the gap rows by the chain rule through the RK4 stages
(:func:`models.discrete_map_jacobian`), checked against CasADi's AD of the expanded map and of the whole
constraint vector."""

import casadi as ca
import numpy as np
import pytest

from models import car_like, diff_drive, diff_drive_parametric, discrete_map, discrete_map_jacobian, figure_eight
from mpc import MPCConfig, NonlinearMPC
from mpc.backends.rti.build import build_functions

DT = 0.033


def _relative(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1.0))


@pytest.mark.parametrize("method,steps", [("rk4", 1), ("rk4", 2), ("euler", 3)])
@pytest.mark.parametrize("model", [diff_drive(), car_like()], ids=["diff_drive", "car"])
def test_the_chain_rule_jacobian_is_ad_of_the_expanded_map(model, method, steps):
    """(A, B) of discrete_map_jacobian = ca.jacobian of discrete_map in x and u, to round-off, at random
    points (states within 0.4 of zero, torques of the scenarios' size); the same sparsity."""
    F = discrete_map(model, DT, method, steps)
    x, u = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    ad = ca.Function("ad", [x, u], [ca.jacobian(F(x, u), x), ca.jacobian(F(x, u), u)])
    chain = discrete_map_jacobian(model, DT, method, steps)
    rng = np.random.default_rng(3)
    for _ in range(5):
        xv, uv = rng.uniform(-0.4, 0.4, model.nx), rng.uniform(-5e-3, 5e-3, model.nu)
        for got, want in zip(chain(xv, uv), ad(xv, uv)):
            assert _relative(got, want) < 1e-13
    for i in range(2):
        assert chain.sparsity_out(i) == ad.sparsity_out(i)
    # fewer operations than AD (the point of it)
    ad_cse = ca.Function("ad", [x, u], ad(x, u), {"cse": True})
    assert ca.Function("c", [x, u], chain(x, u), {"cse": True}).n_instructions() < ad_cse.n_instructions()


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="open parameters"):
        discrete_map_jacobian(diff_drive_parametric(), DT)
    with pytest.raises(ValueError, match="method"):
        discrete_map_jacobian(diff_drive(), DT, "rk5")


@pytest.mark.parametrize("model", [diff_drive(), car_like()], ids=["diff_drive", "car"])
def test_the_prepared_constraint_jacobian_is_ad_of_the_constraints(model):
    """The fresh preparation's A (from the chain rule) = ca.jacobian(g, w) of the transcription at its
    linearisation point and reference, entry by entry on the same sparsity."""
    controller = NonlinearMPC(model, figure_eight(), MPCConfig(dt=DT), solver="rti")
    backend = controller.backend
    fns = build_functions(controller.problem, {**backend.values, "codegen": False}, backend.options)
    ms = fns.transcription
    rng = np.random.default_rng(5)
    w_prev = rng.uniform(-0.5, 0.5, ms.layout.nw)
    out = fns.prep(w_prev=w_prev, t=1.3, cold=0.0, reference_prev=fns.horizon_reference(t=1.3 - DT)["reference"])
    p = np.r_[np.asarray(out["reference"]).ravel(), 1.3]
    jac = ca.Function("constraint_jacobian", [ms.w, ms.p], [ca.jacobian(ms.g, ms.w)])
    want = jac(out["w_lin"], p)
    assert want.sparsity() == fns.A_sp
    assert _relative(out["A"], want) < 1e-13
