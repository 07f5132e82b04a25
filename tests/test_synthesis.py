"""Certified PDC synthesis on the paper's robot (issue 3)."""

from __future__ import annotations

import math
import numpy as np
import pytest
import scipy.linalg

from fjr_opt.errors import InfeasibleError, ModelError
from fjr_opt.fuzzy import vertex_jacobians, build_ts, region_from_params
from fjr_opt.plant import equilibrium, param_dict, param_vector
from fjr_opt.robust import lumped_values, synthetic_parameters
from fjr_opt.synthesis import (
    PAPER_STEPS,
    DesignSpec,
    DesignSpecError,
    design_vertices,
    feedforward_table,
    synthesize,
    synthesize_payload_bands,
)

DEG = math.pi / 180


@pytest.fixture(scope="module")
def default(params):
    return synthesize(params, DesignSpec(law="setpoint", conditions="wtg"))


# ---------------------------------------------------------------------------
# the paper's robot
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("cond", ["wtg", "tuan", "liu-zhang"])
def test_each_condition_set_is_feasible_for_a_modest_decay_rate_under_24_V(params, cond):
    g = synthesize(params, DesignSpec(law="setpoint", conditions=cond, decay=0.1))
    assert g.decay_rate == 0.1
    assert g.report.ok and g.certificate.conditions == cond
    # the voltage bound holds with the feed-forward: |V* | + max |K e| <= 24 V
    b = g.solver["budget"]
    assert b["v_max"] == 24.0 and b["mu"] == pytest.approx(24.0 - b["v_ff_max"] - 2.0)
    Pinv = np.linalg.inv(g.P)
    for K in g.K:
        assert math.sqrt(K @ Pinv @ K) <= b["mu"] * (1 + 1e-9)
    assert g.K.shape == (4, 5) and len(g.vertices.vertices) == 8


def test_default_design_maximises_the_decay_rate(default, params):
    g = default
    assert 0.12 < g.decay_rate < 0.5
    assert g.report.ok and g.report.grid_points >= 21 ** 3
    # a 10 % larger decay rate is not certifiable (the search found the edge)
    with pytest.raises(InfeasibleError, match="largest certifiable decay rate is"):
        synthesize(params, DesignSpec(law="setpoint", conditions="wtg", decay=1.1 * g.decay_rate))
    # the declared step lies inside the ellipsoid, its mirror too
    e0 = g.certificate.initial_errors[0]
    assert e0 @ g.P @ e0 <= 1 and np.allclose(e0[[0, 2]], [-45 * DEG, -equilibrium(params, 45 * DEG).theta2])
    # the setpoint range covers the steps; gravity uses the file's region |theta1| <= 150 deg; the
    # file's |phi| <= 30 deg has no certificate, so the spring region is widened to 60 deg, and the
    # gain set says why
    assert g.region.setpoints == (-45 * DEG, 45 * DEG)
    assert g.region.theta_max == pytest.approx(params.design.theta_max.nominal) == pytest.approx(150 * DEG)
    assert g.region.phi_max == pytest.approx(60 * DEG)
    assert len(g.region_notes) == 1 and "instead of the file's 30 deg" in g.region_notes[0]
    assert g.spec.theta_max is None and g.spec.phi_max is None


def test_gains_come_with_everything_the_law_needs(default):
    g = default
    assert [dict(r) for r in g.rules] == [
        {"gravity": a, "spring": b} for a in ("min", "max") for b in ("min", "max")]
    h = g.memberships({"gravity": 0.5, "spring": 3.3})
    assert h.shape == (4,) and h.sum() == pytest.approx(1.0) and np.all(h >= 0)
    assert {pr.name: pr.scheduled for pr in g.premises} == {"gravity": True, "spring": True, "friction": False}
    assert g.lab["voltage_limit"] == 24.0 and g.lab["sample_time"] == pytest.approx(0.01)


def test_paper_steps_are_not_certifiable_and_the_error_says_how_far(params):
    with pytest.raises(InfeasibleError, match=r"no certificate exists even at decay rate 0.*scaled by") as ei:
        synthesize(params, DesignSpec(law="setpoint", conditions="wtg", steps=PAPER_STEPS))
    d = ei.value.distance
    assert 0 < d["step_fraction"] < 1
    assert d["feasible_without"] == []


def test_an_impossible_voltage_bound_is_infeasible_with_its_distance(params):
    with pytest.raises(InfeasibleError, match=r"feasible without the voltage bound.*V_max >= ") as ei:
        synthesize(params, DesignSpec(law="setpoint", conditions="wtg", decay=0.1, v_max=4.5))
    d = ei.value.distance
    assert "input_bound" in d["feasible_without"] and d["v_max_needed"] > 4.5


def test_gains_carry_the_problem_that_produced_them(default):
    from dataclasses import FrozenInstanceError

    from fjr_opt.gainfile import gains_to_dict
    from fjr_opt.synthesis.problem import Prepared

    g = default
    prep = g.problem
    assert isinstance(prep, Prepared) and prep.vs is g.vertices
    np.testing.assert_array_equal(np.array(prep.e0), g.certificate.initial_errors)
    np.testing.assert_array_equal(prep.data.S, g.certificate.scaling)
    assert prep.budget.to_dict() == g.solver["budget"] and prep.data.mu == g.certificate.input_bound
    if g.integrator_preset:  # the second pass declared the preset steps as initial errors
        assert not prep.spec.integrator_preset and len(prep.spec.initial_errors) == len(g.spec.steps)
    with pytest.raises(FrozenInstanceError):
        prep.spec = g.spec
    assert "problem" not in gains_to_dict(g) and "problem" not in repr(g)


def test_every_lmi_of_the_problem_has_a_kind(default):
    from fjr_opt.synthesis.problem import Problem

    prob = Problem(default.problem.vs, default.problem.data)
    kinds = [l.kind for l in prob.lmis]
    assert set(kinds) == {"X", "condition", "contains", "input", "current", "region"}
    assert [(l.name, l.size) for l in prob.lmis] == list(default.lmis)
    assert all(l.name.startswith("|K") for l in prob.lmis if l.kind == "input")


@pytest.mark.parametrize("cost", [False, True])
def test_one_upsilon_serves_the_cvxpy_problem_and_the_numpy_polish(default, cost):
    import cvxpy as cp

    from fjr_opt.synthesis.problem import cost_factor, upsilon

    vs = default.vertices
    n = vs.A.shape[1]
    qh = cost_factor(np.array([1.0, 0.0, 2.0, 0.0, 3.0])) if cost else None
    X, M, gamma = cp.Variable((n, n), symmetric=True), cp.Variable((1, n)), cp.Variable()
    alpha = cp.Parameter(nonneg=True)
    rng = np.random.default_rng(7)
    Xv = rng.normal(size=(n, n))
    Xv = Xv + Xv.T
    Mv = rng.normal(size=(1, n))
    X.value, M.value, gamma.value, alpha.value = Xv, Mv, 1.7, 0.3
    for v in (0, len(vs.vertices) - 1):
        expr = upsilon(vs.A[v], vs.B[v], X, M, alpha, qh=qh, r=0.01, gamma=gamma)
        num = upsilon(vs.A[v], vs.B[v], Xv, Mv, 0.3, qh=qh, r=0.01, gamma=1.7)
        assert isinstance(expr, cp.Expression) and isinstance(num, np.ndarray)
        assert num.shape == ((n + 3 + 1,) * 2 if cost else (n, n))
        np.testing.assert_allclose(expr.value, num, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(num, num.T)
        Z = vs.A[v] @ Xv - vs.B[v] @ Mv
        np.testing.assert_allclose(num[:n, :n], Z + Z.T + 0.6 * Xv, rtol=1e-12, atol=1e-12)
        if cost:  # the border: X Q^1/2, sqrt(r) M^T and -gamma on the diagonal
            np.testing.assert_allclose(num[:n, n:n + 3], Xv[:, [0, 2, 4]] * np.sqrt([1.0, 2.0, 3.0]))
            np.testing.assert_allclose(num[:n, -1], 0.1 * Mv.ravel())
            np.testing.assert_allclose(np.diag(num)[n:], -1.7)


# ---------------------------------------------------------------------------
# known answer: one rule = LQR
# ---------------------------------------------------------------------------
def test_one_rule_guaranteed_cost_is_the_riccati_value(params):
    ts = build_ts(params, region_from_params(params, setpoint=30 * DEG), premises=())
    assert ts.n_rules == 1
    A, B = ts.A[0], ts.B[0]
    q, r = (1.0, 0.5, 1.0, 0.5, 2.0), 0.1
    x0 = np.array([-0.5, 0.0, -0.6, 0.0, 0.0])
    g = synthesize(ts, DesignSpec(law="setpoint", decay=0.0, steps=(), initial_errors=(tuple(x0),), input_bound=False,
                                  current_bound=False, region_bound=False, q=q, r=r, margin=1e-7))
    P = scipy.linalg.solve_continuous_are(A, B, np.diag(q), np.array([[r]]))
    assert g.gamma == pytest.approx(float(x0 @ P @ x0), rel=1e-5)
    np.testing.assert_allclose(g.K[0], (B.T @ P / r).ravel(), rtol=2e-3, atol=2e-3)
    assert g.report.ok


def test_q6_weights_the_integral_action(params):
    ks = []
    for q6 in (0.1, 10.0):
        g = synthesize(params, DesignSpec(law="setpoint", conditions="wtg", decay=0.1, q=(1, 0, 0, 0, q6)))
        assert g.gamma is not None and g.gamma > 0 and g.report.ok
        ks.append(np.abs(g.K[:, 4]).mean())
    assert ks[1] > 1.5 * ks[0]


# ---------------------------------------------------------------------------
# vertex sets
# ---------------------------------------------------------------------------
def test_vertex_set_reproduces_the_ts_model_when_nothing_is_widened(params):
    region = region_from_params(params, theta_max=100 * DEG, setpoint_range=45 * DEG, phi_max=30 * DEG)
    ts = build_ts(params, region)
    vs, info = design_vertices(ts, DesignSpec(law="setpoint", friction_sector="region"))
    assert [dict(v) for v in vs.vertices] == [dict(v) for v in ts.vertices]
    np.testing.assert_allclose(vs.A, ts.A, rtol=0, atol=1e-12)
    np.testing.assert_allclose(vs.B, ts.B, rtol=0, atol=1e-12)
    names = [c[0] for c in info["constraints"]]
    assert any("spring" in n for n in names) and any("gravity" in n for n in names)
    assert any("friction" in n for n in names)
    # widened: global friction sector and, at 180 deg, the global gravity sector
    ts180 = build_ts(params, region_from_params(params, theta_max=math.pi, setpoint_range=45 * DEG))
    vs2, info2 = design_vertices(ts180, DesignSpec(law="setpoint"))
    pr = {p.name: (p.min, p.max) for p in vs2.premises}
    assert pr["gravity"] == (-1.0, 1.0) and pr["friction"][0] == 0.0
    assert [c[0] for c in info2["constraints"]] == ["spring |theta2 - theta1| <= phi_max"]


def test_lumped_coefficients_determine_the_vertex_matrices(params):
    fn = vertex_jacobians()
    rng = np.random.default_rng(3)
    base = param_vector(params)
    for _ in range(5):
        p = base * rng.uniform(0.7, 1.3, base.size)
        c = {k: float(v) for k, v in lumped_values(param_dict(p)).items()}
        ps = synthetic_parameters(c, p)
        for q in ([0.3, 3.2, 1.0], [-1.0, 2.5, 0.0]):
            A1, B1 = fn(q, p, np.zeros(5), 0.0)
            A2, B2 = fn(q, ps, np.zeros(5), 0.0)
            np.testing.assert_allclose(np.array(A1), np.array(A2), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(np.array(B1), np.array(B2), rtol=1e-12, atol=1e-12)


def test_payload_scheduled_bands_are_each_certified(params):
    sets = synthesize_payload_bands(params, DesignSpec(law="setpoint", conditions="wtg", decay=0.05), bands=2,
                                    payload=(0.08, 0.12))
    assert [g.spec.payload for g in sets] == [(0.08, 0.1), (0.1, 0.12)]
    for g in sets:
        assert g.report.ok and g.decay_rate == 0.05
        names = [u.name for u in g.vertices.uncertain]
        assert names == ["G/I1", "1/I1"]  # only the payload varies
        assert len(g.vertices.vertices) == 2 * 2 * 2 * 4  # gravity x spring x friction x corners
        assert [p.name for p in g.premises if p.scheduled] == ["gravity"]  # spring made robust
        assert g.model["parameters"]["m_P"] == pytest.approx(sum(g.spec.payload) / 2)


def test_robust_over_the_tolerances_is_reported_infeasible_for_45_deg(params):
    with pytest.raises(InfeasibleError, match="scaled by"):
        synthesize(params, DesignSpec(law="setpoint", conditions="wtg", robust=True, payload=(0.09, 0.11), decay=0.0))


# ---------------------------------------------------------------------------
# feed-forward and spec validation
# ---------------------------------------------------------------------------
def test_feedforward_interpolation_is_within_a_tenth_of_a_millivolt(params):
    p = param_vector(params)
    ff = feedforward_table(p, (-150 * DEG, 150 * DEG))
    assert np.all(np.diff(ff.theta_d) <= 0.5 * DEG + 1e-12)
    mids = 0.5 * (ff.theta_d[1:] + ff.theta_d[:-1])
    worst = max(abs(ff.at(float(t))["V"] - equilibrium(p, float(t)).V) for t in mids)
    assert worst < 1e-4


@pytest.mark.parametrize("kw, match", [
    ({"conditions": "lmi"}, "conditions must be one of"),
    ({"decay": -1.0}, "decay must be"),
    ({"decay": "fast"}, "decay must be"),
    ({"q": (1.0, 2.0)}, "q must be 5 non-negative weights"),
    ({"steps": (4.0,)}, "within \\+-180 deg"),
    ({"theta_max": 4.0}, "at most 180 deg"),
    ({"solver": "mosek9"}, "solver must be one of"),
    ({"payload": (0.2, 0.1)}, "payload must be"),
])
def test_bad_specs_are_refused(kw, match):
    with pytest.raises(DesignSpecError, match=match):
        DesignSpec(**kw)


def test_spec_round_trips_through_a_dict():
    s = DesignSpec(law="setpoint", conditions="tuan", decay=0.2, q=(1, 0, 0, 0, 5), payload=(0.0, 0.1),
                   initial_errors=((0.1, 0, 0, 0, 0),))
    assert DesignSpec.from_dict(s.to_dict()) == s
    with pytest.raises(DesignSpecError, match="unknown field"):
        DesignSpec.from_dict({"bogus": 1})


def test_region_without_room_is_refused(params):
    with pytest.raises(DesignSpecError, match="outside theta_max"):
        synthesize(params, DesignSpec(law="setpoint", theta_max=30 * DEG))
    ts30 = build_ts(params, region_from_params(params, setpoint=30 * DEG), premises=())
    with pytest.raises(DesignSpecError, match="outside the TS model's setpoint range"):
        synthesize(ts30, DesignSpec(law="setpoint", v_max=24.0))
    ts = build_ts(params, region_from_params(params, theta_max=45 * DEG, setpoint_range=45 * DEG))
    with pytest.raises(ModelError, match="no room for an ellipsoid"):
        synthesize(ts, DesignSpec(law="setpoint", friction_sector="region", v_max=24.0))


# ---------------------------------------------------------------------------
# saturation-aware certificate (Hu, Lin & Chen 2002)
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def hu_lin(params):
    return synthesize(params, DesignSpec(law="setpoint", conditions="wtg", saturation="hu-lin"))


def test_hu_lin_is_certified_and_bounds_h_not_k(hu_lin, default):
    g = hu_lin
    assert g.report.ok and g.spec.saturation == "hu-lin"
    sat = g.certificate.saturation
    assert sat["method"] == "hu-lin" and sat["branches"] == ["K", "H"]
    H = np.array(sat["H"])
    assert H.shape == g.K.shape
    mu = g.solver["budget"]["mu"]
    assert sat["level"] == pytest.approx(mu)
    Pinv = np.linalg.inv(g.P)
    for h in H:
        assert math.sqrt(h @ Pinv @ h) <= mu * (1 + 1e-9)
    assert any(n.startswith("Y11<0 [H-branch") for n, _ in g.lmis)
    assert any(n.startswith("|H1 e|") for n, _ in g.lmis) and not any(n.startswith("|K1 e|") for n, _ in g.lmis)


def test_hu_lin_cannot_raise_the_uniform_decay_rate(hu_lin, default):
    # Measured and proved: the H-branch LMIs with |H e| <= mu ARE the ellipsoidal
    # ("none") problem with H for K, so alpha(hu-lin) <= alpha(none); N = M gives >=.
    # Equal to within the search tolerance (2 %); the gain of hu-lin is freedom in K.
    tol = hu_lin.spec.decay_tol
    assert hu_lin.decay_rate == pytest.approx(default.decay_rate, rel=2 * tol)


def test_hu_lin_refuses_a_spec_without_the_voltage_bound():
    with pytest.raises(DesignSpecError, match="needs the voltage bound"):
        DesignSpec(law="setpoint", saturation="hu-lin", input_bound=False)
    with pytest.raises(DesignSpecError, match="saturation must be one of"):
        DesignSpec(law="setpoint", saturation="clip")


def test_spec_dict_omits_the_default_saturation():
    assert "saturation" not in DesignSpec(law="setpoint").to_dict()
    s = DesignSpec(law="setpoint", saturation="hu-lin")
    assert s.to_dict()["saturation"] == "hu-lin" and DesignSpec.from_dict(s.to_dict()) == s


def test_clip_lies_between_k_e_and_h_e_in_the_ellipsoid(hu_lin):
    """Known answer / lemma: the real drive clip (levels >= mu on both sides of V* + d) of
    u = -sum h K e lies between u and v = -sum h H e whenever |v| <= mu."""
    g = hu_lin
    rng = np.random.default_rng(11)
    mu = g.certificate.saturation["level"]
    H = np.array(g.certificate.saturation["H"])
    L = np.linalg.cholesky(np.linalg.inv(g.P))       # e = L z, |z| <= 1  <=>  e^T P e <= 1
    n_sat = 0
    for _ in range(4000):
        z = rng.normal(size=5)
        z *= rng.uniform() ** 0.2 / np.linalg.norm(z)
        e = L @ z
        h = rng.dirichlet(np.ones(4))
        # the lemma holds for any u; scale the PDC term up so the clip is exercised
        u, v = -rng.uniform(1.0, 4.0) * (h @ g.K) @ e, -(h @ H) @ e
        assert abs(v) <= mu * (1 + 1e-9)
        c = rng.uniform(-1, 1) * (24.0 - mu)         # offset V* + d, |c| <= v_ff_max + dither
        lo, hi = -24.0 - c, 24.0 - c
        assert lo <= -mu + 1e-12 and hi >= mu - 1e-12
        s = min(max(u, lo), hi)
        n_sat += s != u
        assert min(u, v) - 1e-12 <= s <= max(u, v) + 1e-12
    assert n_sat > 200  # the clip acted often enough for the test to mean something
    # and it fails for a v outside [-mu, mu] (the test can fail): u = 30, v = 25 > hi = 24
    assert not (min(30.0, 25.0) <= min(max(30.0, -24.0), 24.0) <= max(30.0, 25.0))


# ---------------------------------------------------------------------------
# integrator preset
# ---------------------------------------------------------------------------
def test_integrator_preset_is_certified_and_removes_the_overshoot(params):
    import math as _m

    from fjr_opt.gainfile import gains_to_dict
    from fjr_opt.plant import equilibrium as _eq
    from fjr_opt.simulate import Scenario, simulate
    from fjr_opt.synthesis import preset_gain_of

    g = synthesize(params, DesignSpec(law="setpoint"))
    assert g.spec.integrator_preset and g.integrator_preset > 0
    c = g.integrator_preset
    assert c <= preset_gain_of(g) + 1e-9                 # the file's c never exceeds the fixed point
    P = np.asarray(g.P)
    for s in g.spec.steps:
        e0 = np.array([-s, 0.0, -_eq(g.vertices.p, s).theta2, 0.0, -c * s])
        assert e0 @ P @ e0 <= 1.0 + 1e-9                 # the preset initial error is certified
    d = gains_to_dict(g)
    assert d["integrator_preset"]["gain"] == c
    off = synthesize(params, DesignSpec(law="setpoint", integrator_preset=False))
    assert off.integrator_preset == 0.0 and "integrator_preset" not in gains_to_dict(off)
    sc = Scenario(setpoint=_m.radians(45), duration=20.0, dither=True)
    with_preset = simulate(params, d, sc).metrics
    without = simulate(params, gains_to_dict(off), sc).metrics
    assert without.overshoot > 15.0
    assert with_preset.overshoot < 5.0 and with_preset.settling_time < without.settling_time
