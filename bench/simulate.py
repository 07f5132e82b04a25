"""Benchmark: the closed-loop simulation fast path against scipy, CVODES and hand-written C floors.

One 20 s closed-loop trajectory of the paper's robot (vibration signal on,
sample time from the model file, 10 RK4 substeps), for each law:

**Set-point law** (step to 45 deg, the LQR reference gains) by

* fjr_opt's fast path (:func:`fjr_opt.simulate.simulate`, one SX sample step
  repeated by ``mapaccum``), JIT-compiled and on the CasADi virtual machine;
  also the bare trajectory Function call, without simulate()'s Python set-up
  and metrics, to show where the time goes;
* the hand-written C floor (``bench/c_floor/fjr_floor.c``: the same full
  model, the same sampled PDC law, the same step, plain C99 RK4), compiled at
  run time with ``gcc -O2`` into a temporary directory and timed inside the C
  program; its trajectory is first checked against fjr_opt's (printed);
* ``scipy.integrate.solve_ivp`` (LSODA, rtol 1e-8, atol 1e-10) on a numpy
  right-hand side, sample by sample, with the same controller logic written
  in numpy — the baseline a hand-written Python lab simulator would be;
* CVODES (``method="cvodes"``, tolerances 1e-10), the accuracy reference.

**Tracking law** (DESIGN §8; the default design, ``fjr-opt synthesize``'s:
synthesised at the start, its gain file written and read back), a 45 deg and
a 150 deg move from rest at 0, by fjr_opt's fast path (JIT and VM, and the
bare trajectory call) against the tracking law's C floor
(``bench/c_floor/fjr_tracking_floor.c``: the same plant and RK4, the move
table lookup, the smoothed-trapezoid reference, the flatness feed-forward,
estimator, PDC blend of the declared payload's band, integrator, vibration
signal, clip; its data written from the gain file), each move against its
own floor run and its own CVODES run. The floor's trajectory is checked
against fjr_opt's first.

Then Monte-Carlo throughput: 1000 trajectories of the set-point law
(parameter samples from the tolerance set) with 1 and 2 threads
(``map(..., "thread")``), JIT on.

The methods are timed round-robin (one call of each per round), medians over
the rounds, so every ratio comes from the same run under the same load.

Usage::

    python bench/simulate.py            # full: 9 rounds, 1000 trajectories
    python bench/simulate.py --quick    # CI: 3 rounds, 100 trajectories

Targets: fjr_opt within 3x of the C floor (set-point law) and within 2x of
the tracking law's C floor; >= 30x faster than scipy per trajectory; 1000
trajectories <= 30 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fjr_opt.controller import lqr_reference_gains  # noqa: E402

try:  # the square wave's edge nudge (periods); absent in older controllers
    from fjr_opt.controller import DITHER_EDGE  # noqa: E402
except ImportError:  # pragma: no cover
    DITHER_EDGE = 0.0
from fjr_opt.params import load_params  # noqa: E402
from fjr_opt.plant import PARAM_NAMES  # noqa: E402
from fjr_opt.simulate import Scenario, jit_available, simulate, simulate_batch  # noqa: E402
from fjr_opt.verify import sample_parameters, overrides_for  # noqa: E402

from _common import (Measured, environment, fmt_ratio, interleaved, median, parallel_capacity,  # noqa: E402
                     ratio_block, table)
from floor import (AGREEMENT, TRACKING_MOVES, TRACKING_SOURCE, compile_floor, compiler_available,  # noqa: E402
                   floor_input, run_floor, tracking_floor_input, tracking_gainfile)

MODEL = ROOT / "models" / "ahar_lab_fjr.toml"


# ---------------------------------------------------------------------------
# the scipy baseline: plant and law in numpy, written from DESIGN §2 / the schema
# ---------------------------------------------------------------------------
def numpy_plant(P: dict):
    I1 = P["I_L"] + P["m_P"] * P["l"] ** 2
    G = (P["m_L"] / 2 + P["m_P"]) * P["g"] * P["l"]

    def rhs(t, x, V, td):
        th1, w1, th2, w2, ia, _ = x
        phi = th2 - th1
        Uc = P["a1"] * phi + P["a3"] * phi ** 3 + P["a5"] * phi ** 5
        Uin = P["K_m"] * P["i_max"] * math.tanh(ia / P["i_max"])
        Uca = P["beta"] * (math.tanh(P["C"] * w2) + P["A"] * w2 / (1 + P["B"] * w2 * w2))
        return [w1,
                (Uc - G * math.sin(th1) - P["F_VL"] * w1 - P["F_CL"] * math.tanh(P["c_CL"] * w1)) / I1,
                w2,
                (Uin - Uc - P["F_Va"] * w2 - Uca) / P["J"],
                (V - P["R"] * ia - P["K_b"] * w2) / P["L"],
                td - th1]
    return rhs


class NumpyController:
    """The gain file's law (estimator, feed-forward, memberships, PDC, dither, clip) in numpy."""

    def __init__(self, g: dict):
        self.g = g
        self.Ts = g["sample_time"]
        self.a = math.exp(-2 * math.pi * g["estimator"]["velocity_filter_cutoff"] * self.Ts)
        self.K = np.array([r["K"] for r in g["rules"]])
        self.q = 2 * math.pi / g["estimator"]["encoder_counts"]
        self.reset()

    def reset(self):
        self.prev = None
        self.w = [0.0, 0.0]
        self.ie = 0.0

    def quantise(self, th):
        return self.q * math.floor(th / self.q + 0.5)

    def step(self, t, th1, th2, td):
        g = self.g
        if self.prev is not None:
            self.w = [self.a * self.w[i] + (1 - self.a) * (v - self.prev[i]) / self.Ts
                      for i, v in enumerate((th1, th2))]
        self.prev = (th1, th2)
        ff = g["feedforward"]
        th2s = float(np.interp(td, ff["theta_d"], ff["theta2"]))
        Vs = float(np.interp(td, ff["theta_d"], ff["V"]))
        c = g["scheduling"]["spring"]
        uc = lambda f: c["a1"] * f + c["a3"] * f ** 3 + c["a5"] * f ** 5  # noqa: E731
        d = (th1 - td) / 2
        z = {"gravity": math.cos((th1 + td) / 2) * (math.sin(d) / d if d != 0 else 1.0)}
        phi, phid = th2 - th1, th2s - td
        z["spring"] = (uc(phi) - uc(phid)) / (phi - phid) if phi != phid else (
            c["a1"] + 3 * c["a3"] * phi ** 2 + 5 * c["a5"] * phi ** 4)
        grade = {}
        for pr in g["premises"]:
            if pr["scheduled"]:
                m = min(max((z[pr["name"]] - pr["min"]) / (pr["max"] - pr["min"]), 0.0), 1.0)
                grade[pr["name"]] = {"min": 1 - m, "max": m}
        h = np.array([np.prod([grade[n][lab] for n, lab in r["vertex"].items()]) for r in g["rules"]])
        e = np.array([th1 - td, self.w[0], th2 - th2s, self.w[1], self.ie])
        Vc = Vs - float(h @ self.K @ e)
        A = g["dither"]["amplitude_pp"]
        dth = A / 2 if (g["dither"]["frequency"] * t + DITHER_EDGE) % 1.0 < 0.5 else -A / 2
        self.ie += self.Ts * (td - th1)
        return min(max(Vc + dth, -g["voltage_limit"]), g["voltage_limit"])


def scipy_trajectory(P: dict, g: dict, td: float, duration: float) -> np.ndarray:
    rhs = numpy_plant(P)
    ctrl = NumpyController(g)
    Ts = g["sample_time"]
    n = int(round(duration / Ts))
    x = np.zeros(6)
    X = [x]
    for k in range(n):
        V = ctrl.step(k * Ts, ctrl.quantise(x[0]), ctrl.quantise(x[2]), td)
        sol = solve_ivp(rhs, (k * Ts, (k + 1) * Ts), x, method="LSODA", args=(V, td), rtol=1e-8, atol=1e-10)
        x = sol.y[:, -1]
        X.append(x)
    return np.array(X)


# ---------------------------------------------------------------------------
def _bare_call(params, gains, sc, jit: bool):
    """The trajectory Function call alone (fjr_opt internals: no set-up, no metrics)."""
    from fjr_opt import simulate as S
    from fjr_opt.controller import initial_cstate

    prep = S._prepare(S._as_law(gains), sc)
    p = S._param_vec(params, sc, prep.friction)
    eng = S._engine(prep.gains, prep.delay, prep.opts, prep.substeps, prep.counts, jit)
    traj = eng.trajectory(prep.n)
    args = (prep.x0, initial_cstate(prep.gains), prep.theta_d[:-1], prep.t[:-1], prep.tau, p, prep.lab(p))
    return lambda: S._call(traj, *args)


#: The row timing how simulate() finds its compiled engine (fjr_opt internals).
KEY_ROW = "simulate() set-up: engine key of the tracking document"


def _key_call(doc):
    """The hash of a gain document simulate() computes to find its cached engine (fjr_opt internals)."""
    from fjr_opt import simulate as S

    return lambda: S._gains_key(S._as_law(doc).gains)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 rounds, 100 trajectories (CI)")
    ap.add_argument("--trajectories", type=int, default=None, help="Monte-Carlo size (default 1000, quick 100)")
    args = ap.parse_args(argv)
    rounds = 3 if args.quick else 9
    slow_rounds = 1 if args.quick else 3
    n_mc = args.trajectories or (100 if args.quick else 1000)
    inner = 5  # trajectories per C-floor call (its time is the mean over them)

    params = load_params(MODEL)
    gains = lqr_reference_gains(params)
    td = math.radians(45.0)
    duration = 20.0
    sc = Scenario(setpoint=td, duration=duration, dither=True)
    n = int(round(duration / gains["sample_time"]))
    print(f"fjr_opt simulation benchmark: {params.name}, {duration:g} s at T_s = {gains['sample_time'] * 1e3:g} ms "
          f"({n} samples), 10 RK4 substeps, vibration signal on; set-point law: step to 45 deg; tracking law: "
          f"moves 0 -> {' and '.join(f'{m:g}' for m in TRACKING_MOVES)} deg")
    print(environment())

    # one-off costs (reported, not in the medians)
    t0 = time.perf_counter()
    r_vm = simulate(params, gains, sc, jit=False)
    build_vm = time.perf_counter() - t0
    has_jit = jit_available()
    t0 = time.perf_counter()
    r_jit = simulate(params, gains, sc, jit=True) if has_jit else r_vm
    build_jit = time.perf_counter() - t0
    substeps = r_vm.info["substeps"]
    tmp = tempfile.TemporaryDirectory(prefix="fjr_floor_")
    try:
        tdoc, synth_tr, _ = tracking_gainfile(params, tmp.name)
        moves = {}
        for deg in TRACKING_MOVES:
            m = {"sc": Scenario(setpoint=math.radians(deg), duration=duration, dither=True)}
            t0 = time.perf_counter()
            m["vm"] = simulate(params, tdoc, m["sc"], jit=False)
            m["build_vm"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            m["jit"] = simulate(params, tdoc, m["sc"], jit=True) if has_jit else m["vm"]
            m["build_jit"] = time.perf_counter() - t0
            m["cvodes"] = simulate(params, tdoc, m["sc"], method="cvodes")
            moves[deg] = m
        has_c = compiler_available()
        agree = {}
        if has_c:
            t0 = time.perf_counter()
            exe = compile_floor(tmp.name)
            build_c = time.perf_counter() - t0
            stdin = floor_input(gains, r_vm.info["p"], td, n, substeps=substeps, reps=inner)
            fl = run_floor(exe, floor_input(gains, r_vm.info["p"], td, n, substeps=substeps, reps=1))
            agree["set-point law, step to 45 deg"] = (float(np.max(np.abs(fl.theta1 - r_jit.x[1:, 0]))),
                                                      float(np.max(np.abs(fl.theta1 - r_vm.x[1:, 0]))))
            t0 = time.perf_counter()
            exe_t = compile_floor(tmp.name, source=TRACKING_SOURCE)
            build_ct = time.perf_counter() - t0
            for deg, m in moves.items():
                r = m["vm"]
                kw = dict(payload=r.info["declared_payload"], substeps=r.info["substeps"])
                m["stdin"] = tracking_floor_input(tdoc, r.info["p"], m["sc"].final_setpoint, len(r.V), reps=inner,
                                                  **kw)
                m["floor"] = run_floor(exe_t, tracking_floor_input(tdoc, r.info["p"], m["sc"].final_setpoint,
                                                                   len(r.V), reps=1, **kw))
                agree[f"tracking law, move 0 -> {deg:g} deg"] = (
                    float(np.max(np.abs(m["floor"].theta1 - m["jit"].x[1:, 0]))),
                    float(np.max(np.abs(m["floor"].theta1 - r.x[1:, 0]))))
        else:
            build_c = build_ct = math.nan
        P = dict(zip(PARAM_NAMES, r_vm.info["p"]))

        fns = {}
        if has_c:
            fns["C floor (gcc -O2)"] = lambda: Measured(run_floor(exe, stdin).seconds)
        if has_jit:
            fns["fjr_opt simulate(), JIT"] = lambda: simulate(params, gains, sc, jit=True)
            fns["fjr_opt trajectory call, JIT"] = _bare_call(params, gains, sc, True)
        fns["fjr_opt simulate(), VM"] = lambda: simulate(params, gains, sc, jit=False)
        fns["scipy solve_ivp LSODA"] = lambda: scipy_trajectory(P, gains, td, duration)
        fns["CVODES (reference)"] = lambda: simulate(params, gains, sc, method="cvodes")
        for deg, m in moves.items():
            key = f"{deg:g} deg: "
            if has_c:
                fns[key + "tracking C floor (gcc -O2)"] = lambda m=m: Measured(run_floor(exe_t, m["stdin"]).seconds)
            if has_jit:
                fns[key + "simulate(), JIT"] = lambda m=m: simulate(params, tdoc, m["sc"], jit=True)
                fns[key + "trajectory call, JIT"] = _bare_call(params, tdoc, m["sc"], True)
            fns[key + "simulate(), VM"] = lambda m=m: simulate(params, tdoc, m["sc"], jit=False)
        fns[KEY_ROW] = _key_call(tdoc)
        times, last = interleaved(fns, rounds, {"scipy solve_ivp LSODA": slow_rounds,
                                                "CVODES (reference)": slow_rounds})
    finally:
        tmp.cleanup()
    T = {k: median(v) for k, v in times.items()}
    cv = last["CVODES (reference)"]
    ref_th = cv.x[:, 0]

    def dev(name):
        out = last.get(name)
        if name.startswith("C floor"):
            return float(np.max(np.abs(fl.theta1 - ref_th[1:])))
        if name == "scipy solve_ivp LSODA":
            return float(np.max(np.abs(out[:, 0] - ref_th)))
        if name.startswith("fjr_opt trajectory"):
            return float(np.max(np.abs(r_jit.x[:, 0] - ref_th)))
        return float(np.max(np.abs(out.x[:, 0] - ref_th)))

    def dev_tracking(deg, name):
        m = moves[deg]
        cv_th = m["cvodes"].x[:, 0]
        if "C floor" in name:
            return float(np.max(np.abs(m["floor"].theta1 - cv_th[1:])))
        if "trajectory call" in name:
            return float(np.max(np.abs(m["jit"].x[:, 0] - cv_th)))
        return float(np.max(np.abs(last[name].x[:, 0] - cv_th)))

    t_c = T.get("C floor (gcc -O2)", math.nan)
    t_sp = T["scipy solve_ivp LSODA"]
    print()
    if has_c:
        ok = all(a <= AGREEMENT and b <= AGREEMENT for a, b in agree.values())
        print("C floors vs fjr_opt fast path, same model, law, gains and move (max |theta1_C - theta1_fjr_opt|, "
              f"bound {AGREEMENT:g} rad):")
        for what, (a, b) in agree.items():
            print(f"  {what}: {a:.2e} rad (JIT), {b:.2e} rad (VM) -> "
                  f"{'agree' if a <= AGREEMENT and b <= AGREEMENT else 'DISAGREE'}")
    else:
        ok = True
        print("C floors: no gcc on the PATH, skipped")
    print()
    print(f"set-point law, one trajectory, median wall time over {rounds} rounds (scipy and CVODES {slow_rounds}), "
          f"all methods of both tables interleaved:")
    rows = []
    setpoint_rows = [k for k in fns if not k.split(":")[0].endswith("deg") and k != KEY_ROW]
    for name in setpoint_rows:
        t = T[name]
        rows.append((name, f"{1e3 * t:.2f}", fmt_ratio(t / t_c), fmt_ratio(t_sp / t), f"{dev(name):.2e}"))
    print(table(("method", "time [ms]", "this / C floor", "scipy / this", "max |theta1 - CVODES| [rad]"), rows))
    print(f"  one-off: VM build {1e3 * build_vm:.0f} ms, JIT compile {1e3 * build_jit:.0f} ms, "
          f"C floor compile {1e3 * build_c:.0f} ms; the C floors are timed inside the program "
          f"(mean of {inner} trajectories per call)")
    best = T.get("fjr_opt simulate(), JIT", T["fjr_opt simulate(), VM"])
    print(f"  target fjr_opt within 3x of the C floor: {best / t_c:.2f}x -> "
          f"{'met' if best / t_c <= 3 else 'NOT met'}")
    print(f"  target >= 30x faster than scipy: {t_sp / best:.0f}x -> {'met' if t_sp / best >= 30 else 'NOT met'}")

    print()
    declared = moves[TRACKING_MOVES[0]]["vm"].info["declared_payload"]
    print(f"tracking law (the default design: {len(tdoc['bands'])} payload bands x "
          f"{len(tdoc['bands'][0]['rules'])} rules, declared payload {declared:g} kg), "
          f"one 20 s trajectory per move, same rounds:")
    rows = []
    for deg, m in moves.items():
        key = f"{deg:g} deg: "
        t_ct = T.get(key + "tracking C floor (gcc -O2)", math.nan)
        for name in (k for k in fns if k.startswith(key)):
            rows.append((name, f"{1e3 * T[name]:.2f}", fmt_ratio(T[name] / t_ct), fmt_ratio(T[name] / t_c),
                         f"{dev_tracking(deg, name):.2e}"))
        mt = m["vm"].metrics
        m["note"] = f"{deg:g} deg: 2 % settling {mt.settling_time:.2f} s, overshoot {mt.overshoot:.2f} %"
    print(table(("move: method", "time [ms]", "this / tracking C floor", "this / set-point C floor",
                 "max |theta1 - CVODES| [rad]"), rows))
    first = moves[TRACKING_MOVES[0]]
    print(f"  one-off: default synthesis and gain file {synth_tr:.1f} s, VM build {1e3 * first['build_vm']:.0f} ms, "
          f"JIT compile {1e3 * first['build_jit']:.0f} ms (the later moves reuse them), tracking C floor compile "
          f"{1e3 * build_ct:.0f} ms; accuracy against each move's own CVODES run")
    for m in moves.values():
        print("  " + m["note"])
    print(f"  simulate()'s set-up includes finding the compiled engine by a hash of the fields the law reads "
          f"(of a {len(json.dumps(tdoc)) / 1e3:.0f} kB gain document here): {1e3 * T[KEY_ROW]:.2f} ms per call, "
          f"timed in the same rounds")
    for deg in TRACKING_MOVES:
        key = f"{deg:g} deg: "
        f = T.get(key + "simulate(), JIT", T[key + "simulate(), VM"])
        r = f / T.get(key + "tracking C floor (gcc -O2)", math.nan)
        print(f"  bar: the tracking law's 20 s trajectory within 2x of its C floor, {deg:g} deg: {r:.2f}x -> "
              f"{'met' if r <= 2 else 'NOT met'}")

    # Monte-Carlo throughput
    samples = sample_parameters(params, n_mc, seed=0)
    ovs = [overrides_for(s, "vibration") for s in samples]
    scs = [sc] * n_mc
    simulate_batch(params, gains, scs[:4], ovs[:4], threads=2, jit=has_jit)  # warm
    cap0 = parallel_capacity()
    mc_times, mc_last = interleaved(
        {thr: (lambda thr=thr: simulate_batch(params, gains, scs, ovs, threads=thr, jit=has_jit)) for thr in (1, 2)},
        1 if args.quick else 2)
    print()
    print(f"Monte-Carlo: {n_mc} trajectories of the set-point law (parameter samples over the tolerances), JIT "
          f"{'on' if has_jit else 'off'}, simulate_batch:")
    mc = {thr: median(v) for thr, v in mc_times.items()}
    rows = [(thr, f"{mc[thr]:.2f}", f"{1e3 * mc[thr] / n_mc:.2f}", f"{n_mc / mc[thr]:.0f}", fmt_ratio(mc[1] / mc[thr]),
             f"{1000 * mc[thr] / n_mc:.1f}") for thr in (1, 2)]
    print(table(("threads", "wall [s]", "per trajectory [ms]", "trajectories/s", "speed-up", "1000 traj. [s]"), rows))
    cap1 = parallel_capacity()
    print(f"  cores free for this run (two busy-loop processes against one, before / after): "
          f"{cap0:.2f} / {cap1:.2f} of 2")
    for res in mc_last.values():
        assert all(not r.metrics.diverged for r in res)
    print(f"  target 1000 trajectories <= 30 s on 2 cores: {1000 * mc[2] / n_mc:.1f} s -> "
          f"{'met' if 1000 * mc[2] / n_mc <= 30 else 'NOT met'}")
    print()
    items = []
    if has_c and has_jit:
        items += [("fjr_opt simulate() JIT / C floor", T["fjr_opt simulate(), JIT"] / t_c),
                  ("fjr_opt trajectory call JIT / C floor", T["fjr_opt trajectory call, JIT"] / t_c)]
    if has_c:
        items.append(("fjr_opt simulate() VM / C floor", T["fjr_opt simulate(), VM"] / t_c))
    for deg in TRACKING_MOVES:
        key = f"{deg:g} deg: "
        t_ct = T.get(key + "tracking C floor (gcc -O2)")
        if has_c and has_jit:
            items += [(f"tracking {deg:g} deg simulate() JIT / tracking C floor", T[key + "simulate(), JIT"] / t_ct),
                      (f"tracking {deg:g} deg trajectory call JIT / tracking C floor",
                       T[key + "trajectory call, JIT"] / t_ct)]
        if has_c:
            items += [(f"tracking {deg:g} deg simulate() VM / tracking C floor", T[key + "simulate(), VM"] / t_ct),
                      (f"tracking {deg:g} deg C floor / set-point C floor", t_ct / t_c)]
        if has_jit:
            items.append((f"tracking {deg:g} deg JIT / set-point law JIT", T[key + "simulate(), JIT"]
                          / T["fjr_opt simulate(), JIT"]))
    k45 = f"{TRACKING_MOVES[0]:g} deg: simulate(), JIT"
    if has_jit:
        items.append((f"engine key / tracking {TRACKING_MOVES[0]:g} deg simulate() JIT", T[KEY_ROW] / T[k45]))
        items.append(("scipy LSODA / fjr_opt simulate() JIT", t_sp / T["fjr_opt simulate(), JIT"]))
        items.append(("CVODES / fjr_opt simulate() JIT", T["CVODES (reference)"] / T["fjr_opt simulate(), JIT"]))
    items += [("scipy LSODA / fjr_opt simulate() VM", t_sp / T["fjr_opt simulate(), VM"]),
              ("Monte-Carlo speed-up, 2 threads over 1", mc[1] / mc[2]),
              ("cores free (2 busy processes / 1), mean before-after", (cap0 + cap1) / 2)]
    print(ratio_block(items))
    try:
        print(f"(load average after: {os.getloadavg()[0]:.2f}; other processes share these cores)")
    except OSError:
        pass
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
