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

Quick mode: seeds 0 and 1, 3 samples each (the plumbing, not the figures).
"""

from __future__ import annotations

import collections
import math

from _common import MODEL, failure_criterion, grows_with, parser, progress, record, setup
from _tracking import tracking_design

import matplotlib.pyplot as plt

from fjr_opt.params import load_params
from fjr_opt.verify import VerifySpec, verify

SEEDS = (0, 1, 2, 3)
SAMPLES = 200
#: Moves of at most this size (deg) count as small in the figure.
SMALL_DEG = 20.0


def _move(r) -> tuple[float, float]:
    return round(math.degrees(r.start), 1), round(math.degrees(r.setpoint), 1)


def main(argv=None) -> int:
    args = parser(__doc__.splitlines()[0]).parse_args(argv)
    dirs = setup(args)
    params = load_params(MODEL)
    seeds = SEEDS[:2] if args.quick else SEEDS
    samples = 3 if args.quick else SAMPLES
    _, doc, gain_path, wall = tracking_design(params, dirs, "seeds")
    rows, classes = [], []
    for seed in seeds:
        progress(f"seeds: verify, {samples} samples, seed {seed}")
        rep = verify(doc, VerifySpec(samples=samples, seed=seed), params=params)
        s = rep.summary
        bad = [r for r in rep.runs if not r.passed]
        by_move = collections.Counter(_move(r) for r in bad)
        crit = collections.Counter(failure_criterion(f) for r in bad for f in r.failures)
        small = sum(1 for r in bad if abs(r.setpoint - r.start) <= math.radians(SMALL_DEG))
        classes.append((seed, small, len(bad) - small))
        sse_on = max((abs(r.metrics.steady_state_error) for r in rep.runs if r.dither), default=math.nan)
        rows.append({
            "seed": seed, "samples": samples, "runs": s["runs"], "failed runs": s["failures"],
            "failing samples": len({r.sample for r in bad}), "exit code": s["exit_code"],
            "worst settling / T_min": s["worst_settling_ratio"], "worst overshoot [%]": s["worst_overshoot"],
            "worst |sse|, vibration on [deg]": math.degrees(sse_on),
            "failing moves (runs)": "; ".join(f"{a:g} -> {b:g} ({n})" for (a, b), n in by_move.most_common()) or "-",
            "criteria (runs)": "; ".join(f"{c} ({n})" for c, n in crit.most_common()) or "-",
            "failures grow with (rank correlation over the samples)": grows_with(rep.sensitivity) or "-",
        })
    fig, ax = plt.subplots(figsize=(7, 3.6))
    xs = [str(c[0]) for c in classes]
    ax.bar(xs, [c[1] for c in classes], label=f"moves of at most {SMALL_DEG:g} deg")
    ax.bar(xs, [c[2] for c in classes], bottom=[c[1] for c in classes], label="larger moves")
    ax.set_xlabel("seed")
    ax.set_ylabel("failing runs")
    ax.set_title(f"Default tracking design, verify --samples {samples}: failing runs of {rows[0]['runs']} per seed")
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = dirs["figures"] / "seeds.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    total = sum(r["failed runs"] for r in rows)
    runs = sum(r["runs"] for r in rows)
    record(dirs, "seeds", "The verify bar over independent Monte-Carlo draws (seeds)",
           list(rows[0]), rows, [png],
           notes=[f"Gain file {gain_path} (the default DesignSpec(), synthesised in {wall:.1f} s); verify with "
                  f"its defaults (the file's moves, {VerifySpec().random_moves} random moves, vibration on and "
                  "off, the nominal plant) and --seed S: a seed draws both the parameter samples and the random "
                  "moves.",
                  f"Over the seeds {total} of {runs} runs fail ({100 * total / runs:.2g} %); "
                  f"{sum(r['exit code'] == 0 for r in rows)} of {len(rows)} seeds pass the bar "
                  "(exit 0). Seed 0 is the README's command."],
           quick=args.quick)
    for r in rows:
        print(f"seed {r['seed']}: {r['runs'] - r['failed runs']}/{r['runs']} runs pass (exit {r['exit code']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
