"""The flatness inverse of the plant: from a link trajectory to the state and voltage.

The link angle ``theta1`` is a flat output of the flexible joint (DESIGN §8):
given ``theta1(t)`` and its derivatives, every state and the input follow
algebraically. With ``I1 = I_L + m_P l^2`` and ``G = (m_L/2 + m_P) g l``::

    tau(t)   = I1 th'' + G sin th + F_VL th' + F_CL tanh(c_CL th')   link torque needed
    phi      = U_c^-1(tau)                  (4 Newton steps: branch-free, exports to C)
    theta2   = th + phi,  dtheta2 = th' + phi',  ddtheta2 = th'' + phi''
    tau_m    = J ddtheta2 + U_c(phi) + F_Va dtheta2 + U_Ca(dtheta2)   motor torque needed
    i_a      = i_max atanh(tau_m / (K_m i_max))                        saturating motor inverted
    V        = R i_a + L di_a/dt + K_b dtheta2

with ``phi' = tau' / U_c'(phi)``, ``phi'' = (tau'' - U_c''(phi) phi'^2) / U_c'(phi)``
and ``phi''' = (tau''' - 3 U_c'' phi' phi'' - U_c''' phi'^3) / U_c'(phi)``. The
derivatives of ``tau`` are written out (chain rule), so the voltage needs
``theta1`` up to its fifth derivative (the armature term ``L di_a/dt``).

Two models (``model``):

``"full"`` (the lab law's feed-forward)
    the full model's smooth truths, as :func:`fjr_opt.plant.full_model` has
    them: link Coulomb friction ``F_CL tanh(c_CL w)``, the saturating motor
    torque ``K_m i_max tanh(i_a / i_max)`` and the armature inductance. With
    this voltage and no feedback the full model follows ``theta1(t)``
    exactly (tested to 1e-9 rad).
``"design"``
    the reduced design model (:func:`fjr_opt.plant.design_model`): no link
    Coulomb friction, the linear motor ``K_m i_a``, ``L = 0``. With this
    voltage the design model follows ``theta1(t)`` exactly.

The actuator Coulomb friction ``U_Ca`` is the smooth (2.8) with the
coefficient set given (the lab law passes the set that matches its
vibration signal: with the signal on, the ``vibration`` set is what the
gearbox shows).

Everything is pure arithmetic on numpy arrays or CasADi expressions alike,
so the same code is the feed-forward of the exported law and of the
synthesis' budget check.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from .errors import ModelError
from .plant import param_dict, spring_torque

__all__ = ["MODELS", "NEWTON_STEPS", "inverse"]

#: The models the inverse is written for.
MODELS: tuple[str, ...] = ("full", "design")
#: Newton steps of ``U_c^-1`` (from ``tau / a1``): the spring is nearly linear
#: (``|3 a3 phi^2| < 0.1 a1`` on the paper's robot), 4 steps reach machine precision.
NEWTON_STEPS = 4


def _lib(*xs):
    return ca if any(isinstance(x, (ca.SX, ca.MX, ca.DM)) for x in xs) else np


def inverse(ref: Sequence, p, friction: Sequence | None = None, *, model: str = "full",
            payload=None) -> Mapping[str, object]:
    """States, current and voltage along a link trajectory.

    Parameters
    ----------
    ref : sequence of 6 arrays or CasADi expressions
        ``theta1`` and its derivatives 1 to 5 (:func:`fjr_opt.reference.profile`).
        ``model="design"`` needs only the first five.
    p : ndarray or casadi.SX
        Parameter vector (:data:`fjr_opt.plant.PARAM_NAMES` order).
    friction : (beta, A, B, C), optional
        Smooth actuator Coulomb friction coefficients; default the ones in ``p``.
    model : {"full", "design"}
    payload : float or expression, optional
        Payload mass replacing ``p``'s ``m_P`` (the law's declared payload).

    Returns
    -------
    dict
        ``theta1, dtheta1, theta2, dtheta2, ddtheta2, phi, i_a, V``,
        ``tau_motor`` (the motor torque needed) and ``tau_link`` (the torque
        the spring must pass to the link), each shaped like the inputs.
        Where the motor torque needed reaches ``K_m i_max`` (no current can
        give it) ``i_a`` and ``V`` are not finite (numpy) — the budget check
        treats that as over budget.
    """
    if model not in MODELS:
        raise ModelError(f"flatness model must be one of {', '.join(MODELS)}, got {model!r}")
    lib = _lib(*ref, p, *(friction or ()), payload)
    P = param_dict(p)
    mP = P["m_P"] if payload is None else payload
    th, d1, d2, d3, d4 = ref[0], ref[1], ref[2], ref[3], ref[4]
    full = model == "full"
    I1 = P["I_L"] + mP * P["l"] ** 2
    G = (P["m_L"] / 2 + mP) * P["g"] * P["l"]
    F = P["F_VL"]
    s, c = lib.sin(th), lib.cos(th)
    tau = I1 * d2 + G * s + F * d1
    tau1 = I1 * d3 + G * c * d1 + F * d2
    tau2 = I1 * d4 + G * (c * d2 - s * d1 ** 2) + F * d3
    if full:
        d5 = ref[5]
        tau3 = I1 * d5 + G * (c * d3 - 3 * s * d1 * d2 - c * d1 ** 3) + F * d4
        # link Coulomb friction y = F_CL tanh(k w), w = th': y', y'', y'''
        Fc, k = P["F_CL"], P["c_CL"]
        tw = lib.tanh(k * d1)
        sw = 1 - tw * tw                       # sech^2
        dtw = k * sw * d2                      # d/dt tanh
        dsw = -2 * tw * dtw                    # d/dt sech^2
        ddtw = k * (dsw * d2 + sw * d3)
        ddsw = -2 * (dtw * dtw + tw * ddtw)
        tau = tau + Fc * tw
        tau1 = tau1 + Fc * dtw
        tau2 = tau2 + Fc * ddtw
        tau3 = tau3 + Fc * k * (ddsw * d2 + 2 * dsw * d3 + sw * d4)
    a1, a3, a5 = P["a1"], P["a3"], P["a5"]
    phi = tau / a1
    for _ in range(NEWTON_STEPS):
        phi = phi - (spring_torque(phi, a1, a3, a5) - tau) / (a1 + 3 * a3 * phi ** 2 + 5 * a5 * phi ** 4)
    U1 = a1 + 3 * a3 * phi ** 2 + 5 * a5 * phi ** 4
    U2 = 6 * a3 * phi + 20 * a5 * phi ** 3
    p1 = tau1 / U1
    p2 = (tau2 - U2 * p1 ** 2) / U1
    th2, w2, acc2 = th + phi, d1 + p1, d2 + p2
    beta, A, B, C = ((P["beta"], P["A"], P["B"], P["C"]) if friction is None else tuple(friction))
    tc = lib.tanh(C * w2)
    Uca = beta * (tc + A * w2 / (1 + B * w2 * w2))
    Uc = spring_torque(phi, a1, a3, a5)
    tm = P["J"] * acc2 + Uc + P["F_Va"] * w2 + Uca
    Km, Kb, R = P["K_m"], P["K_b"], P["R"]
    if full:
        U3 = 6 * a3 + 60 * a5 * phi ** 2
        p3 = (tau3 - 3 * U2 * p1 * p2 - U3 * p1 ** 3) / U1
        jerk2 = d3 + p3
        dUca = beta * (C * (1 - tc * tc) + A * (1 - B * w2 * w2) / (1 + B * w2 * w2) ** 2)
        dtm = P["J"] * jerk2 + U1 * p1 + P["F_Va"] * acc2 + dUca * acc2
        im = P["i_max"]
        z = tm / (Km * im)
        ia = im * (lib.arctanh(z) if lib is np else ca.atanh(z))
        dia = dtm / (Km * (1 - z * z))
        V = R * ia + P["L"] * dia + Kb * w2
    else:
        ia = tm / Km
        V = R * ia + Kb * w2
    return {"theta1": th, "dtheta1": d1, "theta2": th2, "dtheta2": w2, "ddtheta2": acc2, "phi": phi,
            "i_a": ia, "V": V, "tau_motor": tm, "tau_link": tau}
