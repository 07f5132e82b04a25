"""The physical limit: minimum-time rest-to-rest steps on the full model.

``min_time_step`` solves, with CasADi Opti and IPOPT, the optimal control
problem

    minimise T  over V(t), T
    subject to  the full 6-state model (smooth truths), rest at 0 at t = 0,
                rest at theta_d at t = T (the state equals the equilibrium, so
                holding V* afterwards keeps it there),
                |V| <= voltage limit, |i_a| <= i_max,

by multiple shooting: N intervals of length T/N with piecewise-constant
voltage, each integrated by RK4 substeps. The result is the fastest any
controller can make the step under the same limits — the yardstick for the
certified design's settling time.

A stiff armature (``L/R`` shorter than the RK4 substep, as on a small servo:
0.18 mH / 2.6 ohm = 69 us) would make that RK4 unstable, and a substep short
enough for it would make the NLP hundreds of times larger. There the armature
is taken as quasi-static (``armature="auto"``): ``i_a = (V - K_b dtheta2) / R``
drives the full model's mechanics (its saturating motor torque included) on
the 4 mechanical states, with the same current bound on that ``i_a``. The
full model's current lags each step of the piecewise-constant voltage by a
few ``L/R``, so the quasi-static ``T`` is a little shorter: on the Quanser
servo (``models/quanser_rotflex.toml``), 45 deg with N = 40 intervals, 0.2685 s
against 0.2706 s on the full model with 80 RK4 substeps per interval
(0.8 %, about one ``L/R`` per interval; ``tests/test_verify_tracking.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import ModelError
from .params import Params
from .plant import PlantOptions, equilibrium, full_model, param_dict, param_vector, rk4

__all__ = ["MinTimeResult", "min_time_step", "time_estimate"]


@dataclass(frozen=True)
class MinTimeResult:
    """Minimum-time step.

    Attributes
    ----------
    theta_d : float
        Setpoint (rad).
    T : float
        Minimum time (s).
    t : ndarray (N+1,)
    x : ndarray (N+1, 6)
    V : ndarray (N,)
        Piecewise-constant voltage on each interval.
    status : str
        IPOPT's return status.
    iterations : int
    armature : str
        ``"full"`` (the 6-state model) or ``"quasi-static"`` (module
        docstring; ``x``'s ``i_a`` column is then the quasi-static current of
        the interval that starts at each node, and ``int_e`` is 0).
    """

    theta_d: float
    T: float
    t: np.ndarray
    x: np.ndarray
    V: np.ndarray
    status: str
    iterations: int
    armature: str = "full"


def time_estimate(params: Params, theta_0: float, theta_d: float, *, payload: float | None = None,
                  v_max: float | None = None, i_max: float | None = None) -> float:
    """A rough rest-to-rest time (s) of the rigid robot: bang-bang at the stall torque, speed-limited.

    The motor and the link as one rigid inertia ``J + I_L + m_P l^2``, driven
    at ``K_m min(i_max, V_lim / R)`` (gravity, friction and the spring left
    out), its speed limited to ``V_lim / K_b``. Used as an initial guess of
    ``T`` (within a factor of about 1.5 of ``T_min`` on the robots of
    ``models/``), not as a bound.
    """
    P = param_dict(param_vector(params, "no_vibration", payload=payload))
    v = params.motor.voltage_limit.nominal if v_max is None else v_max
    i = min(params.motor.current_max.nominal if i_max is None else i_max, v / P["R"])
    acc = P["K_m"] * i / (P["J"] + P["I_L"] + P["m_P"] * P["l"] ** 2)
    d, w = abs(theta_d - theta_0), v / P["K_b"]
    if d <= 0 or acc <= 0:
        return 1.0
    return float(d / w + w / acc if np.sqrt(d * acc) > w else 2.0 * np.sqrt(d / acc))


def _rk4(f, x, u, td, p, h, n):
    return rk4(lambda z: f(z, u, td, 0, p), x, h, n)


def min_time_step(
    params: Params,
    theta_d: float,
    *,
    theta_0: float = 0.0,
    N: int = 60,
    substeps: int = 6,
    payload: float | None = None,
    friction: str = "no_vibration",
    v_max: float | None = None,
    i_max: float | None = None,
    T_guess: float = 1.5,
    armature: str = "auto",
) -> MinTimeResult:
    """Minimum-time rest-to-rest step from ``theta_0`` to ``theta_d`` (rad).

    Parameters
    ----------
    params : Params
    theta_d, theta_0 : float
        Target and initial link angles (rad); both are rest states.
    N : int
        Shooting intervals (piecewise-constant voltage).
    substeps : int
        RK4 steps per interval.
    payload : float, optional
    friction : str
        Friction set of the smooth model.
    v_max, i_max : float, optional
        Limits (default: the drive's voltage limit and the motor's i_max).
    T_guess : float
        Initial guess of ``T`` (s). Where IPOPT fails from it, the solve is
        retried from :func:`time_estimate` and from twice and half of it.
    armature : {"auto", "full", "quasi-static"}
        The armature's model (module docstring); ``"auto"`` takes the
        quasi-static one when ``L/R`` is shorter than the RK4 substep at
        ``T_guess``.

    Raises
    ------
    ModelError
        If IPOPT does not find a feasible minimum-time trajectory.
    """
    if armature not in ("auto", "full", "quasi-static"):
        raise ModelError(f"armature: expected 'auto', 'full' or 'quasi-static', got {armature!r}")
    p = param_vector(params, friction, payload=payload)
    P = param_dict(p)
    v_max = params.motor.voltage_limit.nominal if v_max is None else v_max
    i_max = params.motor.current_max.nominal if i_max is None else i_max
    if armature == "auto":
        armature = "quasi-static" if P["L"] / P["R"] < T_guess / N / substeps else "full"
    x0 = equilibrium(p, theta_0).x
    xf = equilibrium(p, theta_d).x
    nx = 6 if armature == "full" else 4
    # one shooting interval as a Function of (x, V, T)
    xs, us, Ts = ca.MX.sym("x", nx), ca.MX.sym("V"), ca.MX.sym("T")
    f = full_model(PlantOptions())
    if armature == "full":
        end = _rk4(f, xs, us, theta_d, p, Ts / N / substeps, substeps)
    else:
        def mech(z):  # the full model's mechanics driven by the quasi-static current
            return f(ca.vertcat(z, (us - P["K_b"] * z[3]) / P["R"], 0), us, theta_d, 0, p)[:4]

        end = rk4(mech, xs, Ts / N / substeps, substeps)
    step = ca.Function("interval", [xs, us, Ts], [end])
    opti = ca.Opti()
    X = opti.variable(nx, N + 1)
    U = opti.variable(1, N)
    T = opti.variable()
    opti.minimize(T)
    opti.subject_to(T >= 0.05)
    opti.subject_to(T <= 20.0)
    F = step.map(N)
    opti.subject_to(X[:, 1:] == F(X[:, :-1], U, T))
    if armature == "full":
        opti.subject_to(X[:5, 0] == x0[:5])
        opti.subject_to(X[5, 0] == 0)
        opti.subject_to(X[:5, N] == xf[:5])          # int_e is free
        opti.subject_to(opti.bounded(-i_max, X[4, :], i_max))
    else:
        opti.subject_to(X[:, 0] == x0[:4])
        opti.subject_to(X[:, N] == xf[:4])
        # the quasi-static current at both ends of every interval
        for k in (slice(0, N), slice(1, N + 1)):
            opti.subject_to(opti.bounded(-i_max, (U - P["K_b"] * X[3, k]) / P["R"], i_max))
    opti.subject_to(opti.bounded(-v_max, U, v_max))
    s = np.linspace(0, 1, N + 1)
    opti.solver("ipopt", {"print_time": False},
                {"print_level": 0, "max_iter": 3000, "tol": 1e-8, "sb": "yes"})
    # IPOPT can stop at a point of local infeasibility from one initial guess and solve from another (a
    # step of 18 deg on a small servo, T_min 0.17 s, failed from T_guess = 1.5 s): retry from the plant's
    # own estimate, then twice and half of it
    est = time_estimate(params, theta_0, theta_d, payload=payload, v_max=v_max, i_max=i_max)
    failed = []
    for guess in (T_guess, est, 2.0 * est, 0.5 * est):
        guess = float(min(max(guess, 0.05), 20.0))
        opti.set_initial(T, guess)
        opti.set_initial(X, np.outer(x0[:nx], 1 - s) + np.outer(xf[:nx], s))
        opti.set_initial(U, np.sign(theta_d - theta_0) * v_max * 0.5)
        try:
            sol = opti.solve()
            break
        except RuntimeError:
            failed.append(f"{opti.stats().get('return_status')} from T = {guess:.3g} s")
    else:
        raise ModelError(f"minimum-time step to {np.degrees(theta_d):.1f} deg: IPOPT failed from every initial "
                         f"guess ({'; '.join(failed)})")
    st = sol.stats()
    Tv = float(sol.value(T))
    x = np.array(sol.value(X)).T
    Vs = np.atleast_1d(np.array(sol.value(U))).ravel()
    if armature != "full":
        ia = (np.append(Vs, Vs[-1]) - P["K_b"] * x[:, 3]) / P["R"]
        x = np.column_stack([x, ia, np.zeros(N + 1)])
    return MinTimeResult(
        theta_d=float(theta_d),
        T=Tv,
        t=np.linspace(0, Tv, N + 1),
        x=x,
        V=Vs,
        status=str(st.get("return_status")),
        iterations=int(st.get("iter_count", -1)),
        armature=armature,
    )
