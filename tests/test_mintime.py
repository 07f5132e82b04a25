"""The minimum-time limit: feasible, at rest at the end, monotone in the limits."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from fjr_opt.mintime import min_time_step
from fjr_opt.plant import equilibrium, full_model, param_vector


@pytest.fixture(scope="module")
def step45(params):
    return min_time_step(params, np.radians(45), N=30)


def test_min_time_trajectory_is_a_true_rest_to_rest_step(params, step45):
    r = step45
    assert r.status == "Solve_Succeeded"
    assert 0.3 < r.T < 10
    assert np.abs(r.V).max() <= params.motor.voltage_limit.nominal + 1e-6
    assert np.abs(r.x[:, 4]).max() <= params.motor.current_max.nominal + 1e-6
    # replay the piecewise-constant voltage with cvodes (independent of the RK4 used inside)
    p = param_vector(params)
    f = full_model()
    x = ca.SX.sym("x", 6)
    V = ca.SX.sym("V")
    dt = r.T / len(r.V)
    I = ca.integrator("I", "cvodes", {"x": x, "p": V, "ode": f(x, V, r.theta_d, 0, p)}, 0, dt,
                      {"abstol": 1e-10, "reltol": 1e-10})
    xk = np.zeros(6)
    for v in r.V:
        xk = np.array(I(x0=xk, p=v)["xf"]).ravel()
    eq = equilibrium(p, r.theta_d)
    assert abs(xk[0] - eq.x[0]) < np.radians(0.5)          # arrives (RK4 vs cvodes)
    assert abs(xk[1]) < 0.05 and abs(xk[3]) < 0.05           # at rest


def test_more_voltage_is_faster(params, step45):
    slow = min_time_step(params, np.radians(45), N=30, v_max=12.0)
    assert slow.T > step45.T * 1.2


def test_larger_step_takes_longer(params, step45):
    r = min_time_step(params, np.radians(120), N=30)
    assert r.T > step45.T


def test_a_failed_solve_is_retried_from_the_plants_own_estimate_and_every_failure_is_named(params, monkeypatch):
    """IPOPT can stop at a point of local infeasibility from one initial guess (seen on a random small servo's
    18 deg step from T_guess = 1.5 s) and solve from another: the first solve is made to fail here."""
    from fjr_opt.errors import ModelError
    from fjr_opt.mintime import time_estimate

    est = time_estimate(params, 0.0, np.radians(45))
    assert 0.5 < est < 1.5  # the rigid robot at the stall torque: rough, below the flexible robot's T_min
    real, seen = ca.Opti.solve, []

    def fail_first(self):
        seen.append(1)
        sol = real(self)
        if len(seen) == 1:
            raise RuntimeError("made to fail")
        return sol

    monkeypatch.setattr(ca.Opti, "solve", fail_first)
    r = min_time_step(params, np.radians(45), N=30)
    assert len(seen) == 2 and r.status == "Solve_Succeeded"
    monkeypatch.setattr(ca.Opti, "solve", real)
    ref = min_time_step(params, np.radians(45), N=30, T_guess=est)  # the retry's guess, solved directly
    assert r.T == pytest.approx(ref.T, rel=1e-9)

    def fail_always(self):
        real(self)
        raise RuntimeError("made to fail")

    monkeypatch.setattr(ca.Opti, "solve", fail_always)
    with pytest.raises(ModelError) as exc:
        min_time_step(params, np.radians(45), N=30)
    msg = str(exc.value)
    assert "IPOPT failed from every initial guess" in msg and msg.count(" from T = ") == 4
    assert f"from T = {est:.3g} s" in msg and f"from T = {2 * est:.3g} s" in msg
