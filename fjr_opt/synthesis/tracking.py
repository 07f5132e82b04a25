"""The tracking design (DESIGN §8): reference, flatness feed-forward, certified error decay.

The law (:func:`fjr_opt.controller.controller_function` for a tracking gain
file) moves the link along a reference from the last target to a new one
(:mod:`fjr_opt.reference`), feeds forward the voltage the full model needs to
follow it (:mod:`fjr_opt.flatness`, at the declared payload, with the
friction set of its vibration switch), and feeds back the tracking error
through PDC gains scheduled on quotients taken around the moving reference.
The drive's voltage is split: the feedback is clipped to ``mu``
(``DesignSpec.feedback_budget``, by default a quarter of ``V_lim``, or a
larger share where a quarter has no certificate: :func:`synthesize_tracking`), the
feed-forward is sized to ``V_lim - mu`` and to the current
``kappa (i_lim - min(mu / R, mu i_lim / V_lim))``, ``kappa`` the weakest
torque constant planned for over the nominal one (:func:`torque_margin`: a
weaker motor needs ``1 / kappa`` times the current to follow the same
reference), and the vibration signal gets what the two leave, so the three
together never exceed ``V_lim``.

The certificate: robust exponential decay of the tracking-error dynamics of
the design model on an ellipsoid ``E = {e^T P e <= 1}``, with the §4
machinery (:mod:`fjr_opt.synthesis.problem`) on the error vertex set:

``gravity`` (scheduled)
    ``(sin(theta1) - sin(theta1_ref)) / (theta1 - theta1_ref)`` over
    ``theta1_ref`` in the setpoint range and ``|theta1 - theta1_ref| <= rho``;
``spring`` (scheduled)
    ``(U_c(phi) - U_c(phi_ref)) / (phi - phi_ref)`` over the deflections of
    the reference family (the move tables' largest, widened by the static
    mismatch of the tolerances) and ``|phi - phi_ref| <= rho``;
``friction`` (robust)
    the quotient of the smooth actuator friction around any speed lies
    between the least and the largest slope of ``U_Ca`` over all speeds
    (mean-value theorem), for both friction sets;
payload and tolerances (robust)
    the lumped coefficients over the payload range (and with
    ``spec.robust`` the tolerances) as the corners of :mod:`fjr_opt.robust`.

Payload. The law knows the declared payload, and the two lumped
coefficients it changes are scheduled: the gravity premise is the effective
gravity stiffness ``(G/I1)(m_P)`` times the gravity quotient, and ``1/I1(m_P)``
is a scheduled factor. One common Lyapunov function over the whole payload
range certifies little (the link's mode moves a lot with the payload: on the
paper's robot the decay rate over 0 - 0.2 kg is 0.1 1/s against 0.9 1/s at
the nominal payload alone), so the range is split into ``payload_bands``
bands, each certified with its own gains and ellipsoid; the law uses the
band of the declared payload.

With the bounds: ``|sum h K e| <= mu - max |Delta V|`` on ``E`` (the
feedback stays within its clip, the regulated offset of the tolerances
included: :mod:`fjr_opt.synthesis.tube`), ``|i_a - i_ref| <= i_lim -
max |i_ref| / kappa``, ``E`` inside ``|e1| <= rho`` and ``|e3 - e1| <= rho``, and ``E``
containing the measurement tube (:data:`TUBE`). The decay rate is the
largest certifiable one (bisection). :mod:`fjr_opt.certificate` re-checks
the LMIs and the bounds before any gain file is written.

What the certificate does not claim: the mismatch between the nominal
feed-forward and a robot whose parameters differ within their tolerances
(the additive ``w`` of DESIGN §8) is not bounded by it. It is measured:
verification runs the tolerance set on the full plant as the lab runs it
and reports how far every run strays from the regulated point
(``max e^T P e``).
"""

from __future__ import annotations

import math
import multiprocessing
import os
import queue
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace

import numpy as np

from ..certificate import check_certificate
from ..design import (FEEDBACK_RAISED, FEEDBACK_SHARE, FEEDBACK_SHARES_MORE, FRICTION_SETS, VELOCITY_FILTER,
                      DesignSpec, GainSet, TrackingDesign, TrackingLaw)
from ..errors import CertificateError, DesignSpecError, FjrError, InfeasibleError, ModelError, SolverFailure
from ..fuzzy import Premise, Region, gravity_quotient, sector_bounds, spring_quotient
from ..params import Params
from ..plant import PARAM_NAMES, param_dict, param_vector
from ..reference import MoveTable, enforce_family, family_peaks, size_moves
from ..robust import Uncertain, lumped_intervals, lumped_values, parameter_box, synthetic_parameters
from .problem import Budget, CurrentBound, Prepared, Problem, ProblemData, Solution, disk_radius
from .search import certificate_of, extract, find, rechecked
from .tube import rest_offsets, tolerance_corners
from .vertices import assemble_vertices

__all__ = ["synthesize_tracking", "verification_moves", "payload_bands", "TARGET_FRACTIONS", "TUBE"]

_DEG = math.pi / 180.0
#: Verification targets as fractions of the range's end: on the paper's robot (150 deg) 45, 120 and 150 deg.
TARGET_FRACTIONS: tuple[float, ...] = (0.3, 0.8, 1.0)
#: The move tables are made to keep the feed-forward this fraction below its budgets on the sizing
#: grid, for what a denser grid (the certificate's re-check) may find between its moves.
BUDGET_MARGIN = 0.03
#: The least ellipsoid, as a fraction of the tube: E contains ``TUBE rho`` on each angle, the link's
#: natural frequency ``omega`` times that on each speed, and on the integrator that angle error held for
#: one period of the link's mode, at most a second (:data:`INTEGRATOR_SPAN`). A fixed second on a fast
#: link (a 4 Hz mode) caps the decay rate: to unwind the integrator at rate ``alpha`` the angle error
#: grows to about ``alpha`` times its extent, which the region ``|e1| <= rho`` bounds.
TUBE = 0.1
#: The integrator's least extent: the tube's angle error ``TUBE rho`` held for ``INTEGRATOR_SPAN / omega``
#: (one period of the link's natural mode), at most :data:`INTEGRATOR_SPAN_MAX` s.
INTEGRATOR_SPAN = 2 * math.pi
INTEGRATOR_SPAN_MAX = 1.0
#: The lumped coefficients a robust tracking design (``spec.robust``) takes over the tolerances: the
#: motor's (:data:`fjr_opt.robust.LUMPED`), which no scheduled premise of the law depends on.
ROBUST_MOTOR: tuple[str, ...] = ("1/J", "KmKb/R", "Km/R", "F_Va")
#: Threads for the independent parts of a design's reference (the friction sets' move tables).
WORKERS = max(1, min(2, os.cpu_count() or 1))

_DEFINITIONS = {
    "gravity": "(sin(theta1) - sin(theta1_ref)) / (theta1 - theta1_ref)",
    "spring": "(U_c(phi) - U_c(phi_ref)) / (phi - phi_ref), phi = theta2 - theta1, "
              "U_c = a1 phi + a3 phi^3 + a5 phi^5",
    "friction": "(U_Ca(w) - U_Ca(w_ref)) / (w - w_ref), w = dtheta2, any speed (robust)",
}


def verification_moves(setpoints: tuple[float, float]) -> tuple[tuple[float, float], ...]:
    """Rest at 0 (or the range's middle) to each target and back, both signs where the range has them."""
    lo, hi = setpoints
    home = 0.0 if lo <= 0.0 <= hi else 0.5 * (lo + hi)
    moves = []
    for end in (hi, lo):
        if abs(end - home) < 1e-9:
            continue
        for f in TARGET_FRACTIONS:
            t = home + f * (end - home)
            moves += [(home, t), (t, home)]
    return tuple(moves)


def _frictions(params: Params) -> dict:
    return {s: tuple(float(getattr(params.friction[s], k).nominal) for k in ("beta", "A", "B", "C"))
            for s in FRICTION_SETS}


def _slope_bounds(frictions) -> tuple[float, float]:
    """Least and largest slope of the smooth friction over all speeds, over the friction sets."""
    w = np.concatenate([np.linspace(-5, 5, 200001), np.geomspace(5, 1e4, 2000), -np.geomspace(5, 1e4, 2000)])
    lo, hi = np.inf, -np.inf
    for b, A, B, C in frictions.values():
        d = b * (C / np.cosh(np.clip(C * w, -350, 350)) ** 2 + A * (1 - B * w * w) / (1 + B * w * w) ** 2)
        lo, hi = min(lo, float(d.min())), max(hi, float(d.max()))
    # the slope is smooth: a 5e-5 rad/s grid misses its extremes by far less than this widening
    pad = 1e-6 * max(1.0, abs(hi))
    return lo - pad, hi + pad


def payload_bands(payload_range: tuple[float, float], n: int) -> tuple[tuple[float, float], ...]:
    """``n`` equal payload bands over the range (one band for an exact payload)."""
    lo, hi = payload_range
    if hi <= lo:
        return ((lo, hi),)
    e = np.linspace(lo, hi, n + 1)
    return tuple((float(e[k]), float(e[k + 1])) for k in range(n))


@dataclass(frozen=True)
class _Shared:
    """What every payload band of a tracking design shares."""

    params: Params
    spec: DesignSpec
    setpoints: tuple[float, float]
    P0: dict
    p_nom: np.ndarray
    v_lim: float
    i_lim: float
    mu: float
    mu_dev: float
    law: TrackingLaw
    i_peak: float
    phi_peak: float
    corners: tuple
    #: the weakest torque constant planned for over the nominal one (:func:`torque_margin`)
    kappa: float
    #: ``spec.robust``: the tolerance box and the motor's robust coefficients (:data:`ROBUST_MOTOR`)
    box: dict | None = None
    motor: tuple = ()


def torque_margin(params: Params) -> float:
    """``kappa``: the weakest output torque constant the feed-forward's current is sized for, over the nominal.

    ``1 - sqrt(sum tol_i^2)`` over the relative lower tolerances of the
    factors of ``K_m,out``: for a motor-side file ``k_t``, ``eta_gear`` and
    ``eta_motor`` (independent catalogue tolerances, stacked root-sum-square),
    else (or when ``K_m`` was replaced after loading) ``K_m``'s own. A
    motor whose torque constant is ``kappa`` times the nominal needs
    ``1 / kappa`` times the current to follow the same reference. 1 without
    a tolerance.
    """
    side = params.motor_side
    qs = ((side.torque_constant, side.gear_efficiency, side.motor_efficiency)
          if side is not None and side.makes(params.motor) else (params.motor.torque_constant,))
    tol = [max(0.0, 1.0 - q.lo / q.nominal) for q in qs if q.nominal > 0]
    return max(1e-3, 1.0 - math.sqrt(sum(t * t for t in tol)))


def _shared(params: Params, spec: DesignSpec, timing: dict) -> _Shared:
    theta_file = float(params.design.theta_max.nominal)
    setpoints = spec.setpoints if spec.setpoints is not None else (-theta_file, theta_file)
    if max(abs(setpoints[0]), abs(setpoints[1])) > math.pi:
        raise DesignSpecError("design spec: the setpoint range must lie within +-180 deg")
    if setpoints[1] - setpoints[0] <= 0:
        raise DesignSpecError("design spec: the tracking law needs a setpoint range of positive width")
    P0 = param_dict(param_vector(params))
    v_lim = float(spec.v_max if spec.v_max is not None else params.motor.voltage_limit.nominal)
    i_lim = float(spec.current_limit if spec.current_limit is not None else params.motor.current_max.nominal)
    mu = float(spec.feedback_budget if spec.feedback_budget is not None else FEEDBACK_SHARE * v_lim)
    v_ff = v_lim - mu
    # the feedback's current: mu / R at stall, or its share of the limit where that is less (a low-resistance
    # armature); the certificate bounds the feedback's actual current, |i_a - i_ref| <= i_lim - i_peak / kappa.
    # The feed-forward's share is sized for the weakest motor of the tolerances: one whose torque constant
    # is kappa times the nominal needs 1 / kappa times the current to follow the same reference.
    kappa = torque_margin(params)
    i_ff = (i_lim - min(mu / float(P0["R"]), mu / v_lim * i_lim)) * kappa
    if v_ff <= 0 or i_ff <= 0:
        raise InfeasibleError(f"the feedback budget {mu:g} V leaves the feed-forward no voltage or current "
                              f"(V_lim = {v_lim:g} V, i_lim = {i_lim:g} A)", {"feedback_budget_max": v_lim})
    payload_range = (spec.payload if spec.payload is not None
                     else (float(params.link.payload.lo), float(params.link.payload.hi)))
    frictions = _frictions(params)
    p_nom = param_vector(params, "no_vibration")
    t1 = time.perf_counter()
    # sized and checked with a margin for what a denser grid than the check's (the certificate's
    # re-check) may find
    v_chk, i_chk = (1.0 - BUDGET_MARGIN) * v_ff, (1.0 - BUDGET_MARGIN) * i_ff

    def tables_of(name):
        """The (payload lo, payload hi) tables of one friction set."""
        one = {name: frictions[name]}
        pair = size_moves(p_nom, setpoints, v_chk, i_chk, cases=[(frictions[name], m) for m in payload_range])
        # the law interpolates between nodes and payloads: slow the nodes where that breaks the budget
        pair = enforce_family(p_nom, setpoints, one, {name: tuple(pair)}, payload_range, v_chk, i_chk)[name]
        # the certificate re-checks on a denser grid (family_peaks' own): where that finds a move over the
        # budget itself (seen at feedback budgets of 4.5 and 5 V on the paper's robot: 20 V > 19.5 V on
        # a 7 deg move near the range's end), slow the tables on that grid too
        peak = family_peaks(p_nom, setpoints, one, {name: pair}, payload_range)
        if peak["V"] > v_ff or peak["i"] > i_ff:
            pair = enforce_family(p_nom, setpoints, one, {name: pair}, payload_range, v_chk, i_chk,
                                  theta_points=25, size_points=33, n_time=240)[name]
        return pair

    try:
        tables = dict(zip(FRICTION_SETS, _parallel(tables_of, FRICTION_SETS)))
    except ModelError as exc:
        raise InfeasibleError(f"the reference: {exc}", {"feed_forward_budget": v_ff}) from None
    tabs = [t for pair in tables.values() for t in pair]
    # the feed-forward's largest current (the tables' own): the feedback's certified current is what the
    # weakest motor leaves of the limit, i_lim - i_peak / kappa
    i_peak = max(t.i_peak for t in tabs)
    timing["reference"] = time.perf_counter() - t1
    corners = tolerance_corners(params, payload_range)
    grid = np.linspace(setpoints[0], setpoints[1], 61)
    dphi_max = dV_max = 0.0
    for pt, m in corners:
        dphi, dV = rest_offsets(pt, p_nom, grid, m)
        dphi_max = max(dphi_max, float(np.max(np.abs(dphi))))
        dV_max = max(dV_max, float(np.max(np.abs(dV))))
    if mu - dV_max <= 0:
        raise InfeasibleError(f"the static mismatch of the tolerances needs up to {dV_max:.3g} V of the "
                              f"{mu:g} V feedback budget", {"feedback_budget_min": dV_max})
    law = TrackingLaw(feedback_budget=mu, v_budget=v_ff, i_budget=i_ff, frictions=frictions,
                      payload_range=tuple(payload_range), tables=tables, parameters=p_nom, tube=spec.tube,
                      mismatch={"dphi_max": dphi_max, "dV_max": dV_max, "corners": len(corners),
                                "torque_margin": kappa},
                      moves=verification_moves(setpoints))
    box, motor = None, ()
    if spec.robust:
        box = parameter_box(params, tolerances=True, payload=None)
        motor = tuple(u for u in lumped_intervals(box) if u.name in ROBUST_MOTOR)
    return _Shared(params, spec, tuple(setpoints), P0, p_nom, v_lim, i_lim, mu, mu - dV_max, law,
                   i_peak, max(t.phi_peak for t in tabs), tuple(corners), kappa, box, motor)


def _parallel(fn, items) -> list:
    """``[fn(x) for x in items]`` on up to :data:`WORKERS` threads, in order; the first error is raised.

    For numpy work over large arrays, which releases the GIL, so two
    threads use two cores.
    """
    items = list(items)
    if len(items) <= 1 or WORKERS <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=min(WORKERS, len(items))) as ex:
        futures = [ex.submit(fn, x) for x in items]
        return [f.result() for f in futures]


def _band(sh: _Shared, band: tuple[float, float], progress, guess: float | None = None) -> GainSet:
    """The certified gains of one payload band (``guess``: a neighbouring band's decay rate)."""
    t0 = time.perf_counter()
    timing = {}
    spec, params, P0, p_nom, setpoints = sh.spec, sh.params, sh.P0, sh.p_nom, sh.setpoints
    rho = spec.tube
    mu, mu_dev = sh.mu, sh.mu_dev
    # The law knows the declared payload, so the lumped coefficients it changes are scheduled: the
    # gravity premise is the effective gravity stiffness (G/I1)(m_P) times the gravity quotient around
    # the reference (the vertex matrices are made with G/I1 = 1, so that the premise is the coefficient
    # itself), and the inverse link inertia 1/I1(m_P) is a scheduled lumped coefficient.
    notes = []
    frozen = {}
    payloads = np.linspace(band[0], band[1], 41)
    lump = [lumped_values(dict(P0, m_P=m)) for m in payloads]
    g_over_i = np.array([float(c["G/I1"]) for c in lump])
    inv_i = np.array([float(c["1/I1"]) for c in lump])
    premises = []
    if g_over_i.max() > 0:
        qlo, qhi = sector_bounds(lambda e, th: gravity_quotient(th + e, th), np.array([-rho, setpoints[0]]),
                                 np.array([rho, setpoints[1]]), 201)
        cands = np.outer(g_over_i, [qlo, qhi])
        premises.append(Premise("gravity", float(cands.min()), float(cands.max()), True,
                                _DEFINITIONS["gravity"], "1/s^2"))
    else:
        frozen["gravity"] = 0.0
        notes.append("no gravity premise: the link is horizontal (g = 0)")
    a1, a3, a5 = P0["a1"], P0["a3"], P0["a5"]
    ph = sh.phi_peak + sh.law.mismatch["dphi_max"]
    lo, hi = sector_bounds(lambda d, f: spring_quotient(f + d, f, a1, a3, a5), np.array([-rho, -ph]),
                           np.array([rho, ph]), 101)
    premises.append(Premise("spring", float(lo), float(hi), True, _DEFINITIONS["spring"], "N m/rad"))
    flo, fhi = _slope_bounds(sh.law.frictions)
    premises.append(Premise("friction", flo, fhi, False, _DEFINITIONS["friction"], "N m s/rad"))
    pad = 1e-12 * max(1.0, float(inv_i.max()))
    uncertain = ()
    if inv_i.max() - inv_i.min() > pad:
        uncertain = (Uncertain("1/I1", float(inv_i.min() - pad), float(inv_i.max() + pad),
                               float(lumped_values(dict(P0, m_P=0.5 * sum(band)))["1/I1"]),
                               "1 / (I_L + m_P l^2) at the declared payload", "1/(kg m^2)", scheduled=True),)
    box = sh.box
    if box is not None:
        # the motor's tolerances as robust corners (the design matrices are multilinear in them); the
        # link's and the spring's enter the scheduled premises, whose values the law computes from the
        # nominal model, so they stay measured by verification, not certified
        uncertain = uncertain + sh.motor
        notes.append("robust over the motor's tolerances: " + ", ".join(
            f"{u.name} in [{u.min:.4g}, {u.max:.4g}] {u.unit}" for u in sh.motor)
            + "; the link's and the spring's tolerances are measured by verify, not certified")
    base = {k: float(v) for k, v in lumped_values(P0).items()}
    base["G/I1"] = 1.0
    p_vert = synthetic_parameters(base, p_nom)
    region = Region(theta_max=float(max(abs(setpoints[0]), abs(setpoints[1]))), phi_max=float(ph + rho),
                    dtheta2_max=float(params.design.dtheta2_max.nominal), setpoints=tuple(setpoints))
    notes.append(f"tracking law, payload band [{band[0]:g}, {band[1]:g}] kg: feedback {mu:g} V, feed-forward "
                 f"{sh.law.v_budget:g} V and {sh.law.i_budget:.3g} A, tube {math.degrees(rho):g} deg")
    vs = assemble_vertices(premises, uncertain, region, p_vert, frozen, notes)

    I1 = P0["I_L"] + 0.5 * sum(band) * P0["l"] ** 2
    omega = math.sqrt(max(a1, 1e-9) / I1)
    d_min = TUBE * rho * np.array([1.0, omega, 1.0, omega, min(INTEGRATOR_SPAN / omega, INTEGRATOR_SPAN_MAX)])
    axes = [d_min[k] * np.eye(5)[k] for k in range(5)]
    # what the weakest motor's feed-forward current leaves the feedback
    i_fb = float(sh.i_lim - sh.i_peak / sh.kappa)
    if box is None:
        current = CurrentBound((float(P0["K_b"]),), float(P0["R"]), i_fb, sh.i_lim)
    else:  # the feedback's current over the tolerances: both ends of K_b, the least R
        current = CurrentBound(tuple(sorted({box["K_b"][0], box["K_b"][2]})), float(box["R"][0]), i_fb, sh.i_lim)
    c1 = np.zeros(5)
    c1[0] = 1.0
    c3 = np.zeros(5)
    c3[0], c3[2] = -1.0, 1.0
    budget = Budget(sh.v_lim, sh.law.v_budget, 0.0, mu_dev)

    def pass_data(points):
        S = np.maximum(np.max(np.abs(np.array(points)), axis=0), d_min)
        region_s = (("gravity |e1| <= rho", S * c1, rho), ("spring |e3 - e1| <= rho", S * c3, rho))
        return ProblemData(S=S, e0=tuple(np.asarray(e) / S for e in points), mu=mu_dev, current=current,
                           region=region_s, q=None, r=spec.r, margin=spec.margin, conditions=spec.conditions,
                           saturation=spec.saturation, damping=spec.damping, disk=disk_radius(spec, params))

    def solve(points, label):
        data = pass_data(points)
        prep = Prepared(spec=spec, ts=None, params=params, vs=vs, data=data, e0=tuple(points),
                        budget=budget, i_lim=sh.i_lim)

        def accept(sol: Solution) -> bool:
            P_, K_ = extract(data.S, sol)
            try:
                return check_certificate(certificate_of(prep, sol, P_, K_, sol.alpha), grid=7,
                                         raise_on_failure=False).ok
            except (CertificateError, np.linalg.LinAlgError):
                return False

        prob = Problem(vs, data, accept=accept, progress=progress)
        search = find(prob, spec, guess)
        if search.solution is None:
            at = search.infeasible_at or 0.0
            distance = {"decay_rate_asked": spec.decay, "infeasible_at": at, "band": list(band)}
            region = ""
            if data.damping is not None or data.disk is not None:
                free = Problem(vs, replace(data, damping=None, disk=None)).solve(0.0, spec.solver)
                distance["feasible_without_pole_region"] = bool(free)
                region = ("; without the pole region (--damping, --omega-max) it is certifiable" if free else
                          "; it is not certifiable without the pole region (--damping, --omega-max) either")
            raise InfeasibleError(
                f"no tracking certificate exists for the payload band [{band[0]:g}, {band[1]:g}] kg ({label}) at "
                f"decay rate {at:.4g} 1/s for the {spec.conditions} conditions: with a feedback budget of "
                f"{mu:g} V (less {sh.law.mismatch['dV_max']:.3g} V for the tolerances' static mismatch) and a "
                f"tube of {math.degrees(rho):g} deg{region}; a larger --feedback-budget or --tube, or more payload "
                "bands, make it easier", distance)
        return prep, prob, search

    t2 = time.perf_counter()
    prep, prob, search = solve(axes, "measurement tube")
    P, K = extract(prep.data.S, search.solution)
    timing["search"] = time.perf_counter() - t2
    sol = search.solution
    t5 = time.perf_counter()
    alpha, cert, report = rechecked(prep, search, P, K)
    timing["certificate"] = time.perf_counter() - t5
    solves = list(prob.solves)
    solver = {
        "name": spec.solver, "status": "optimal",
        "solve_time": sum(s["solver_time"] for s in solves),
        "solver_reported_time": sum(s["solve_time"] or 0.0 for s in solves),
        "setup_time": sum(s["compile"] for s in solves),
        "iterations": sum(s["iterations"] or 0 for s in solves),
        "n_solves": len(solves),
        "n_failed": sum(1 for s in solves if s["status"] != "optimal"),
        "solver_errors": sum(1 for s in solves if s["status"] == "solver_error"),
        "solves": [{k: v for k, v in s.items() if k != "error"} for s in solves],
        "n_lmis": len(prob.lmis),
        "budget": budget.to_dict(),
    }
    timing["solver"] = solver["solve_time"]
    timing["total"] = time.perf_counter() - t0
    c = params.controller
    lab = {
        "sample_time": float(c.sample_time.nominal), "voltage_limit": sh.v_lim, "current_limit": sh.i_lim,
        "estimator": {"encoder_counts": float(c.encoder_counts.nominal),
                      "velocity_filter_cutoff": float(c.velocity_filter_cutoff.nominal),
                      "velocity_filter": VELOCITY_FILTER},
        "dither": {"frequency": float(params.dither.frequency.nominal),
                   "amplitude_pp": float(params.dither.amplitude_pp.nominal), "waveform": "square"},
    }
    model = {"name": params.name, "file": params.source, "sha256": params.sha256, "text": params.text,
             "parameters": {n: float(v) for n, v in zip(PARAM_NAMES, p_nom)}}
    return GainSet(K=K, rules=vs.rules, P=P, decay_rate=float(alpha), vertices=replace(vs, notes=tuple(notes)),
                   certificate=cert, spec=spec, feedforward=None, model=model, solver=solver, timing=timing,
                   lmis=tuple((l.name, l.size) for l in prob.lmis), report=report, gamma=None, lab=lab,
                   problem=prep, tracking=sh.law, band=tuple(band))


def _chain(sh: _Shared, bands, progress) -> tuple:
    """The gain sets of neighbouring payload bands, one after the other.

    Each search starts from its neighbours' decay rates (adjacent bands
    certify similar rates): the last band's, scaled by the trend of the last two.
    """
    out: list[GainSet] = []
    for b in bands:
        guess = None
        if len(out) >= 2:  # the trend of the last two
            guess = out[-1].decay_rate * min(max(out[-1].decay_rate / out[-2].decay_rate, 0.5), 2.0)
        elif out:
            guess = out[-1].decay_rate
        out.append(_band(sh, b, progress, guess))
    return tuple(out)


#: What a forked band process reads from its parent (set only while the pool runs).
_FORKED: dict = {}


def _chain_in_child(bands) -> tuple:
    q = _FORKED.get("queue")
    return _chain(_FORKED["shared"], bands, None if q is None else q.put)


def _forked_chains(sh: _Shared, chains, progress) -> tuple:
    """The chains' gain sets, one forked process per chain, in band order.

    The LMI problems' compilation is Python, which threads would only
    contend for; forked children start from this process's state (the
    shared reference). Their solve records come back through a queue to
    ``progress``, called here.
    """
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue() if progress is not None else None
    _FORKED.update(shared=sh, queue=q)

    def drain(timeout: float) -> bool:
        """Pass on one record if one comes within ``timeout`` seconds; False if none came."""
        try:
            progress(q.get(timeout=timeout))
            return True
        except queue.Empty:
            return False

    try:
        # a process pool that says so when a process is lost (BrokenProcessPool), not one that waits
        with ProcessPoolExecutor(max_workers=len(chains), mp_context=ctx) as ex:
            futures = [ex.submit(_chain_in_child, c) for c in chains]
            while not all(f.done() for f in futures):
                if q is None:
                    wait(futures, timeout=0.05)
                else:
                    drain(0.05)
            try:
                out = [f.result() for f in futures]
            except BrokenProcessPool:
                raise SolverFailure("a process certifying payload bands was lost (killed, or out of "
                                    "memory); nothing was written") from None
            while q is not None and drain(0.05):  # the records still on their way
                pass
    finally:
        _FORKED.clear()
    return tuple(g for chain in out for g in chain)


#: The payload bands are certified in this many contiguous chains (each search starting from its
#: neighbour's decay rate), whatever the machine, so that the gains do not depend on its cores.
CHAINS = 2


def _chains(bands) -> list:
    """The payload bands split into :data:`CHAINS` contiguous chains (fewer for fewer bands)."""
    n = min(CHAINS, len(bands))
    edges = np.linspace(0, len(bands), n + 1).round().astype(int)
    return [tuple(bands[edges[k]:edges[k + 1]]) for k in range(n)]


def _can_fork() -> bool:
    """True where the chains may run in forked processes: a second core, ``fork``, and no other
    thread in this process (forking one is unsafe)."""
    return (WORKERS > 1 and "fork" in multiprocessing.get_all_start_methods()
            and threading.active_count() == 1)


def synthesize_tracking(params: Params, spec: DesignSpec, *, progress=None) -> TrackingDesign:
    """Certified tracking-law gains for a robot, one gain set per payload band.

    Parameters
    ----------
    params : Params
    spec : DesignSpec
        ``law="tracking"``; used: ``setpoints`` (default: the file's
        ``[design] theta_max`` both ways), ``feedback_budget``, ``tube``,
        ``payload_bands``, ``v_max``, ``current_limit``, ``conditions``,
        ``decay``, ``margin``, ``payload``, ``saturation``, ``solver``.
    progress : callable, optional
        ``progress(record)`` after every LMI solve (called in this
        process). The payload bands are certified in :data:`CHAINS`
        contiguous chains, each search starting from its neighbour's decay
        rate; on a machine with two cores the chains run in forked
        processes (:func:`_can_fork` says when not), else one after the
        other, with the same result.

    Returns
    -------
    TrackingDesign
        The law (move tables, the feed-forward's parameters and budgets) and
        a certified gain set per payload band, each re-checked independently.

    Raises
    ------
    InfeasibleError
        No certificate for some band (the message names it and what would
        make it easier), or the budget leaves the feed-forward nothing.
    CertificateError
        The solver's answer failed the independent re-check.
    DesignSpecError, ModelError

    Notes
    -----
    With the default feedback budget (``spec.feedback_budget`` None) a
    band without a certificate at :data:`fjr_opt.design.FEEDBACK_SHARE` of
    the voltage limit, or a static mismatch of the tolerances larger than
    that budget, makes the design try the larger shares of
    :data:`fjr_opt.design.FEEDBACK_SHARES_MORE` in turn; the first one
    with a certificate is used, and every band's notes record it. A budget
    given in the spec is used as it is.
    """
    if spec.law != "tracking":
        raise DesignSpecError("synthesize_tracking needs a spec with law='tracking'")
    if spec.feedback_budget is not None:
        return _synthesize_tracking(params, spec, progress)
    v_lim = float(spec.v_max if spec.v_max is not None else params.motor.voltage_limit.nominal)
    missed: list = []
    for share in (FEEDBACK_SHARE,) + FEEDBACK_SHARES_MORE:
        mu = share * v_lim
        need = max((float(e.distance.get("feedback_budget_min", 0.0)) for _, e in missed), default=0.0)
        if mu <= need:  # the tolerances' static mismatch alone needs more than this budget
            continue
        try:
            td = _synthesize_tracking(params, spec if share == FEEDBACK_SHARE else replace(spec, feedback_budget=mu),
                                      progress)
        except FjrError as exc:
            if isinstance(exc, InfeasibleError) and _more_feedback_helps(exc):
                missed.append((mu, exc))
                continue
            if not missed:
                raise
            # a larger feedback budget leaves the feed-forward less, and that failed another way: say both
            first_mu, first = missed[0]
            raise InfeasibleError(
                f"no tracking certificate at the default feedback budget of {first_mu:.3g} V ({_why(first)}"
                + (f"; nor at {', '.join(f'{m:.3g}' for m, _ in missed[1:])} V" if len(missed) > 1 else "")
                + f"), and at {mu:.3g} V: {exc}",
                dict(first.distance, feedback_budgets_tried=[m for m, _ in missed] + [mu])) from None
        if not missed:
            return td
        note = (f"{FEEDBACK_RAISED} from {missed[0][0]:.3g} V (the default, {FEEDBACK_SHARE:g} of {v_lim:g} V) to "
                f"{mu:.3g} V: no certificate at {', '.join(f'{m:.3g}' for m, _ in missed)} V (at {missed[-1][0]:.3g} V "
                f"{_why(missed[-1][1])})")
        bands = tuple(replace(g, vertices=replace(g.vertices, notes=(note,) + tuple(g.vertices.notes)))
                      for g in td.bands)
        return replace(td, bands=bands)
    mu, last = missed[-1]
    top = FEEDBACK_SHARES_MORE[-1] * v_lim
    need = max(float(e.distance.get("feedback_budget_min", 0.0)) for _, e in missed)
    skipped = (f"; the budgets above {mu:.3g} V up to {top:.3g} V are below the {need:.3g} V the tolerances' static "
               "mismatch needs" if mu < top - 1e-9 else "")
    raise InfeasibleError(f"no feedback budget up to {top:.3g} V ({FEEDBACK_SHARES_MORE[-1]:g} of {v_lim:g} V) "
                          f"gives a certificate (tried {', '.join(f'{m:.3g}' for m, _ in missed)} V{skipped}); "
                          f"at {mu:.3g} V: {last}",
                          dict(last.distance or {}, feedback_budgets_tried=[m for m, _ in missed]))


def _more_feedback_helps(exc: InfeasibleError) -> bool:
    """A band without a certificate, or a static mismatch beyond the budget: a larger feedback share may help."""
    d = exc.distance or {}
    return "band" in d or "feedback_budget_min" in d


def _why(exc: InfeasibleError) -> str:
    d = exc.distance or {}
    if "band" in d:
        return f"the payload band [{d['band'][0]:g}, {d['band'][1]:g}] kg has none"
    return f"the tolerances' static mismatch needs {d['feedback_budget_min']:.3g} V"


def _synthesize_tracking(params: Params, spec: DesignSpec, progress) -> TrackingDesign:
    """:func:`synthesize_tracking` at the spec's own feedback budget."""
    t0 = time.perf_counter()
    timing: dict = {}
    sh = _shared(params, spec, timing)
    all_bands = payload_bands(sh.law.payload_range, spec.payload_bands)
    chains = _chains(all_bands)
    t_bands = time.perf_counter()
    if len(chains) > 1 and _can_fork():
        bands = _forked_chains(sh, chains, progress)
        timing["band_processes"] = len(chains)
    else:  # the same chains one after the other: the same gains on any machine
        bands = tuple(g for chain in chains for g in _chain(sh, chain, progress))
    timing["bands"] = [g.timing["total"] for g in bands]
    timing["bands_wall"] = time.perf_counter() - t_bands
    timing["total"] = time.perf_counter() - t0
    return TrackingDesign(sh.law, bands, timing)
