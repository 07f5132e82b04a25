"""``fjr-opt``: the command-line shell over the fjr_opt API.

Each subcommand parses its arguments, calls the API, and prints. Every
:class:`~fjr_opt.errors.FjrError`, and every bad option, becomes a
one-paragraph message on stderr and the error's exit code (2 bad input or an
unwritable output, 3 infeasible / certificate failure, 4 a numerical failure of
the simulator); no traceback is shown for them. Project warnings
(:class:`~fjr_opt.errors.FjrWarning`) are printed as one ``warning:`` line each
on stderr and do not change the exit code.

Outputs follow one policy (:mod:`fjr_opt._io`): each command collects the
files it reads and the files it will write and refuses, before any work, an
output that is one of its inputs (unless ``--force``) or that cannot be
written; results are rendered in memory and written atomically (a set of
files, such as figures or C sources, all or none); missing directories are
created. Messages name files as the user gave them.

Options that take numbers accept negative values directly after the option
(``--setpoints -45,45``), as well as in the ``--setpoints=-45,45`` form.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np

from .errors import FjrError, FjrWarning

__all__ = ["main", "build_parser"]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("fjr_opt")
    except PackageNotFoundError:  # pragma: no cover - a source tree without metadata
        from . import __version__

        return __version__


def _paragraph(text: str) -> str:
    return textwrap.fill(text, width=100, break_long_words=False, break_on_hyphens=False)


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's one-paragraph error message (exit code 2)."""

    def error(self, message: str):
        self.exit(2, _paragraph(f"{self.prog}: {message} (see {self.prog} --help)") + "\n")


#: A command-line value that starts like a negative number: ``-45``, ``-45,30``, ``-.5``.
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--opt -45,45`` becomes ``--opt=-45,45``.

    argparse takes a value starting with ``-`` for an option unless it is a
    single plain number, so ``--setpoints -45,45`` would fail with "expected
    one argument". No option of ``fjr-opt`` starts with a digit and no
    positional argument is a number, so a token that starts like a negative
    number after a long option is that option's value. (After a flag, the
    joined form is refused by argparse with "ignored explicit argument".)
    Nothing after a ``--`` is touched.
    """
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            out.extend(argv[i:])
            break
        if (a.startswith("--") and len(a) > 2 and "=" not in a and i + 1 < len(argv)
                and _NEGATIVE_VALUE.match(argv[i + 1])):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _deg(x: str) -> float:
    try:
        v = float(x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an angle in degrees, got {x!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite angle, got {x!r}")
    return math.radians(v)


def _float(x: str) -> float:
    try:
        v = float(x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {x!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {x!r}")
    return v


def _int(x: str, lo: int, what: str) -> int:
    try:
        v = int(x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {x!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"expected {what}, got {x!r}")
    return v


def _positive_int(x: str) -> int:
    return _int(x, 1, "a positive integer")


def _nonneg_int(x: str) -> int:
    return _int(x, 0, "an integer >= 0")


def _number_list(x: str, item, what: str, example: str) -> tuple:
    """Comma-separated values: no empty list, no empty item."""
    items = x.split(",")
    if not x.strip():
        raise argparse.ArgumentTypeError(f"expected {what} separated by commas (e.g. {example}), got nothing")
    for k, v in enumerate(items):
        if not v.strip():
            raise argparse.ArgumentTypeError(f"expected {what} separated by commas (e.g. {example}), "
                                             f"got {x!r}: item {k + 1} is empty")
    out = []
    for v in items:
        try:
            out.append(item(v))
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"expected {what} separated by commas (e.g. {example}), "
                                             f"got {x!r}: {v.strip()!r} is not a finite number") from None
    return tuple(out)


def _deg_list(x: str):
    return _number_list(x, _deg, "angles in degrees", "-45,45")


def _move_list(x: str):
    """``FROM:TO,...`` in degrees -> ((from, to), ...) in rad."""
    def move(v: str):
        parts = v.split(":")
        if len(parts) != 2:
            raise argparse.ArgumentTypeError(v)
        a, b = (_deg(p) for p in parts)
        if a == b:
            raise argparse.ArgumentTypeError(v)
        return (a, b)

    items = [v for v in x.split(",")]
    if not x.strip() or any(not v.strip() for v in items):
        raise argparse.ArgumentTypeError(f"expected moves FROM:TO in degrees separated by commas "
                                         f"(e.g. 0:150,150:-150), got {x!r}")
    out = []
    for v in items:
        try:
            out.append(move(v.strip()))
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"expected moves FROM:TO in degrees separated by commas "
                                             f"(e.g. 0:150,150:-150), got {x!r}: {v.strip()!r} is not two "
                                             "different finite angles") from None
    return tuple(out)


def _float_list(x: str):
    return _number_list(x, _float, "numbers", "0.1,0.5")


def _add_force(sp, what: str) -> None:
    sp.add_argument("--force", action="store_true",
                    help=f"allow {what} to replace one of this command's input files (refused by default)")


def _check_outputs(outputs, inputs, force: bool, *, writable: bool = True) -> None:
    from ._io import check_outputs

    check_outputs(outputs, inputs, force=force, writable=writable)


def _bounded(parse, lo: float, strict: bool, what: str):
    """An argparse type: ``parse(x)`` (a number, in the option's own unit), then ``> lo`` or ``>= lo``."""
    def check(x: str):
        v = parse(x)
        shown = float(x) if parse is _deg else v
        if shown < lo or (strict and shown == lo):
            raise argparse.ArgumentTypeError(f"expected {what}, got {x!r}")
        return v
    check.__name__ = parse.__name__
    return check


_nonneg_float = _bounded(_float, 0.0, False, "a number >= 0")
_pos_deg = _bounded(_deg, 0.0, True, "a positive angle in degrees")
_pos_float = _bounded(_float, 0.0, True, "a positive number")
_nonneg_deg = _bounded(_deg, 0.0, False, "an angle >= 0 in degrees")


def _print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")


# ---------------------------------------------------------------------------
# model
# ---------------------------------------------------------------------------
def _cmd_model(args) -> int:
    from .params import load_params

    p = load_params(args.model)
    rows = []
    for key, q in p.quantities().items():
        if q.uncertain:
            symmetric = abs((q.hi - q.nominal) - (q.nominal - q.lo)) < 1e-12 * max(1, abs(q.nominal))
            if q.nominal != 0 and symmetric and q.rel_tol < 0.995:
                unc = f"+/- {100 * q.rel_tol:.3g} %"
            else:
                unc = f"[{q.lo:.6g}, {q.hi:.6g}]"
        else:
            unc = "exact"
        rows.append((key, f"{q.nominal:.6g}", q.unit, unc, "assumed" if q.assumed else ""))
    if args.json:
        _print_json({
            "name": p.name, "sha256": p.sha256,
            "parameters": {k: {"value": float(v), "unit": u, "uncertainty": c, "assumed": bool(a)}
                           for (k, v, u, c, a) in rows},
        })
        return 0
    w = [max(len(r[i]) for r in rows) for i in range(5)]
    print(f"{p.name}  ({args.model}, sha256 {p.sha256[:12]})")
    print("SI units, referred to the gearbox output; 'assumed' = not given by the source")
    head = ("parameter", "value", "unit", "uncertainty", "")
    print("  ".join(h.ljust(w[i]) for i, h in enumerate(head)).rstrip())
    print("  ".join("-" * w[i] for i in range(4)))
    for r in rows:
        print("  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip())
    return 0


# ---------------------------------------------------------------------------
# tsk
# ---------------------------------------------------------------------------
def _ts_from_args(args):
    from .fuzzy import build_ts, region_from_params
    from .params import load_params

    p = load_params(args.model)
    region = region_from_params(
        p, theta_max=args.theta_max, setpoint=args.setpoint, setpoint_range=args.setpoint_range,
        phi_max=args.phi_max, dtheta2_max=args.dtheta2_max,
    )
    return p, build_ts(p, region, payload=args.payload)


def _cmd_tsk(args) -> int:
    from .plant import equilibrium

    p, ts = _ts_from_args(args)
    if args.json:
        _print_json(ts.to_dict())
        return 0
    np.set_printoptions(precision=5, suppress=True, linewidth=110)
    lo, hi = ts.region.setpoints
    sp = f"{math.degrees(lo):g} deg" if lo == hi else f"[{math.degrees(lo):g}, {math.degrees(hi):g}] deg"
    print(f"TS model of {p.name}: setpoints {sp}, |theta1| <= {math.degrees(ts.region.theta_max):g} deg, "
          f"|phi| <= {math.degrees(ts.region.phi_max):g} deg, |dtheta2| <= {ts.region.dtheta2_max:g} rad/s")
    print(f"design states: {', '.join(ts.states)}   input: {', '.join(ts.inputs)}")
    for sp_deg in sorted({math.degrees(lo), math.degrees(hi)}):
        eq = equilibrium(p, math.radians(sp_deg))
        print(f"rest at {sp_deg:g} deg: theta2* = {math.degrees(eq.theta2):.4f} deg, "
              f"i_a* = {eq.i_a:.4f} A, V* = {eq.V:.4f} V (residual {eq.residual:.1e})")
    print("premises:")
    for pr in ts.premises:
        kind = "scheduled" if pr.scheduled else "robust"
        print(f"  {pr.name:9s} [{pr.min:.6g}, {pr.max:.6g}] {pr.unit:10s} {kind}   z = {pr.definition}")
    print(f"{ts.n_rules} rules (vertex models):")
    for i, vx in enumerate(ts.vertices):
        tag = ", ".join(f"{k}={v}" for k, v in vx.items())
        print(f"rule {i + 1}: {tag}")
        print(textwrap.indent(f"A =\n{ts.A[i]}\nB^T = {ts.B[i].ravel()}", "    "))
    return 0


# ---------------------------------------------------------------------------
# parser
# ---------------------------------------------------------------------------
def _add_region_args(sp) -> None:
    sp.add_argument("--theta-max", type=_pos_deg, metavar="DEG",
                    help="region |theta1| <= DEG (default: the model file's design.theta_max, "
                         "or the setpoint range)")
    g = sp.add_mutually_exclusive_group()
    g.add_argument("--setpoint", type=_deg, metavar="DEG", help="one setpoint")
    g.add_argument("--setpoint-range", type=_nonneg_deg, metavar="DEG",
                   help="every setpoint in [-DEG, DEG] (default: |theta_d| <= theta-max)")
    sp.add_argument("--phi-max", type=_pos_deg, metavar="DEG", help="region |theta2 - theta1| <= DEG")
    sp.add_argument("--dtheta2-max", type=_pos_float, metavar="RAD_S", help="region |dtheta2| <= RAD_S")
    sp.add_argument("--payload", type=_nonneg_float, metavar="KG", help="payload (default: the file's nominal)")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="fjr-opt",
        description="Certified TS fuzzy PDC gains for flexible-joint robots. Exit codes: 0 success; "
                    "1 verification failed; 2 bad input, a bad option or an unwritable output; "
                    "3 infeasible specification or a certificate that does not hold.",
    )
    ap.add_argument("--version", action="version", version=f"fjr-opt {_version()}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)

    sp = sub.add_parser("model", help="print a parameter file as a table (SI units, tolerances)")
    sp.add_argument("model", metavar="MODEL.toml")
    sp.add_argument("--json", action="store_true", help="print JSON instead of a table")
    sp.set_defaults(func=_cmd_model)

    sp = sub.add_parser("tsk", help="the TS fuzzy vertex models of the design plant")
    sp.add_argument("model", metavar="MODEL.toml")
    _add_region_args(sp)
    sp.add_argument("--json", action="store_true", help="print JSON")
    sp.set_defaults(func=_cmd_tsk)

    for register in _REGISTRY:
        register(sub)
    return ap


#: Functions ``register(subparsers)`` adding further subcommands.
_REGISTRY: list = []


# ---------------------------------------------------------------------------
# export
# ---------------------------------------------------------------------------
def _cmd_export(args) -> int:
    from .export import certificate_status, export, export_targets, load_for_export

    targets = export_targets(args.format, args.output)
    _check_outputs(targets, [args.gains], args.force)
    if args.real is not None and args.format != "c":
        from .export import ExportError
        raise ExportError(f"the option --real applies to the C export only, not to --format {args.format}")
    opts = {} if args.real is None else {"real": args.real}
    g = load_for_export(args.gains, allow_uncertified=args.allow_uncertified)
    status = certificate_status(g, where=args.gains)
    paths = export(g, args.format, args.output, allow_uncertified=args.allow_uncertified, **opts)
    if status == "uncertified":
        print(f"warning: {args.gains} is an uncertified stand-in: its gains guarantee nothing; "
              "the export says so", file=sys.stderr)
    for p in paths:
        print(f"wrote {p}")
    print(f"certificate: {'re-checked, holds' if status == 'passed' else 'none (uncertified)'}")
    return 0


def _register_export(sub) -> None:
    sp = sub.add_parser(
        "export", help="write a gain file as CSV, C (CasADi codegen) or MATLAB .mat",
        description="Export a gain file of either law (set-point or tracking) for a lab controller "
                    "(layouts: docs/gainfile.md). The gain file is validated and its certificate re-checked "
                    "first (for a tracking file every band's certificate, the bands' payload edges and the "
                    "reference budget of its move tables): an invalid or tampered file writes nothing "
                    "(exit 2), nor does a certificate that does not hold (exit 3). Every export states the "
                    "certificate status (passed, or uncertified).",
    )
    sp.add_argument("gains", metavar="GAINS.json")
    sp.add_argument("--format", required=True, choices=("csv", "c", "mat"),
                    help="csv: coefficient file; c: C99 source + header; mat: MATLAB file")
    sp.add_argument("-o", "--output", required=True, metavar="PATH",
                    help="output file (csv, mat), or directory or DIR/STEM prefix (c)")
    sp.add_argument("--real", choices=("double", "float"), default=None,
                    help="floating-point type of the C code (default double; c only; the tracking law "
                         "needs double)")
    sp.add_argument("--allow-uncertified", action="store_true",
                    help="export a stand-in whose certificate says \"uncertified\" (refused by default, "
                         "exit 3); the export is marked uncertified")
    _add_force(sp, "an output")
    sp.set_defaults(func=_cmd_export)


_REGISTRY.append(_register_export)


# ---------------------------------------------------------------------------
# simulate and verify
# ---------------------------------------------------------------------------
def _impact(x: str):
    parts = x.split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected T:NM or T:NM:WIDTH (s, N m, s), got {x!r}")
    vals = [_float(v) for v in parts]
    return tuple(vals) if len(vals) == 3 else (vals[0], vals[1], 0.05)


def _step(x: str):
    parts = x.split(":")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected T:DEG, got {x!r}")
    return (_float(parts[0]), _deg(parts[1]))


def _backlash(x: str):
    return x if x == "file" else _nonneg_deg(x)


def _truth_kwargs(args) -> dict:
    return {"spring": args.spring, "coulomb": "stick_slip" if args.stick_slip else "smooth",
            "backlash": (True if args.backlash == "file" else args.backlash) if args.backlash is not None else False,
            "friction": args.friction, "delay": args.delay, "substeps": args.substeps}


def _cmd_simulate(args) -> int:
    from ._io import atomic_write_many
    from .controller import load_gains
    from .plots import figure_format, render_result
    from .simulate import Impact, Scenario, simulate
    from .verify import find_model_file

    outputs = [args.csv, args.plot]
    if args.plot:
        figure_format(args.plot)
    _check_outputs(outputs, [args.gains, args.model], args.force)
    gains = load_gains(args.gains)
    params, model_file = find_model_file(gains, args.gains, args.model)
    _check_outputs(outputs, [model_file], args.force, writable=False)
    profile = [(0.0, args.setpoint)] + sorted(args.step or [])
    sc = Scenario(setpoint=profile, duration=args.duration, dither=args.dither,
                  impacts=tuple(Impact(*d) for d in (args.disturbance or [])), payload=args.payload,
                  **_truth_kwargs(args))
    res = simulate(params, gains, sc, method="cvodes" if args.reference else "rk4")
    m = res.metrics
    files = {}
    if args.csv:
        files[args.csv] = res.csv_text().encode("utf-8")
    if args.plot:
        files[args.plot] = render_result(res, figure_format(args.plot))
    if files:
        atomic_write_many(files)
        for f in files:
            print(f"wrote {f}")
    if args.json:
        _print_json(res.to_dict())
        return 0
    settle = "not settled" if math.isinf(m.settling_time) else f"{m.settling_time:.3f} s"
    print(f"{params.name}: step to {math.degrees(sc.final_setpoint):g} deg, {args.duration:g} s, "
          f"vibration signal {'on' if res.info['dither'] else 'off'} (friction set {res.info['friction']}), "
          + (f"rk4 with {res.info['substeps']} substeps" if res.method == "rk4" else "cvodes (tolerances 1e-10)"))
    rows = [("2 % settling time", settle), ("overshoot", f"{m.overshoot:.2f} %"),
            ("steady-state error", f"{math.degrees(m.steady_state_error):.4f} deg (mean, last 1 s)"),
            ("peak |V| (applied)", f"{m.peak_V:.2f} V"), ("peak |V_ctrl| (law)", f"{m.peak_V_ctrl:.2f} V"),
            ("peak |i_a|", f"{m.peak_current:.3f} A"), ("ISE", f"{m.ise:.4g} rad^2 s"),
            ("diverged", f"yes, at t = {m.diverged_at:.3f} s" if m.diverged else "no")]
    if m.max_level is not None:
        rows.append(("max e'Pe", f"{m.max_level:.4g} (the run {'stays in' if m.max_level <= 1 else 'leaves'} "
                                 f"the certified ellipsoid E, e'Pe <= 1)"))
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"  {k.ljust(w)}  {v}")
    return 0


def _cmd_verify(args) -> int:
    from ._io import atomic_write_many
    from .controller import law_kind, load_gains
    from .verify import VerifySpec, find_model_file, verify

    _check_outputs([args.json], [args.gains, args.model], args.force)
    if args.plots is not None and Path(args.plots).exists() and not Path(args.plots).is_dir():
        from .errors import OutputError
        raise OutputError(f"{args.plots}: cannot write the figures there: it is a file, not a directory")
    gains = load_gains(args.gains)
    kw = _truth_kwargs(args)
    outside = ()
    tracking = law_kind(gains) == "tracking"
    if tracking:
        given = [m for s in (args.setpoints or ()) for m in ((0.0, s), (s, 0.0)) if s != 0.0]
        given += list(args.moves or ())
        if given:
            kw["moves"] = tuple(given)
    elif args.moves is not None:
        from .errors import SimulationError

        raise SimulationError(f"--moves: {args.gains} holds the set-point law, which steps from rest at 0; "
                              "give --setpoints")
    elif args.setpoints is not None:
        kw["setpoints"] = args.setpoints
    else:
        from .verify import default_setpoints

        kw["setpoints"], outside = default_setpoints(gains)
    spec = VerifySpec(
        samples=args.samples, seed=args.seed, duration=args.duration,
        dither=tuple({"on": True, "off": False}[d] for d in args.dither_runs.split(",")),
        payload=args.payload, max_settling_time=args.max_settling, max_overshoot=args.max_overshoot,
        max_steady_state_error=math.radians(args.max_sse), sse_floor_counts=args.sse_floor_counts,
        max_current=args.max_current,
        check_certificate=not args.skip_certificate, threads=args.threads,
        jit=False if args.no_jit else None, progress=args.progress, include_nominal=not args.no_nominal,
        workers=args.workers, scheduler=args.scheduler, scheduler_timeout=args.scheduler_timeout,
        runs_per_task=args.runs_per_task, random_moves=args.random_moves, settling_ratio=args.settling_ratio,
        **kw,
    )
    params, model_file = find_model_file(gains, args.gains, args.model)
    figures = []
    if args.plots is not None:
        from .plots import report_figure_names
        from .verify import default_moves

        moves = None
        if tracking:
            moves = spec.moves if spec.moves is not None else default_moves(gains, spec.random_moves, spec.seed)
        figures = [Path(args.plots) / n for n in report_figure_names(spec.setpoints, spec.dither, moves)]
    _check_outputs([args.json, *figures], [args.gains, args.model, model_file], args.force)
    if outside:
        steps = " and ".join(f"{math.degrees(v):g}" for v in outside)
        print(_paragraph(f"fjr-opt verify: note: the paper's steps to {steps} deg lie outside this gain "
                         "file's certified setpoint range and are not run (give --setpoints to choose)"),
              file=sys.stderr)
    report = verify(args.gains, spec, params=params)
    files: dict = {}
    if args.json:
        files[args.json] = report.json_text().encode("utf-8")
    if args.plots is not None:
        from .plots import render_report

        files.update({Path(args.plots) / n: data for n, data in render_report(report).items()})
    print(report.table())  # the result first: a failed write below does not hide it
    if files:
        atomic_write_many(files)
    if args.json:
        print(f"wrote {args.json}")
    if args.plots is not None:
        print(f"wrote {len(files) - bool(args.json)} figures to {args.plots}")
    return report.exit_code


def _add_truth_args(sp) -> None:
    g = sp.add_argument_group("plant truth and loop")
    g.add_argument("--model", metavar="MODEL.toml",
                   help="the robot's parameter file (default: the one the gain file embeds); it must be "
                        "the file the gains were designed for (same sha256)")
    g.add_argument("--spring", choices=("smooth", "asymmetric"), default="smooth",
                   help="spring truth: smooth (2.14) or asymmetric (2.12) (default smooth)")
    g.add_argument("--stick-slip", action="store_true",
                   help="stick-slip actuator friction (2.7) instead of the smooth (2.8)")
    g.add_argument("--backlash", nargs="?", const="file", type=_backlash,
                   metavar="DEG", help="gear backlash of total play DEG (default: the parameter file's)")
    g.add_argument("--friction", choices=("auto", "no_vibration", "vibration"), default="auto",
                   help="smooth friction set; auto (the default): 'vibration' when the vibration signal is on, "
                        "else 'no_vibration'")
    g.add_argument("--delay", action="store_true", help="one-sample delay between measurement and voltage")
    g.add_argument("--substeps", type=_positive_int, metavar="N",
                   help="RK4 steps per sample (default: chosen from the plant, at least 10, 20 stick-slip; "
                        "an unstable N is refused)")
    g.add_argument("--payload", type=_nonneg_float, metavar="KG",
                   help="payload mass (verify: instead of sampling it)")


def _register_simulate_verify(sub) -> None:
    sp = sub.add_parser(
        "simulate", help="one closed-loop run of a gain file on the full nonlinear plant",
        description="Simulate the sampled lab loop (encoders, filtered velocities, PDC law, vibration "
                    "signal, +/-24 V clip, zero-order hold) on the full 6-state plant and print its metrics.",
    )
    sp.add_argument("gains", metavar="GAINS.json")
    sp.add_argument("--setpoint", type=_deg, required=True, metavar="DEG", help="step from rest to DEG at t = 0")
    sp.add_argument("--step", type=_step, action="append", metavar="T:DEG", help="a further step to DEG at T s")
    sp.add_argument("--duration", type=_pos_float, default=20.0, metavar="S", help="simulated time (default 20 s)")
    sp.add_argument("--dither", action=argparse.BooleanOptionalAction, default=None,
                    help="vibration signal on/off (default: the gain file's)")
    sp.add_argument("--disturbance", type=_impact, action="append", metavar="T:NM[:WIDTH]",
                    help="impact of NM newton-metres on the link at T s, for WIDTH s (default 0.05)")
    sp.add_argument("--plot", metavar="PNG", help="write a figure (.png, .pdf or .svg, by the suffix)")
    sp.add_argument("--csv", metavar="CSV", help="write the signals")
    _add_force(sp, "--csv or --plot")
    sp.add_argument("--reference", action="store_true", help="integrate with CVODES (accuracy reference)")
    sp.add_argument("--json", action="store_true", help="print the metrics as JSON")
    _add_truth_args(sp)
    sp.set_defaults(func=_cmd_simulate)

    sp = sub.add_parser(
        "verify", help="certificate re-check and Monte-Carlo verification of a gain file",
        description="Re-check the gain file's certificate and run N parameter samples (uniform in the "
                    "tolerances and the payload range, seeded) plus the nominal plant x moves (tracking law) or "
                    "steps from rest (set-point law) x vibration signal on/off on the full plant. Tracking law: "
                    "each run settles within --settling-ratio x its move's minimum time, overshoots by at most "
                    "2 %%, ends within 0.1 deg, keeps |i_a| within the limit, and the nominal run stays in the "
                    "certified ellipsoid E (e'Pe <= 1). Exit 0: every run passes and the certificate holds; "
                    "1: a run fails; 3: the runs pass but the certificate does not hold; 2: bad input; "
                    "4: the fast simulator disagrees with CVODES. When tolerance samples fail, the report "
                    "also names the sampled parameters their failures grow with (rank correlation; a diagnosis "
                    "for what to identify, not part of the verdict).",
    )
    sp.add_argument("gains", metavar="GAINS.json")
    sp.add_argument("--samples", type=_nonneg_int, default=50, metavar="N",
                    help="random parameter samples, besides the nominal plant (default 50); refused when "
                         "their records would not fit in half the available memory")
    sp.add_argument("--seed", type=_nonneg_int, default=0, metavar="S", help="sampler seed, >= 0 (default 0)")
    sp.add_argument("--setpoints", type=_deg_list, default=None, metavar="DEG,...",
                    help="set-point law: steps from rest at 0, e.g. -45,45 (default: the steps the design was "
                         "made for; a file without them: those of the paper's 45, 120 and 150 that lie in its "
                         "certified setpoint range, else the end of the range farthest from 0); tracking law: "
                         "moves from rest at 0 to each and back")
    sp.add_argument("--moves", type=_move_list, default=None, metavar="FROM:TO,...",
                    help="tracking law: moves from rest at FROM to TO (deg), e.g. 0:150,150:-150,30:33 (default: "
                         "the gain file's own moves, rest at 0 to +-45, +-120, +-150 deg and back as far as its "
                         "range reaches, plus --random-moves random pairs)")
    sp.add_argument("--random-moves", type=_nonneg_int, default=4, metavar="N",
                    help="tracking law: random setpoint pairs in the range added to the default moves, the first "
                         "half small steps of 1 to 10 deg (default 4; seeded by --seed)")
    sp.add_argument("--settling-ratio", type=_pos_float, default=2.0, metavar="X",
                    help="tracking law: a run passes when it settles within X times its move's minimum time "
                         "T_min (computed on the nominal plant; default 2)")
    sp.add_argument("--dither-runs", default="on,off", choices=("on,off", "on", "off", "off,on"),
                    metavar="on,off|on|off", help="vibration signal settings to run (default on,off)")
    sp.add_argument("--duration", type=_pos_float, default=None, metavar="S",
                    help="simulated time per run (default 20 s for the set-point law; for the tracking law each "
                         "move's: settling-ratio x T_min + 3 s after its target is sent, and at least 8 / the least certified "
                         "decay rate + 1 s)")
    sp.add_argument("--max-settling", type=_nonneg_float, default=15.0, metavar="S",
                    help="set-point law: 2 %% settling bound (default 15 s)")
    sp.add_argument("--max-overshoot", type=_nonneg_float, default=None, metavar="PCT",
                    help="overshoot bound (default 2 %% for a tracking gain file, 5 %% for a set-point one)")
    sp.add_argument("--max-sse", type=_nonneg_float, default=0.1, metavar="DEG",
                    help="steady-state error bound, mean over the last second (default 0.1 deg; never below "
                         "one count of the gain file's encoder, see --sse-floor-counts)")
    sp.add_argument("--sse-floor-counts", type=_nonneg_float, default=1.0, metavar="N",
                    help="the steady-state error bound is at least N encoder counts (default 1; 0: the "
                         "--max-sse bound alone)")
    sp.add_argument("--max-current", type=_pos_float, default=None, metavar="A",
                    help="|i_a| bound (default the gain file's current_limit)")
    sp.add_argument("--no-nominal", action="store_true", help="do not add the nominal plant to the samples")
    sp.add_argument("--skip-certificate", action="store_true",
                    help="do not re-check the certificate (reported as skipped)")
    sp.add_argument("--threads", type=_positive_int, default=2, metavar="N",
                    help="threads of the in-process executor, the default (default 2)")
    ex = sp.add_mutually_exclusive_group()
    ex.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                    help="run the samples on a local pool of N processes instead of in-process threads")
    ex.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="run the samples on a Dask distributed cluster, e.g. tcp://HOST:8786 "
                         "(optional extra: pip install \"fjr_opt[dask]\"); results equal the local run's")
    sp.add_argument("--scheduler-timeout", type=_pos_float, default=10.0, metavar="S",
                    help="seconds to wait for the Dask scheduler (default 10)")
    sp.add_argument("--runs-per-task", type=_positive_int, default=None, metavar="N",
                    help="runs per task for --workers/--scheduler (default: about 4 tasks per worker)")
    sp.add_argument("--no-jit", action="store_true", help="do not JIT-compile the sample step")
    sp.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="progress bar on stderr (default: when stderr is a terminal)")
    sp.add_argument("--json", metavar="PATH", help="write the JSON report")
    sp.add_argument("--plots", metavar="DIR",
                    help="write PNG figures into DIR (created if missing): response_<tag>.png and "
                         "memberships_<tag>.png per setpoint and vibration setting, written as one set")
    _add_force(sp, "--json or --plots")
    _add_truth_args(sp)
    sp.set_defaults(func=_cmd_verify)


_REGISTRY.append(_register_simulate_verify)


# ---------------------------------------------------------------------------
# identify
# ---------------------------------------------------------------------------
def _cmd_identify(args) -> int:
    from ._io import check_outputs
    from .errors import OutputExistsError
    from .identify import identify, infer_kind
    from .paramfile import SUSPECT_FACTOR, suspect_changes, write_params
    from .params import load_params

    out = Path(args.output)
    plot = Path(args.plot) if args.plot else None
    outputs = [out] + ([plot] if plot else [])
    # the cheap refusals first: an output that is an input, or that exists
    check_outputs(outputs, [args.log, args.model], force=args.force)
    for path in outputs:
        if path.exists() and not args.force:
            raise OutputExistsError(f"{path}: exists; refusing to overwrite it (use --force)")
    params = load_params(args.model)
    names = [n.strip() for n in args.fit.split(",") if n.strip()]
    kind = args.kind or infer_kind(names)
    opts: dict = {}
    if kind in ("friction", "dynamics"):
        opts["friction"] = args.friction_set
    if kind in ("spring", "dynamics") and args.payload is not None:
        opts["payload"] = args.payload
    if kind == "dynamics":
        opts["interval"] = args.interval
        if args.substeps is not None:
            opts["substeps"] = args.substeps
    res = identify(args.log, params, names, kind=kind, **opts)
    suspect = suspect_changes(params, res)
    flags = {n: f"{abs(v / p):.3g} x the model file's {p:.6g}" for n, (p, v) in suspect.items()}
    how = " ".join(str(res.info.get(k, "")) for k in ("solver", "status")).strip()
    print(f"{kind} fit of {args.log} ({res.n_data} residuals" + (f", {how}" if how else "")
          + "):")
    print(res.table(flags))
    if suspect:
        print(f"! more than {SUSPECT_FACTOR:g}x above or below the model file's value")
    write_params(args.model, res, out, force=args.force, coverage=args.coverage, plot=plot)
    for w in res.info.get("warnings", ()):
        print(f"warning: {w}", file=sys.stderr)
    if suspect:
        print(f"warning: written (--force) with estimates more than {SUSPECT_FACTOR:g}x off the "
              f"model file's values: {', '.join(suspect)}", file=sys.stderr)
    print(f"wrote {out} (tolerances +/- {args.coverage:g} standard errors)"
          + (f" and {plot}" if plot else ""))
    return 0


def _register_identify(sub) -> None:
    from .paramfile import SUSPECT_FACTOR

    sp = sub.add_parser(
        "identify", help="fit parameters to a lab log and write a new parameter file",
        description="Fit parameters of MODEL.toml to a CSV log (format: docs/logs.md) and write "
                    "NEW.toml: a copy of the model file with the estimates, their tolerances "
                    "(+/- COVERAGE standard errors) and provenance. Kinds: 'friction' (beta, A, "
                    "B, C, F_Va from a constant-voltage speed sweep; S_f and C_f follow by "
                    "(2.9)), 'spring' (a1, a3, a5, a1_pos, ... from torque-deflection data), "
                    "'dynamics' (any model parameters from a step or PRBS log, multiple "
                    "shooting with IPOPT). Nothing is written on failure (exit 2): not over an "
                    "existing file, the log or the model file, and not when an estimate differs "
                    f"from the model file's value by more than {SUSPECT_FACTOR:g}x, unless "
                    "--force; a missing output directory is created.",
    )
    sp.add_argument("log", metavar="LOG.csv")
    sp.add_argument("--model", required=True, metavar="MODEL.toml", help="the parameter file to start from")
    sp.add_argument("--fit", required=True, metavar="NAME,NAME,...",
                    help="parameters to fit (plant names, e.g. J,F_Va,a1,I_L or beta,A,B,C)")
    sp.add_argument("-o", "--output", required=True, metavar="NEW.toml", help="the new parameter file")
    sp.add_argument("--force", action="store_true",
                    help="overwrite NEW.toml and --plot if they exist (even the log or the model "
                         f"file), and write estimates more than {SUSPECT_FACTOR:g}x off the model "
                         "file's values")
    sp.add_argument("--kind", choices=("dynamics", "friction", "spring"),
                    help="default: friction if every name is a friction coefficient, spring if "
                         "every name is a spring coefficient, else dynamics")
    sp.add_argument("--plot", metavar="PNG", help="write the residual plot")
    sp.add_argument("--friction-set", choices=("no_vibration", "vibration"), default="no_vibration",
                    help="the friction set in force during the log (default no_vibration)")
    sp.add_argument("--payload", type=_float, metavar="KG", help="payload during the log (default: the file's nominal)")
    sp.add_argument("--coverage", type=_float, default=2.0, metavar="K",
                    help="written tolerance = K standard errors (default 2)")
    sp.add_argument("--interval", type=int, default=10, metavar="N",
                    help="dynamics: samples per shooting interval (default 10)")
    sp.add_argument("--substeps", type=int, metavar="N",
                    help="dynamics: RK4 steps per sample (default: steps of at most 5 ms and L/(3R))")
    sp.set_defaults(func=_cmd_identify)


_REGISTRY.append(_register_identify)


# ---------------------------------------------------------------------------
# synthesize
# ---------------------------------------------------------------------------
def _decay_arg(x: str):
    if x.strip().lower() == "max":
        return "max"
    v = _float(x)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a decay rate >= 0 (1/s) or 'max', got {x!r}")
    return v


def _damping_arg(x: str):
    if x.strip().lower() in ("none", "off"):
        return "none"
    v = _float(x)
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a damping ratio in (0, 1) or 'none', got {x!r}")
    return v


def _omega_arg(x: str):
    t = x.strip().lower()
    if t in ("none", "off", "auto"):
        return t if t == "auto" else "none"
    v = _float(x)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a radius > 0 (1/s), 'auto' or 'none', got {x!r}")
    return v


def _bands(x: str) -> int:
    try:
        v = int(x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of payload bands >= 2, got {x!r}") from None
    if v == 1:
        raise argparse.ArgumentTypeError("expected a number of payload bands >= 2, got 1 (one band is the "
                                         "robust design over the whole payload range: give --payload-range "
                                         "LO,HI instead)")
    if v < 2:
        raise argparse.ArgumentTypeError(f"expected a number of payload bands >= 2, got {x!r}")
    return v


def _synth_spec(args, params):
    from .design import DEFAULT_Q, DesignSpec

    kw = {}
    if args.conditions is not None:
        kw["conditions"] = args.conditions
    if args.decay is not None:
        kw["decay"] = args.decay
    if args.steps is not None:
        kw["steps"] = tuple(s for d in args.steps for s in ((d, -d) if d else (d,)))
    for name in ("vmax", "theta_max", "phi_max", "current_limit", "margin"):
        v = getattr(args, name)
        if v is not None:
            kw["v_max" if name == "vmax" else name] = v
    if args.q is not None or args.q6 is not None:
        q = list(args.q if args.q is not None else DEFAULT_Q)
        if args.q6 is not None:
            if len(q) < 5:
                raise argparse.ArgumentTypeError("--q needs 5 weights")
            q[4] = args.q6
        kw["q"] = tuple(q)
    if args.r is not None:
        kw["r"] = args.r
    if args.robust:
        kw["robust"] = True
    if args.payload_range is not None:
        kw["payload"] = tuple(args.payload_range)
    for flag, field in (("no_voltage_bound", "input_bound"), ("no_current_bound", "current_bound"),
                        ("no_region_bound", "region_bound"), ("no_dither_reserve", "dither_reserve")):
        if getattr(args, flag):
            kw[field] = False
    if args.solver is not None:
        kw["solver"] = args.solver.upper()
    if getattr(args, "saturation", None) is not None:
        kw["saturation"] = args.saturation
    if args.no_integrator_preset:
        kw["integrator_preset"] = False
    kw["law"] = args.law
    if args.setpoint_range is not None:
        kw["setpoints"] = (-args.setpoint_range, args.setpoint_range)
    for name in ("feedback_budget", "tube", "payload_bands"):
        v = getattr(args, name)
        if v is not None:
            kw[name] = v
    if args.law == "tracking":
        given = [f"--{n.replace('_', '-')}" for n in ("steps", "q", "q6", "schedule_payload")
                 if getattr(args, n) not in (None, 0)]
        given += [f"--{n.replace('_', '-')}" for n in ("no_integrator_preset",) if getattr(args, n)]
        if given:
            raise argparse.ArgumentTypeError(f"{', '.join(given)} belong to the set-point law: give --law setpoint "
                                             "(the tracking law, the default, moves between any setpoints of its range)")
    if args.damping is not None:
        kw["damping"] = None if args.damping == "none" else args.damping
    if args.omega_max is not None:
        kw["omega_max"] = None if args.omega_max == "none" else args.omega_max
    return DesignSpec(**kw)


def _weakest(law) -> str:
    """The summary's words on the motor the feed-forward's current is sized for."""
    kappa = law.mismatch.get("torque_margin")
    if kappa is None or kappa >= 1.0:
        return ""
    return f" (sized for a torque constant {100 * (1 - kappa):.3g} % below nominal, the tolerances' stack)"


def _tracking_summary(d, path, t_total: float) -> None:
    from .plant import DESIGN_STATES

    law = d.law
    g0 = d.bands[0]
    lo, hi = g0.vertices.region.setpoints
    print(f"certified tracking law for {g0.model['name'] or 'the model'} ({g0.model['file']})")
    print(f"  moves between any setpoints in [{math.degrees(lo):g}, {math.degrees(hi):g}] deg; "
          f"budget {g0.lab['voltage_limit']:g} V = feed-forward {law.v_budget:g} V + feedback {law.feedback_budget:g} V "
          "(the vibration signal uses what the two leave); "
          f"feed-forward current {law.i_budget:.3g} A of {g0.lab['current_limit']:g} A{_weakest(law)}; "
          f"tube {math.degrees(law.tube):g} deg; payload [{law.payload_range[0]:g}, {law.payload_range[1]:g}] kg "
          f"in {len(d.bands)} band(s)")
    for note in d.law_notes:
        print(f"  {note}")
    tab = law.tables["vibration"]
    durs = []
    for a, b in law.moves:
        if a == 0.0 and b > 0:
            w = 0.5
            T = (1 - w) * float(tab[0].duration(a, b - a)) + w * float(tab[1].duration(a, b - a))
            durs.append(f"{math.degrees(b):g} deg {T:.2f} s")
    if durs:
        print(f"  reference move from 0 (vibration on, middle payload): {', '.join(durs)}")
    print(f"  static mismatch of the tolerances at rest: up to {math.degrees(law.mismatch['dphi_max']):.3g} deg "
          f"deflection, {law.mismatch['dV_max']:.3g} V")
    print(f"  feedback u = clip(-sum_i h_i(z) K_i e, +-{law.feedback_budget:g} V), e = ({', '.join(DESIGN_STATES)}) "
          "- reference, per payload band:")
    for g in d.bands:
        print(f"    payload [{g.band[0]:g}, {g.band[1]:g}] kg: decay rate {g.decay_rate:.4g} 1/s, ellipsoid E "
              f"reaches +-{math.degrees(g.extent_theta1):.3g} deg on theta1; {len(g.rules)} rules, "
              f"{len(g.lmis)} LMIs, re-checked (largest LMI eigenvalue "
              f"{max(v for k, v in g.report.max_eigs.items() if 'min eig' not in k):.3g})")
        q = g.report.pole_region
        if q:
            print(f"      error-dynamics poles: damping >= {q['min_damping_pairs_diagonal']:.3g} at the vertex "
                  f"closed loops, >= {q['min_damping_grid']:.3g} on {int(q['grid_points'])} grid points; "
                  f"|s| <= {q['max_modulus_grid']:.4g} 1/s")
    robust = [u for u in g0.vertices.uncertain if not u.scheduled]
    if robust:
        print("  robust over the motor's tolerances (certified for every corner): " + ", ".join(
            f"{u.name} in [{u.min:.4g}, {u.max:.4g}]" for u in robust)
            + "; the link's and the spring's tolerances are measured by verify")
    print(f"  the gains of every rule are in the gain file ({len(d.bands)} x {len(g0.rules)} rules)")
    print(f"  time: synthesis {d.timing['total']:.2f} s (reference {d.timing.get('reference', 0):.2f} s), "
          f"total {t_total:.2f} s")
    print(f"  wrote {path}")


def _synth_summary(g, path, t_total: float) -> None:
    from .plant import DESIGN_STATES

    sp = g.spec
    steps = sorted({round(math.degrees(abs(s)), 6) for s in sp.steps})
    b = g.solver.get("budget", {})
    reg = g.region
    print(f"certified PDC gains for {g.model['name'] or 'the model'} ({g.model['file'] or 'TS model'})")
    items = [f"conditions {sp.conditions}",
             f"steps +-{', +-'.join(f'{s:g}' for s in steps)} deg from rest" if steps else "no steps"]
    if sp.input_bound:
        items.append(f"|V| <= {b.get('v_max', 0):g} V (feedback budget {b.get('mu', 0):.3g} V after "
                     f"|V*| <= {b.get('v_ff_max', 0):.3g} V and dither {b.get('dither', 0):.3g} V)")
    if sp.current_bound and g.lab is not None:
        items.append(f"|i_a| <= {g.lab['current_limit']:g} A")
    if sp.region_bound:
        items.append("region " + _region_text(g))
    if sp.robust or sp.payload is not None:
        pl = (f"payload [{sp.payload[0]:g}, {sp.payload[1]:g}] kg" if sp.payload
              else "the file's payload range")
        items.append(f"robust over {len(g.vertices.uncertain)} uncertain lumped coefficient(s) "
                     f"({', '.join(u.name for u in g.vertices.uncertain)}; "
                     f"{'tolerances and ' if sp.robust else ''}{pl}): {len(g.vertices.vertices)} vertices")
    pr = g.certificate.pole_region
    if pr is not None:
        parts = ([f"damping >= {pr['damping']:g}"] if pr["damping"] is not None else []) + \
                ([f"|s| < {pr['disk']:.4g} 1/s"] if pr["disk"] is not None else [])
        items.append("poles " + ", ".join(parts))
    print("  spec: " + "; ".join(items))
    for note in g.region_notes:
        print("  region: " + note)
    print(f"  certified decay rate alpha = {g.decay_rate:.4g} 1/s (V = e'Pe <= exp(-2 alpha t) V(0)); "
          f"setpoints [{math.degrees(reg.setpoints[0]):g}, {math.degrees(reg.setpoints[1]):g}] deg")
    if g.gamma is not None:
        print(f"  guaranteed LQ cost <= {g.gamma:.4g} for every declared initial error")
    if g.integrator_preset:
        print(f"  integrator preset c = {g.integrator_preset:.4g} s (int_e = -c x step, inside the certificate)")
    print(f"  gains, V = V*(theta_d) - sum_i h_i(z) K_i e, e = ({', '.join(DESIGN_STATES)}):")
    for rule, K in zip(g.rules, g.K):
        tag = ", ".join(f"{k}={v}" for k, v in rule.items()) or "single rule"
        print(f"    {tag:28s} K = [" + " ".join(f"{k:9.4g}" for k in K) + "]")
    sizes: dict = {}
    for _, n in g.lmis:
        sizes[n] = sizes.get(n, 0) + 1
    size_txt = ", ".join(f"{c} of size {n}" for n, c in sorted(sizes.items()))
    print(f"  LMIs: {len(g.lmis)} ({size_txt}); {len(g.vertices.vertices)} vertex models, "
          f"{len(g.rules)} rules")
    print(f"  time: solver {g.solver['solve_time']:.3f} s over {g.solver['n_solves']} solves "
          f"({g.solver['name']}), synthesis {g.timing['total']:.3f} s, total {t_total:.3f} s")
    rep = g.report
    if rep.pole_region:
        q = rep.pole_region
        print(f"  closed-loop poles (eigenvalues): damping >= {q['min_damping_pairs_diagonal']:.3g} at the vertex "
              f"closed loops, >= {q['min_damping_grid']:.3g} on {int(q['grid_points'])} grid points"
              + (f" ({q['min_damping_pairs_cross']:.3g} at the cross pairs A_i - B_i K_j, which the region does "
                 "not constrain)" if "min_damping_pairs_cross" in q else "")
              + f"; |s| <= {q['max_modulus_grid']:.4g} 1/s")
    print(f"  certificate re-checked: largest LMI eigenvalue {max(v for k, v in rep.max_eigs.items() if 'min eig' not in k):.3g}"
          f" (margin {g.certificate.margin:.3g}), closed loop on {rep.grid_points} grid points <= {rep.grid_max:.3g}")
    print(f"  wrote {path}")


class _SolveProgress:
    """The decay-rate search as a tqdm counter on stderr: solves so far, the last alpha and its outcome."""

    def __init__(self, enabled: bool | None):
        self.enabled = sys.stderr.isatty() if enabled is None else bool(enabled)
        self._bar = None

    def __call__(self, record: dict) -> None:
        if not self.enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=None, desc="synthesize", unit="solve", file=sys.stderr, leave=False,
                             dynamic_ncols=True,
                             bar_format="{desc}: {n_fmt} LMI solves [{elapsed}]{postfix}")
        ok = "feasible" if record.get("status") == "optimal" else "infeasible"
        self._bar.set_postfix_str(f"decay rate {record.get('alpha', float('nan')):.4g} 1/s {ok}", refresh=False)
        self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def _band_paths(out: Path, n: int) -> list[Path]:
    return [out.with_name(f"{out.stem}.payload{k + 1}{out.suffix or '.json'}") for k in range(n)]


def _region_text(g) -> str:
    """The region a gain set's sectors hold on, for the premises it has."""
    reg = g.region
    names = {pr.name: pr for pr in g.premises}
    parts = []
    if "gravity" in names:
        pr = names["gravity"]
        if pr.min <= -1 and pr.max >= 1:
            parts.append("gravity: global sector (no |theta1| bound)")
        else:
            parts.append(f"|theta1| <= {math.degrees(reg.theta_max):g} deg")
    else:
        parts.append("no gravity premise")
    if "spring" in names:
        parts.append(f"|phi| <= {math.degrees(reg.phi_max):g} deg")
    return ", ".join(parts)


def _cmd_synthesize(args) -> int:
    import time as _time

    from ._io import atomic_write_many
    from .gainfile import encode_gainfile
    from .params import load_params
    from .synthesis import synthesize, synthesize_payload_bands

    t0 = _time.perf_counter()
    out = Path(args.output)
    paths = _band_paths(out, args.schedule_payload) if args.schedule_payload else [out]
    _check_outputs(paths, [args.model], args.force)  # before the synthesis, not after it
    params = load_params(args.model)
    try:
        spec = _synth_spec(args, params)
    except argparse.ArgumentTypeError as exc:
        from .errors import DesignSpecError
        raise DesignSpecError(str(exc)) from None
    bar = _SolveProgress(args.progress)
    try:
        if args.schedule_payload:
            sets = synthesize_payload_bands(params, spec, args.schedule_payload,
                                            tuple(args.payload_range) if args.payload_range else None,
                                            progress=bar)
        else:
            sets = (synthesize(params, spec, progress=bar),)
    finally:
        bar.close()
    # every file is encoded (and its certificate re-checked) before the first is written
    files = {path: encode_gainfile(path, g)[1] for g, path in zip(sets, paths)}
    atomic_write_many(files)
    for g, path in zip(sets, paths):
        if g.kind == "tracking":
            _tracking_summary(g, path, _time.perf_counter() - t0)
            continue
        if args.schedule_payload:
            lo, hi = g.spec.payload
            print(f"payload band [{lo:g}, {hi:g}] kg:")
        _synth_summary(g, path, _time.perf_counter() - t0)
    return 0


def _register_synthesize(sub) -> None:
    sp = sub.add_parser(
        "synthesize", help="certified PDC gains (CVXPY + Clarabel) written to a gain file",
        description="Synthesise TS fuzzy PDC gains with an LMI certificate, re-check the certificate "
                    "independently and write the gain file (fjr-opt/gains/2; a missing directory is "
                    "created). Exit 0: written; 2: bad input or an unwritable output; 3: infeasible (the "
                    "message gives the distance: the largest certifiable decay rate, or which spec item "
                    "makes it feasible when dropped).",
    )
    sp.add_argument("model", metavar="MODEL.toml")
    sp.add_argument("-o", "--output", required=True, metavar="GAINS.json",
                    help="the gain file to write (replaced atomically; its directory is created if missing)")
    _add_force(sp, "the gain file")
    sp.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="count the LMI solves of the decay-rate search on stderr (default: when stderr "
                         "is a terminal)")
    sp.add_argument("--law", choices=("tracking", "setpoint"), default="tracking",
                    help="tracking (the default): reference moves between any setpoints of the range, the "
                         "flatness feed-forward along them and certified tracking-error decay; setpoint: the "
                         "PDC law around each setpoint, certified for the declared --steps from rest")
    sp.add_argument("--setpoint-range", type=_pos_deg, metavar="DEG",
                    help="tracking law: setpoints in [-DEG, DEG] (default: the model file's design.theta_max)")
    sp.add_argument("--feedback-budget", type=_pos_float, metavar="V",
                    help="tracking law: the feedback's share of the drive's voltage (default a quarter of the "
                         "voltage limit: 6 V of 24 V, or a third, 5/12 or a half of it where a quarter has no "
                         "certificate, which synthesize then says; the feed-forward gets the rest)")
    sp.add_argument("--tube", type=_pos_deg, metavar="DEG",
                    help="tracking law: half-width of the region around the reference where the sector bounds "
                         "are taken (default 5 deg)")
    sp.add_argument("--payload-bands", type=_positive_int, metavar="N",
                    help="tracking law: certified gain sets over N equal bands of the payload range (default 4)")
    sp.add_argument("--conditions", choices=("wtg", "tuan", "liu-zhang"),
                    help="PDC relaxation (default wtg: as good as the others on this robot, and the fastest)")
    sp.add_argument("--no-integrator-preset", action="store_true",
                    help="do not preset the integrator on a step (default: preset it by -c times the step, "
                         "c certified, which removes the overshoot the integrator would cause)")
    sp.add_argument("--saturation", choices=("none", "hu-lin"),
                    help="none (default): certify |K e| within the voltage budget; hu-lin: saturation-aware "
                         "certificate with auxiliary gains H (|H e| within the budget, the clip may act)")
    sp.add_argument("--decay", type=_decay_arg, metavar="RATE|max",
                    help="guaranteed decay rate (1/s), or 'max' for the largest certifiable (default)")
    sp.add_argument("--vmax", type=_pos_float, metavar="V", help="voltage bound (default: the drive's limit)")
    sp.add_argument("--no-voltage-bound", action="store_true", help="drop the voltage bound")
    sp.add_argument("--no-dither-reserve", action="store_true",
                    help="do not reserve half the dither amplitude in the voltage budget")
    sp.add_argument("--current-limit", type=_pos_float, metavar="A",
                    help="armature current bound (default: the motor's current_max)")
    sp.add_argument("--no-current-bound", action="store_true", help="drop the current bound")
    sp.add_argument("--steps", type=_deg_list, metavar="DEG,DEG,...",
                    help="steps from rest at 0 to +-each DEG that the certificate must cover, e.g. 30,45 "
                         "(default 45)")
    sp.add_argument("--theta-max", type=_pos_deg, metavar="DEG",
                    help="region |theta1| <= DEG (default: the model file's design.theta_max, widened to max "
                         "setpoint + max step + 40, at most 180, where the steps do not fit, with the reason "
                         "printed; 180 uses the global gravity sector [-1, 1])")
    sp.add_argument("--phi-max", type=_pos_deg, metavar="DEG",
                    help="region |theta2 - theta1| <= DEG (default: the model file's design.phi_max, widened to "
                         "60 where no certificate exists on it, with the reason printed)")
    sp.add_argument("--no-region-bound", action="store_true",
                    help="drop the ellipsoid-in-region constraint (for diagnosis: the sector bounds, "
                         "and so the certificate, are then not guaranteed along the trajectories)")
    sp.add_argument("--q", type=_float_list, metavar="Q1,...,Q5",
                    help="guaranteed LQ cost with Q = diag(Q1..Q5) on (theta1, dtheta1, theta2, dtheta2, int_e)")
    sp.add_argument("--q6", type=_nonneg_float, metavar="Q6",
                    help="the paper's Q6: LQ weight on int_e (with --q or the default (1, 0, 0, 0, Q6))")
    sp.add_argument("--r", type=_pos_float, metavar="R", help="LQ weight on the voltage (default 0.01 1/V^2)")
    sp.add_argument("--robust", action="store_true",
                    help="robust over the parameter tolerances and the payload range (tracking law: over "
                         "the motor's tolerances, K_m/R, K_m K_b/R, 1/J; the payload is scheduled)")
    sp.add_argument("--payload-range", type=_float_list, metavar="LO,HI",
                    help="payload interval (kg) the design is robust over")
    sp.add_argument("--schedule-payload", type=_bands, metavar="N", default=None,
                    help="k(x, m_p): N >= 2 certified gain sets on equal payload bands, written as "
                         "GAINS.payload1.json ... GAINS.payloadN.json, all or none (one band is the "
                         "robust design over the whole range: --payload-range LO,HI)")
    sp.add_argument("--damping", type=_damping_arg, metavar="ZETA|none",
                    help="minimum damping ratio of the closed loop's poles, 0 < ZETA < 1: conic-sector LMI "
                         "region of half-angle arccos(ZETA) on the vertex pairs (default none)")
    sp.add_argument("--omega-max", type=_omega_arg, metavar="RAD_S|auto|none",
                    help="keep the closed loop's poles in the disk |s| < RAD_S (LMI region); 'auto': "
                         "0.5/T_s from the model file's sample time (default none)")
    sp.add_argument("--margin", type=_pos_float, metavar="EPS", help="LMI margin (default 1e-6)")
    sp.add_argument("--solver", choices=("clarabel", "scs", "CLARABEL", "SCS"), help="conic solver")
    sp.set_defaults(func=_cmd_synthesize)


_REGISTRY.append(_register_synthesize)


def _show_warning(message, category, filename, lineno, file=None, line=None, _show=warnings.showwarning):
    """Print an :class:`~fjr_opt.errors.FjrWarning` as one ``warning:`` line; others as Python does."""
    if issubclass(category, FjrWarning):
        print(f"warning: {' '.join(str(message).split())}", file=sys.stderr)
    else:
        _show(message, category, filename, lineno, file, line)


def main(argv: list[str] | None = None) -> int:
    """Run ``fjr-opt``; returns the exit code."""
    ap = build_parser()
    args = ap.parse_args(_join_negative_values(list(sys.argv[1:] if argv is None else argv)))
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return int(args.func(args) or 0)
    except FjrError as exc:
        print(_paragraph(f"fjr-opt {args.command}: {exc}"), file=sys.stderr)
        return exc.exit_code
    except MemoryError:
        print(_paragraph(f"fjr-opt {args.command}: out of memory; nothing was written (ask for less: "
                         "fewer samples, setpoints or a shorter duration)"), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fjr-opt: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head & co.
        sys.stderr.close()
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
