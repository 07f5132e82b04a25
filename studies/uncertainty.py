"""Study: uncertainty — Monte-Carlo envelope at 60 deg over the Table 1-2 tolerances (Fig 15).

The paper's Fig 15 shows the 60 deg step under changed link length. Here:

1. **The design.** The default design covers setpoints +-45 deg only, so a
   design whose steps include +-60 deg is made. First robust over the
   tolerances (payload at its nominal value) if that is certifiable (tried in
   full mode; the quick mode skips this ~10 s attempt), otherwise nominal. The
   nominal default spec with steps +-60 deg does not fit the +-24 V budget,
   so the region (``theta_max``, ``phi_max``) is searched on a small grid and
   the candidate with the largest certified decay rate is taken (quick mode:
   the first certified candidate). The table and notes say which.
2. **Monte-Carlo.** Parameter samples uniform in every tolerance interval of
   the parameter file (Tables 1-2, :func:`fjr_opt.verify.sample_parameters`),
   payload at its nominal value; the full nonlinear plant and the sampled lab
   loop (:func:`fjr_opt.simulate.simulate_batch`), a 60 deg step from rest,
   vibration signal on (full mode: also off), 20 s. Pass criteria are
   :class:`fjr_opt.verify.VerifySpec`'s defaults (settling <= 15 s, overshoot
   <= 5 %, |sse| <= 0.1 deg, |i_a| <= the gain file's current limit, no
   divergence). A second group samples the payload range too.
3. **Link length alone** (the paper's experiment): ``l`` on a uniform grid over
   its tolerance interval (+-6 %), every other parameter nominal.

Beside the set-point design, the **tracking design** (the default
``DesignSpec()``, DESIGN §8, synthesised once; studies/_tracking.py) runs on
the same samples, moves and criteria; it covers 60 deg in its setpoint range
as it is. The payload each sample mounts is declared to it, as the lab does.
Its rows also give the worst ``max e'Pe`` along the runs (the true plant state
against the law's reference, on the ellipsoid of the band in use) and how many
runs left E. The worst settling time is also given against the minimum-time
60 deg move of the nominal model (fjr_opt.mintime). These are this study's
samples at 60 deg; the Monte-Carlo bar at 45 / 120 / 150 deg (>= 200 samples)
is `fjr-opt verify`'s.

The envelope figure shows min / max / median of theta1 over the samples.
Each row says which parameters were sampled and whether every sampled value
lies in its tolerance interval; the results JSON also holds each one's
sampled range beside its interval (``sample ranges``, not a table column).

    python studies/uncertainty.py [--quick] [--out DIR]
"""

from __future__ import annotations

import math
import time

import numpy as np

from _common import MODEL, parser, progress, record, setup
from _tracking import LABEL, MinTime, tube_levels, tracking_design

import matplotlib.pyplot as plt

from fjr_opt.errors import InfeasibleError
from fjr_opt.gainfile import gains_to_dict, write_gainfile
from fjr_opt.params import load_params
from fjr_opt.simulate import Scenario, resolve_friction, simulate_batch
from fjr_opt.synthesis import DEFAULT_STEPS, DesignSpec, synthesize
from fjr_opt.verify import VerifySpec, certificate_status, overrides_for, sample_parameters, sse_limit

NAME = "uncertainty"
LEVEL = "worst max e'Pe along the run"
#: The paper's Fig 15 experiment.
SETPOINT = math.radians(60.0)
DURATION = 20.0
COLUMNS = ["case", "law", "design", "dither", "samples", "runs", "pass fraction", "worst settling [s]",
           "worst settling/T_min", "worst overshoot [%]", "worst |sse| [deg]", "max |V| [V]", "max |i_a| [A]",
           "diverged", "worst max e'Pe along the run", "runs that left E", "parameters sampled",
           "samples inside tolerance intervals"]
#: Region grid searched for the nominal 60 deg design (deg): theta_max x phi_max.
THETA_GRID = (150.0, 155.0, 160.0)
PHI_GRID = (60.0, 70.0, 80.0, 90.0)


def _quantities(params) -> dict:
    """The parameter file's quantity behind every sampled name (Tables 1-2 and the payload)."""
    L, S, M = params.link, params.spring, params.motor
    return {"m_L": L.mass, "l": L.length, "I_L": L.inertia, "g": L.gravity, "m_P": L.payload,
            "a1": S.a1, "a3": S.a3, "a5": S.a5, "R": M.resistance, "L": M.inductance,
            "K_m": M.torque_constant, "K_b": M.backemf_constant, "J": M.inertia}


def _design(params, quick: bool):
    """(GainSet, label, notes, candidate rows) of the 60 deg design."""
    notes, tried = [], []
    covered = max(DEFAULT_STEPS) >= SETPOINT - 1e-12
    if covered:
        return synthesize(params, DesignSpec(law="setpoint")), "default", ["The default design covers 60 deg."], tried
    notes.append(f"The default design covers setpoints +-{math.degrees(max(DEFAULT_STEPS)):.0f} deg only, not "
                 "60 deg: designs with steps +-60 deg were made.")
    steps = (SETPOINT, -SETPOINT)
    nom = float(params.link.payload.nominal)
    if not quick:
        progress("uncertainty: robust design over the tolerances, steps +-60 deg")
        try:
            g = synthesize(params, DesignSpec(law="setpoint", steps=steps, robust=True, payload=(nom, nom)))
            notes.append(f"Robust over the tolerances (payload {nom:g} kg): alpha = {g.decay_rate:.4g} 1/s.")
            return g, "robust over the tolerances", notes, tried
        except InfeasibleError as exc:
            frac = exc.distance.get("step_fraction")
            notes.append("A design robust over the tolerances (payload at its nominal value) is not certifiable "
                         "at +-60 deg" + (f": the steps fit only when scaled by {frac:.3g} (about "
                                          f"{math.degrees(frac * SETPOINT):.3g} deg)" if frac else "")
                         + ". The design used is NOMINAL.")
    else:
        notes.append("Quick mode: the robust attempt is skipped; the design used is NOMINAL.")
    cands = [(None, None)] + [(t, f) for t in THETA_GRID for f in PHI_GRID]
    best = None
    for tm, pm in cands:
        kw = {}
        if tm is not None:
            kw = {"theta_max": math.radians(tm), "phi_max": math.radians(pm)}
        label = "default region" if tm is None else f"theta_max {tm:g} deg, phi_max {pm:g} deg"
        progress(f"uncertainty: nominal, steps +-60 deg, {label}")
        try:
            g = synthesize(params, DesignSpec(law="setpoint", steps=steps, **kw))
            tried.append((label, g.decay_rate, ""))
            if best is None or g.decay_rate > best[0].decay_rate:
                best = (g, label)
            if quick:
                break
        except InfeasibleError as exc:
            d = exc.distance
            why = []
            if d.get("v_max_needed") is not None:
                why.append(f"needs V_max >= {d['v_max_needed']:.3g} V")
            if d.get("step_fraction") is not None:
                why.append(f"step fraction {d['step_fraction']:.3g}")
            tried.append((label, None, "; ".join(why)))
    if best is None:
        raise SystemExit("uncertainty: no certified design covering 60 deg was found")
    g, label = best
    notes.append(f"Nominal 60 deg design: {label}, certified alpha = {g.decay_rate:.4g} 1/s (the largest of "
                 f"{sum(1 for t in tried if t[1] is not None)} certified candidates out of {len(tried)} tried).")
    infeasible = [f"{lab} ({why})" for lab, a, why in tried if a is None]
    if infeasible:
        notes.append("Not certifiable at +-60 deg: " + "; ".join(infeasible) + ".")
    return g, f"nominal, {label}", notes, tried


def _judge(m, crit) -> bool:
    if m.diverged:
        return False
    return (m.settling_time <= crit["max_settling_time"] and m.overshoot <= crit["max_overshoot"]
            and abs(m.steady_state_error) <= sse_limit(crit)
            and m.peak_current <= crit["max_current"])


def _group(params, doc, samples, dither, nominal: float, declare: bool = False):
    """The runs of one group; ``declare``: tell the law each sample's payload (default the nominal one)."""
    fr = resolve_friction("auto", dither, "smooth")
    ov = [overrides_for(s, fr) for s in samples]
    if declare:
        scs = [Scenario(setpoint=SETPOINT, duration=DURATION, dither=dither,
                        declared_payload=float(o.get("m_P", nominal))) for o in ov]
    else:
        scs = [Scenario(setpoint=SETPOINT, duration=DURATION, dither=dither)] * len(samples)
    return simulate_batch(params, doc, scs, ov, threads=2)


def _summary(case, law, design, dither, n_samples, results, crit, tmin, td=None) -> dict:
    ms = [r.metrics for r in results]
    finite = [m for m in ms if not m.diverged]
    worst = max(m.settling_time for m in ms)
    out = {}
    if td is not None:
        lev = [float(np.max(tube_levels(r, td))) for r in results if not r.metrics.diverged]
        out = {"worst max e'Pe along the run": max(lev) if lev else math.nan,
               "runs that left E": sum(v > 1.0 for v in lev) + sum(m.diverged for m in ms)}
    return out | {
        "case": case, "law": law, "design": design, "dither": "on" if dither else "off", "samples": n_samples,
        "runs": len(ms), "pass fraction": sum(_judge(m, crit) for m in ms) / len(ms),
        "worst settling [s]": worst, "worst settling/T_min": worst / tmin if math.isfinite(worst) else None,
        "worst overshoot [%]": max((m.overshoot for m in finite), default=math.nan),
        "worst |sse| [deg]": max((abs(math.degrees(m.steady_state_error)) for m in finite), default=math.nan),
        "max |V| [V]": max(m.peak_V for m in ms), "max |i_a| [A]": max(m.peak_current for m in ms),
        "diverged": sum(m.diverged for m in ms),
    }


def _sample_info(samples, quants) -> dict:
    """Columns on the sampled parameters, and (outside the table) each one's sampled range and interval."""
    ranges, inside = {}, True
    for n in sorted({k for s in samples for k in s}):
        if n not in quants:
            raise SystemExit(f"uncertainty: sampled parameter {n!r} has no quantity in the study's table")
        q = quants[n]
        vals = np.array([s[n] for s in samples if n in s])
        ok = bool(vals.min() >= q.lo - 1e-12 and vals.max() <= q.hi + 1e-12)
        inside &= ok
        ranges[n] = {"min": float(vals.min()), "max": float(vals.max()), "lo": float(q.lo), "hi": float(q.hi),
                     "nominal": float(q.nominal), "n": int(vals.size)}
    return {"parameters sampled": ", ".join(ranges), "samples inside tolerance intervals": inside,
            "sample ranges": ranges}


def main(argv=None) -> int:
    args = parser(__doc__.splitlines()[0]).parse_args(argv)
    dirs = setup(args)
    t0 = time.perf_counter()
    params = load_params(MODEL)
    quants = _quantities(params)
    n = 10 if args.quick else 200
    n_len = 5 if args.quick else 21
    g, label, notes, tried = _design(params, args.quick)
    gpath = dirs["gains"] / "uncertainty_60deg.json"
    doc = write_gainfile(gpath, g)
    cert = certificate_status(doc)
    crit = VerifySpec().criteria(doc)
    nom = float(params.link.payload.nominal)

    td, tdoc, tfile, t_synth = tracking_design(params, dirs, NAME)
    # both designs are judged by the same criteria here: the set-point law's (verify judges a tracking
    # file on moves against T_min and E instead); the limits they share must agree
    tcrit = VerifySpec().criteria(tdoc)
    shared = ("max_steady_state_error", "sse_floor", "max_current")
    if any(tcrit[k] != crit[k] for k in shared):
        raise SystemExit(f"uncertainty: the two gain files give different limits ({crit} / {tcrit})")
    tcert = certificate_status(tdoc)
    tmin = MinTime(params, 30 if args.quick else 100)(SETPOINT)
    laws = (("set-point", label, doc, None), ("tracking", LABEL, tdoc, td))

    rows = []
    groups = {}
    # 1. all Table 1-2 tolerances, payload nominal
    tol_samples = sample_parameters(params, n, seed=0, payload=nom)
    # 2. tolerances and the payload range
    pl_samples = sample_parameters(params, n, seed=1)
    # 3. link length alone
    lq = params.link.length
    lens = np.linspace(lq.lo, lq.hi, n_len)
    len_samples = [{"l": float(v)} for v in lens]
    for law, dlabel, gdoc, tdes in laws:
        for dither in ((True,) if args.quick else (True, False)):
            progress(f"uncertainty: {law}, {n} tolerance samples + nominal, 60 deg, vibration "
                     f"{'on' if dither else 'off'}")
            res = _group(params, gdoc, [{}] + tol_samples, dither, nom)
            groups[(law, "tolerances", dither)] = res
            rows.append(_summary("Table 1-2 tolerances, payload nominal", law, dlabel, dither, n, res, crit, tmin,
                                 tdes) | _sample_info(tol_samples, quants))
        progress(f"uncertainty: {law}, {n} samples over tolerances and payload range")
        res = _group(params, gdoc, [{}] + pl_samples, True, nom, declare=True)
        groups[(law, "payload", True)] = res
        rows.append(_summary("tolerances + payload range", law, dlabel, True, n, res, crit, tmin, tdes)
                    | _sample_info(pl_samples, quants))
        progress(f"uncertainty: {law}, link length sweep, {n_len} values")
        res = _group(params, gdoc, len_samples, True, nom)
        groups[(law, "length", True)] = res
        rows.append(_summary(f"link length only (+-{100 * (lq.hi - lq.nominal) / lq.nominal:.3g} %)", law, dlabel,
                             True, n_len, res, crit, tmin, tdes) | _sample_info(len_samples, quants))

    # --- figure ---------------------------------------------------------------------------
    fig, ax = plt.subplots(4, 2, figsize=(12, 12), sharex=True)
    for c, (law, dlabel, _, tdes) in enumerate(laws):
        res = groups[(law, "tolerances", True)]
        t = res[0].t
        th = np.degrees(np.array([r["theta1"] for r in res[1:]]))
        V = np.array([r.V_ctrl for r in res[1:]])
        ia = np.array([r["i_a"] for r in res[1:]])
        a = ax[0, c]
        a.fill_between(t, th.min(0), th.max(0), color="tab:blue", alpha=0.25, label=f"min-max of {n} samples")
        a.plot(t, np.median(th, 0), color="tab:blue", label="median")
        a.plot(t, np.degrees(res[0]["theta1"]), color="k", lw=0.8, ls="--", label="nominal")
        a.axhline(math.degrees(SETPOINT), color="k", lw=0.5, ls=":")
        a.set_ylabel("theta1 [deg]")
        a.set_title(f"{dlabel if law == 'tracking' else 'set-point (' + dlabel + ')'}: Table 1-2 tolerances, "
                    "60 deg, vibration on", fontsize=9)
        a.legend(fontsize=7)
        a = ax[1, c]
        lres = groups[(law, "length", True)]
        cmap = plt.get_cmap("viridis")
        for k, r in enumerate(lres):
            a.plot(r.t, np.degrees(r["theta1"]), color=cmap(k / max(1, len(lres) - 1)), lw=0.8,
                   label=(f"l = {lens[k]:.4g} m" if k in (0, len(lres) - 1) else None))
        a.axhline(math.degrees(SETPOINT), color="k", lw=0.5, ls=":")
        a.set_ylabel("theta1 [deg]")
        a.set_title(f"{law}: link length only (Fig 15)", fontsize=9)
        a.legend(fontsize=7)
        a = ax[2, c]
        a.fill_between(t[:-1], V.min(0), V.max(0), color="tab:orange", alpha=0.3)
        a.plot(t[:-1], np.median(V, 0), color="tab:orange")
        a.set_ylabel("V_ctrl [V] (before dither)")
        a = ax[3, c]
        a.fill_between(t, ia.min(0), ia.max(0), color="tab:green", alpha=0.3)
        a.plot(t, np.median(ia, 0), color="tab:green")
        a.set_ylabel("i_a [A]")
        a.set_xlabel("t [s]")
    fig.suptitle(f"Monte-Carlo envelope at 60 deg: set-point design ({label}, alpha = {g.decay_rate:.3g} 1/s) and "
                 "tracking design (default)", fontsize=10)
    fig.tight_layout()
    png = dirs["figures"] / "uncertainty_envelope.png"
    fig.savefig(png, dpi=100)
    plt.close(fig)

    def row_of(law, case):
        return next(r for r in rows if r["law"] == law and r["case"].startswith(case))

    main_row = row_of("set-point", "Table 1-2")
    m0 = groups[("set-point", "tolerances", True)][0].metrics
    notes.append(f"The nominal plant itself (vibration on), set-point design: settling {m0.settling_time:.3g} s, "
                 f"overshoot {m0.overshoot:.3g} %, sse {math.degrees(m0.steady_state_error):.3g} deg: the certified "
                 "decay rate near the feasibility edge is small, and so is the integral action that removes the "
                 "error.")
    notes.append(f"Certificates of the gain files re-checked: set-point {cert['status']}, tracking "
                 f"{tcert['status']}. Pass criteria (both): settling <= {crit['max_settling_time']:g} s, overshoot <= "
                 f"{crit['max_overshoot']:g} %, |sse| <= {math.degrees(sse_limit(crit)):.3g} deg, "
                 f"|i_a| <= {crit['max_current']:g} A.")
    for law in ("set-point", "tracking"):
        r = row_of(law, "Table 1-2")
        pr = row_of(law, "tolerances + payload")
        ws = r["worst settling/T_min"]
        notes.append(f"{law} design over the Table 1-2 tolerances (vibration on): {100 * r['pass fraction']:.3g} % of "
                     f"{r['runs']} runs pass; worst settling {r['worst settling [s]']:.3g} s"
                     + (f" = {ws:.3g} x T_min ({tmin:.3g} s, nominal 60 deg move)" if ws is not None else "")
                     + f", worst overshoot {r['worst overshoot [%]']:.3g} %, worst |sse| "
                     f"{r['worst |sse| [deg]']:.3g} deg; with the payload range sampled too "
                     f"{100 * pr['pass fraction']:.3g} % pass, worst |sse| {pr['worst |sse| [deg]']:.3g} deg"
                     + (f"; max e'Pe along the runs up to {r[LEVEL]:.3g} (tolerances) and {pr[LEVEL]:.3g} (with the "
                        f"payload range), {r['runs that left E']} and {pr['runs that left E']} runs left E"
                        if law == "tracking" else "") + ".")
    t0m = groups[("tracking", "tolerances", True)][0].metrics
    notes.append(f"Tracking design, nominal plant (vibration on): settling {t0m.settling_time:.3g} s = "
                 f"{t0m.settling_time / tmin:.3g} x T_min, overshoot {t0m.overshoot:.3g} %, sse "
                 f"{math.degrees(t0m.steady_state_error):.3g} deg. These are this study's {n} samples at 60 deg; the "
                 "Monte-Carlo bar (worst of >= 200 samples <= 2 x T_min at 45 / 120 / 150 deg) is evaluated by "
                 "`fjr-opt verify`, not here. Its certificate does not bound the feed-forward's mismatch to a robot "
                 "off its nominal parameters (DESIGN §8): a run that leaves E is measured, not certified.")
    notes.append(f"Gain files {gpath.name}, {tfile.split('/')[-1]} (tracking synthesised in {t_synth:.0f} s); run took "
                 f"{time.perf_counter() - t0:.0f} s.")
    record(dirs, NAME, "Uncertainty: Monte-Carlo envelope at 60 deg (Fig 15)", COLUMNS, rows, [png], notes,
           quick=args.quick)
    for nline in notes:
        print(nline)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
