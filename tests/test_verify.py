"""Monte-Carlo verification: the sampler, pass/fail judgement, the report, and
the ``fjr-opt verify`` / ``simulate`` exit codes."""

from __future__ import annotations

import copy
import io
import json
import math

import numpy as np
import pytest

from fjr_opt.cli import main
from fjr_opt.controller import lqr_reference_gains
from fjr_opt.errors import ParameterError, SimulationError
from fjr_opt.verify import (
    PAPER_SETPOINTS,
    Progress,
    VerifySpec,
    find_model,
    overrides_for,
    sample_parameters,
    verify,
)

DEG = math.pi / 180
#: Criteria the uncertified LQR stand-in meets (its overshoot is large).
RELAXED = dict(max_overshoot=60.0, max_steady_state_error=1.0 * DEG, max_settling_time=19.0)


@pytest.fixture(scope="module")
def gains(params):
    return lqr_reference_gains(params)


@pytest.fixture(scope="module")
def bad_gains(gains):
    g = copy.deepcopy(gains)
    for r in g["rules"]:
        r["K"] = [-v for v in r["K"]]  # positive feedback
    return g


def _write(path, g):
    """Write a gain file the way the project does (checksummed when gainfile exists)."""
    try:
        from fjr_opt.gainfile import write_gainfile
    except ImportError:
        path.write_text(json.dumps(g), encoding="utf-8")
        return path
    write_gainfile(path, g)
    return path


# ---------------------------------------------------------------------------
# the sampler
# ---------------------------------------------------------------------------
def test_sampler_respects_the_tolerances_and_is_reproducible(params):
    from fjr_opt.plant import _source

    a = sample_parameters(params, 400, seed=11)
    b = sample_parameters(params, 400, seed=11)
    c = sample_parameters(params, 400, seed=12)
    assert a == b and a != c
    src = _source(params)
    uncertain = {n for n, q in src.items() if q.hi > q.lo}
    assert uncertain >= {"m_L", "l", "I_L", "g", "a1", "a3", "a5", "R", "L", "K_m", "K_b", "J", "m_P"}
    for s in a:
        assert set(k for k in s if ":" not in k) == uncertain  # exact values are not sampled
        for k, v in s.items():
            if ":" in k:
                fs, name = k.split(":")
                continue
            assert src[k].lo <= v <= src[k].hi, (k, v)
    # uniform: mean near the middle, spread near (hi - lo)/sqrt(12), both ends reached
    for k in ("l", "m_P", "a3", "R"):
        v = np.array([s[k] for s in a])
        lo, hi = src[k].lo, src[k].hi
        assert abs(v.mean() - (lo + hi) / 2) < 4 * (hi - lo) / math.sqrt(12 * len(v))
        assert v.std() == pytest.approx((hi - lo) / math.sqrt(12), rel=0.12)
        assert v.min() < lo + 0.03 * (hi - lo) and v.max() > hi - 0.03 * (hi - lo)
    # the payload range is the parameter file's: 0 ... 0.2 kg
    assert (src["m_P"].lo, src["m_P"].hi) == (0.0, 0.2)


def _motor_side_robot(kt_tol: float, km_tol: float, eta_g_tol: float | None, eta_m_tol: float | None):
    """A geared servo robot given motor-side (the Quanser file's structure, other catalogue numbers)."""
    from pathlib import Path

    from fjr_opt.params import params_from_text

    text = (Path(__file__).parent.parent / "models" / "quanser_rotflex.toml").read_text(encoding="utf-8")

    def tol(t):
        return "" if t is None else f", tol = {t}"

    repl = {
        "torque_constant =": f'torque_constant = {{ value = 11.5, unit = "mN m/A"{tol(kt_tol)} }}',
        "backemf_constant =": f'backemf_constant = {{ value = 11.5, unit = "mV s/rad"{tol(km_tol)} }}',
        "gear_efficiency =": f'gear_efficiency = {{ value = 0.85, unit = "1"{tol(eta_g_tol)} }}',
        "motor_efficiency =": f'motor_efficiency = {{ value = 0.8, unit = "1"{tol(eta_m_tol)} }}',
        "gear_ratio =": 'gear_ratio = { value = 50.0, unit = "1" }',
    }
    lines = []
    for line in text.splitlines():
        key = next((k for k in repl if line.startswith(k)), None)
        lines.append(repl[key] if key else line)
    return params_from_text("\n".join(lines) + "\n", source="servo.toml")


def test_a_motor_side_file_draws_each_catalogue_value_and_one_motor_constant():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the drive above the rating
        tied = _motor_side_robot(0.12, 0.12, None, None)
        apart = _motor_side_robot(0.12, 0.05, None, None)
        product = _motor_side_robot(0.12, 0.12, 0.10, 0.05)
    assert tied.motor_side.tied and not apart.motor_side.tied
    km0 = 50 * 0.85 * 0.8 * 11.5e-3
    # one constant of the motor: K_m / K_b is the efficiencies' product in every draw
    s = sample_parameters(tied, 400, seed=3)
    ratio = np.array([x["K_m"] / x["K_b"] for x in s])
    assert np.allclose(ratio, 0.85 * 0.8, rtol=1e-12)
    km = np.array([x["K_m"] for x in s]) / km0
    assert km.min() < 0.89 and km.max() > 1.11 and 0.88 - 1e-12 <= km.min() and km.max() <= 1.12 + 1e-12
    # two constants given apart: drawn apart
    s = sample_parameters(apart, 400, seed=3)
    kb = np.array([x["K_b"] for x in s]) / (50 * 11.5e-3)
    ratio = np.array([x["K_m"] / x["K_b"] for x in s])
    assert ratio.std() > 0.02 and 0.95 - 1e-12 <= kb.min() and kb.max() <= 1.05 + 1e-12
    # a product of three catalogue values: each factor from its own interval, so the draw spreads as
    # the product does (std 9.5 % here), not uniformly over the product's extreme interval (15.6 %)
    s = sample_parameters(product, 2000, seed=3)
    km = np.array([x["K_m"] for x in s]) / km0
    q = product.motor.torque_constant
    assert q.lo / km0 == pytest.approx(0.88 * 0.9 * 0.95) and q.hi / km0 == pytest.approx(1.12 * 1.1 * 1.05)
    assert np.all((km >= q.lo / km0) & (km <= q.hi / km0))
    assert 0.085 < km.std() < 0.105
    assert sample_parameters(product, 3, seed=4) == sample_parameters(product, 6, seed=4)[:3]


def test_replaced_referred_constants_are_drawn_on_their_own_interval():
    import dataclasses
    import warnings

    from fjr_opt.params import Quantity

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = _motor_side_robot(0.12, 0.12, 0.10, 0.05)
    km = Quantity(0.5, 0.4, 0.6, "N m/A")
    q = dataclasses.replace(p, motor=dataclasses.replace(p.motor, torque_constant=km))
    v = np.array([x["K_m"] for x in sample_parameters(q, 400, seed=1)])
    assert v.min() < 0.41 and v.max() > 0.59 and abs(v.mean() - 0.5) < 0.01


def test_an_output_side_file_draws_its_motor_constants_apart(params):
    assert params.motor_side is None
    s = sample_parameters(params, 2000, seed=5)
    km = np.array([x["K_m"] for x in s])
    kb = np.array([x["K_b"] for x in s])
    assert abs(np.corrcoef(km, kb)[0, 1]) < 0.1


def test_sampler_fixed_payload_and_friction_sets(params):
    s = sample_parameters(params, 5, seed=0, payload=0.1)
    assert all("m_P" not in x for x in s)
    # the first draws do not depend on n: a longer run extends a shorter one
    assert sample_parameters(params, 3, seed=4) == sample_parameters(params, 6, seed=4)[:3]
    smp = {"l": 0.5, "no_vibration:beta": 0.8, "vibration:beta": 0.31}
    assert overrides_for(smp, "vibration") == {"l": 0.5, "beta": 0.31}
    assert overrides_for(smp, "no_vibration") == {"l": 0.5, "beta": 0.8}


# ---------------------------------------------------------------------------
# verify
# ---------------------------------------------------------------------------
def test_a_lab_without_a_vibration_signal_runs_each_group_once(params, gains):
    import dataclasses

    exact = params.nominal().friction["no_vibration"]
    one_set = dataclasses.replace(params, friction={"no_vibration": exact, "vibration": exact})
    quiet = copy.deepcopy(gains)
    quiet["dither"]["amplitude_pp"] = 0.0
    spec = VerifySpec(samples=2, seed=1, setpoints=(45 * DEG, 120 * DEG), dither=(True, False),
                      check_certificate=False, jit=False, **RELAXED)
    rep = verify(quiet, spec, params=one_set)
    on = [r for r in rep.runs if r.dither]
    off = [r for r in rep.runs if not r.dither]
    assert len(on) == len(off) == 6 and [r.metrics for r in on] == [r.metrics for r in off]
    assert len({r.metrics.settling_time for r in on}) > 1  # the samples differ: the parameters are drawn
    assert [g.get("same_as") for g in rep.numerics["groups"]] == [None, None, 0, 1]
    assert "2 of 4 groups repeat another group's runs" in rep.table()
    # a vibration signal, or friction sets that differ, make the switch matter: every group runs
    for g, p in ((gains, one_set), (quiet, params)):
        rep = verify(g, spec, params=p)
        assert all("same_as" not in x for x in rep.numerics["groups"])


def test_a_stabilising_design_passes_and_the_report_says_so(params, gains, tmp_path):
    spec = VerifySpec(samples=3, seed=5, setpoints=(45 * DEG, 150 * DEG), dither=(True,),
                      check_certificate=False, jit=False, **RELAXED)
    rep = verify(gains, spec, params=params)
    assert rep.runs_passed and rep.passed and rep.exit_code == 0
    s = rep.summary
    assert s["passed"] is True and s["runs"] == 8 and s["failures"] == 0
    for k in ("worst_settling_time", "worst_overshoot", "worst_V", "worst_i_a"):
        assert isinstance(s[k], float)
    assert s["worst_V"] <= 24.0 and s["worst_i_a"] <= 4.0
    assert rep.certificate["status"] == "skipped"
    assert rep.samples[0] == {}  # the nominal plant first
    d = json.loads(rep.to_json(tmp_path / "r.json").read_text())
    assert d["summary"] == s and len(d["runs"]) == 8
    assert "45 deg" in rep.table() and "PASSED" in rep.table()
    pngs = rep.plot(tmp_path / "plots")
    assert len(pngs) == 4 and all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)
    # reproducible from the seed
    rep2 = verify(gains, spec, params=params)
    assert [r.metrics for r in rep2.runs] == [r.metrics for r in rep.runs]


def test_strict_criteria_fail_with_reasons(params, gains):
    spec = VerifySpec(samples=1, setpoints=(45 * DEG,), dither=(True,), check_certificate=False,
                      jit=False, max_overshoot=1.0, max_current=0.5)
    rep = verify(gains, spec, params=params)
    assert not rep.passed and rep.exit_code == 1
    reasons = " ".join(f for r in rep.runs for f in r.failures)
    assert "overshoot" in reasons and "|i_a|" in reasons


def test_a_bad_gain_fails_as_diverged_or_unsettled(params, bad_gains):
    rep = verify(bad_gains, VerifySpec(samples=1, setpoints=(45 * DEG,), dither=(False,), jit=False,
                                       check_certificate=False), params=params)
    assert rep.summary["failures"] == rep.summary["runs"] == 2
    for r in rep.runs:
        assert not r.passed
        assert r.metrics.diverged or math.isinf(r.metrics.settling_time)


def test_uncertified_gains_do_not_pass(params, gains):
    rep = verify(gains, VerifySpec(samples=0, setpoints=(45 * DEG,), dither=(True,), jit=False, **RELAXED),
                 params=params)
    assert rep.runs_passed
    assert rep.certificate["status"] in ("unavailable", "failed")
    assert not rep.passed and rep.exit_code == 3


def test_spec_and_model_errors(params, gains):
    with pytest.raises(SimulationError, match="samples"):
        VerifySpec(samples=-1)
    with pytest.raises(SimulationError, match="nothing to run"):
        VerifySpec(samples=0, include_nominal=False)
    with pytest.raises(SimulationError, match="friction"):
        VerifySpec(friction="sticky")
    with pytest.raises(SimulationError, match="outside the gain file's setpoint range"):
        verify(gains, VerifySpec(samples=0, setpoints=(170 * DEG,)), params=params)
    g = copy.deepcopy(gains)
    g["provenance"]["model_sha256"] = "0" * 64
    with pytest.raises(ParameterError, match="cannot find the parameter file"):
        find_model(g)
    assert PAPER_SETPOINTS == pytest.approx((45 * DEG, 120 * DEG, 150 * DEG))


def test_progress_bar_only_when_asked_or_on_a_terminal():
    buf = io.StringIO()
    p = Progress(stream=buf, enabled=True)
    p(0, 3)
    p(3, 3)
    assert "3/3 runs" in buf.getvalue() and buf.getvalue().endswith("\n")
    quiet = io.StringIO()
    p = Progress(stream=quiet)  # StringIO is not a terminal
    p(1, 2)
    assert quiet.getvalue() == ""


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------
def test_cli_verify_exit_codes(params, gains, bad_gains, tmp_path, capsys, monkeypatch, model_path):
    good = _write(tmp_path / "good.json", gains)
    bad = _write(tmp_path / "bad.json", bad_gains)
    common = ["--samples", "1", "--setpoints", "45", "--dither-runs", "on", "--model", str(model_path),
              "--no-progress"]
    relaxed = ["--max-overshoot", "60", "--max-sse", "1", "--max-settling", "19"]
    # every run passes, certificate skipped on request: 0
    out = tmp_path / "good_report.json"
    assert main(["verify", str(good), *common, *relaxed, "--skip-certificate", "--json", str(out),
                 "--plots", str(tmp_path / "figs")]) == 0
    rep = json.loads(out.read_text())
    assert rep["summary"]["passed"] is True and rep["summary"]["runs"] == 2
    assert {"passed", "runs", "failures", "worst_settling_time", "worst_overshoot", "worst_V",
            "worst_i_a"} <= set(rep["summary"])
    assert len(list((tmp_path / "figs").glob("*.png"))) == 2
    # the runs pass but the (absent) certificate does not hold: 3
    assert main(["verify", str(good), *common, *relaxed]) == 3
    # a deliberately bad gain: its runs fail: 1
    out = tmp_path / "bad_report.json"
    assert main(["verify", str(bad), *common, "--json", str(out)]) == 1
    rep = json.loads(out.read_text())
    assert rep["summary"]["passed"] is False and rep["summary"]["failures"] == rep["summary"]["runs"] == 2
    capsys.readouterr()
    # a missing, unreadable or tampered gain file: 2, with a message
    assert main(["verify", str(tmp_path / "absent.json"), *common]) == 2
    assert "absent.json" in capsys.readouterr().err
    (tmp_path / "junk.json").write_text("{ not json")
    assert main(["verify", str(tmp_path / "junk.json"), *common]) == 2
    tampered = tmp_path / "tampered.json"
    text = good.read_text()
    k0 = json.dumps(gains["rules"][0]["K"][0])
    assert k0 in text
    tampered.write_text(text.replace(k0, "-" + k0 if not k0.startswith("-") else k0[1:], 1)
                        .replace('"fjr-opt/gains/2"', '"fjr-opt/gains/9"'))
    assert main(["verify", str(tampered), *common]) == 2
    err = capsys.readouterr().err
    assert "fjr-opt verify" in err and "Traceback" not in err


def test_cli_simulate(gains, tmp_path, capsys, model_path):
    g = _write(tmp_path / "g.json", gains)
    csv_path, png = tmp_path / "s.csv", tmp_path / "s.png"
    assert main(["simulate", str(g), "--setpoint", "60", "--disturbance", "6:1.5", "--no-dither",
                 "--payload", "0.2", "--duration", "8", "--model", str(model_path),
                 "--csv", str(csv_path), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "settling time" in out and "peak |i_a|" in out and "vibration signal off" in out
    assert csv_path.read_text().startswith("t,theta_d,theta1")
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["simulate", str(g), "--setpoint", "170", "--model", str(model_path)]) == 2
    assert "outside the gain file's setpoint range" in capsys.readouterr().err


def test_certificate_hook_on_a_synthesised_design(params):
    """A certified design's certificate passes the re-check; an edited P fails it."""
    synthesis = pytest.importorskip("fjr_opt.synthesis")
    gainfile = pytest.importorskip("fjr_opt.gainfile")
    doc = gainfile.gains_to_dict(synthesis.synthesize(params, synthesis.DesignSpec(law="setpoint")))
    lo, hi = doc["setpoints"]
    spec = VerifySpec(samples=0, setpoints=(0.9 * hi,), dither=(True,), jit=False, **RELAXED)
    rep = verify(doc, spec, params=params)
    assert rep.certificate["status"] == "passed" and rep.certificate_holds
    assert rep.exit_code == (0 if rep.runs_passed else 1)
    forged = copy.deepcopy(doc)
    forged["certificate"]["P"] = (-np.array(forged["certificate"]["P"])).tolist()
    rep = verify(forged, spec, params=params)
    assert rep.certificate["status"] == "failed" and not rep.passed
    assert "positive definite" in rep.certificate["message"]


# ---------------------------------------------------------------------------
# numerics: the step per group and the CVODES cross-check
# ---------------------------------------------------------------------------
def test_crosscheck_passes_on_the_paper_robot_and_is_reported(params, gains):
    spec = VerifySpec(samples=2, setpoints=(45 * DEG,), dither=(True, False), check_certificate=False,
                      jit=False, **RELAXED)
    rep = verify(gains, spec, params=params)
    groups = rep.numerics["groups"]
    assert len(groups) == 2
    for g in groups:
        assert g["step"]["substeps"] == 10 and not g["step"]["explicit"]
        cc = g["crosscheck"]
        assert cc["agree"] and cc["angle_error"] < 1e-7 and cc["samples"] == 200
    assert rep.numerics["crosscheck_seconds"] > 0
    assert "CVODES cross-check" in rep.table() and "RK4 10 substeps" in rep.table()
    assert rep.to_dict()["numerics"]["groups"][0]["crosscheck"]["agree"] is True


def _broken_fast_path(monkeypatch):
    """The fast path integrates 10 % too fast: what a numerical failure looks like to verify."""
    import fjr_opt.simulate as sim

    real = sim.sample_step_function

    def wrong(ctrl, plant, sample_time, substeps, encoder_counts=0.0, **kw):
        return real(ctrl, plant, 1.1 * sample_time, substeps, encoder_counts, **kw)

    monkeypatch.setattr(sim, "sample_step_function", wrong)
    monkeypatch.setattr(sim, "_ENGINES", {})


def test_a_disagreeing_fast_path_is_a_numerical_error_not_a_failed_verification(params, gains,
                                                                                 monkeypatch):
    from fjr_opt.errors import NumericalError

    _broken_fast_path(monkeypatch)
    spec = VerifySpec(samples=1, setpoints=(45 * DEG,), dither=(True,), check_certificate=False, jit=False)
    with pytest.raises(NumericalError, match="the simulator, not the controller, failed") as exc:
        verify(gains, spec, params=params)
    assert exc.value.exit_code == 4
    assert exc.value.details["crosscheck"]["angle_error"] > 1e-4
    # without the cross-check the same broken simulator would have produced a verdict
    rep = verify(gains, VerifySpec(samples=1, setpoints=(45 * DEG,), dither=(True,), check_certificate=False,
                                   jit=False, crosscheck=False, **RELAXED), params=params)
    assert rep.numerics["groups"][0]["crosscheck"] is None


def test_cli_verify_numerical_failure_exits_4_and_unstable_substeps_exit_2(gains, tmp_path, capsys,
                                                                            monkeypatch, model_path):
    g = _write(tmp_path / "g.json", gains)
    common = ["verify", str(g), "--samples", "0", "--setpoints", "45", "--dither-runs", "on",
              "--model", str(model_path), "--no-progress", "--skip-certificate"]
    capsys.readouterr()
    assert main(common + ["--substeps", "1"]) == 4      # stable at 10 ms, but far from CVODES
    err = capsys.readouterr().err
    assert "the simulator, not the controller, failed" in err and "Traceback" not in err
    from dataclasses import replace

    import fjr_opt.verify as ver
    from fjr_opt.params import load_params

    stiff = load_params(model_path)
    stiff = replace(stiff, motor=replace(stiff.motor, inductance=replace(stiff.motor.inductance,
                                                                           nominal=9 * 69e-6, lo=9 * 69e-6,
                                                                           hi=9 * 69e-6)))
    monkeypatch.setattr(ver, "find_model", lambda *a, **k: stiff)
    assert main(common + ["--substeps", "10"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    n_min = math.ceil(0.01 / (2.785293563405282 * 69e-6))  # RK4's real-axis limit, L/R = 69 us
    assert "unstable for this plant" in err and f"needs at least {n_min} substeps" in err
