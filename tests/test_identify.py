"""Identification from logs: the reader, the three fits, the written file, the CLI.

Known answers: on noise-free synthetic logs each fit returns the truth to
solver tolerance; on noisy ones (encoder quantisation + noise) the truth lies
within about 2 standard errors; every kind of bad log is refused by name; a
failing run writes nothing.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fjr_opt.cli import main
from fjr_opt.errors import LogError, OutputError, OutputExistsError, ParameterError, SuspectEstimateError
from fjr_opt.identify import (
    FitResult,
    dynamics_parameters,
    encoder,
    fit_dynamics,
    fit_friction,
    fit_spring,
    friction_levels,
    infer_kind,
    render_params,
    simulate_open_loop,
    steady_speed,
    write_params,
)
from fjr_opt.logs import parse_log, read_log, write_log
from fjr_opt.paramfile import suspect_changes
from fjr_opt.params import load_params
from fjr_opt.plant import param_vector, spring_torque

MODEL = Path(__file__).resolve().parents[1] / "models" / "ahar_lab_fjr.toml"
COUNTS = 4096.0

TRUTH_FRICTION = {"beta": 0.83 * 1.08, "A": 3.6 * 0.92, "B": 9.0 * 1.10, "C": 1.0 * 1.15}
TRUTH_SPRING = {"a1_pos": 3.42, "a3_pos": -0.30, "a5_pos": 0.05,
                "a1_neg": 3.28, "a3_neg": -0.02, "a5_neg": -0.04}
TRUTH_DYN = {"J": 2.15 * 1.03, "F_Va": 1.43 * 0.95, "a1": 3.35 * 0.985, "I_L": 0.083 * 1.04}
LEVELS = np.array([0.4, 0.6, 0.8, 1.0, 1.3, 1.6, 2.0, 2.5, 3, 4, 5, 6, 8, 10, 12, 15, 18, 21, 24])
UNITS = {"time": "s", "V": "V", "theta1": "rad", "theta2": "rad", "i_a": "A", "phi": "rad",
         "torque": "N m"}


def _text(cols: dict) -> str:
    names = list(cols)
    rows = zip(*(np.asarray(cols[n], dtype=float) for n in names))
    return (",".join(f"{n}[{UNITS[n]}]" for n in names) + "\n"
            + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n")


def _log(cols: dict, **kw):
    return parse_log(_text(cols), source="test.csv", **kw)


def _z(res: FitResult, truth: dict) -> dict:
    return {k: (res.estimate[k] - truth[k]) / res.stderr[k] for k in truth}


# ---------------------------------------------------------------------------
# synthetic logs
# ---------------------------------------------------------------------------
def _friction_truth_vector(params):
    return param_vector(params, overrides={**TRUTH_FRICTION, "a1": 0.0, "a3": 0.0, "a5": 0.0})


def _steady_sweep(params, levels=LEVELS, n=100, dt=0.01):
    """A transient-free sweep: theta2 exactly linear on each plateau."""
    pt = _friction_truth_vector(params)
    volts = np.concatenate([-levels[::-1], levels])
    t = np.arange(len(volts) * n) * dt
    V = np.repeat(volts, n)
    th2 = np.zeros_like(t)
    pos = 0.0
    for k, v in enumerate(volts):
        w = steady_speed(pt, v)
        sl = slice(k * n, (k + 1) * n)
        th2[sl] = pos + w * (t[sl] - t[k * n])
        pos = th2[(k + 1) * n - 1] + w * dt
    return {"time": t, "V": V, "theta2": th2}


@pytest.fixture(scope="module")
def sweep_noisy(params):
    """The simulated gearbox under 8 s plateaus, encoder 4096/rev + 0.5 count noise."""
    dt = 0.01
    V = np.repeat(np.concatenate([-LEVELS[::-1], LEVELS]), 800)
    X = simulate_open_loop(_friction_truth_vector(params), V, dt, substeps=4)
    rng = np.random.default_rng(11)
    return _log({"time": np.arange(len(V)) * dt, "V": V,
                 "theta2": encoder(X[:, 2], COUNTS, noise=0.5, rng=rng)},
                require=("time", "V", "theta2"), uniform=False)


def _spring_cols(rng=None, T=40.0, dt=0.02):
    t = np.arange(0.0, T, dt)
    th2 = math.radians(30.0) * np.sin(4 * math.pi * t / T)
    tr = TRUTH_SPRING
    tau = np.where(th2 > 0, spring_torque(th2, tr["a1_pos"], tr["a3_pos"], tr["a5_pos"]),
                   spring_torque(th2, tr["a1_neg"], tr["a3_neg"], tr["a5_neg"]))
    if rng is None:
        return {"time": t, "theta1": np.zeros_like(t), "theta2": th2, "torque": tau}
    return {"time": t, "theta1": encoder(np.zeros_like(t), COUNTS, noise=0.5, rng=rng),
            "theta2": encoder(th2, COUNTS, noise=0.5, rng=rng),
            "torque": tau + rng.normal(0.0, 0.005, t.shape)}


def _prbs_cols(params, *, N=801, substeps=8, rng=None, seed=3, current=True):
    gen = np.random.default_rng(seed)
    hold = gen.integers(10, 60, size=N)
    V = np.repeat(gen.choice([-6.0, 6.0], size=N), hold)[:N]
    X = simulate_open_loop(param_vector(params, overrides=TRUTH_DYN), V, 0.01, substeps=substeps)
    cols = {"time": np.arange(N) * 0.01, "V": V}
    if rng is None:
        cols.update(theta1=X[:, 0], theta2=X[:, 2])
        if current:
            cols["i_a"] = X[:, 4]
    else:
        cols.update(theta1=encoder(X[:, 0], COUNTS, noise=0.5, rng=rng),
                    theta2=encoder(X[:, 2], COUNTS, noise=0.5, rng=rng))
        if current:
            cols["i_a"] = X[:, 4] + rng.normal(0.0, 0.01, N)
    return cols


def _good_text(n=20):
    return "time[s],V[V],theta1[rad],theta2[rad]\n" + "".join(
        f"{0.01 * k:.2f},1.0,0.0,{0.001 * k}\n" for k in range(n))


# ---------------------------------------------------------------------------
# reader
# ---------------------------------------------------------------------------
def test_reader_converts_units_and_keeps_comments():
    text = ("# lab run 3\n# PRBS\ntime[ms],V[mV],theta1[deg],theta2[deg],i_a[mA]\n"
            + "".join(f"{10 * k},{500 * k},{k},{2 * k},{100 * k}\n" for k in range(12)))
    log = parse_log(text)
    assert log.comments == ("lab run 3", "PRBS")
    assert log.dt == pytest.approx(0.01)
    np.testing.assert_allclose(log["theta2"][3], math.radians(6))
    np.testing.assert_allclose(log["V"][2], 1.0)
    np.testing.assert_allclose(log["i_a"][1], 0.1)
    assert log.units["theta1"] == "deg"
    with pytest.raises(ValueError):
        log["theta1"][0] = 1.0  # read-only


def test_reader_round_trips_write_log(tmp_path):
    cols = {"time": np.arange(15) * 0.02, "V": np.linspace(-3, 3, 15),
            "theta1": np.linspace(0, 0.1, 15), "theta2": np.linspace(0, 0.2, 15)}
    p = write_log(tmp_path / "a.csv", cols, units={"theta2": "deg"}, comments=["x"])
    log = read_log(p)
    assert log.source == "a.csv" and len(log.sha256) == 64
    for k, v in cols.items():
        np.testing.assert_allclose(log[k], v, rtol=1e-12, atol=1e-15)
    with pytest.raises(OutputExistsError, match="exists"):
        write_log(p, cols)


@pytest.mark.parametrize("text, match", [
    ("", "empty log: no header"),
    ("time[s],V[V],theta1[rad]\n" + "".join(f"{k},0,0\n" for k in range(20)),
     r"missing column\(s\) theta2"),
    ("time[s],V[V],theta_1[rad],theta2[rad]\n", "unknown column 'theta_1'"),
    ("time[s],V,theta1[rad],theta2[rad]\n", "column 'V' has no unit"),
    ("time[s],V[V],theta1[rad],theta2[V]\n", "'theta2' has unit 'V', which is not a unit of angle"),
    ("time[s],V[V],theta1[furlong],theta2[rad]\n", "unit 'furlong'"),
    ("time[s],V[V],V[V],theta2[rad]\n", "appears twice"),
    ("time[s],V[V],theta1 rad,theta2[rad]\n", "not of the form name"),
])
def test_reader_refuses_bad_headers(text, match):
    with pytest.raises(LogError, match=match):
        parse_log(text)


def _mutate(line_no: int, new: str) -> str:
    lines = _good_text().splitlines()
    lines[line_no] = new
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("text, match", [
    (_mutate(5, "0.04,1.0,0.0,nan"), r"line 6, column theta2: nan \(NaN or infinite"),
    (_mutate(5, "0.04,1.0,0.0,inf"), "NaN or infinite"),
    (_mutate(5, "0.04,1.0,abc,0.0"), "line 6, column theta1: 'abc' is not a number"),
    (_mutate(5, "0.04,1.0,0.0"), "line 6: 3 fields, the header has 4"),
    (_mutate(6, "0.04,1.0,0.0,0.0"), "line 7: time does not increase"),
    (_mutate(6, "0.03,1.0,0.0,0.0"), r"line 7: time does not increase \(t = 0.03 s after 0.04 s\)"),
    (_mutate(6, "0.0515,1.0,0.0,0.0"), r"uneven time step .* within 1 % of it"),
    (_good_text(5), r"log too short: 5 sample\(s\), at least 10 needed"),
])
def test_reader_refuses_bad_rows(text, match):
    with pytest.raises(LogError, match=match):
        parse_log(text)


def test_time_step_tolerance_is_one_percent():
    # a 0.5 % jitter passes, 2 % is refused; friction/spring logs skip the check
    jitter = _mutate(6, "0.05005,1.0,0.0,0.0")
    assert parse_log(jitter).dt == pytest.approx(0.01)
    bad = _mutate(6, "0.0502,1.0,0.0,0.0")
    with pytest.raises(LogError, match="uneven"):
        parse_log(bad)
    assert parse_log(bad, uniform=False).dt is None


def test_read_log_missing_file(tmp_path):
    with pytest.raises(LogError, match="no such log file"):
        read_log(tmp_path / "nope.csv")


# ---------------------------------------------------------------------------
# friction
# ---------------------------------------------------------------------------
def test_friction_levels_2_9():
    b, A, B, C = 0.83, 3.6, 9.0, 1.0
    lv, se, w_peak = friction_levels(b, A, B, C, cov=np.diag([1e-6, 1e-4, 1e-3, 1e-5]))
    assert se["C_f"] == pytest.approx(1e-3) and se["S_f"] > 0
    w = np.linspace(0, 50, 2_000_001)
    u = b * (np.tanh(C * w) + A * w / (1 + B * w * w))
    assert lv["C_f"] == b
    assert lv["S_f"] == pytest.approx(u.max(), rel=1e-9)
    assert w_peak == pytest.approx(w[np.argmax(u)], abs=1e-4)
    # delta-method gradient against a finite difference in beta and A
    for k, h in ((0, 1e-6), (1, 1e-6)):
        x = [b, A, B, C]
        x[k] += h
        d = (friction_levels(*x)[0]["S_f"] - lv["S_f"]) / h
        cov = np.zeros((4, 4))
        cov[k, k] = 1.0
        assert friction_levels(b, A, B, C, cov=cov)[1]["S_f"] == pytest.approx(abs(d), rel=1e-4)
    # without the hump the maximum is the limit beta
    assert friction_levels(0.5, 0.0, 1.0, 1.0)[0]["S_f"] == 0.5


def test_friction_noise_free_returns_truth(params):
    log = _log(_steady_sweep(params), require=("time", "V", "theta2"), uniform=False)
    for start in (TRUTH_FRICTION, None):  # from the truth and from the file's nominal values
        res = fit_friction(log, params, start=start)
        for k, v in TRUTH_FRICTION.items():
            assert res.estimate[k] == pytest.approx(v, rel=1e-8), (k, start)
    lv, _, _ = friction_levels(*(TRUTH_FRICTION[k] for k in ("beta", "A", "B", "C")))
    assert res.derived["S_f"] == pytest.approx(lv["S_f"], rel=1e-8)
    assert res.derived["C_f"] == pytest.approx(TRUTH_FRICTION["beta"], rel=1e-8)


def test_friction_noisy_within_two_sigma(params, sweep_noisy):
    res = fit_friction(sweep_noisy, params)
    z = _z(res, TRUTH_FRICTION)
    assert all(abs(v) < 2.5 for v in z.values()), z
    # and the standard errors are small: a wrong fit cannot hide behind them
    assert all(res.stderr[k] < 0.01 * abs(v) for k, v in TRUTH_FRICTION.items())
    assert res.info["plateaus_stuck"] == 2  # +/- 0.4 V do not break away far enough
    assert res.info["warnings"] == ()


def test_friction_refuses_too_few_plateaus(params):
    log = _log(_steady_sweep(params, levels=np.array([2.0, 6.0])),
               require=("time", "V", "theta2"), uniform=False)
    with pytest.raises(LogError, match="4 usable constant-voltage plateau.*at least 7"):
        fit_friction(log, params)


def test_friction_refuses_unknown_names(params):
    log = _log(_steady_sweep(params), require=("time", "V", "theta2"), uniform=False)
    with pytest.raises(ParameterError, match="J cannot be determined by a friction fit"):
        fit_friction(log, params, ["beta", "J"])
    with pytest.raises(ParameterError, match="unknown parameter.*bogus"):
        fit_friction(log, params, ["bogus"])


# ---------------------------------------------------------------------------
# spring
# ---------------------------------------------------------------------------
ALL_SPRING = list(TRUTH_SPRING) + ["a1", "a3", "a5"]


def test_spring_noise_free_returns_truth(params):
    res = fit_spring(_log(_spring_cols(), require=("time",), uniform=False), params, ALL_SPRING)
    for k, v in TRUTH_SPRING.items():
        assert res.estimate[k] == pytest.approx(v, rel=1e-9, abs=1e-10), k
    # the smooth fit of symmetric samples is the mean of the two sides, (2.15)
    for i in (1, 3, 5):
        mean = (TRUTH_SPRING[f"a{i}_pos"] + TRUTH_SPRING[f"a{i}_neg"]) / 2
        assert res.estimate[f"a{i}"] == pytest.approx(mean, abs=1e-9)


def test_spring_noisy_coverage(params):
    z = []
    for seed in range(30):
        log = _log(_spring_cols(np.random.default_rng(seed), T=20.0), require=("time",),
                   uniform=False)
        res = fit_spring(log, params, list(TRUTH_SPRING))
        z.append(list(_z(res, TRUTH_SPRING).values()))
    z = np.abs(np.array(z))
    assert z.max() < 4.0
    assert (z <= 2.0).mean() > 0.88  # about 95 % expected
    assert (z <= 2.0).mean(axis=0).min() > 0.75


def test_spring_static_balance(params):
    # the hanging link at rest: U_c(theta2 - theta1) = G sin(theta1), no torque column
    P = dict(zip(("m_L", "l", "g", "m_P"), (params.link.mass.nominal, params.link.length.nominal,
                                            params.link.gravity.nominal, 0.05)))
    G = (P["m_L"] / 2 + P["m_P"]) * P["g"] * P["l"]
    a1, a3 = 3.30, -0.2
    th1 = np.linspace(-1.4, 1.4, 60)
    # the gearbox angle that holds the link at theta1: solve a1 phi + a3 phi^3 = G sin theta1
    phi = np.array([np.roots([a3, 0.0, a1, -G * math.sin(x)]) for x in th1])
    phi = np.array([r[np.argmin(abs(r.imag) + abs(r.real - G * math.sin(x) / a1))].real
                    for r, x in zip(phi, th1)])
    log = _log({"time": np.arange(60.0), "theta1": th1, "theta2": th1 + phi},
               require=("time",), uniform=False)
    res = fit_spring(log, params, ["a1", "a3"], payload=0.05)
    assert res.estimate["a1"] == pytest.approx(a1, rel=1e-9)
    assert res.estimate["a3"] == pytest.approx(a3, rel=1e-7)
    assert "static balance" in res.info["torque_source"]


def test_spring_refuses_one_sided_log(params):
    cols = _spring_cols()
    cols["theta2"] = np.abs(cols["theta2"])
    with pytest.raises(LogError, match="samples with phi < 0; the log has 0"):
        fit_spring(_log(cols, require=("time",), uniform=False), params, ["a1_neg"])
    with pytest.raises(LogError, match="needs a phi column or both theta1"):
        fit_spring(_log({"time": cols["time"], "torque": cols["torque"]}, require=("time",),
                        uniform=False), params)


# ---------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------
def test_dynamics_noise_free_returns_truth(params):
    # data from the fit's own integrator (3 RK4 steps per 10 ms sample): exact
    log = _log(_prbs_cols(params, N=401, substeps=3, current=False))
    res = fit_dynamics(log, params, start=TRUTH_DYN)
    for k, v in TRUTH_DYN.items():
        assert res.estimate[k] == pytest.approx(v, rel=1e-8), k
    assert res.info["substeps"] == 3 and res.info["channels"] == ("theta1", "theta2")


@pytest.fixture(scope="module")
def dyn_noisy(params):
    # truth simulated finer (8 steps per sample) than the fit integrates (3)
    log = _log(_prbs_cols(params, rng=np.random.default_rng(5)))
    return log, fit_dynamics(log, params)  # from the file's nominal values


def test_dynamics_noisy_within_two_sigma(dyn_noisy):
    log, res = dyn_noisy
    z = _z(res, TRUTH_DYN)
    assert all(abs(v) < 2.5 for v in z.values()), z
    assert all(res.stderr[k] < 0.005 * v for k, v in TRUTH_DYN.items())
    assert res.sigma == pytest.approx(1.0, abs=0.1)  # weights = the channels' noise levels
    assert res.info["noise"]["i_a"] == pytest.approx(0.01, rel=0.1)


def test_dynamics_covariance_equals_single_shooting(params, dyn_noisy):
    # independent check of the reduced Gauss-Newton covariance: simulate from the
    # fitted initial state, differentiate by central differences in (x0, parameters)
    log, res = dyn_noisy
    names, est = res.names, res.estimate
    chans = res.info["channels"]
    idx = {"theta1": 0, "theta2": 2, "i_a": 4}
    noise = np.array([res.info["noise"][c] for c in chans])
    Y = np.vstack([log[c] for c in chans])
    V, sub = np.asarray(log["V"]), res.info["substeps"]
    x0 = np.array(res.info["x0"])

    def resid(z):
        p = param_vector(params, overrides={n: z[5 + j] for j, n in enumerate(names)})
        X = simulate_open_loop(p, V, log.dt, x0=z[:5], substeps=sub)
        return ((X[:, [idx[c] for c in chans]].T - Y) / noise[:, None]).ravel()

    z0 = np.concatenate([x0, [est[n] for n in names]])
    r0 = resid(z0)
    h = np.concatenate([np.full(5, 1e-6), [1e-6 * abs(est[n]) for n in names]])
    J = np.column_stack([(resid(z0 + h[k] * e) - resid(z0 - h[k] * e)) / (2 * h[k])
                         for k, e in enumerate(np.eye(len(z0)))])
    s2 = float(r0 @ r0) / (len(r0) - len(z0))
    cov = s2 * np.linalg.inv(J.T @ J)[5:, 5:]
    np.testing.assert_allclose(res.covariance, cov, rtol=2e-3, atol=0)
    assert res.sigma ** 2 == pytest.approx(s2, rel=1e-6)


def test_dynamics_refuses_what_the_log_cannot_separate(params):
    log = _log(_prbs_cols(params, N=301, substeps=3, current=False))
    with pytest.raises(LogError, match="does not determine .*m_L.*g|does not determine .*g.*m_L"):
        fit_dynamics(log, params, ["m_L", "g"])


def test_dynamics_refuses_bad_requests(params):
    cols = _prbs_cols(params, N=101, substeps=3, current=False)
    with pytest.raises(ParameterError, match="S_f cannot be determined by a dynamics fit"):
        fit_dynamics(_log(cols), params, ["J", "S_f"])
    with pytest.raises(LogError, match="evenly sampled"):
        fit_dynamics(_log(cols, uniform=False), params, ["J"])
    with pytest.raises(LogError, match="fewer than 2 shooting intervals"):
        fit_dynamics(_log({k: v[:15] for k, v in cols.items()}), params, ["J"])
    assert "J" in dynamics_parameters() and "S_f" not in dynamics_parameters()


def test_infer_kind():
    assert infer_kind(["beta", "A", "B", "C"]) == "friction"
    assert infer_kind(["beta", "F_Va"]) == "friction"
    assert infer_kind(["F_Va"]) == "dynamics"
    assert infer_kind(["a1", "a3_pos"]) == "spring"
    assert infer_kind(["J", "a1"]) == "dynamics"


# ---------------------------------------------------------------------------
# the new parameter file
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def friction_result(params):
    log = _log(_steady_sweep(params), require=("time", "V", "theta2"), uniform=False)
    res = fit_friction(log, params, ["beta", "A", "B", "C", "F_Va"], friction="vibration")
    # give it standard errors of a realistic size (the sweep is noise-free)
    se = {k: 1e-3 * abs(v) for k, v in res.estimate.items()}
    return dataclasses.replace(res, stderr=se, derived_stderr={"S_f": 1e-3, "C_f": 1e-3},
                               log_sha256="ab" * 32, log_source="sweep.csv")


def test_written_file_loads_and_carries_estimates(params, friction_result, tmp_path):
    out = write_params(MODEL, friction_result, tmp_path / "new.toml", date="2025-01-01T00:00:00Z")
    new = load_params(out)
    fs = new.friction["vibration"]
    for k in ("beta", "A", "B", "C"):
        q = getattr(fs, k)
        assert q.nominal == friction_result.estimate[k]
        assert not q.assumed
        assert q.hi - q.nominal == pytest.approx(2 * friction_result.stderr[k], rel=1e-2)
    assert fs.static.nominal == friction_result.derived["S_f"]
    assert fs.kinetic.nominal == friction_result.derived["C_f"]
    assert new.motor.viscous.nominal == friction_result.estimate["F_Va"]
    # everything else is unchanged
    changed = {f"friction.vibration.{k}" for k in ("beta", "A", "B", "C", "static", "kinetic")}
    changed.add("motor.viscous")
    for key, q in params.quantities().items():
        if key not in changed:
            assert new.quantities()[key] == q, key
    text = out.read_text()
    assert "sha256 " + "ab" * 32 in text and "2025-01-01T00:00:00Z" in text
    assert f"sha256 {params.sha256}" in text
    assert "friction (friction set vibration) of beta, A, B, C, F_Va" in text
    assert str(MODEL.parent) not in text and str(tmp_path) not in text  # no machine paths
    doc = tomllib.loads(text)
    assert "identified (friction fit of sweep.csv" in doc["friction"]["vibration"]["beta"]["note"]


def test_write_refuses_overwrite_and_writes_nothing_on_failure(friction_result, tmp_path):
    out = tmp_path / "new.toml"
    out.write_text("keep me")
    with pytest.raises(OutputExistsError, match="refusing to overwrite"):
        write_params(MODEL, friction_result, out)
    assert out.read_text() == "keep me"
    write_params(MODEL, friction_result, out, force=True)
    assert load_params(out).friction["vibration"].beta.nominal == friction_result.estimate["beta"]
    # a positive parameter whose 2-sigma interval reaches zero cannot be written
    bad = dataclasses.replace(friction_result,
                              stderr={**friction_result.stderr, "C": friction_result.estimate["C"]})
    out2 = tmp_path / "bad.toml"
    with pytest.raises(ParameterError, match="friction.vibration.C .*too poorly"):
        write_params(MODEL, bad, out2, plot=tmp_path / "bad.png")
    assert not out2.exists() and not (tmp_path / "bad.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.toml"]  # no temp files left


def test_written_file_keeps_the_model_files_comments_and_layout(friction_result, tmp_path):
    out = write_params(MODEL, friction_result, tmp_path / "new.toml", date="2025-01-01T00:00:00Z")
    model, new = MODEL.read_text().splitlines(), out.read_text().splitlines()
    body = new[new.index("# " + "-" * 60) + 1:]  # below the provenance comment
    assert len(body) == len(model)
    replaced = {("vibration", k) for k in ("beta", "A", "B", "C", "static", "kinetic")}
    replaced.add(("motor", "viscous"))
    section = ""
    for old, line in zip(model, body):
        if old.startswith("["):
            section = old.strip("[]").split(".")[-1]
        key = old.split("=")[0].strip()
        if (section, key) in replaced:
            assert line.startswith(f"{key} = {{ value = ") and "note = " in line
            if "#" in old:  # the comment after the value stays, where it was
                assert line.endswith(old[old.index("}") + 1:])
        else:
            assert line == old


def test_suspect_estimates_are_flagged_and_refused(params, friction_result, tmp_path):
    beta = friction_result.estimate["beta"]
    off = dataclasses.replace(friction_result,
                              estimate={**friction_result.estimate, "beta": 20 * beta})
    prior = params.friction["vibration"].beta.nominal
    got = suspect_changes(params, off)
    assert got == {"beta": (prior, 20 * beta)}
    assert suspect_changes(params, friction_result) == {}
    small = dataclasses.replace(friction_result, estimate={**friction_result.estimate,
                                                           "F_Va": 0.05 * params.motor.viscous.nominal})
    assert set(suspect_changes(params, small)) == {"F_Va"}  # ten times too small counts too
    out = tmp_path / "new.toml"
    with pytest.raises(SuspectEstimateError, match=rf"beta = {20 * beta:.6g} N m, .* this file's "
                                                   rf"{prior:.6g}.*nothing written") as exc:
        write_params(MODEL, off, out, plot=tmp_path / "fit.png")
    assert exc.value.exit_code == 2 and set(exc.value.changes) == {"beta"}
    assert list(tmp_path.iterdir()) == []
    write_params(MODEL, off, out, force=True)
    assert load_params(out).friction["vibration"].beta.nominal == 20 * beta


def test_write_params_refuses_to_overwrite_the_model(friction_result, tmp_path):
    model = tmp_path / "model.toml"
    model.write_bytes(MODEL.read_bytes())
    with pytest.raises(OutputError, match="would overwrite the input file"):
        write_params(model, friction_result, tmp_path / "." / "model.toml")
    assert model.read_bytes() == MODEL.read_bytes()


@pytest.mark.parametrize("kind, scale, match", [
    ("spring", ("theta2", 1e300), "spring fit overflows on this log's values"),
    ("friction", ("theta2", 1e300), "friction fit overflows on this log's values"),
    ("friction", ("V", 1e3), "V reaches .* more than 10 times the drive's voltage limit"),
    ("dynamics", ("theta1", 1e300), "dynamics fit overflows on this log's values"),
    ("dynamics", ("i_a", 1e3), "i_a reaches .* more than 10 times the motor's current limit"),
])
def test_absurd_values_are_log_errors(params, kind, scale, match):
    col, factor = scale
    if kind == "spring":
        cols, fn = _spring_cols(np.random.default_rng(1)), fit_spring
        kw = dict(require=("time",), uniform=False)
    elif kind == "friction":
        cols, fn = _steady_sweep(params), fit_friction
        kw = dict(require=("time", "V", "theta2"), uniform=False)
    else:
        cols, fn, kw = _prbs_cols(params, N=101, substeps=3), fit_dynamics, {}
    cols = {**cols, col: cols[col] * factor}
    with pytest.raises(LogError, match=match):
        fn(_log(cols, **kw), params)


def test_motor_side_file_is_converted_back(params, tmp_path):
    text = MODEL.read_text()
    start, end = text.index("[motor]"), text.index("[drive]")
    motor = ("[motor]\nreferred = \"motor\"\n"
             "resistance = { value = 9.0, unit = \"ohm\", tol = 0.04 }\n"
             "inductance = { value = 0.1, unit = \"H\", tol = 0.05 }\n"
             "torque_constant = { value = 36.6667, unit = \"mN m/A\", tol = 0.03 }\n"
             "backemf_constant = { value = 56.2, unit = \"mV s/rad\", tol = 0.03 }\n"
             "rotor_inertia = { value = 2.0e-4, unit = \"kg m^2\", tol = 0.03 }\n"
             "gear_inertia = { value = 0.15, unit = \"kg m^2\" }\n"
             "gear_ratio = { value = 100.0, unit = \"1\" }\n"
             "gear_efficiency = { value = 0.9, unit = \"1\" }\n"
             "viscous = { value = 1.43e-4, unit = \"N m s/rad\" }\n"
             "current_max = { value = 4.0, unit = \"A\" }\n"
             "voltage_rated = { value = 36.0, unit = \"V\" }\n\n")
    side = text[:start] + motor + text[end:]
    res = FitResult(kind="dynamics", names=("J", "K_m", "F_Va"),
                    estimate={"J": 2.2, "K_m": 3.4, "F_Va": 1.5},
                    stderr={"J": 0.002, "K_m": 0.01, "F_Va": 0.003},
                    start={"J": 2.15, "K_m": 3.3, "F_Va": 1.43}, covariance=np.eye(3),
                    units={}, derived={}, derived_stderr={}, sigma=1.0, residual_unit="1",
                    n_data=100, dof=90, friction_set="no_vibration", log_source="x.csv",
                    log_sha256="0" * 64)
    new_text = render_params(side, res, model_name="side.toml")
    (tmp_path / "side_new.toml").write_text(new_text)
    new = load_params(tmp_path / "side_new.toml")
    assert new.motor.inertia.nominal == pytest.approx(2.2, rel=1e-12)
    assert new.motor.torque_constant.nominal == pytest.approx(3.4, rel=1e-12)
    assert new.motor.viscous.nominal == pytest.approx(1.5, rel=1e-12)
    assert 'rotor_inertia = { value = 0.000205' in new_text  # (2.2 - 0.15)/100^2


def test_an_identified_torque_constant_keeps_its_tolerance_in_a_motor_side_file(tmp_path):
    """K_m at the output is fitted as a whole (N eta_g eta_m k_t): the new Quanser file writes eta_g and eta_m
    exact, so that the loaded K_m, the Monte-Carlo draws and the feed-forward's torque margin have the
    identified tolerance, not the catalogue's efficiencies again."""
    import warnings

    from fjr_opt.synthesis.tracking import torque_margin
    from fjr_opt.verify import sample_parameters

    quanser = MODEL.parent / "quanser_rotflex.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the drive above the motor's rating
        base = load_params(quanser)
    km0 = base.motor.torque_constant
    assert km0.rel_tol > 0.25  # the catalogue stack: k_t, eta_g, eta_m
    res = FitResult(kind="dynamics", names=("K_m", "J"), estimate={"K_m": 0.30, "J": 2.7e-3},
                    stderr={"K_m": 3e-4, "J": 1e-5}, start={"K_m": km0.nominal, "J": base.motor.inertia.nominal},
                    covariance=np.eye(2), units={}, derived={}, derived_stderr={}, sigma=1.0, residual_unit="1",
                    n_data=100, dof=98, friction_set="no_vibration", log_source="prbs.csv", log_sha256="0" * 64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        text = render_params(quanser.read_text(), res, model_name="quanser_rotflex.toml")
    doc = tomllib.loads(text)
    m = doc["motor"]
    for k in ("gear_efficiency", "motor_efficiency"):
        assert "tol" not in m[k] and m[k]["value"] == tomllib.loads(quanser.read_text())["motor"][k]["value"]
        assert "folded into K_m" in m[k]["note"]
    assert "exact" not in m["resistance"].get("note", "")  # what the fit did not touch keeps its tolerance
    assert m["resistance"]["tol"] == 0.12 and m["rotor_inertia"]["tol"] == pytest.approx(2 * 1e-5 / (2.7e-3 - 5.528e-4), rel=0.01)
    (tmp_path / "q.toml").write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        new = load_params(tmp_path / "q.toml")
    km = new.motor.torque_constant
    assert km.nominal == pytest.approx(0.30, rel=1e-9)
    assert km.rel_tol == pytest.approx(2 * 3e-4 / 0.30, rel=0.01)  # +/- 2 sigma, nothing stacked on it
    draws = [d["K_m"] for d in sample_parameters(new, 100, 0) if d]
    assert max(abs(v / 0.30 - 1) for v in draws) <= km.rel_tol * (1 + 1e-9)
    assert torque_margin(new) > 1 - 3 * km.rel_tol and torque_margin(base) < 0.85
    # an exact but assumed efficiency is folded too: the identified K_m is no longer marked assumed
    src = quanser.read_text().replace('gear_efficiency = { value = 0.90, unit = "1", tol = 0.10 }',
                                      'gear_efficiency = { value = 0.90, unit = "1", assumed = true }')
    assert "assumed = true }" in src
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        text2 = render_params(src, res, model_name="quanser_rotflex.toml")
        (tmp_path / "q2.toml").write_text(text2)
        new2 = load_params(tmp_path / "q2.toml")
    assert "assumed" not in tomllib.loads(text2)["motor"]["gear_efficiency"] and not new2.motor.torque_constant.assumed


def test_a_synthetic_log_of_a_stiff_armature_chooses_its_step_or_refuses():
    """open_loop_log on the Quanser servo (L/R = 69 us, 2 ms samples): 8 RK4 steps per sample are unstable
    there, so the default takes more (a third of L/R, the fit's rule) and agrees with a finer run; an explicit
    unstable count is refused, not returned as NaN columns."""
    import warnings

    from fjr_opt.errors import SimulationError
    from fjr_opt.identify import open_loop_log, prbs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the drive above the motor's rating
        q = load_params(MODEL.parent / "quanser_rotflex.toml")
    V = prbs(301, amplitude=2.0, hold=(5, 20), rng=np.random.default_rng(0))
    auto = open_loop_log(q, V, 0.002, channels=("theta1", "theta2", "i_a"))
    fine = open_loop_log(q, V, 0.002, channels=("theta1", "theta2", "i_a"), substeps=120)
    assert np.all(np.isfinite(auto["theta1"])) and np.abs(auto["theta1"]).max() > 0.05
    assert np.abs(auto["theta1"] - fine["theta1"]).max() < 1e-6
    with pytest.raises(SimulationError, match="diverged with 8 RK4 steps"):
        open_loop_log(q, V, 0.002, substeps=8)


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------
@pytest.fixture()
def sweep_file(params, tmp_path):
    cols = _steady_sweep(params)
    rng = np.random.default_rng(2)
    cols["theta2"] = encoder(cols["theta2"], COUNTS, noise=0.5, rng=rng)
    return write_log(tmp_path / "sweep.csv", cols, units={"theta2": "deg"})


def test_cli_identify_writes_loads_and_refuses_overwrite(sweep_file, tmp_path, capsys):
    out, png = tmp_path / "new.toml", tmp_path / "fit.png"
    argv = ["identify", str(sweep_file), "--model", str(MODEL), "--fit", "beta,A,B,C",
            "-o", str(out), "--plot", str(png)]
    assert main(argv) == 0
    got = capsys.readouterr().out
    assert f"friction fit of {sweep_file}" in got and "S_f (2.9)" in got and f"wrote {out}" in got
    new = load_params(out)
    assert new.friction["no_vibration"].beta.nominal == pytest.approx(TRUTH_FRICTION["beta"],
                                                                      rel=0.02)
    assert "identified (friction fit of sweep.csv" in out.read_text()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    before = out.read_bytes()
    assert main(argv) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main(argv + ["--force"]) == 0


def _nan_at_row_500(text: str) -> str:
    lines = text.splitlines()
    lines[500] = ",".join(lines[500].split(",")[:-1] + ["nan"])
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("edit, fit, match", [
    (lambda t: t.replace("theta2[deg]", "theta2[V]"), "beta,A,B,C", "not a unit of angle"),
    (_nan_at_row_500, "beta,A,B,C", "column theta2: nan (NaN"),
    (lambda t: t, "beta,bogus", "unknown parameter"),
    (lambda t: t, "J,F_Va", "missing column"),
])
def test_cli_bad_input_exit_2_writes_nothing(sweep_file, tmp_path, capsys, edit, fit, match):
    bad = tmp_path / "bad.csv"
    bad.write_text(edit(sweep_file.read_text()))
    out, png = tmp_path / "new.toml", tmp_path / "fit.png"
    rc = main(["identify", str(bad), "--model", str(MODEL), "--fit", fit, "-o", str(out),
               "--plot", str(png)])
    assert rc == 2
    assert match in " ".join(capsys.readouterr().err.split())  # the message is wrapped
    assert not out.exists() and not png.exists()


def test_cli_missing_model_exit_2(sweep_file, tmp_path, capsys):
    rc = main(["identify", str(sweep_file), "--model", str(tmp_path / "none.toml"),
               "--fit", "beta", "-o", str(tmp_path / "n.toml")])
    assert rc == 2 and "no such parameter file" in " ".join(capsys.readouterr().err.split())
    assert not (tmp_path / "n.toml").exists()


# ---------------------------------------------------------------------------
# the study, quick mode
# ---------------------------------------------------------------------------
def test_identify_demo_quick(tmp_path, capsys):
    import importlib.util

    path = MODEL.parents[1] / "studies" / "identify_demo.py"
    spec = importlib.util.spec_from_file_location("identify_demo", path)
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)
    demo.FIGURES = tmp_path / "figures"  # keep the repository's figures/ out of tests
    assert demo.main(["--quick", "--keep", str(tmp_path / "work")]) == 0
    out = capsys.readouterr().out
    for kind in ("friction", "spring", "dynamics"):
        assert (tmp_path / "figures" / f"identify_{kind}.png").stat().st_size > 10_000
        assert f"{kind} fit of {kind}.csv" in out
    assert load_params(tmp_path / "work" / "identified_3_dynamics.toml").motor.inertia.nominal \
        == pytest.approx(TRUTH_DYN["J"], rel=0.01)
    assert str(tmp_path) not in out and str(MODEL.parent) not in out  # no machine paths
