"""Study: seeds — the verify bar of the default design over independent Monte-Carlo draws.

``fjr-opt verify G --samples 200`` draws its parameter samples (uniform in
every tolerance interval and over the payload range) and its random moves
from one seed, 0 unless ``--seed`` is given. A verdict on one draw says how
that draw went; how often the design's runs fail is what the lab meets. Here
the default tracking design of the paper's robot (the default
``DesignSpec()``, written to ``gains/seeds_tracking.json``) is verified on
several seeds with the verify command's defaults, and each seed's failing
runs are counted by move, with the criterion they fail.

    python studies/seeds.py [--quick] [--out DIR]

The same seeds are run on a second design whose only change is the budget
split (:data:`SPLIT_V`: the feedback's clip, the feed-forward gets the rest):
a smaller feedback budget leaves the reference more voltage, so the moves
get shorter (the nominal settling ratio of the longest move without the
vibration signal is a column), and the certificate and the tolerance set
get less feedback. The table shows what the split buys and what it costs.

Quick mode: seed 0 on each design, 3 samples, the longest move and a move
back part-way (the plumbing, not the figures).
"""

from __future__ import annotations

import collections
import math
import time

from _common import MODEL, failure_criterion, grows_with, parser, progress, quick_moves, record, setup
from _tracking import tracking_design

import matplotlib.pyplot as plt

from fjr_opt.gainfile import write_gainfile
from fjr_opt.params import load_params
from fjr_opt.synthesis import DesignSpec, synthesize
from fjr_opt.verify import VerifySpec, verify

SEEDS = (0, 1, 2, 3)
SAMPLES = 200
#: The second design's feedback budget (V): 5 V of the paper's 24 V, against the default's quarter (6 V).
SPLIT_V = 5.0
#: Moves of at most this size (deg) count as small in the figure.
SMALL_DEG = 20.0


def _move(r) -> tuple[float, float]:
    return round(math.degrees(r.start), 1), round(math.degrees(r.setpoint), 1)


def _row(label: str, doc: dict, seed: int, samples: int, params, quick: bool) -> tuple[dict, int, int]:
    """One design's verify on one seed: its table row, and its failing runs on small and larger moves."""
    progress(f"seeds: {label}, verify, {samples} samples, seed {seed}")
    spec = VerifySpec(samples=samples, seed=seed)
    if quick:  # verify's minimum times cost about 2 s a move: the longest move, and back part-way
        end = max(float(v) for v in doc["setpoints"])
        spec = VerifySpec(samples=samples, seed=seed, moves=quick_moves(end))
    rep = verify(doc, spec, params=params)
    s = rep.summary
    bad = [r for r in rep.runs if not r.passed]
    by_move = collections.Counter(_move(r) for r in bad)
    crit = collections.Counter(failure_criterion(f) for r in bad for f in r.failures)
    small = sum(1 for r in bad if abs(r.setpoint - r.start) <= math.radians(SMALL_DEG))
    sse_on = max((abs(r.metrics.steady_state_error) for r in rep.runs if r.dither), default=math.nan)
    longest = max(float(v) for v in doc["setpoints"])
    nominal = [r.settling_ratio for r in rep.runs if r.sample == 0 and r.start == 0.0 and not r.dither
               and abs(r.setpoint - longest) < 1e-9]
    row = {
        "design": label, "seed": seed, "samples": samples, "runs": s["runs"], "failed runs": s["failures"],
        "failing samples": len({r.sample for r in bad}), "exit code": s["exit_code"],
        "worst settling / T_min": s["worst_settling_ratio"], "worst overshoot [%]": s["worst_overshoot"],
        "worst |sse|, vibration on [deg]": math.degrees(sse_on),
        f"nominal settling / T_min, 0 -> {math.degrees(longest):.0f} deg, vibration off":
            nominal[0] if nominal else math.nan,
        "failing moves (runs)": "; ".join(f"{a:g} -> {b:g} ({n})" for (a, b), n in by_move.most_common()) or "-",
        "criteria (runs)": "; ".join(f"{c} ({n})" for c, n in crit.most_common()) or "-",
        "failures grow with (rank correlation over the samples)": grows_with(rep.sensitivity) or "-",
    }
    return row, small, len(bad) - small


def main(argv=None) -> int:
    args = parser(__doc__.splitlines()[0]).parse_args(argv)
    dirs = setup(args)
    params = load_params(MODEL)
    seeds = SEEDS[:1] if args.quick else SEEDS
    samples = 3 if args.quick else SAMPLES
    td, doc, gain_path, wall = tracking_design(params, dirs, "seeds")
    progress(f"seeds: the design with a {SPLIT_V:g} V feedback budget")
    t0 = time.perf_counter()
    td2 = synthesize(params, DesignSpec(feedback_budget=SPLIT_V))
    wall2 = time.perf_counter() - t0
    name2 = f"seeds_feedback_{SPLIT_V:g}V.json"
    doc2 = write_gainfile(dirs["gains"] / name2, td2)
    designs = ((f"default (feedback {td.law.feedback_budget:g} V)", doc, seeds, ""),
               (f"feedback {td2.law.feedback_budget:g} V", doc2, seeds,
                f" ({td2.law.feedback_budget:g} V)"))
    rows, classes = [], []
    for label, gdoc, design_seeds, tag in designs:
        for seed in design_seeds:
            row, small, large = _row(label, gdoc, seed, samples, params, args.quick)
            rows.append(row)
            classes.append((f"{seed}{tag}", small, large))
    fig, ax = plt.subplots(figsize=(8, 3.8))
    xs = [c[0] for c in classes]
    ax.bar(xs, [c[1] for c in classes], label=f"moves of at most {SMALL_DEG:g} deg")
    ax.bar(xs, [c[2] for c in classes], bottom=[c[1] for c in classes], label="larger moves")
    ax.set_xlabel(f"seed (and the design: default feedback {td.law.feedback_budget:g} V, or as marked)")
    ax.set_ylabel("failing runs")
    ax.set_title(f"Tracking design, verify --samples {samples}: failing runs of {rows[0]['runs']} per seed",
                 fontsize=10)
    ax.tick_params(axis="x", labelsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = dirs["figures"] / "seeds.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    notes = [f"Gain file {gain_path} (the default DesignSpec(), synthesised in {wall:.1f} s); verify with "
             f"its defaults (the file's moves, {VerifySpec().random_moves} random moves, vibration on and "
             "off, the nominal plant) and --seed S: a seed draws both the parameter samples and the random "
             "moves (the same draws for both designs).",
             f"Second design: gains/{name2}, DesignSpec(feedback_budget={SPLIT_V:g}) (synthesised in "
             f"{wall2:.1f} s, least band decay rate {min(b.decay_rate for b in td2.bands):.3g} 1/s against "
             f"{min(b.decay_rate for b in td.bands):.3g} 1/s): the feed-forward gets "
             f"{td2.law.v_budget:g} V instead of {td.law.v_budget:g} V."]
    for label, _, _, _ in designs:
        mine = [r for r in rows if r["design"] == label]
        total = sum(r["failed runs"] for r in mine)
        runs = sum(r["runs"] for r in mine)
        notes.append(f"{label}: over the seeds {total} of {runs} runs fail ({100 * total / runs:.2g} %); "
                     f"{sum(r['exit code'] == 0 for r in mine)} of {len(mine)} seeds pass the bar (exit 0).")
    notes.append("Seed 0 of the default design is the README's command.")
    record(dirs, "seeds", "The verify bar over independent Monte-Carlo draws (seeds), and the budget split",
           list(rows[0]), rows, [png], notes=notes, quick=args.quick)
    for r in rows:
        print(f"{r['design']}, seed {r['seed']}: {r['runs'] - r['failed runs']}/{r['runs']} runs pass "
              f"(exit {r['exit code']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
