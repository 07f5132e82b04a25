"""Benchmark of the gain synthesis: the default (tracking) design and the set-point design. Not a test.

    python bench/synthesis.py            # everything (about 8 minutes)
    python bench/synthesis.py --quick    # the paper's robot only, smaller sweeps, one repeat (CI)

Measures, in one run on one machine (ratios are within the run):

0. the default design, ``fjr-opt synthesize MODEL -o G.json`` in-process
   (the tracking law of DESIGN §8: synthesis, certificate re-check, gain file
   written), on the paper's robot, the Quanser rotary flexible joint and the
   SRV02 vertical link (quick: the paper's robot), by stage: the reference's
   move tables, the per-band LMI search (Clarabel, CVXPY compile, the rest),
   each band's certificate re-check, and the gain file's write with the
   document re-check (every band and the reference budget). The stages come
   from the design's own ``timing`` and from wrapping the functions named in
   :data:`_SYNTH_SPY` / :data:`_WRITE_SPY` while it runs. Each robot's
   tracking design is timed round-robin with its set-point design
   (``--law setpoint``), medians; the issue's bar (2 s end to end) is an
   absolute time, printed with the load and the free cores beside it;
1. the set-point design on the paper's robot, end to end (TS model, LMIs,
   decay-rate search, certificate re-check, feed-forward, gain file), with
   the pure Clarabel time (wall time of the solver calls) beside it;
2. the decay-rate search on ONE DPP problem (alpha a cp.Parameter) against
   rebuilding and recompiling the problem for every alpha of the same search;
3. Clarabel against SCS on the same problem (fixed alpha, then the search);
4. r = 2, 4, 8, 16 scheduled rules for each condition set (robot vertex sets
   with more premises scheduled; r = 16 also schedules the payload's G/I1 on
   a payload band), solve time and largest certified decay rate.

Sections 2 and 4 use the region the set-point design settles on (it widens
the file's ``|phi|`` bound when no certificate exists on it) and one pass.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import ratio_block  # noqa: E402
from fjr_opt import synthesis as S  # noqa: E402
from fjr_opt.synthesis.problem import Problem, prepare  # noqa: E402
from fjr_opt.synthesis.search import find  # noqa: E402
from fjr_opt.synthesis.vertices import assemble_vertices  # noqa: E402
from fjr_opt.errors import FjrError  # noqa: E402
from fjr_opt.gainfile import write_gainfile  # noqa: E402
from fjr_opt.params import load_params  # noqa: E402

MODEL = ROOT / "models" / "ahar_lab_fjr.toml"


def _table(title, head, rows):
    print(f"\n## {title}\n")
    w = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    print("| " + " | ".join(str(h).ljust(w[i]) for i, h in enumerate(head)) + " |")
    print("|" + "|".join("-" * (w[i] + 2) for i in range(len(head))) + "|")
    for r in rows:
        print("| " + " | ".join(str(x).ljust(w[i]) for i, x in enumerate(r)) + " |")


def _f(x, d=3):
    return "-" if x is None else f"{x:.{d}f}"


def end_to_end(params, conditions, repeats):
    rows = []
    for cond in conditions:
        best = None
        for _ in range(repeats):
            t0 = time.perf_counter()
            g = S.synthesize(params, S.DesignSpec(law="setpoint", conditions=cond))
            with tempfile.TemporaryDirectory() as d:
                t1 = time.perf_counter()
                write_gainfile(Path(d) / "g.json", g)
                t_write = time.perf_counter() - t1
            wall = time.perf_counter() - t0
            if best is None or wall < best[0]:
                best = (wall, g, t_write)
        wall, g, t_write = best
        solver = g.solver["solve_time"]
        RATIOS.append((f"{cond} set-point design, end-to-end / Clarabel", wall / solver))
        rows.append([cond, f"{g.decay_rate:.4f}", g.solver["n_solves"], _f(solver), _f(g.timing["total"]),
                     _f(t_write), _f(wall), f"{wall / solver:.2f}",
                     _f(g.timing["prepare"]), _f(sum(s["compile"] for s in g.solver["solves"])),
                     _f(g.timing["certificate"])])
    _table("Set-point design (--law setpoint) on the paper's robot (best of %d)" % repeats,
           ["conditions", "alpha", "solves", "Clarabel s", "synthesize s", "write s", "end-to-end s",
            "end-to-end / Clarabel", "TS+data s", "compile s", "re-check s"], rows)


def _on_region(spec, region):
    """``spec`` on the region the set-point synthesis settled on (it may widen the file's, see
    ``fjr_opt.synthesis.search.design_region``), one pass (no integrator preset): the problems
    below are then the ones the default design solves."""
    return replace(spec, theta_max=region.theta_max, phi_max=region.phi_max, integrator_preset=False)


def dpp_vs_rebuild(params, cond, repeats, region):
    spec = _on_region(S.DesignSpec(law="setpoint", conditions=cond), region)
    g = S.synthesize(params, spec)
    alphas = [s["alpha"] for s in g.solver["solves"]]
    prep = prepare(params, spec)
    t_dpp = t_reb = s_dpp = s_reb = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        prob = Problem(prep.vs, prep.data)
        for a in alphas:
            prob.solve(a, "CLARABEL")
        if time.perf_counter() - t0 < t_dpp:
            t_dpp, s_dpp = time.perf_counter() - t0, sum(s["solver_time"] for s in prob.solves)
        t0 = time.perf_counter()
        s = 0.0
        for a in alphas:
            p = Problem(prep.vs, prep.data)
            p.solve(a, "CLARABEL")
            s += p.solves[-1]["solver_time"]
        if time.perf_counter() - t0 < t_reb:
            t_reb, s_reb = time.perf_counter() - t0, s
    RATIOS.append(("decay-rate search, rebuild each time / one DPP problem", t_reb / t_dpp))
    _table(f"Decay-rate search ({len(alphas)} solves, {cond}, best of {repeats}): one DPP problem vs rebuilding",
           ["variant", "wall s", "Clarabel s", "wall / Clarabel", "speed-up"],
           [["one DPP problem, alpha a Parameter", _f(t_dpp), _f(s_dpp), f"{t_dpp / s_dpp:.2f}", "1.00"],
            ["rebuild + recompile per alpha", _f(t_reb), _f(s_reb), f"{t_reb / s_reb:.2f}",
             f"{t_reb / t_dpp:.2f}"]])


def clarabel_vs_scs(params, cond, repeats, decays=(0.1, "max")):
    rows = []
    for solver in ("CLARABEL", "SCS"):
        for decay in decays:
            best = None
            for _ in range(repeats if solver == "CLARABEL" else 1):  # SCS is slow: once
                t0 = time.perf_counter()
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        g = S.synthesize(params, S.DesignSpec(law="setpoint", conditions=cond, decay=decay, solver=solver))
                    wall = time.perf_counter() - t0
                    row = [solver, decay, f"{g.decay_rate:.4f}", g.solver["n_solves"], g.solver["n_failed"],
                           _f(g.solver["solve_time"]), _f(wall), "passed"]
                except FjrError as exc:
                    wall = time.perf_counter() - t0
                    row = [solver, decay, "-", "-", "-", "-", _f(wall), type(exc).__name__]
                if best is None or wall < float(best[6]):
                    best = row
            rows.append(best)
    base = {r[1]: float(r[6]) for r in rows if r[0] == "CLARABEL"}
    for r in rows:
        r.append(f"{float(r[6]) / base[r[1]]:.2f}")
        if r[0] == "SCS":
            RATIOS.append((f"SCS / Clarabel wall, decay {r[1]}", float(r[6]) / base[r[1]]))
    _table(f"Clarabel (best of {repeats}) vs SCS (once) ({cond})", ["solver", "decay", "alpha", "solves", "failed", "solver s", "wall s",
                                        "certificate", "wall / Clarabel"], rows)


def _vertex_set(params, r, region):
    """Robot vertex sets with r = 2, 4, 8, 16 scheduled rules (on the default design's region)."""
    spec = S.DesignSpec(law="setpoint", payload=(0.08, 0.12)) if r == 16 else S.DesignSpec(law="setpoint")
    spec = _on_region(spec, region)
    prep = prepare(params, spec, 0.1 if r == 16 else None)
    vs = prep.vs
    sched = {2: {"gravity"}, 4: {"gravity", "spring"}, 8: {"gravity", "spring", "friction"},
             16: {"gravity", "spring", "friction", "G/I1"}}[r]
    prem = tuple(replace(p, scheduled=p.name in sched) for p in vs.premises)
    unc = tuple(replace(u, scheduled=u.name in sched) for u in vs.uncertain)
    vs2 = assemble_vertices(prem, unc, vs.region, vs.p, {}, vs.notes)
    assert len(vs2.rules) == r, (r, len(vs2.rules))
    return vs2, prep.data


def rules_sweep(params, rs, conditions, region, search_budget=5.0):
    """Rows are printed as they are measured. The max-alpha search is skipped
    when one solve takes longer than ``search_budget`` seconds."""
    head = ["r", "conditions", "vertices", "LMIs", "max size", "feasible 0.05", "compile s", "solve s",
            "max alpha", "search solves", "search s", "Clarabel s", "search / Clarabel"]
    print("\n## Rules sweep: scheduled rules r x condition set (alpha = 0.05 first, then the max-alpha search)\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for r in rs:
        vs, data = _vertex_set(params, r, region)
        for cond in conditions:
            d = replace(data, conditions=cond)
            t0 = time.perf_counter()
            prob = Problem(vs, d)
            ok = prob.solve(0.05, "CLARABEL")
            first = prob.solves[-1]
            row = [r, cond, len(vs.vertices), len(prob.lmis), max(l.size for l in prob.lmis),
                   "yes" if ok else "no", _f(first["compile"]), _f(first["solver_time"])]
            if first["solver_time"] > search_budget:
                row += [f"skipped (one solve > {search_budget:g} s)", "-", "-", "-", "-"]
            else:
                t1 = time.perf_counter()
                res = find(prob, S.DesignSpec(law="setpoint", conditions=cond))
                t_search = time.perf_counter() - t1
                solver = sum(s["solver_time"] for s in prob.solves[1:])
                row += [_f(res.decay_rate, 4) if res.solution is not None else "infeasible", len(prob.solves) - 1,
                        _f(t_search), _f(solver), f"{t_search / solver:.2f}" if solver else "-"]
            print("| " + " | ".join(str(x) for x in row) + " |", flush=True)


# ---------------------------------------------------------------------------
# the default design (tracking law) end to end
# ---------------------------------------------------------------------------
#: The robots of the default-design table (the paper's first).
TRACKING_MODELS = ("ahar_lab_fjr.toml", "quanser_rotflex.toml", "srv02_vertical_link.toml")
#: The issue's bar for the default synthesis, end to end on 2 cores (s): an absolute time, printed
#: beside the machine's load, never as a ratio.
BAR_SECONDS = 2.0


class Spy:
    """Wall time spent inside some functions while active (the functions are wrapped, not changed).

    ``targets`` maps a label to ``"module:attribute"``; a target that does
    not exist (renamed by later work) is listed in :attr:`missing` and its
    time reads as None. Calls may run on several threads at once: :meth:`get`
    is the wall time during which at least one call of the label was running
    (the union of the calls' intervals), :meth:`summed` the calls' times added
    up (larger when they overlapped).
    """

    def __init__(self, targets):
        self.targets = dict(targets)
        self.intervals = {k: [] for k in self.targets}
        self.missing = set()
        self._saved = []

    def __enter__(self):
        import importlib

        for label, where in self.targets.items():
            mod_name, attr = where.split(":")
            mod = importlib.import_module(mod_name)
            fn = getattr(mod, attr, None)
            if fn is None:
                self.missing.add(label)
                continue
            self._saved.append((mod, attr, fn))

            def wrapper(*a, _fn=fn, _label=label, **kw):
                t0 = time.perf_counter()
                try:
                    return _fn(*a, **kw)
                finally:
                    self.intervals[_label].append((t0, time.perf_counter()))  # list.append: thread-safe

            setattr(mod, attr, wrapper)
        return self

    def __exit__(self, *exc):
        for mod, attr, fn in reversed(self._saved):
            setattr(mod, attr, fn)
        self._saved = []
        return False

    def get(self, label):
        """Wall time inside the label's calls (their union), None if its function was not found."""
        if label in self.missing:
            return None
        total, end = 0.0, -math.inf
        for a, b in sorted(self.intervals[label]):
            if b > end:
                total += b - max(a, end)
                end = b
        return total

    def summed(self, label):
        return None if label in self.missing else sum(b - a for a, b in self.intervals[label])


_SYNTH_SPY = {"size_moves": "fjr_opt.synthesis.tracking:size_moves",
              "enforce_family": "fjr_opt.synthesis.tracking:enforce_family",
              "certificate checks": "fjr_opt.synthesis.tracking:check_certificate"}
_WRITE_SPY = {"document re-check": "fjr_opt.gainfile:check_document",
              "reference budget": "fjr_opt.certificate:check_reference_budget"}


def _minus(*v):
    """``v[0] - v[1] - ...`` (None if any is None; timer noise below 0 reads 0)."""
    return None if any(x is None for x in v) else max(0.0, v[0] - sum(v[1:]))


def tracking_end_to_end(params, directory):
    """``fjr-opt synthesize MODEL -o G.json`` in-process: the default design, its gain file written.

    Returns ``(stages, bands)``: seconds by stage (None where a stage's
    function was not found) and one row per payload band.
    """
    path = Path(directory) / "tracking.json"
    t0 = time.perf_counter()
    with Spy(_SYNTH_SPY) as spy:
        g = S.synthesize(params, S.DesignSpec())
    t1 = time.perf_counter()
    with Spy(_WRITE_SPY) as wspy:
        write_gainfile(path, g)
    t2 = time.perf_counter()
    tm, bands = g.timing, g.bands
    sum_bands = sum(b.timing["total"] for b in bands)
    wall_bands = tm.get("bands_wall", sum_bands)
    forked = tm.get("band_processes", 1) > 1
    final_checks = sum(b.timing.get("certificate", 0.0) for b in bands)
    st = {
        "end to end": t2 - t0,
        "synthesize()": t1 - t0,
        "reference tables": tm.get("reference"),
        "size_moves": spy.get("size_moves"),
        "enforce_family": spy.get("enforce_family"),
        "other shared set-up": tm["total"] - tm.get("reference", 0.0) - wall_bands,
        "payload bands": wall_bands,
        "payload bands, summed": sum_bands,
        "LMI search": sum(b.timing.get("search", 0.0) for b in bands),
        "Clarabel": sum(b.solver["solve_time"] for b in bands),
        "CVXPY compile": sum(b.solver["setup_time"] for b in bands),
        # the spies see this process only: with the bands in forked processes these checks ran there
        "candidate certificate checks": None if forked else _minus(spy.get("certificate checks"), final_checks),
        "rest of the search": None,
        "certificate re-check of each band": final_checks,
        "write_gainfile()": t2 - t1,
        "document re-check": wspy.get("document re-check"),
        "reference budget re-check": wspy.get("reference budget"),
        "encode and write": _minus(t2 - t1, wspy.get("document re-check")),
    }
    st["rest of the search"] = _minus(st["LMI search"], st["Clarabel"], st["CVXPY compile"],
                                      st["candidate certificate checks"] or 0.0)
    rows = [{"payload": tuple(b.band), "alpha": float(b.decay_rate), "solves": int(b.solver["n_solves"]),
             "lmis": int(b.solver["n_lmis"]), "rules": len(b.rules), "search": b.timing.get("search"),
             "clarabel": b.solver["solve_time"], "compile": b.solver["setup_time"],
             "certificate": b.timing.get("certificate")} for b in bands]
    threads = {k: (sp.summed(k), sp.get(k)) for sp in (spy, wspy) for k in sp.targets
               if sp.get(k) is not None and sp.summed(k) > 1.05 * sp.get(k)}
    return st, rows, spy.missing | wspy.missing, threads


def setpoint_end_to_end(params, directory):
    """``fjr-opt synthesize MODEL -o G.json --law setpoint`` in-process (the earlier default)."""
    t0 = time.perf_counter()
    g = S.synthesize(params, S.DesignSpec(law="setpoint"))
    write_gainfile(Path(directory) / "setpoint.json", g)
    return time.perf_counter() - t0


#: Rows of the stage table: (label, key, indent).
_STAGES = (
    ("default design (tracking law), end to end", "end to end", 0),
    ("synthesize()", "synthesize()", 1),
    ("reference: move tables", "reference tables", 2),
    ("size_moves (table nodes)", "size_moves", 3),
    ("enforce_family (between nodes, payloads)", "enforce_family", 3),
    ("other shared set-up (tolerance corners, rest offsets)", "other shared set-up", 2),
    ("payload bands, all (wall time)", "payload bands", 2),
    ("the bands' own times, summed (two processes: more than the wall time)", "payload bands, summed", 3),
    ("LMI search (decay-rate bisection)", "LMI search", 3),
    ("Clarabel", "Clarabel", 4),
    ("CVXPY compile", "CVXPY compile", 4),
    ("certificate checks of answers Clarabel calls inaccurate", "candidate certificate checks", 4),
    ("the rest (CVXPY parameter updates, answers, bisection)", "rest of the search", 4),
    ("certificate re-check of each band's answer", "certificate re-check of each band", 3),
    ("write_gainfile()", "write_gainfile()", 1),
    ("document re-check (every band + reference budget)", "document re-check", 2),
    ("reference budget re-check", "reference budget re-check", 3),
    ("encode JSON, atomic write", "encode and write", 2),
)


def default_design(models, rounds):
    """The default design end to end per robot, round-robin with the set-point design, medians."""
    from _common import environment, interleaved, median, parallel_capacity

    print("\n## Default design (tracking law) end to end: `fjr-opt synthesize MODEL -o G.json`\n")
    print(f"{environment()}; {rounds} round(s), tracking and set-point designs of a robot interleaved, medians")
    cap0 = parallel_capacity()
    res = {}
    with tempfile.TemporaryDirectory() as d:
        for name in models:
            params = load_params(ROOT / "models" / name)
            out = {"stages": [], "bands": None, "missing": set()}

            def tracking(params=params, out=out):
                st, rows, missing, threads = tracking_end_to_end(params, d)
                out["stages"].append(st)
                out["bands"] = rows
                out["missing"] |= missing
                out["threads"] = threads

            times, _ = interleaved({"tracking": tracking, "setpoint": lambda params=params: setpoint_end_to_end(
                params, d)}, rounds)
            out["setpoint"] = median(times["setpoint"])
            out["median"] = {k: (None if any(s[k] is None for s in out["stages"])
                                 else median([s[k] for s in out["stages"]])) for k in out["stages"][0]}
            out["params"] = params
            res[name] = out
    cap1 = parallel_capacity()
    names = list(res)
    head = ["stage (median s)"] + [Path(n).stem for n in names]
    rows = []
    for label, key, ind in _STAGES:
        rows.append(["· " * ind + label] + [_f(res[n]["median"][key]) for n in names])
    rows.append(["set-point design (`--law setpoint`), end to end"] + [_f(res[n]["setpoint"]) for n in names])
    rows.append(["payload bands x rules"] + [f"{len(res[n]['bands'])} x {res[n]['bands'][0]['rules']}"
                                            for n in names])
    _table("Default design end to end, by stage", head, rows)
    for n in names:
        _table(f"Payload bands of {Path(n).stem} (last round)",
               ["payload kg", "decay rate 1/s", "solves", "LMIs", "search s", "Clarabel s", "compile s",
                "re-check s"],
               [[f"{b['payload'][0]:g} - {b['payload'][1]:g}", f"{b['alpha']:.4f}", b["solves"], b["lmis"],
                 _f(b["search"]), _f(b["clarabel"]), _f(b["compile"]), _f(b["certificate"])] for b in res[n]["bands"]])
    for n in names:
        over = [f"{k} {summed:.3f} s of calls in {wall:.3f} s" for k, (summed, wall) in res[n]["threads"].items()]
        if over:
            print(f"\n({Path(n).stem}, last round: calls that ran on several threads at once: {'; '.join(over)} "
                  "of wall time; the table gives the wall time)")
    missing = set().union(*(res[n]["missing"] for n in names))
    if missing:
        print(f"\n(not measured: {', '.join(sorted(missing))}: the function was not found)")
    print(f"\nbar: default synthesis <= {BAR_SECONDS:g} s end to end on 2 cores (an absolute time, not a ratio):")
    for n in names:
        e2e = res[n]["median"]["end to end"]
        print(f"  {Path(n).stem}: {e2e:.2f} s -> {'met' if e2e <= BAR_SECONDS else 'NOT met'}")
    print(f"  measured on: {environment()}; cores free (two busy-loop processes against one) before / after: "
          f"{cap0:.2f} / {cap1:.2f} of 2")
    for n in names:
        m = res[n]["median"]
        stem = Path(n).stem
        RATIOS.append((f"{stem}: tracking end-to-end / set-point end-to-end", m["end to end"] / res[n]["setpoint"]))
        if m["reference tables"] is not None:
            RATIOS.append((f"{stem}: reference tables / tracking end-to-end", m["reference tables"] / m["end to end"]))
        RATIOS.append((f"{stem}: payload bands / tracking end-to-end", m["payload bands"] / m["end to end"]))
        RATIOS.append((f"{stem}: write_gainfile() / tracking end-to-end", m["write_gainfile()"] / m["end to end"]))

#: (label, ratio) pairs measured in this run, printed as the shared ratio block.
RATIOS: list = []


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="smaller sweeps (wtg end to end, SCS at a fixed decay rate, r <= 4, one repeat)")
    args = ap.parse_args(argv)
    params = load_params(MODEL)
    # warm-up (imports, CasADi caches), and the region the set-point design settles on
    region = S.synthesize(params, S.DesignSpec(law="setpoint")).vertices.region
    conds = ("wtg", "tuan", "liu-zhang")
    print(f"# bench/synthesis.py{' --quick' if args.quick else ''}: {params.name}")
    reps = 1 if args.quick else 3
    default_design(TRACKING_MODELS[:1] if args.quick else TRACKING_MODELS, reps)
    end_to_end(params, ("wtg",) if args.quick else conds, reps)
    dpp_vs_rebuild(params, "wtg", reps, region)
    clarabel_vs_scs(params, "wtg", reps, (0.1,) if args.quick else (0.1, "max"))
    rules_sweep(params, (2, 4) if args.quick else (2, 4, 8, 16), conds, region)
    print()
    print(ratio_block(RATIOS))


if __name__ == "__main__":
    main()
