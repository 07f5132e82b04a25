"""Study: identify a catalogue robot, then design for it — the workflow that closes the catalogue robots' gap.

The catalogue robots of ``models/`` fail ``verify`` on tolerance samples
(README: the failures grow with a low torque constant at the output, a low
back-EMF constant, a heavy arm, a high R). Here a lab's workflow is run on a
simulated robot whose values are off the catalogue's by 5-10 % (the "truth"
below, inside the tolerances):

1. a +/- 2 V PRBS log of the robot at the lab's sample time, with the
   encoders (4096 counts, 0.5 count noise) and the current (5 mA noise),
   written in the lab format (docs/logs.md);
2. ``fjr-opt identify`` of K_m, K_b, R, I_L and a1 (multiple shooting with
   IPOPT) from the catalogue file, which writes the identified file
   (tolerances +/- 2 standard errors; the motor-side efficiencies that enter
   only K_m are written exact);
3. the default design of the identified file and ``verify`` with its
   defaults (50 samples, 1632 runs), against the same on the catalogue file.

Through the API (``identify``, ``write_params``, ``synthesize``,
``write_gainfile``, ``verify``); the files go to ``gains/identify_catalogue/``.

    python studies/identify_catalogue.py [--quick] [--out DIR]

Quick mode (CI): a 0.8 s log, K_m and I_L only, the identified file's design
and its nominal run of one move (the plumbing, and that the identified file
carries the identified tolerance; not the figures).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
from _common import ROOT, grows_with, parser, progress, record, setup
from variants import pass_figure

from fjr_opt.gainfile import write_gainfile
from fjr_opt.identify import identify, open_loop_log, prbs, write_params
from fjr_opt.logs import write_log
from fjr_opt.params import load_params
from fjr_opt.plant import param_dict, param_vector
from fjr_opt.synthesis import DesignSpec, synthesize
from fjr_opt.verify import VerifySpec, verify

ROBOT = ROOT / "models" / "quanser_rotflex.toml"
#: The simulated robot: the catalogue's values times these factors (each inside its tolerance).
TRUTH = {"K_m": 0.90, "K_b": 0.95, "R": 1.07, "I_L": 1.08, "a1": 0.92}
FIT = ("K_m", "K_b", "R", "I_L", "a1")
QUICK_FIT = ("K_m", "I_L")
SAMPLES = 50


def _load(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the catalogue servo's drive above the motor's rating
        return load_params(path)


def _design_and_verify(params, folder, name, spec: VerifySpec) -> tuple[dict, object]:
    t0 = time.perf_counter()
    td = synthesize(params, DesignSpec())
    doc = write_gainfile(folder / f"{name}.json", td)
    progress(f"identify_catalogue: verify {name}, {spec.samples} samples")
    rep = verify(doc, spec, params=params)
    s = rep.summary
    return ({"runs": s["runs"], "passed": s["runs"] - s["failures"], "exit code": s["exit_code"],
             "worst settling / T_min": s["worst_settling_ratio"], "worst overshoot [%]": s["worst_overshoot"],
             "K_m at the output, +/- [%]": 100 * params.motor.torque_constant.rel_tol,
             "least decay rate [1/s]": min(b.decay_rate for b in td.bands),
             "failures grow with": grows_with(rep.sensitivity) or "-",
             "design and verify [s]": time.perf_counter() - t0}, rep)


def main(argv=None) -> int:
    args = parser(__doc__.splitlines()[0]).parse_args(argv)
    dirs = setup(args)
    folder = dirs["gains"] / "identify_catalogue"
    folder.mkdir(parents=True, exist_ok=True)
    base = _load(ROBOT)
    names = QUICK_FIT if args.quick else FIT
    samples = 0 if args.quick else SAMPLES
    P = param_dict(param_vector(base, "no_vibration"))
    # (quick: only the fitted values are off, so that the short fit is not biased by the others)
    truth = {k: float(P[k]) * f for k, f in TRUTH.items() if k in names}
    dt = float(base.controller.sample_time.nominal)
    rng = np.random.default_rng(1)
    n = 401 if args.quick else 2001
    V = prbs(n, amplitude=2.0, hold=(10, 60), rng=rng)
    progress(f"identify_catalogue: a {n * dt:g} s PRBS log of the simulated robot")
    cols = open_loop_log(base, V, dt, truth=truth, channels=("theta1", "theta2", "i_a"), rng=rng, noise=0.5,
                         current_noise=0.005)
    log = write_log(folder / "prbs.csv", cols, force=True,
                    comments=[f"synthetic PRBS log (studies/identify_catalogue.py): +/- 2 V, {1 / dt:g} Hz, "
                              "encoders 4096 counts + 0.5 count noise, current noise 5 mA"])
    progress(f"identify_catalogue: identify {', '.join(names)} (multiple shooting)")
    t0 = time.perf_counter()
    res = identify(log, base, list(names), kind="dynamics")
    t_fit = time.perf_counter() - t0
    new = folder / "quanser_identified.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        write_params(ROBOT, res, new, force=True)
    ident = _load(new)
    fit_rows = []
    vals, errs = res.values(), res.errors()
    for k in names:
        fit_rows.append({"parameter": k, "catalogue": float(P[k]), "truth": truth[k], "estimate": vals[k],
                         "+/- sigma": errs[k], "error / sigma": (vals[k] - truth[k]) / errs[k]})
    # quick: the identified file only, its nominal run of one move (the plumbing)
    spec = (VerifySpec(samples=0, moves=((0.0, math.radians(27.0)),), random_moves=0, dither=(True,),
                       crosscheck=False, undeclared=False) if args.quick else VerifySpec(samples=samples))
    models = ((("identified file", ident, "identified"),) if args.quick else
              (("catalogue file (models/)", base, "catalogue"), ("identified file", ident, "identified")))
    rows = []
    for label, params, stem in models:
        progress(f"identify_catalogue: design for the {label}")
        row, _ = _design_and_verify(params, folder, stem, spec)
        rows.append({"model": label, **row})
    png = pass_figure(rows, samples, "Quanser joint: the default design before and after identification",
                      dirs["figures"] / "identify_catalogue.png", label="model")
    fit_text = "; ".join(f"{r['parameter']} {r['estimate']:.5g} (truth {r['truth']:.5g}, catalogue "
                         f"{r['catalogue']:.5g}, {r['error / sigma']:+.1f} sigma)" for r in fit_rows)
    cols_ = ["model", "K_m at the output, +/- [%]", "least decay rate [1/s]", "runs", "passed", "exit code",
             "worst settling / T_min", "worst overshoot [%]", "failures grow with", "design and verify [s]"]
    record(dirs, "identify_catalogue", "A catalogue robot identified, then designed for (identify_catalogue)",
           cols_, rows, [png],
           notes=[f"The simulated Quanser joint has {', '.join(f'{k} x {TRUTH[k]:g}' for k in truth)} of the "
                  f"catalogue's values; a {n * dt:g} s PRBS log (+/- 2 V, {1 / dt:g} Hz, current logged) is in "
                  "gains/identify_catalogue/prbs.csv.",
                  f"identify ({t_fit:.0f} s, {res.n_data} residuals): {fit_text}.",
                  "Each row: the default DesignSpec() of that model file, then verify with its defaults and "
                  f"--samples {samples} on it (its own nominal values and tolerances)."],
           quick=args.quick)
    for r in rows:
        print(f"{r['model']}: {r['passed']}/{r['runs']} runs pass (exit {r['exit code']}), K_m +/- "
              f"{r['K_m at the output, +/- [%]']:.3g} %")
    print(f"identify: {fit_text}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
