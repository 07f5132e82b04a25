"""Study: random robots — robots no one here has seen, many things changed at once.

The variants study changes one thing at a time. Here each robot is one of
the three robots of ``models/`` with its arm, spring, motor, drive,
sampling, payload range and setpoint range all drawn at random
(:func:`draw`, reproducible from :data:`SEED`), a third of the vertical ones
made horizontal. Each goes through the README's main-job pattern, as the
variants do (``studies/variants.py``'s :func:`run_variant`): the default
design, written to ``gains/random_robots/NAME.json`` beside its model file,
then verify with its defaults and :data:`SAMPLES` tolerance samples.

    python studies/random_robots.py [--quick] [--out DIR]

Quick mode: the first robot, the nominal runs of two moves only (the
plumbing, not the figures).
"""

from __future__ import annotations

import math
import random
import tomllib

from _common import QUICK_MOVES, ROOT, parser, record, setup
from variants import COLUMNS, PAPER, QUANSER, SRV02, pass_figure, print_rows, run_variant

from fjr_opt.verify import VerifySpec

SEED = 2026
ROBOTS = 6
SAMPLES = 10
#: Each draw's ranges: a factor on the base robot's value (uniform), or a choice.
MASS, LENGTH, INERTIA = (0.5, 2.0), (0.7, 1.4), (0.5, 2.0)
SPRING, RESISTANCE, MOTOR_INERTIA, DRIVE, PAYLOAD = (0.4, 3.0), (0.6, 1.5), (0.5, 2.0), (0.6, 1.25), (0.5, 1.5)
SAMPLE_MS = (1.0, 2.0, 5.0, 10.0)
RANGE_DEG = (45.0, 60.0, 90.0, 120.0, 150.0, 170.0)
#: The chance that a vertical robot is drawn horizontal (g = 0).
HORIZONTAL = 1.0 / 3.0


def _value(doc, section, key, field="value") -> float:
    return float(doc[section][key][field])


def draw(rng: random.Random, base: str) -> tuple[str, dict]:
    """A random robot from ``models/BASE``: what changed (text) and the changes for ``edit_model``."""
    doc = tomllib.loads((ROOT / "models" / base).read_text())
    f = {k: rng.uniform(*r) for k, r in (("mass", MASS), ("length", LENGTH), ("inertia", INERTIA),
                                         ("spring", SPRING), ("R", RESISTANCE), ("J", MOTOR_INERTIA),
                                         ("drive", DRIVE), ("payload", PAYLOAD))}
    ch = {("link", "mass"): {"value": _value(doc, "link", "mass") * f["mass"]},
          ("link", "length"): {"value": _value(doc, "link", "length") * f["length"]},
          ("link", "inertia"): {"value": _value(doc, "link", "inertia") * f["inertia"]}}
    horizontal = _value(doc, "link", "gravity") > 0 and rng.random() < HORIZONTAL
    if horizontal:
        ch[("link", "gravity")] = {"value": 0.0, "tol": None}
    for key in ("a1", "a1_pos", "a1_neg"):
        ch[("spring", key)] = {"value": _value(doc, "spring", key) * f["spring"]}
    ch[("motor", "resistance")] = {"value": _value(doc, "motor", "resistance") * f["R"]}
    jkey = "inertia" if "inertia" in doc["motor"] else "rotor_inertia"
    ch[("motor", jkey)] = {"value": _value(doc, "motor", jkey) * f["J"]}
    ch[("drive", "voltage_limit")] = {"value": _value(doc, "drive", "voltage_limit") * f["drive"]}
    ts = rng.choice(SAMPLE_MS)
    cutoff = min(_value(doc, "controller", "velocity_filter_cutoff"), 250.0 / ts)  # a quarter of the sample rate
    ch[("controller", "sample_time")] = {"value": ts}
    ch[("controller", "velocity_filter_cutoff")] = {"value": cutoff}
    hi = _value(doc, "link", "payload", "max") * f["payload"]
    ch[("link", "payload")] = {"value": hi / 2, "max": hi}
    rng_deg = rng.choice(RANGE_DEG)
    ch[("design", "theta_max")] = {"value": rng_deg}
    text = (f"{'horizontal, ' if horizontal else ''}arm mass x{f['mass']:.2f}, length x{f['length']:.2f}, "
            f"inertia x{f['inertia']:.2f}; spring x{f['spring']:.2f}; R x{f['R']:.2f}, motor inertia "
            f"x{f['J']:.2f}; drive {ch[('drive', 'voltage_limit')]['value']:.3g} V; {ts:g} ms, "
            f"{cutoff:.3g} Hz filter; payload 0-{hi:.3g} kg; +-{rng_deg:g} deg")
    return text, ch


def robots(n: int = ROBOTS, seed: int = SEED) -> list[tuple[str, str, str, dict]]:
    """``n`` robots, the bases in turn: ``(name, base, what changed, changes)``."""
    rng = random.Random(seed)
    out = []
    for k in range(n):
        base = (PAPER, QUANSER, SRV02)[k % 3]
        text, ch = draw(rng, base)
        out.append((f"robot_{k:02d}_{base.split('_')[0]}", base, text, ch))
    return out


def main(argv=None) -> int:
    args = parser(__doc__.splitlines()[0]).parse_args(argv)
    dirs = setup(args)
    samples = 0 if args.quick else SAMPLES
    chosen = robots(1 if args.quick else ROBOTS)
    rows = [run_variant(*r, dirs, samples, folder="random_robots", writer="studies/random_robots.py",
                        moves=QUICK_MOVES if args.quick else None) for r in chosen]
    png = pass_figure(rows, samples, f"Random robots (seed {SEED}): the default design, verify's runs",
                      dirs["figures"] / "random_robots.png")
    certified = [r for r in rows if r["synthesize"] == "certified"]
    verified = [r for r in certified if "runs" in r]
    nominal_ok = sum(1 for r in verified if r["nominal passed"].split("/")[0] == r["nominal passed"].split("/")[1])
    record(dirs, "random_robots", "Robots no one here has seen: many changes at once (random robots)", COLUMNS, rows,
           [png],
           notes=[f"{len(rows)} robots drawn with seed {SEED} from the three files of models/ in turn; each "
                  "model file and gain file is in gains/random_robots/. The default DesignSpec(), then verify "
                  f"with its defaults and --samples {samples} (the file's moves and {VerifySpec().random_moves} "
                  "random ones, vibration on and off).",
                  f"synthesize certifies {len(certified)} of {len(rows)}; verify runs on {len(verified)} of "
                  f"them; every nominal run passes on {nominal_ok}; "
                  f"{sum(1 for r in verified if r['exit code'] == 0)} pass every run."],
           quick=args.quick)
    print_rows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
