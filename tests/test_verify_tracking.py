"""Verification of a tracking gain file (DESIGN §8, issue: certified fast moves).

Moves between setpoint pairs from rest, each judged against its own
minimum time; e'Pe of the nominal run against the certified ellipsoid; the
undeclared-payload row outside the verdict; the settling band's encoder floor;
the quasi-static armature of the minimum-time problem on a stiff servo.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from fjr_opt.errors import SimulationError
from fjr_opt.mintime import min_time_step
from fjr_opt.plant import STATES
from fjr_opt.simulate import BAND_FLOOR_COUNTS, Scenario, compute_metrics, error_levels, simulate
from fjr_opt.verify import (
    SMALL_MOVE,
    VerifySpec,
    default_moves,
    min_times,
    move_scenario,
    verify,
)

D = math.radians


def _run_args(**kw):
    spec = dict(samples=1, dither=(False,), random_moves=0, crosscheck=False, check_certificate=False,
                undeclared=False)
    spec.update(kw)
    return VerifySpec(**spec)


# ---------------------------------------------------------------------------
# moves
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def gdoc(tracking_design):
    """The tracking gain document as written (what verify reads)."""
    from fjr_opt.gainfile import gains_to_dict

    return gains_to_dict(tracking_design)


def test_default_moves_are_the_files_own_then_seeded_random_pairs_small_first(tracking_doc):
    own = [tuple(m) for m in tracking_doc["tracking"]["moves"]]
    lo, hi = tracking_doc["setpoints"]
    moves = default_moves(tracking_doc, 6, seed=3)
    assert list(moves[:len(own)]) == own
    extra = moves[len(own):]
    assert len(extra) == 6
    for k, (a, b) in enumerate(extra):
        assert lo <= a <= hi and lo <= b <= hi and a != b
        if k < 3:
            assert SMALL_MOVE[0] - 1e-12 <= abs(b - a) <= SMALL_MOVE[1] + 1e-12
    assert default_moves(tracking_doc, 6, seed=3) == moves
    assert default_moves(tracking_doc, 6, seed=4)[len(own):] != extra
    # the gain file's own moves reach the paper's steps both ways
    assert any(abs(a) < 1e-12 and abs(b - D(150)) < 1e-9 for a, b in own)
    assert any(abs(b) < 1e-12 and abs(a + D(150)) < 1e-9 for a, b in own)


def test_a_move_from_elsewhere_first_reaches_its_start_then_holds_long_enough():
    spec = VerifySpec(samples=0)
    sc = move_scenario(spec, (0.0, D(45)), 1.3, None, True, 0.9)
    assert sc.setpoint == ((0.0, D(45)),)
    assert sc.duration == pytest.approx(max(2 * 1.3 + 3.0, 8.0 / 0.9 + 1.0))
    sc = move_scenario(spec, (D(45), 0.0), 1.3, 1.33, False, 50.0)
    t1 = 2 * 1.33 + 3.0
    assert sc.setpoint == ((0.0, D(45)), (t1, 0.0))
    assert sc.duration == pytest.approx(t1 + 2 * 1.3 + 3.0)


def test_min_times_are_the_minimum_time_moves_of_the_nominal_plant(params):
    mv = ((0.0, D(45)), (D(45), 0.0))
    t = min_times(params, mv)
    assert t[mv[0]] == pytest.approx(min_time_step(params, D(45)).T, rel=1e-9)
    assert t[mv[1]] == pytest.approx(min_time_step(params, 0.0, theta_0=D(45)).T, rel=1e-9)


# ---------------------------------------------------------------------------
# the Monte-Carlo verdict of a tracking file
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def report(gdoc):
    doc = gdoc
    spec = VerifySpec(samples=2, dither=(False,), moves=((0.0, D(45)), (D(45), D(40))), crosscheck=False,
                      undeclared=True)
    return doc, verify(doc, spec)


def test_each_run_is_judged_against_its_own_moves_minimum_time(report, params):
    doc, rep = report
    assert rep.tracking and rep.criteria["max_overshoot"] == 2.0
    t = min_times(params, ((0.0, D(45)), (D(45), D(40))))
    for r in rep.runs:
        assert r.t_min == t[(r.start, r.setpoint)]
        assert r.settling_ratio == pytest.approx(r.metrics.settling_time / r.t_min)
    assert {(round(math.degrees(r.start)), round(math.degrees(r.setpoint))) for r in rep.runs} == {(0, 45), (45, 40)}
    # the nominal run of a move from 45 deg starts there: its step is the 5 deg of the move
    nom = [r for r in rep.runs if r.sample == 0 and r.start != 0.0][0]
    assert nom.metrics.step == pytest.approx(D(-5), abs=D(0.2))
    assert rep.passed and rep.exit_code == 0
    assert "T_min" in rep.table() and "e'Pe" in rep.table()


def test_the_nominal_runs_level_is_e_P_e_along_the_run_and_inside_E(report, params):
    doc, rep = report
    nom = [r for r in rep.runs if r.sample == 0 and r.start == 0.0][0]
    sc = move_scenario(rep.spec, (0.0, D(45)), nom.t_min, None, False,
                       min(b["certificate"]["decay_rate"] for b in doc["bands"]))
    res = simulate(params, doc, sc)
    ref = res.reference
    P = np.array(doc["bands"][0]["certificate"]["P"])
    n = len(res.V)
    e = np.column_stack([res.x[:n, 0] - ref["theta1_ref"], res.x[:n, 1] - ref["dtheta1_ref"],
                         res.x[:n, 2] - ref["theta2_ref"], res.x[:n, 3] - ref["dtheta2_ref"], ref["int_e"]])
    by_hand = np.array([v @ P @ v for v in e])
    assert np.allclose(error_levels(doc, res.x, res.ref), by_hand, rtol=1e-12, atol=0)
    assert nom.metrics.max_level == pytest.approx(by_hand.max(), rel=1e-9)
    assert 0 < nom.metrics.max_level <= 1.0


def test_leaving_E_fails_the_nominal_run_only(gdoc):
    rep = verify(gdoc, _run_args(moves=((0.0, D(45)),), samples=1, max_level=1e-9))
    nom = [r for r in rep.runs if r.sample == 0][0]
    other = [r for r in rep.runs if r.sample != 0][0]
    assert not nom.passed and any("left the certified ellipsoid" in f for f in nom.failures)
    assert not any("ellipsoid" in f for f in other.failures)
    assert rep.exit_code == 1


def test_settling_beyond_the_ratio_of_T_min_fails(gdoc):
    rep = verify(gdoc, _run_args(moves=((0.0, D(45)),), samples=0, settling_ratio=0.5))
    (r,) = rep.runs
    assert not r.passed and any("T_min" in f for f in r.failures)


def test_the_undeclared_payload_row_is_reported_outside_the_verdict(report):
    doc, rep = report
    lo, hi = doc["tracking"]["payload_range"]
    assert rep.undeclared and {u["mounted_kg"] for u in rep.undeclared} <= {lo, hi}
    for u in rep.undeclared:
        assert u["declared_kg"] != u["mounted_kg"]
        assert u["metrics"]["max_level"] is not None
    # the verdict is the runs' and the certificate's alone
    assert rep.passed == (all(r.passed for r in rep.runs) and rep.certificate_holds)
    assert "undeclared payload" in rep.table()
    d = json.loads(rep.json_text())
    assert len(d["undeclared_payload"]) == len(rep.undeclared)


def test_the_report_figures_show_reference_response_and_level(report):
    from fjr_opt.plots import render_report, report_figure_names

    doc, rep = report
    files = render_report(rep)
    names = report_figure_names(rep.spec.setpoints, rep.spec.dither, rep.spec.moves)
    assert sorted(files) == sorted(names)
    assert "response_0to45deg_nodither.png" in files
    env = rep.envelopes[0]
    assert env.theta1_ref_nom is not None and env.level_nom is not None
    assert np.all(env.level_hi >= env.level_nom - 1e-15)
    assert all(data[:8] == b"\x89PNG\r\n\x1a\n" for data in files.values())


# ---------------------------------------------------------------------------
# the settling band's encoder floor
# ---------------------------------------------------------------------------
def test_a_small_step_holding_a_one_count_limit_cycle_settles_with_the_floor_only():
    counts = 4096
    q = 2 * math.pi / counts
    Ts, n = 0.01, 600
    t = np.arange(n + 1) * Ts
    step = D(2.0)
    th = np.full(n + 1, step)
    th[:50] = np.linspace(0, step, 50)
    th[100:] += q * np.where(np.arange(n + 1 - 100) % 2 == 0, 1.0, -1.0)  # +-1 count around the target
    x = np.zeros((n + 1, len(STATES)))
    x[:, 0] = th
    td = np.full(n + 1, step)
    z = np.zeros(n)
    without = compute_metrics(t, td, x, z, z, z)
    with_floor = compute_metrics(t, td, x, z, z, z, band_floor=BAND_FLOOR_COUNTS * q)
    assert math.isinf(without.settling_time)  # 2 % of 2 deg is 0.04 deg, less than one count (0.088 deg)
    # in the band from the ramp's last 1.5 counts on: where step - theta1 first drops to the floor
    k = int(np.flatnonzero(step - th[:50] <= BAND_FLOOR_COUNTS * q + 1e-15)[0])
    assert with_floor.settling_time == pytest.approx(t[k], abs=1e-12)


def test_simulate_applies_the_encoder_floor_of_its_gain_file(gdoc, params):
    res = simulate(params, gdoc, Scenario(setpoint=D(3.0), duration=6.0, dither=False))
    assert res.info["band_floor"] == pytest.approx(
        BAND_FLOOR_COUNTS * 2 * math.pi / gdoc["estimator"]["encoder_counts"])


# ---------------------------------------------------------------------------
# the minimum time of a stiff armature
# ---------------------------------------------------------------------------
def test_minimum_time_of_a_stiff_armature_is_quasi_static_and_agrees_with_the_full_model():
    from fjr_opt.params import load_params

    from conftest import ROOT

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = load_params(ROOT / "models" / "quanser_rotflex.toml")
    auto = min_time_step(p, D(45), N=40)
    assert auto.armature == "quasi-static"
    assert np.max(np.abs(auto.x[:, 4])) <= p.motor.current_max.nominal * (1 + 1e-6)
    # the full 6-state model, with substeps short enough for its 69 us armature (h |lambda| = 1.2)
    full = min_time_step(p, D(45), armature="full", N=40, substeps=80, T_guess=auto.T)
    assert full.armature == "full"
    # the quasi-static current does not lag the voltage's steps: a little faster, by about L/R per interval
    LR = p.motor.inductance.nominal / p.motor.resistance.nominal
    assert 0 < full.T - auto.T <= 40 * LR


# ---------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------
def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fjr_opt.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_cli_verify_of_a_tracking_file_takes_moves(tmp_path, tracking_design):
    from fjr_opt.gainfile import write_gainfile

    g = tmp_path / "g.json"
    write_gainfile(g, tracking_design)
    out = _cli("verify", str(g), "--moves", "0:-45,-45:-40", "--random-moves", "0", "--samples", "0",
               "--dither-runs", "off", "--json", str(tmp_path / "r.json"))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 -> -45" in out.stdout and "-45 -> -40" in out.stdout and "PASSED" in out.stdout
    rep = json.loads((tmp_path / "r.json").read_text())
    assert [round(r["start_deg"]) for r in rep["runs"]] == [0, -45]
    bad = _cli("verify", str(g), "--moves", "10:10")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "FROM:TO" in bad.stderr
    bad = _cli("verify", str(g), "--sse-floor-counts", "-1")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "--sse-floor-counts" in bad.stderr
    sim = _cli("simulate", str(g), "--setpoint", "30", "--duration", "6")
    assert sim.returncode == 0, sim.stderr
    line = [ln for ln in sim.stdout.splitlines() if "max e'Pe" in ln][0]
    assert "stays in the certified ellipsoid" in line and 0 < float(line.split()[2]) <= 1
    # --json of a tracking run: its per-sample e'Pe is a signal (in --csv), not a JSON field
    sim = _cli("simulate", str(g), "--setpoint", "30", "--duration", "2", "--json")
    assert sim.returncode == 0 and "Traceback" not in sim.stderr, sim.stderr
    res = json.loads(sim.stdout)
    assert res["info"]["law"] == "tracking" and 0 < res["metrics"]["max_level"] <= 1
    assert "levels" not in res["info"]


def test_the_steady_state_error_is_judged_with_the_vibration_signal_on_only(gdoc):
    rep = verify(gdoc, _run_args(moves=((0.0, D(45)),), samples=0, dither=(True, False),
                                 max_steady_state_error=1e-12, sse_floor_counts=0.0))
    on = [r for r in rep.runs if r.dither][0]
    off = [r for r in rep.runs if not r.dither][0]
    assert any("|sse|" in f for f in on.failures)
    assert not any("|sse|" in f for f in off.failures) and abs(off.metrics.steady_state_error) > 1e-12
    strict = verify(gdoc, _run_args(moves=((0.0, D(45)),), samples=0, dither=(False,),
                                    max_steady_state_error=1e-12, sse_with_vibration_only=False,
                                    sse_floor_counts=0.0))
    assert any("|sse|" in f for f in strict.runs[0].failures)


def test_the_steady_state_error_bound_is_never_below_one_count_of_the_files_encoder(gdoc):
    """0.1 deg is about one count of a 4096-count encoder; on a coarser one the bound is one count."""
    import copy

    from fjr_opt.verify import SSE_FLOOR_COUNTS, sse_floor, sse_limit

    fine = VerifySpec(samples=0).criteria(gdoc)
    assert gdoc["estimator"]["encoder_counts"] == 4096
    assert sse_limit(fine) == pytest.approx(D(0.1))  # one count (0.088 deg) is below 0.1 deg
    coarse = copy.deepcopy(gdoc)
    coarse["estimator"]["encoder_counts"] = 1024.0
    q = 2 * math.pi / 1024
    c = VerifySpec(samples=0).criteria(coarse)
    assert SSE_FLOOR_COUNTS == 1.0 and sse_floor(1024.0) == pytest.approx(q)
    assert c["sse_floor"] == pytest.approx(q) and sse_limit(c) == pytest.approx(q)
    assert sse_limit(VerifySpec(samples=0, sse_floor_counts=0.0).criteria(coarse)) == pytest.approx(D(0.1))
    assert sse_limit(VerifySpec(samples=0, sse_floor_counts=2.0).criteria(coarse)) == pytest.approx(2 * q)
    # a lab run on the coarse encoder: the move back to 0 rests a fraction of a count off, above 0.1 deg
    kw = dict(moves=((D(45), 0.0),), samples=0, dither=(True,), max_level=math.inf)
    floored = verify(coarse, _run_args(**kw)).runs[0]
    sse = abs(floored.metrics.steady_state_error)
    assert D(0.1) < sse < q
    assert not any("|sse|" in f for f in floored.failures)
    strict = verify(coarse, _run_args(sse_floor_counts=0.0, **kw)).runs[0]
    assert strict.metrics.steady_state_error == floored.metrics.steady_state_error
    assert [f for f in strict.failures if "|sse|" in f] == [f"|sse| {math.degrees(sse):.3f} deg > 0.1 deg"]
    assert D(0.1) < 0.3 * q < sse  # a floor between 0.1 deg and the run's error names itself
    rep = verify(coarse, _run_args(sse_floor_counts=0.3, **kw))
    assert [f for f in rep.runs[0].failures if "|sse|" in f] == [
        f"|sse| {math.degrees(sse):.3f} deg > {math.degrees(0.3 * q):.3g} deg (0.3 encoder counts)"]
    assert f"|sse| <= 0.1 deg (or 0.3 encoder counts, {math.degrees(0.3 * q):.3g} deg, whichever is larger)" \
        in rep.table()
    assert "whichever is larger) with the vibration" not in verify(gdoc, _run_args(**kw)).table()
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(SimulationError, match="sse_floor_counts"):
            VerifySpec(samples=0, sse_floor_counts=bad)


def test_a_nominal_run_driven_out_of_E_by_a_coarse_encoder_is_diagnosed_as_such(gdoc, tmp_path):
    """1024 counts through a 25 Hz velocity filter: out of E; the same run with ideal encoders stays in."""
    import copy

    coarse = copy.deepcopy(gdoc)
    coarse["estimator"]["encoder_counts"] = 1024.0
    kw = dict(moves=((0.0, D(45)), (D(45), 0.0)), samples=0, dither=(True,))
    rep = verify(coarse, _run_args(**kw))
    d = rep.encoder
    out, back = rep.runs
    assert 1 < out.metrics.max_level < back.metrics.max_level  # both leave E; the diagnosis takes the worse
    assert all(any("max e'Pe" in f for f in r.failures) for r in rep.runs)
    assert (d["start_deg"], d["setpoint_deg"], d["runs_outside"]) == (pytest.approx(45.0), 0.0, 2)
    assert d["quantisation"] and d["max_level"] == back.metrics.max_level and d["max_level_ideal"] <= 1
    q, Ts, fc = 2 * math.pi / 1024, gdoc["sample_time"], gdoc["estimator"]["velocity_filter_cutoff"]
    assert d["speed_step_per_count"] == pytest.approx(q / Ts * (1 - math.exp(-2 * math.pi * fc * Ts)))
    line = [ln for ln in rep.table().splitlines() if ln.startswith("encoder (diagnosis")]
    assert len(line) == 1 and "the encoder's quantisation drives it out" in line[0]
    assert rep.to_dict()["encoder_diagnosis"]["runs_outside"] == 2
    assert not rep.passed  # a diagnosis, not a pardon
    # the 4096-count encoder keeps the runs in E: nothing to diagnose; with ideal encoders neither
    assert verify(gdoc, _run_args(**kw)).encoder is None
    ideal = copy.deepcopy(gdoc)
    ideal["estimator"]["encoder_counts"] = 0.0
    assert verify(ideal, _run_args(max_level=1e-4, **kw)).encoder is None
    # a run that leaves E without the encoder's help is not blamed on it
    strict = verify(gdoc, _run_args(max_level=1e-4, **kw))
    assert strict.encoder is not None and not strict.encoder["quantisation"]
    assert "it leaves E with ideal encoders too" in strict.table()


def test_simulate_csv_and_figure_of_a_tracking_run_carry_e_P_e(gdoc, params, tmp_path):
    import csv

    from fjr_opt.plots import render_result

    res = simulate(params, gdoc, Scenario(setpoint=D(30), duration=4.0, dither=True))
    rows = list(csv.reader(res.to_csv(tmp_path / "run.csv").open()))
    assert rows[0][-1] == "ePe"
    col = np.array([float(r[-1]) for r in rows[1:-1]])
    assert np.allclose(col, res.info["levels"], rtol=1e-9, atol=1e-15) and rows[-1][-1] == ""
    assert col.max() == pytest.approx(res.metrics.max_level, rel=1e-9)
    png = render_result(res)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_set_point_file_is_verified_on_its_own_design_steps():
    from fjr_opt.verify import PAPER_SETPOINTS, default_setpoints

    doc = {"setpoints": [D(-45), D(45)], "spec": {"steps": [D(45), D(-45), D(30)]}}
    assert default_setpoints(doc) == ((D(30), D(45), D(-45)), ())
    # without design steps: the paper's that lie in the range, the others named as left out
    doc = {"setpoints": [D(-130), D(130)], "spec": {"steps": []}}
    assert default_setpoints(doc) == ((PAPER_SETPOINTS[0], PAPER_SETPOINTS[1]), (PAPER_SETPOINTS[2],))


def test_a_duration_too_short_for_a_moves_start_is_refused(gdoc):
    from fjr_opt.errors import SimulationError

    with pytest.raises(SimulationError, match="too short for the move 45 -> 0"):
        verify(gdoc, _run_args(moves=((D(45), 0.0),), samples=0, duration=2.0))


def test_the_engine_key_follows_what_the_law_reads_only(gdoc):
    import copy

    from fjr_opt import simulate as sim

    k = sim._gains_key(gdoc)
    same = copy.deepcopy(gdoc)
    same["bands"][0]["certificate"]["decay_rate"] += 1.0  # not read by the law
    same["created"] = "another day"
    assert sim._gains_key(same) == k
    edited = copy.deepcopy(gdoc)
    edited["bands"][0]["rules"][0]["K"][0] += 1e-12  # read by the law: a new engine
    assert sim._gains_key(edited) != k
    table = copy.deepcopy(gdoc)
    name = sorted(table["tracking"]["move_tables"])[0]
    table["tracking"]["move_tables"][name][0]["T_a"][0][0] *= 1.0 + 1e-15
    assert sim._gains_key(table) != k


def test_a_range_too_narrow_for_random_moves_gets_the_files_own_only(tracking_doc):
    import copy

    doc = copy.deepcopy(tracking_doc)
    doc["setpoints"] = [D(-0.5), D(0.5)]
    doc["tracking"]["moves"] = [[0.0, D(0.5)], [D(0.5), 0.0]]
    assert default_moves(doc, 4, seed=0) == ((0.0, D(0.5)), (D(0.5), 0.0))


def test_failing_tolerance_samples_get_the_parameters_they_correlate_with(gdoc, monkeypatch):
    """verify names the sampled parameters a failing criterion grows with (fjr_opt.sensitivity), in the
    table and the JSON, from its own runs: the JSON's samples and runs give the same ranks again."""
    from scipy.stats import rankdata

    # the 45 deg move cannot settle within 0.6 T_min: every sample fails on settling, and the samples
    # settle at different times, so the ranking has something to rank
    rep = verify(gdoc, _run_args(moves=((0.0, D(45)),), samples=20, settling_ratio=0.6))
    d = rep.to_dict()["tolerance_sensitivity"]
    assert d is not None and d == json.loads(rep.json_text())["tolerance_sensitivity"]
    assert [c["criterion"] for c in d["criteria"]] == [c["criterion"] for c in rep.sensitivity["criteria"]]
    crit = {c["criterion"]: c for c in d["criteria"]}
    assert crit["settling"]["failing_samples"] == 20 and d["samples"] == 20
    assert "tolerance sensitivity (diagnosis, not part of the verdict" in rep.table()
    runs = rep.to_dict()["runs"]
    y = np.array([max(r["settling_ratio"] for r in runs if r["sample"] == k) for k in range(1, 21)])
    # a heavier declared payload gets a slower reference: it settles later
    assert crit["settling"]["parameters"][0]["name"] == "m_P"
    assert crit["settling"]["parameters"][0]["worse_when"] == "high"
    for p in crit["settling"]["parameters"]:
        assert p["failing_shift_pct"] is None  # every sample fails: no shift to give (NaN, null in JSON)
        x = np.array([rep.samples[k][p["name"]] for k in range(1, 21)])
        rho = np.corrcoef(rankdata(x), rankdata(y))[0, 1]
        assert p["rho"] == pytest.approx(rho) and abs(rho) >= d["threshold"]
        assert p["worse_when"] == ("high" if rho > 0 else "low")
    # each criterion's failing samples are those whose runs _judge failed on it
    judged = {r["sample"] for r in runs if r["sample"] > 0 and any("settling" in f for f in r["failures"])}
    assert crit["settling"]["failing_samples"] == len(judged)
    # the verdict is the runs' alone: without the diagnosis the same runs, summary and exit code
    import fjr_opt.verify as V

    monkeypatch.setattr(V, "tolerance_sensitivity", lambda *a, **k: None)
    bare = verify(gdoc, _run_args(moves=((0.0, D(45)),), samples=20, settling_ratio=0.6))
    assert bare.sensitivity is None and "tolerance sensitivity" not in bare.table()
    assert [(r.sample, r.passed, r.failures) for r in bare.runs] == [(r.sample, r.passed, r.failures) for r in rep.runs]
    assert bare.summary == rep.summary and bare.exit_code == rep.exit_code == 1
    # too few samples for a ranking: none, and no line
    rep2 = verify(gdoc, _run_args(moves=((0.0, D(45)),), samples=3, settling_ratio=0.6))
    assert rep2.sensitivity is None and "tolerance sensitivity" not in rep2.table()
