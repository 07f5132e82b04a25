"""Study: variants — robots that are not in models/, one change at a time.

Each variant is a model file of ``models/`` with one thing changed (a
horizontal arm, a stiff armature, a 12 V drive, a coarse encoder, a heavy
payload, ...), written to ``gains/variants/NAME.toml`` next to its gain
file. Each goes through the README's main-job pattern with fewer samples::

    fjr-opt synthesize gains/variants/NAME.toml -o gains/variants/NAME.json
    fjr-opt verify gains/variants/NAME.json --samples 10

through the API (``synthesize``, ``write_gainfile``, ``verify``). A variant
that synthesize refuses is a row with its message: a refusal names what
cannot be done (the spring or the motor cannot give the torque), which is a
result too.

    python studies/variants.py [--quick] [--out DIR]

Quick mode: one variant (the 1024-count encoder), the nominal runs of two
moves only (the plumbing, not the figures).
"""

from __future__ import annotations

import math
import re
import time
import tomllib

from _common import QUICK_MOVES, ROOT, failure_criterion, grows_with, parser, progress, record, setup

import matplotlib.pyplot as plt

from fjr_opt._io import atomic_write
from fjr_opt.errors import FjrError
from fjr_opt.gainfile import write_gainfile
from fjr_opt.params import load_params
from fjr_opt.synthesis import DesignSpec, synthesize
from fjr_opt.verify import VerifySpec, verify

SAMPLES = 10
PAPER, SRV02, QUANSER = "ahar_lab_fjr.toml", "srv02_vertical_link.toml", "quanser_rotflex.toml"

#: (name, base model, what changes, {(section, key): {field: value or None (drop the field)}})
VARIANTS = (
    ("horizontal", PAPER, "a horizontal arm: g = 0", {("link", "gravity"): {"value": 0.0, "tol": None}}),
    ("stiff_armature", PAPER, "a 0.5 mH armature (L/R = 56 us at 10 ms sampling)",
     {("motor", "inductance"): {"value": 0.5, "unit": "mH"}}),
    ("stiff_spring", PAPER, "a 10 N m/rad spring (3x)",
     {("spring", "a1"): {"value": 10.0}, ("spring", "a1_pos"): {"value": 10.05},
      ("spring", "a1_neg"): {"value": 9.95}}),
    ("heavy_link", PAPER, "a link of 0.3 kg, 0.6 m, 0.15 kg m^2 (2.5 x the mass)",
     {("link", "mass"): {"value": 0.3}, ("link", "length"): {"value": 0.6}, ("link", "inertia"): {"value": 0.15}}),
    ("payload_0.5kg", PAPER, "a payload range of 0 to 0.5 kg (2.5 x)",
     {("link", "payload"): {"value": 0.25, "max": 0.5}}),
    ("fixed_payload", PAPER, "one payload, 0.1 kg, no range", {("link", "payload"): {"min": None, "max": None}}),
    ("range_30deg", PAPER, "a +-30 deg setpoint range", {("design", "theta_max"): {"value": 30.0}}),
    ("range_180deg", PAPER, "a +-180 deg setpoint range", {("design", "theta_max"): {"value": 180.0}}),
    ("drive_12V", PAPER, "a 12 V drive", {("drive", "voltage_limit"): {"value": 12.0}}),
    ("no_vibration", PAPER, "no vibration signal (amplitude 0)", {("dither", "amplitude_pp"): {"value": 0.0}}),
    ("backlash_2deg", PAPER, "2 deg of backlash", {("backlash", "width"): {"value": 2.0}}),
    ("sample_1ms", PAPER, "1 ms sampling", {("controller", "sample_time"): {"value": 1.0}}),
    ("sample_20ms", PAPER, "20 ms sampling, 12 Hz velocity filter",
     {("controller", "sample_time"): {"value": 20.0}, ("controller", "velocity_filter_cutoff"): {"value": 12.0}}),
    ("encoder_2048", PAPER, "a 2048-count encoder", {("controller", "encoder_counts"): {"value": 2048.0}}),
    ("encoder_1024", PAPER, "a 1024-count encoder", {("controller", "encoder_counts"): {"value": 1024.0}}),
    ("encoder_1024_10Hz", PAPER, "a 1024-count encoder, 10 Hz velocity filter",
     {("controller", "encoder_counts"): {"value": 1024.0},
      ("controller", "velocity_filter_cutoff"): {"value": 10.0}}),
    ("soft_spring", PAPER, "a 1 N m/rad softening spring (0.3x)",
     {("spring", "a1"): {"value": 1.0}, ("spring", "a1_pos"): {"value": 1.02}, ("spring", "a1_neg"): {"value": 0.98}}),
    ("srv02_low_gear", SRV02, "the SRV02 vertical link on its 14:1 gear", {("motor", "gear_ratio"): {"value": 14.0}}),
    ("srv02_5ms", SRV02, "the SRV02 vertical link at 5 ms, 25 Hz velocity filter",
     {("controller", "sample_time"): {"value": 5.0}, ("controller", "velocity_filter_cutoff"): {"value": 25.0}}),
    ("quanser_stiff", QUANSER, "the Quanser joint with a 2.5 N m/rad spring (2x)",
     {("spring", "a1"): {"value": 2.5}, ("spring", "a1_pos"): {"value": 2.5}, ("spring", "a1_neg"): {"value": 2.5}}),
)
#: What a lab that has identified its robot knows (``fjr-opt identify`` fits the output torque constant, the
#: link's inertia and the spring from a log; an ohmmeter gives R): the catalogue robots with those tolerances
#: narrowed, everything else as in models/. The changes the verify's tolerance sensitivity points at.
_IDENTIFIED = {("motor", "torque_constant"): {"tol": 0.01}, ("motor", "backemf_constant"): {"tol": 0.01},
               ("motor", "gear_efficiency"): {"tol": 0.01}, ("motor", "motor_efficiency"): {"tol": 0.01},
               ("motor", "resistance"): {"tol": 0.02}, ("link", "inertia"): {"tol": 0.02, "assumed": None},
               ("spring", "a1"): {"tol": 0.02, "assumed": None}}
_IDENTIFIED_TEXT = ("its motor, arm and spring identified: k_t, k_m, eta_g and eta_m +-1 % (K_m,out +-3 % at the "
                    "extremes, 1.7 % root-sum-square), R, the arm's inertia and the spring +-2 %")
VARIANTS = VARIANTS + (
    ("quanser_identified", QUANSER, "the Quanser joint with " + _IDENTIFIED_TEXT, _IDENTIFIED),
    ("srv02_identified", SRV02, "the SRV02 vertical link with " + _IDENTIFIED_TEXT, _IDENTIFIED),
)
QUICK = ("encoder_1024",)
#: The table's columns (:func:`run_variant`'s row).
COLUMNS = ["variant", "base", "change", "synthesize", "feedback budget [V]", "least decay rate [1/s]", "runs",
           "passed", "nominal passed", "worst settling / T_min", "worst overshoot [%]", "worst |sse| [deg]",
           "exit code", "synthesis [s]", "verify [s]", "note"]

_LINE = re.compile(r"^(?P<key>[A-Za-z0-9_]+)\s*=\s*\{(?P<body>[^}]*)\}(?P<rest>.*)$")
_FIELD = re.compile(r'\s*([A-Za-z0-9_]+)\s*=\s*("(?:[^"\\]|\\.)*"|[^,"]+?)\s*(?:,|$)')


def _literal(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace('"', '\\"') + '"'
    return repr(float(v))


def edit_model(text: str, changes) -> str:
    """The model text with each ``(section, key)``'s inline-table fields changed (None drops a field).

    Comments and every other line are kept. The result is parsed back and
    compared with the base document plus the changes, so a key that is not
    where it was expected, or a field the simple inline-table reader would
    lose, is an error (:class:`ValueError`), not a silent change.
    """
    lines = text.splitlines(keepends=True)
    heads = [i for i, ln in enumerate(lines) if ln.lstrip().startswith("[")]
    for (section, key), fields in changes.items():
        head = next((i for i in heads if lines[i].split("#")[0].strip() == f"[{section}]"), None)
        if head is None:
            raise ValueError(f"edit_model: no section [{section}]")
        end = min([i for i in heads if i > head], default=len(lines))
        at = [k for k in range(head + 1, end) if (m := _LINE.match(lines[k])) and m["key"] == key]
        if not at:
            raise ValueError(f"edit_model: no inline table {key} = {{ ... }} in [{section}]")
        m = _LINE.match(lines[at[0]])
        have = dict(_FIELD.findall(m["body"]))
        for n, v in fields.items():
            if v is None:
                have.pop(n, None)
            else:
                have[n] = _literal(v)
        lines[at[0]] = f"{key} = {{ " + ", ".join(f"{n} = {v}" for n, v in have.items()) + f" }}{m['rest']}\n"
    out = "".join(lines)
    want = tomllib.loads(text)
    for (section, key), fields in changes.items():
        for n, v in fields.items():
            if v is None:
                want[section][key].pop(n, None)
            else:
                want[section][key][n] = v
    if tomllib.loads(out) != want:
        raise ValueError(f"edit_model: the edited file is not the base with the changes {changes}")
    return out


def run_variant(name, base, change, changes, dirs, samples, *, folder: str = "variants",
                writer: str = "studies/variants.py", moves=None) -> dict:
    """One variant through the main-job pattern: its model file written to ``gains/FOLDER/``, the default
    design synthesised and written beside it, verify with ``samples`` samples (and ``moves`` as fractions
    of the setpoint range's end, ``((from, to), ...)``, instead of the file's moves and the random ones);
    the table row (a refusal is a row with its message)."""
    study, folder = folder, dirs["gains"] / folder
    folder.mkdir(parents=True, exist_ok=True)
    model = folder / f"{name}.toml"
    text = edit_model((ROOT / "models" / base).read_text(), changes)
    atomic_write(model, (f"# A variant of models/{base} written by {writer}: {change}.\n" + text).encode())
    row = {"variant": name, "base": base, "change": change}
    progress(f"{study}: {name}: synthesize")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a drive above the motor's rating (the SRV02 files)
        params = load_params(model)
    t0 = time.perf_counter()
    try:
        td = synthesize(params, DesignSpec())
    except FjrError as exc:
        return row | {"synthesize": "refused", "note": str(exc).replace("\n", " ")}
    doc = write_gainfile(folder / f"{name}.json", td)
    row |= {"synthesize": "certified", "synthesis [s]": time.perf_counter() - t0,
            "feedback budget [V]": td.law.feedback_budget, "least decay rate [1/s]": min(b.decay_rate for b in td.bands)}
    progress(f"{study}: {name}: verify, {samples} samples")
    t1 = time.perf_counter()
    spec = VerifySpec(samples=samples)
    if moves is not None:
        end = max(float(v) for v in doc["setpoints"])
        spec = VerifySpec(samples=samples, moves=tuple((a * end, b * end) for a, b in moves))
    try:
        rep = verify(doc, spec, params=params)
    except FjrError as exc:  # verify could not run (a minimum time it could not compute): a result too
        return row | {"exit code": exc.exit_code, "note": "verify could not run: " + str(exc).replace("\n", " ")}
    s = rep.summary
    nominal = [r for r in rep.runs if r.sample == 0]
    notes = list(td.law_notes)
    if rep.encoder is not None:
        e = rep.encoder
        n = e["runs_outside"]
        notes.append(f"{n} nominal run{'s' if n != 1 else ''} leave{'' if n != 1 else 's'} E; "
                     + (f"the rerun with ideal encoders failed: {e['error']}" if "error" in e else
                        f"with ideal encoders the worst reaches e'Pe {e['max_level_ideal']:.2g} "
                        f"({'quantisation' if e['quantisation'] else 'not quantisation'})"))
    fails = [f for r in rep.runs if not r.passed for f in r.failures]
    if fails:
        notes.append("fails on: " + ", ".join(sorted({failure_criterion(f) for f in fails})))
    if grows_with(rep.sensitivity):
        notes.append("failures grow with (rank correlation over the samples): " + grows_with(rep.sensitivity))
    return row | {"runs": s["runs"], "passed": s["runs"] - s["failures"],
                  "nominal passed": f"{sum(r.passed for r in nominal)}/{len(nominal)}",
                  "worst settling / T_min": s["worst_settling_ratio"], "worst overshoot [%]": s["worst_overshoot"],
                  "worst |sse| [deg]": s["worst_steady_state_error_deg"], "verify [s]": time.perf_counter() - t1,
                  "exit code": s["exit_code"], "note": "; ".join(notes) or "-"}


def pass_figure(rows, samples: int, title: str, png, label: str = "variant"):
    """A bar per row (named by its ``label`` field): the fraction of verify's runs that pass, green where all
    do, red where synthesize refused or verify could not run (a row without a ``synthesize`` field was
    certified); written to ``png``, returned."""
    fig, ax = plt.subplots(figsize=(8, 0.32 * len(rows) + 1.4))
    names = [r[label] for r in rows][::-1]
    refused = [r.get("synthesize", "certified") == "refused" or "runs" not in r for r in rows][::-1]
    frac = [0.0 if no else r["passed"] / r["runs"] for r, no in zip(rows[::-1], refused)]
    colors = ["tab:red" if no else "tab:green" if f == 1.0 else "tab:orange" for f, no in zip(frac, refused)]
    ax.barh(names, frac, color=colors)
    for k, (r, no) in enumerate(zip(rows[::-1], refused)):
        text = (f"{r['passed']}/{r['runs']}" if not no else "refused by synthesize"
                if r.get("synthesize") == "refused" else "verify could not run")
        ax.text(0.01, k, text, va="center", fontsize=7)
    ax.set_xlim(0, 1)
    ax.set_xlabel(f"fraction of verify's runs that pass ({samples} samples + the nominal plant)")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def print_rows(rows) -> None:
    """A line per row: its runs passed, or why it has none."""
    for r in rows:
        print(f"{r['variant']}: " + (f"{r['passed']}/{r['runs']} runs pass (exit {r['exit code']})" if "runs" in r
                                      else f"refused: {r['note']}" if r["synthesize"] == "refused" else r["note"]))


def main(argv=None) -> int:
    args = parser(__doc__.splitlines()[0]).parse_args(argv)
    dirs = setup(args)
    samples = 0 if args.quick else SAMPLES
    chosen = [v for v in VARIANTS if not args.quick or v[0] in QUICK]
    # quick: two moves (verify's minimum times cost about 2 s a move)
    rows = [run_variant(*v, dirs, samples, moves=QUICK_MOVES if args.quick else None) for v in chosen]
    png = pass_figure(rows, samples, "Variants of the robots in models/, one change each: the default design",
                      dirs["figures"] / "variants.png")
    ok = sum(1 for r in rows if r.get("exit code") == 0)
    record(dirs, "variants", "Robots that are not in models/: one change at a time (variants)", COLUMNS, rows, [png],
           notes=[f"Each variant's model file and gain file are in gains/variants/; the default DesignSpec(), then "
                  f"verify with its defaults and --samples {samples} (the file's moves and "
                  f"{VerifySpec().random_moves} random ones, vibration on and off).",
                  f"{ok} of {len(rows)} variants pass every run; "
                  f"{sum(1 for r in rows if r['synthesize'] == 'refused')} are refused by synthesize with the "
                  "reason in the note."],
           quick=args.quick)
    print_rows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
