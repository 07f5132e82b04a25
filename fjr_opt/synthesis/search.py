"""The search for certified gains: decay rate, certificate, re-check, passes.

Decay rate
    fixed, or ``"max"``: the largest certifiable ``alpha``, by bracketing and
    bisection on ONE DPP problem built once (``alpha`` is a
    ``cp.Parameter``, :class:`~fjr_opt.synthesis.problem.Problem`); a
    ``SolverError`` near the feasibility boundary counts as infeasible. After
    each feasible solve the decay rate the solution itself certifies is
    computed by a generalised eigenvalue problem
    (:meth:`~fjr_opt.synthesis.problem.Problem.polish`: the conditions are
    affine in ``alpha`` with the variables fixed), which shortens the search
    and is what is finally claimed. When a fixed decay rate is not
    certifiable the largest one that is is searched for and named in the
    error; when not even 0 is, :func:`fjr_opt.synthesis.diagnose.infeasible`
    says why.
Certificate
    ``P = S^-1 X^-1 S^-1``, ``K_j = M_j X^-1 S^-1`` (design coordinates), and
    everything the independent re-check (:func:`fjr_opt.certificate.check_certificate`)
    needs. No gain set is returned unless the re-check passes; a polished
    decay rate that fails it falls back to the solved one.
Passes
    With the integrator preset (:mod:`fjr_opt.synthesis.preset`) the design is
    made twice; payload-scheduled designs are one design per payload band.
Region
    A spec without ``theta_max`` / ``phi_max`` takes the parameter file's
    ``[design]`` region (:func:`design_region`). Where the synthesis must use
    another one it says why in the gain set's ``region_notes`` (the gain
    file's ``region_notes``, printed by ``fjr-opt synthesize``): a gravity
    region too narrow for the declared steps (the ellipsoid holds each
    step's initial error and its mirror image around the setpoint) is
    widened to ``max|theta_d| + max|step| + 40 deg``; a spring region on
    which no certificate exists is widened to :data:`PHI_WIDE`; with
    ``g = 0`` there is no gravity premise and ``theta_max`` bounds the
    setpoints only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from ..certificate import Certificate, check_certificate
from ..design import VELOCITY_FILTER, DesignSpec, GainSet
from ..errors import CertificateError, DesignSpecError, FjrError, InfeasibleError, ModelError
from ..fuzzy import TSModel
from ..params import Params
from ..plant import PARAM_NAMES
from .diagnose import infeasible
from .preset import PRESET_COVER, preset_gain_of, preset_initial_errors
from .problem import Prepared, Problem, Solution, _default_theta_max, _setpoints, prepare
from .vertices import feedforward_table

__all__ = [
    "Search",
    "find",
    "extract",
    "certificate_of",
    "synthesize_setpoint",
    "synthesize_once",
    "synthesize_payload_bands",
    "design_region",
    "PHI_WIDE",
]

_DEG = math.pi / 180.0
#: The spring region a design widens to when the file's is too narrow for a
#: certificate: the ellipsoid of a 45 deg step needs about 0.5 rad of
#: deflection room, and the spring quotient of the paper's robot drops 7 %
#: over 60 deg.
PHI_WIDE = 60.0 * _DEG
#: :func:`find` with a guess: the bracket's relative step around it.
GUESS_STEP = 0.2


@dataclass(frozen=True)
class Search:
    """The outcome of :func:`find`.

    Attributes
    ----------
    solution : Solution or None
        The solution the decay rate is claimed for; None if none was found.
    decay_rate : float or None
        The decay rate claimed (``>= solution.alpha`` after the polish).
    infeasible_at : float or None
        The decay rate no solution exists at (when ``solution`` is None).
    upper : float or None
        The smallest decay rate found infeasible in a ``"max"`` search
        (None if the search reached ``decay_max``, or for a fixed rate).
    """

    solution: Solution | None
    decay_rate: float | None
    infeasible_at: float | None = None
    upper: float | None = None


def find(prob: Problem, spec: DesignSpec, guess: float | None = None) -> Search:
    """Solve for the spec's decay rate (fixed, or the largest by bracketing and bisection).

    ``guess`` (a ``"max"`` search only): a decay rate near the answer, e.g.
    a neighbouring payload band's. The bracket then starts there and moves
    by the factor :data:`GUESS_STEP` (up, or down at most three times
    before the search falls back to decay rate 0) instead of doubling from
    the rate of the first solution, which saves solves; the answer meets
    the same tolerance.
    """
    solver = spec.solver
    if spec.decay != "max":
        if not prob.solve(spec.decay, solver):
            return Search(None, None, infeasible_at=spec.decay)
        return Search(prob.last, float(spec.decay))
    hi = None
    if guess is not None and guess > 0:
        g = min(float(guess), spec.decay_max)
        if prob.solve(g, solver):
            best = prob.last
            lo = min(max(prob.polish(best), g), spec.decay_max)
            step = GUESS_STEP
        else:
            hi, best = g, None
            for _ in range(3):  # down from the guess: (1 - step), (1 - step)^2, (1 - step)^3 of it
                low = (1.0 - GUESS_STEP) * hi
                if prob.solve(low, solver):
                    best = prob.last
                    lo = min(max(prob.polish(best), low), hi)
                    break
                hi = low
            if best is None:
                if not prob.solve(0.0, solver):
                    return Search(None, None, infeasible_at=0.0)
                best = prob.last
                lo = min(prob.polish(best), hi)
    else:
        if not prob.solve(0.0, solver):
            return Search(None, None, infeasible_at=0.0)
        best = prob.last
        lo = min(prob.polish(best), spec.decay_max)
        step = 1.0
    # bracket
    cand = max((1.0 + step) * lo, lo + 0.05 * step) if hi is None else None
    while hi is None:
        cand = min(cand, spec.decay_max)
        if prob.solve(cand, solver):
            sol = prob.last
            a = min(max(prob.polish(sol), cand), spec.decay_max)
            if a >= lo:
                lo, best = a, sol
            if cand >= spec.decay_max:
                break
            cand = max((1.0 + step) * lo, lo + 0.05 * step)
        else:
            hi = cand
    # bisection
    while hi is not None and hi - lo > max(spec.decay_tol * lo, 1e-4):
        mid = 0.5 * (lo + hi)
        if prob.solve(mid, solver):
            sol = prob.last
            a = min(max(prob.polish(sol), mid), hi)
            if a >= lo:
                lo, best = a, sol
        else:
            hi = mid
    return Search(best, lo, upper=hi)


def _gains(S: np.ndarray, X: np.ndarray, rows) -> tuple[np.ndarray, np.ndarray]:
    """``P`` and the gains ``row X^-1`` of the scaled variables, in design coordinates."""
    Xs = 0.5 * (X + X.T)
    Ps = np.linalg.inv(Xs)
    Ps = 0.5 * (Ps + Ps.T)
    return Ps / np.outer(S, S), np.array([(m @ Ps).ravel() / S for m in rows])


def extract(S: np.ndarray, sol: Solution) -> tuple[np.ndarray, np.ndarray]:
    """``P`` and ``K_j = M_j X^-1`` (design coordinates) of a solution with scaling ``S``."""
    return _gains(S, sol.X, sol.M)


def _extract_h(S: np.ndarray, sol: Solution) -> np.ndarray | None:
    """Auxiliary gains ``H_j = N_j X^-1`` (design coordinates), or None."""
    if not sol.N:
        return None
    return _gains(S, sol.X, sol.N)[1]


def rechecked(prep: Prepared, search: Search, P, K):
    """The independent re-check of a search's answer: ``(alpha, Certificate, report)``.

    The decay rate is the search's (polished) one; if that fails the re-check
    in a ``"max"`` search, the rate the solver solved at is checked instead.

    Raises
    ------
    CertificateError
        The answer fails the re-check.
    """
    sol, alpha = search.solution, search.decay_rate
    cert = certificate_of(prep, sol, P, K, alpha)
    report = check_certificate(cert, raise_on_failure=False)
    if not report.ok and prep.spec.decay == "max" and alpha > sol.alpha:
        # the polished decay rate failed the re-check: fall back to the solved one
        alpha = sol.alpha
        cert = certificate_of(prep, sol, P, K, alpha)
        report = check_certificate(cert, raise_on_failure=False)
    if not report.ok:
        raise CertificateError("the solver's answer failed the independent certificate check: "
                               + "; ".join(report.failures[:5]))
    return alpha, cert, report


def certificate_of(prep: Prepared, sol: Solution, P, K, alpha) -> Certificate:
    """The certificate a solution claims at decay rate ``alpha``, for the independent re-check."""
    vs, d = prep.vs, prep.data
    slack = None
    r = len(vs.rules)

    def slack_list(slacks):
        return [[[s[(i, j)].tolist() if i <= j else None for j in range(r)] for i in range(r)]
                for s in slacks]

    if d.conditions == "liu-zhang" and r > 1:
        slack = slack_list(sol.slack)
    saturation = None
    H = _extract_h(d.S, sol)
    if H is not None:
        saturation = {"method": "hu-lin", "H": H.tolist(), "branches": ["K", "H"], "level": float(d.mu),
                      "slack": slack_list(sol.slack_h) if (d.conditions == "liu-zhang" and r > 1) else None}
    cost = None
    if d.q is not None:
        cost = {"q": list(prep.spec.q), "r": d.r, "gamma": sol.gamma}
    region = [{"name": n, "c": (c / d.S).tolist(), "bound": b} for n, c, b in d.region]
    current = None
    if d.current is not None:
        current = {"K_b": list(d.current.K_b), "R": d.current.R, "budget": d.current.budget}
    pole_region = None
    if d.damping is not None or d.disk is not None:
        lz = d.conditions == "liu-zhang" and r > 1
        pole_region = {"damping": d.damping, "disk": d.disk,
                       "slack": {"sector": slack_list(sol.slack_sector) if lz and d.damping is not None else None,
                                 "disk": slack_list(sol.slack_disk) if lz and d.disk is not None else None}
                       if lz else None}
    return Certificate(
        P=P, K=K, decay_rate=float(alpha), conditions=d.conditions, margin=0.5 * d.margin,
        A=vs.A, B=vs.B, vertices=vs.vertices, rules=vs.rules, scaling=d.S.copy(),
        slack=slack, cost=cost, initial_errors=np.array(prep.e0),
        input_bound=d.mu, current_bound=current, region=tuple(region), saturation=saturation,
        pole_region=pole_region,
    )


def _not_certifiable(prep: Prepared, search: Search, prob: Problem, diagnose: bool = True) -> InfeasibleError:
    """The error of a failed search: the largest certifiable decay rate, else the diagnosis."""
    t0 = time.perf_counter()
    spec = prep.spec
    alpha = float(search.infeasible_at or 0.0)
    if not diagnose:
        return InfeasibleError(f"no certificate exists at decay rate {alpha:.4g} 1/s (not diagnosed)",
                               {"decay_rate_asked": spec.decay, "infeasible_at": alpha})
    if alpha > 0:
        # is it the decay rate? find the largest certifiable one
        try:
            best = find(prob, replace(spec, decay="max"))
        except FjrError:  # pragma: no cover
            best = Search(None, None)
        if best.solution is not None:
            a = best.decay_rate
            return InfeasibleError(
                f"decay rate {alpha:.4g} 1/s is not certifiable for this spec; the largest certifiable "
                f"decay rate is {a:.4g} 1/s (use --decay max or a value up to it)",
                {"decay_rate_asked": spec.decay, "decay_rate_max": a})
    return infeasible(prep, alpha, prob, started=t0)


def design_region(params: Params, spec: DesignSpec) -> tuple[DesignSpec, list[str]]:
    """The spec with the parameter file's ``[design]`` region filled in, and why it differs.

    ``theta_max`` (when the spec has none) is the file's ``design.theta_max``,
    unless the declared steps do not fit in it: a symmetric ellipsoid around
    the setpoint that holds a step's initial error ``|e_theta1| = |step|``
    also holds its mirror image, so the gravity region must exceed
    ``max|theta_d| + max|step|``; then the old rule ``min(180 deg,
    max|theta_d| + max|step| + 40 deg)`` is used. With ``g = 0`` (no
    gravity premise) the file's value only bounds the setpoints; setpoints
    beyond it widen it to them. ``phi_max`` (when the spec has none) is the
    file's ``design.phi_max`` (:func:`synthesize_setpoint` widens it to
    :data:`PHI_WIDE` if no certificate exists on it).

    Returns
    -------
    DesignSpec
        With ``theta_max`` and ``phi_max`` set.
    list of str
        Why the region differs from the file's, one sentence each.
    """
    notes: list[str] = []
    sp = _setpoints(spec)
    reach = max(abs(sp[0]), abs(sp[1]))
    th, ph = spec.theta_max, spec.phi_max
    file_th = float(params.design.theta_max.nominal)
    if th is None:
        th = file_th
        step = max([abs(x) for x in spec.steps] + [abs(e[0]) for e in spec.initial_errors] + [0.0])
        if float(params.link.gravity.nominal) == 0.0:
            if reach > th:
                notes.append(f"theta_max = {math.degrees(reach):.4g} deg instead of the file's "
                             f"{math.degrees(file_th):.4g} deg: the setpoints reach {math.degrees(reach):.4g} deg; "
                             "with g = 0 there is no gravity premise, so no sector depends on it")
                th = reach
        elif th < math.pi - 1e-12 and step > 0 and th - reach <= step:
            wide = _default_theta_max(spec, sp)
            notes.append(f"|theta1| <= {math.degrees(wide):.4g} deg instead of the file's {math.degrees(file_th):.4g} "
                         f"deg: the certified ellipsoid holds each step's initial error (|theta1 - theta_d| up to "
                         f"{math.degrees(step):.4g} deg) and its mirror image around setpoints up to "
                         f"{math.degrees(reach):.4g} deg, so the gravity region must exceed "
                         f"{math.degrees(reach + step):.4g} deg; used setpoints + step + 40 deg"
                         + (" (the global sector at 180 deg)" if wide >= math.pi - 1e-12 else ""))
            th = wide
    if ph is None:
        ph = float(params.design.phi_max.nominal)
    return replace(spec, theta_max=float(th), phi_max=float(ph)), notes


def synthesize_setpoint(ts_or_params: TSModel | Params, spec: DesignSpec = DesignSpec(), *,
                        progress=None, _payload_nominal: float | None = None) -> GainSet:
    """Synthesise certified PDC gains for the set-point law.

    Region: with the Params, a spec without ``theta_max`` / ``phi_max``
    takes the parameter file's ``[design]`` region (:func:`design_region`).
    If no certificate exists on it (or the rest deflection fills the spring
    region), the design tries, in this order, the spring region widened to
    :data:`PHI_WIDE`, then the gravity region of the steps
    (``max|theta_d| + max|step| + 40 deg``, where that is narrower than the
    file's and so has the tighter gravity sector) with the file's and the
    wide spring region; it keeps the first that is certifiable. Only what
    the spec leaves open is changed. Every departure from the file's region
    is a sentence in the result's ``region_notes`` (``timing`` counts the
    attempts that failed); ``spec`` stays the spec as given.

    With ``spec.integrator_preset`` the design is made twice: the first pass
    gives the preset gain ``c1`` (:func:`preset_gain_of`); the second declares,
    besides each step's initial error, the same error with the integrator
    preset to ``-1.25 c1 s`` (the ellipsoid then contains every preset in
    between), and the gain file carries ``c = min(c2, 1.25 c1)`` of the final
    gains, so every preset initial error the controller makes lies in the
    certified ellipsoid. If the second pass is infeasible the cover is
    shrunk (1.0, 0.75, 0.5 of ``c1``) before giving up the preset.

    ``progress``, if given, is called as ``progress(record)`` after every
    solve of the decay-rate search (``record``: ``alpha``, ``status``,
    ``wall``, ... as in the gain file's ``solver.solves``).

    See :func:`synthesize_once` for the parameters, the result and the errors.
    """
    if not isinstance(ts_or_params, Params) or (spec.theta_max is not None and spec.phi_max is not None):
        return _passes(ts_or_params, spec, _payload_nominal, progress=progress)
    params = ts_or_params
    t0 = time.perf_counter()
    used, notes = design_region(params, spec)
    cands = [used]
    if spec.phi_max is None and PHI_WIDE > used.phi_max:
        cands.append(replace(used, phi_max=PHI_WIDE))
    narrow = _default_theta_max(spec, _setpoints(spec))
    if (spec.theta_max is None and float(params.link.gravity.nominal) != 0.0
            and used.theta_max == float(params.design.theta_max.nominal) and narrow < used.theta_max):
        cands += [replace(c, theta_max=narrow) for c in cands]
    first = None
    for k, cand in enumerate(cands):
        last = k == len(cands) - 1
        if not last and spec.decay != "max":
            # a region that holds a certificate at decay rate 0 is kept: a fixed decay rate it
            # cannot certify is the spec's error (with the largest it can), not the region's
            why = _holds(params, cand, _payload_nominal)
            if why is not None:
                first = first or why
                continue
            g = _passes(params, cand, _payload_nominal, progress=progress)
            break
        try:
            g = _passes(params, cand, _payload_nominal, diagnose=last, progress=progress)
            break
        except (InfeasibleError, ModelError) as exc:
            if first is None:
                first = exc
            if not last:
                continue
            if len(cands) == 1:
                raise
            others = "; ".join(_region_words(c) for c in cands[1:])
            msg = f"no certificate on the file's region ({_region_words(cands[0])}) nor on {others}: {exc}"
            if isinstance(exc, InfeasibleError):
                raise InfeasibleError(msg, exc.distance) from None
            raise ModelError(msg) from None
    if cand is not used:
        if isinstance(first, InfeasibleError):
            at = float(first.distance.get("infeasible_at", 0.0))
            why = ("no certificate exists on the file's region for this spec, not even at decay rate 0" if at <= 0
                   else f"no certificate exists on the file's region at decay rate {at:.4g} 1/s")
        else:
            why = f"on the file's region: {first}"
        if cand.phi_max != used.phi_max:
            notes.append(f"|phi| <= {math.degrees(cand.phi_max):.4g} deg instead of the file's "
                         f"{math.degrees(used.phi_max):.4g} deg: {why}")
        if cand.theta_max != used.theta_max:
            notes.append(f"|theta1| <= {math.degrees(cand.theta_max):.4g} deg instead of the file's "
                         f"{math.degrees(used.theta_max):.4g} deg: {why}"
                         + (f" (nor with |phi| <= {math.degrees(PHI_WIDE):.4g} deg)" if len(cands) == 4 else "")
                         + "; used setpoints + step + 40 deg, whose gravity sector is narrower")
        timing = dict(g.timing)
        timing["region_attempts"] = k
        timing["total_with_attempts"] = time.perf_counter() - t0
        g = replace(g, timing=timing)
    return replace(g, spec=spec, region_notes=tuple(notes))


def _holds(params: Params, spec: DesignSpec, payload_nominal: float | None) -> FjrError | None:
    """None if the first pass of ``spec`` has a certificate at decay rate 0 (one solve), else why not."""
    try:
        prep = prepare(params, replace(spec, integrator_preset=False), payload_nominal)
    except (InfeasibleError, ModelError) as exc:
        return exc
    if Problem(prep.vs, prep.data).solve(0.0, spec.solver):
        return None
    return InfeasibleError("no certificate exists at decay rate 0 (not diagnosed)", {"infeasible_at": 0.0})


def _region_words(spec: DesignSpec) -> str:
    return f"|theta1| <= {math.degrees(spec.theta_max):.4g} deg, |phi| <= {math.degrees(spec.phi_max):.4g} deg"


def _passes(ts_or_params: TSModel | Params, spec: DesignSpec, _payload_nominal: float | None,
            diagnose: bool = True, progress=None) -> GainSet:
    """:func:`synthesize_setpoint` on a spec whose region is settled: one pass, or two with the preset."""
    if not spec.integrator_preset:
        return synthesize_once(ts_or_params, spec, progress=progress, _payload_nominal=_payload_nominal,
                               _diagnose=diagnose)
    t0 = time.perf_counter()
    base = replace(spec, integrator_preset=False)
    g1 = synthesize_once(ts_or_params, base, progress=progress, _payload_nominal=_payload_nominal,
                         _diagnose=diagnose)
    c1 = preset_gain_of(g1)
    if c1 <= 0 or not spec.steps:
        return replace(g1, spec=spec)
    p = g1.vertices.p
    for cover in (PRESET_COVER, 1.0, 0.75, 0.5):
        cmax = cover * c1
        extra = preset_initial_errors(p, spec.steps, cmax)
        spec2 = replace(base, initial_errors=tuple(spec.initial_errors) + extra)
        try:
            g2 = synthesize_once(ts_or_params, spec2, progress=progress, _payload_nominal=_payload_nominal)
        except InfeasibleError:
            continue
        c = min(preset_gain_of(g2), cmax)
        return replace(g2, spec=spec, integrator_preset=float(c), **_two_pass(g1, g2, t0))
    return replace(g1, spec=spec)


def _two_pass(g1: GainSet, g2: GainSet, t0: float) -> dict:
    """Timing and solver figures of a two-pass (preset) design: both passes counted."""
    timing = dict(g2.timing)
    timing["first_pass"] = g1.timing["total"]
    timing["solver"] = g1.timing["solver"] + g2.timing["solver"]
    timing["total"] = time.perf_counter() - t0
    solver = dict(g2.solver)
    solver["solve_time"] = g1.solver["solve_time"] + g2.solver["solve_time"]
    solver["n_solves"] = g1.solver["n_solves"] + g2.solver["n_solves"]
    return {"timing": timing, "solver": solver}


def synthesize_once(ts_or_params: TSModel | Params, spec: DesignSpec = DesignSpec(), *,
                    progress=None, _payload_nominal: float | None = None, _diagnose: bool = True) -> GainSet:
    """Synthesise certified PDC gains (one pass; see :func:`synthesize_setpoint`).

    The region is the spec's, else the parameter file's, as it is (the
    widening of :func:`synthesize_setpoint` is not done here).

    Parameters
    ----------
    ts_or_params : Params or TSModel
        The robot (the TS model is then built on the spec's region, setpoints
        from the steps), or a TS model you built (its region and premises are
        used as they are; robust designs need the Params).
    spec : DesignSpec

    Returns
    -------
    GainSet
        Gains, Lyapunov matrix, the certificate and its independent re-check;
        ``problem`` is the :class:`~fjr_opt.synthesis.problem.Prepared` data
        of this pass.

    Raises
    ------
    InfeasibleError
        No certificate exists; ``.distance`` says the largest certifiable decay
        rate, or which spec item makes it feasible when dropped, the voltage
        needed and the fraction of the declared steps that fits.
    CertificateError
        The solver's answer failed the independent re-check.
    DesignSpecError, ModelError
        Bad specification or region.
    """
    t0 = time.perf_counter()
    prep = prepare(ts_or_params, spec, _payload_nominal)
    t_prep = time.perf_counter() - t0
    S = prep.data.S

    def accept(sol: Solution) -> bool:
        P_, K_ = extract(S, sol)
        cert_ = certificate_of(prep, sol, P_, K_, sol.alpha)
        try:
            return check_certificate(cert_, grid=7, raise_on_failure=False).ok
        except (CertificateError, np.linalg.LinAlgError):
            return False

    prob = Problem(prep.vs, prep.data, accept=accept, progress=progress)
    t1 = time.perf_counter()
    search = find(prob, spec)
    t_search = time.perf_counter() - t1
    if search.solution is None:
        raise _not_certifiable(prep, search, prob, diagnose=_diagnose)
    sol = search.solution
    P, K = extract(S, sol)
    t2 = time.perf_counter()
    alpha, cert, report = rechecked(prep, search, P, K)
    t_check = time.perf_counter() - t2
    t3 = time.perf_counter()
    ff = feedforward_table(prep.ts.p, prep.vs.region.setpoints)
    t_ff = time.perf_counter() - t3
    solves = prob.solves
    solve_time = sum(s["solver_time"] for s in solves)
    solver = {
        "name": spec.solver,
        "status": "optimal",
        "solve_time": solve_time,
        "solver_reported_time": sum(s["solve_time"] or 0.0 for s in solves),
        "setup_time": sum(s["compile"] for s in solves),
        "iterations": sum(s["iterations"] or 0 for s in solves),
        "n_solves": len(solves),
        "n_failed": sum(1 for s in solves if s["status"] != "optimal"),
        "solver_errors": sum(1 for s in solves if s["status"] == "solver_error"),
        "solves": [{k: v for k, v in s.items() if k != "error"} for s in solves],
        "n_lmis": len(prob.lmis),
        "budget": prep.budget.to_dict(),
    }
    total = time.perf_counter() - t0
    timing = {
        "prepare": t_prep, "build": prob.build_time, "search": t_search, "solver": solve_time,
        "certificate": t_check, "feedforward": t_ff, "total": total,
    }
    return GainSet(
        K=K, rules=prep.vs.rules, P=P, decay_rate=float(alpha), vertices=prep.vs,
        certificate=cert, spec=spec, feedforward=ff, model=_model_info(prep.params, prep.ts.p),
        solver=solver, timing=timing, lmis=tuple((l.name, l.size) for l in prob.lmis), report=report,
        gamma=sol.gamma, lab=_lab_settings(prep.params, prep.i_lim), problem=prep,
    )


def _model_info(params: Params | None, p: np.ndarray) -> dict:
    return {
        "name": params.name if params is not None else "",
        "file": params.source if params is not None else "",
        "sha256": params.sha256 if params is not None else "",
        "text": params.text if params is not None else "",
        "parameters": {n: float(v) for n, v in zip(PARAM_NAMES, p)},
    }


def _lab_settings(params: Params | None, i_lim: float | None) -> dict | None:
    """What the lab loop needs from the parameter file (for the gain file)."""
    if params is None:
        return None
    c = params.controller
    return {
        "sample_time": float(c.sample_time.nominal),
        "voltage_limit": float(params.motor.voltage_limit.nominal),
        "current_limit": float(i_lim if i_lim is not None else params.motor.current_max.nominal),
        "estimator": {
            "encoder_counts": float(c.encoder_counts.nominal),
            "velocity_filter_cutoff": float(c.velocity_filter_cutoff.nominal),
            "velocity_filter": VELOCITY_FILTER,
        },
        "dither": {"frequency": float(params.dither.frequency.nominal),
                   "amplitude_pp": float(params.dither.amplitude_pp.nominal), "waveform": "square"},
    }


def synthesize_payload_bands(params: Params, spec: DesignSpec = DesignSpec(), bands: int = 3,
                             payload: tuple[float, float] | None = None, *,
                             progress=None) -> tuple[GainSet, ...]:
    """Payload-scheduled design ``k(x, m_p)``: one certified gain set per payload band.

    The payload range (default the file's) is split into ``bands`` equal
    sub-intervals; each gain set is robust over its band (and over the
    tolerances if ``spec.robust``). The lab controller selects the set whose
    band contains the declared payload; each set's feed-forward is computed
    at its band's midpoint.

    Raises
    ------
    InfeasibleError
        For the first band that cannot be certified (its message names it).
    """
    if bands < 1:
        raise DesignSpecError(f"design spec: payload bands must be at least 1, got {bands}")
    lo, hi = payload if payload is not None else (params.link.payload.lo, params.link.payload.hi)
    edges = np.linspace(lo, hi, bands + 1)
    out = []
    for b in range(bands):
        band = (float(edges[b]), float(edges[b + 1]))
        try:
            out.append(synthesize_setpoint(params, replace(spec, payload=band), progress=progress,
                                  _payload_nominal=0.5 * sum(band)))
        except InfeasibleError as exc:
            raise InfeasibleError(f"payload band {b + 1}/{bands} [{band[0]:.4g}, {band[1]:.4g}] kg: {exc}",
                                  dict(exc.distance, band=list(band))) from None
    return tuple(out)
