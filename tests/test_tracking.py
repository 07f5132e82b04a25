"""The tracking design (DESIGN §8): reference, feed-forward, error-dynamics LMIs, certificate claims.

Known answers, not regression numbers: the reference's derivatives against
CasADi's automatic differentiation, the feed-forward against the models it
inverts, the one-rule error vertex against the Jacobian linearisation, a
decay rate that is known in closed form, and forged claims refused.
"""

from __future__ import annotations

import copy
import math
import tomllib

import casadi as ca
import numpy as np
import pytest

from fjr_opt.certificate import check_document
from fjr_opt.design import DesignSpec, VertexSet
from fjr_opt.errors import CertificateError
from fjr_opt.flatness import inverse
from fjr_opt.fuzzy import Region
from fjr_opt.params import params_from_dict
from fjr_opt.plant import PARAM_NAMES, design_rhs, full_model, param_dict, param_vector
from fjr_opt.reference import MoveTable, family_peaks, profile
from fjr_opt.synthesis.problem import ProblemData, Problem
from fjr_opt.synthesis.search import find
from fjr_opt.synthesis.tracking import synthesize_tracking

DEG = math.pi / 180.0


# ---------------------------------------------------------------------------
# the reference
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("theta_a, delta, T_a, T_c", [(0.0, 150 * DEG, 0.9, 2.6), (0.4, -1.1, 0.35, 0.2),
                                                      (-2.0, 0.05, 0.2, 1e-3)])
def test_reference_derivatives_equal_casadi_ad(theta_a, delta, T_a, T_c):
    t = ca.SX.sym("t")
    sym = profile(t, theta_a, delta, T_a, T_c)
    ad = [sym[0]]
    for _ in range(5):
        ad.append(ca.jacobian(ad[-1], t))
    f_ad = ca.Function("ad", [t], ad)
    ts = np.concatenate([np.linspace(-0.1, T_a + T_c + 0.1, 97), [T_a, T_c, T_a + T_c, 0.5 * (T_a + T_c)]])
    num = profile(ts, theta_a, delta, T_a, T_c)
    for k in range(6):
        want = np.array([float(f_ad(x)[k]) for x in ts])
        scale = max(1.0, float(np.max(np.abs(want))))
        assert np.max(np.abs(num[k] - want)) <= 1e-9 * scale, f"derivative {k}"
    # rest to rest: the move ends where it says, every derivative zero at both ends
    end = profile(np.array([0.0, T_a + T_c]), theta_a, delta, T_a, T_c)
    assert end[0][0] == pytest.approx(theta_a, abs=1e-12)
    assert end[0][1] == pytest.approx(theta_a + delta, abs=1e-12)
    for k in range(1, 6):
        assert np.max(np.abs(end[k])) <= 1e-9 * max(1.0, abs(delta) / T_a ** k)


# ---------------------------------------------------------------------------
# the feed-forward drives the model it inverts along the reference
# ---------------------------------------------------------------------------
def _drive(rhs_of, x0, V_of, T):
    """Integrate xdot = rhs(x, V(t)) with CVODES at tight tolerances; t is a state."""
    x = ca.SX.sym("x", len(x0))
    t = ca.SX.sym("t")
    ode = ca.vertcat(rhs_of(x, V_of(t)), 1)
    F = ca.integrator("F", "cvodes", {"x": ca.vertcat(x, t), "ode": ode},
                      0.0, np.linspace(0.0, T, 41)[1:].tolist(), {"abstol": 1e-12, "reltol": 1e-12, "max_num_steps": 1000000})
    out = np.array(F(x0=np.concatenate([x0, [0.0]]))["xf"])
    return out[: len(x0), :], np.linspace(0.0, T, 41)[1:]


@pytest.mark.parametrize("model", ["design", "full"])
def test_feed_forward_drives_the_nominal_model_along_the_reference(params, model):
    p = param_vector(params, "no_vibration")
    P = param_dict(p)
    th_a, dl, Ta, Tc = 0.2, 150 * DEG, 1.3, 2.9  # within the 18 V feed-forward budget
    T = Ta + Tc + 0.5
    ref_of = lambda t: profile(t, th_a, dl, Ta, Tc)  # noqa: E731
    V_of = lambda t: inverse(ref_of(t), ca.DM(p), model=model)["V"]  # noqa: E731
    f0 = {k: np.ravel(v) for k, v in inverse(ref_of(np.array([0.0])), p, model=model).items()}
    if model == "design":
        x0 = np.array([th_a, 0.0, float(f0["theta2"][0]), 0.0, 0.0])
        rhs = lambda x, V: design_rhs(x, V, 0.0, ca.DM(p))  # noqa: E731
    else:
        x0 = np.array([th_a, 0.0, float(f0["theta2"][0]), 0.0, float(f0["i_a"][0]), 0.0])
        fm = full_model()
        rhs = lambda x, V: fm(x, V, 0.0, 0.0, ca.DM(p))  # noqa: E731
    X, ts = _drive(rhs, x0, V_of, T)
    want = ref_of(ts)
    f = inverse(want, p, model=model)
    assert np.max(np.abs(X[0] - want[0])) <= 1e-9
    assert np.max(np.abs(X[1] - want[1])) <= 1e-8
    assert np.max(np.abs(X[2] - f["theta2"])) <= 1e-9
    assert np.max(np.abs(X[3] - f["dtheta2"])) <= 1e-8
    assert P["L"] > 0  # the full model's armature is in the loop


# ---------------------------------------------------------------------------
# the error-dynamics LMIs
# ---------------------------------------------------------------------------
def _linear_robot(doc):
    """The paper's robot made linear: no gravity, a linear spring, no friction nonlinearity, one payload."""
    d = copy.deepcopy(doc)
    d["link"]["gravity"] = {"value": 0.0, "unit": "m/s^2"}
    d["link"]["coulomb"] = {"value": 0.0, "unit": "N m"}
    m = d["link"]["payload"]["value"]
    d["link"]["payload"] = {"value": m, "min": m, "max": m, "unit": "kg"}
    for k in ("a3", "a5", "a3_pos", "a3_neg", "a5_pos", "a5_neg"):
        d["spring"][k] = {"value": 0.0, "unit": d["spring"][k]["unit"]}
    for a in ("a1_pos", "a1_neg"):
        d["spring"][a] = dict(d["spring"]["a1"])
        d["spring"][a].pop("tol", None)
    for fs in ("no_vibration", "vibration"):
        d["friction"][fs]["beta"] = {"value": 0.0, "unit": "N m"}
    return params_from_dict(d)


@pytest.fixture(scope="module")
def linear(model_path):
    return _linear_robot(tomllib.loads(model_path.read_text()))


def test_one_rule_error_vertex_is_the_jacobian_linearisation(linear):
    d = synthesize_tracking(linear, DesignSpec(law="tracking", payload_bands=2))
    for g in d.bands:
        vs = g.vertices
        # one rule: every scheduled premise is a single value (a zero-width sector); the robust
        # friction slope is 0 widened to +-1e-6 N m s/rad (a sector needs a width)
        assert len(vs.rules) == 1
        assert all(pr.max - pr.min <= 1e-12 * abs(pr.max) for pr in vs.premises if pr.scheduled)
        width = max([pr.max - pr.min for pr in vs.premises if not pr.scheduled] + [0.0])
        assert width <= 2e-6
        # the robot's own parameters at the band's payload (vs.p are the vertices' synthetic ones)
        p = np.array(d.law.parameters, dtype=float)
        p[PARAM_NAMES.index("m_P")] = g.band[0]
        tol = 1e-12 + width / param_dict(p)["J"]
        x = ca.SX.sym("x", 5)
        V = ca.SX.sym("V")
        f = design_rhs(x, V, 0.0, ca.DM(p))
        # the error dynamics of a linear model along any reference are the model's Jacobian
        Jx = ca.Function("Jx", [x, V], [ca.jacobian(f, x)])
        Jv = ca.Function("Jv", [x, V], [ca.jacobian(f, V)])
        for x0, v0 in [(np.zeros(5), 0.0), (np.array([1.0, 2.0, 1.1, 2.2, 0.3]), 5.0)]:
            for A, B in zip(vs.A, vs.B):
                assert np.max(np.abs(A - np.array(Jx(x0, v0)))) <= tol
                assert np.allclose(B, np.array(Jv(x0, v0)), rtol=1e-12, atol=1e-12)


def test_known_decay_rate_of_a_linear_example():
    """With no input (B = 0) the largest certifiable decay rate of A = diag(-1, ..., -5) is 1."""
    n = 5
    A = np.diag(-np.arange(1.0, n + 1.0))[None]
    vs = VertexSet(premises=(), uncertain=(), vertices=({},), A=A, B=np.zeros((1, n, 1)), rules=({},),
                   rule_index=(0,), group_index=(0,), region=Region(math.pi, 1.0, 10.0), p=np.zeros(len(PARAM_NAMES)))
    data = ProblemData(S=np.ones(n), e0=(), mu=None, current=None, region=(), q=None, r=0.01, margin=1e-7,
                       conditions="wtg")
    spec = DesignSpec(law="setpoint", decay="max", decay_tol=1e-3)
    full = Problem(vs, data)
    s = find(full, spec)
    assert s.decay_rate == pytest.approx(1.0, rel=2e-3)
    assert s.upper is not None and s.upper > 1.0
    # started from a guess on either side, the search lands on the same rate; a close guess saves solves
    for guess in (0.3, 0.97, 1.6):
        prob = Problem(vs, data)
        g = find(prob, spec, guess=guess)
        assert g.decay_rate == pytest.approx(1.0, rel=2e-3)
        if guess == 0.97:
            assert len(prob.solves) < len(full.solves)


# ---------------------------------------------------------------------------
# the document's claims are re-checked
# ---------------------------------------------------------------------------
def test_the_tracking_certificate_holds(tracking_doc):
    reps = check_document(tracking_doc)
    assert all(r.ok for r in reps)


@pytest.mark.parametrize("forge, match", [
    (lambda b: b["certificate"].__setitem__("P", (0.25 * np.array(b["certificate"]["P"])).tolist()),
     r"input bound: \|K1 e\| reaches .* on the ellipsoid"),
    (lambda b: b["certificate"].__setitem__("decay_rate", 2.0 * b["certificate"]["decay_rate"] + 0.5),
     r"LMI Y11<0 .*largest eigenvalue"),
    (lambda b: b.__setitem__("extent_theta1_deg", 2.0 * b["extent_theta1_deg"]), "extent_theta1_deg"),
    (lambda b: [r.__setitem__("bound", 2.0 * r["bound"]) for r in b["certificate"]["region_constraints"]],
     "tube"),
])
def test_a_forged_ellipsoid_or_decay_rate_is_refused(tracking_doc, forge, match):
    forge(tracking_doc["bands"][0])
    with pytest.raises(CertificateError, match=match):
        check_document(tracking_doc)


def test_a_faster_move_table_breaks_the_reference_budget(tracking_doc):
    tr = tracking_doc["tracking"]
    for name, pair in tr["move_tables"].items():
        for t in pair:
            t["T_a"] = [[0.8 * v for v in row] for row in t["T_a"]]
            t["T_c"] = [[0.8 * v for v in row] for row in t["T_c"]]
    with pytest.raises(CertificateError, match="reference budget"):
        check_document(tracking_doc)


def test_the_reference_budget_holds_between_the_sizing_grid(tracking_design):
    """Denser than both the sizing and the re-check grids: the 3 % margin covers what lies between."""
    law = tracking_design.law
    lo, hi = tracking_design.bands[0].region.setpoints
    r = family_peaks(law.parameters, (lo, hi), law.frictions, law.tables, law.payload_range,
                     theta_points=37, size_points=41, payload_points=4, n_time=300)
    assert r["V"] <= law.v_budget and r["i"] <= law.i_budget
    for pair in law.tables.values():
        for t in pair:
            assert isinstance(t, MoveTable) and t.checked_moves > 0 and t.v_peak <= law.v_budget


def test_the_move_tables_hold_the_certificates_denser_grid_at_another_feedback_budget(params):
    """At 4.5 V of feedback the tables sized on the synthesis' grid broke the budget on the re-check's."""
    from fjr_opt.certificate import check_reference_budget
    from fjr_opt.gainfile import gains_to_dict

    td = synthesize_tracking(params, DesignSpec(law="tracking", payload_bands=1, feedback_budget=4.5))
    rep = check_reference_budget(gains_to_dict(td), raise_on_failure=False)
    assert rep.ok, rep.failures
    assert rep.values["V_ff max"] <= 24.0 - 4.5


def _paper_variant(edit, model="ahar_lab_fjr.toml"):
    import warnings
    from pathlib import Path

    d = tomllib.loads((Path(__file__).resolve().parents[1] / "models" / model).read_text())
    edit(d)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a drive above the motor's rating
        return params_from_dict(d)


def test_a_weak_drive_gets_longer_moves_not_a_refusal(monkeypatch):
    """The paper's robot on a 12 V drive: the 169 deg moves at 0.2 kg need a cruise beyond the first 10 s."""
    import fjr_opt.reference as R
    from fjr_opt.errors import ModelError

    p12 = _paper_variant(lambda d: d["drive"]["voltage_limit"].update(value=12.0))
    p_nom = param_vector(p12, "no_vibration")
    fr = tuple(float(getattr(p12.friction["no_vibration"], k).nominal) for k in ("beta", "A", "B", "C"))
    sp, v_b, i_b = (-150 * DEG, 150 * DEG), 8.73, 3.45
    (table,) = R.size_moves(p_nom, sp, v_b, i_b, cases=[(fr, 0.2)])
    assert max(max(r) for r in table.T_c) > 10.0
    assert table.checked_moves > 0 and table.v_peak <= v_b and table.i_peak <= i_b
    # with the old 10 s ceiling the same table is refused, and the message says what the slowest move needs
    monkeypatch.setattr(R, "CRUISE_MAX", 10.0)
    with pytest.raises(ModelError, match=r"the slowest move tried needs [0-9.]+ V and [0-9.]+ A: the load at rest"):
        R.size_moves(p_nom, sp, v_b, i_b, cases=[(fr, 0.2)])


def test_a_spring_that_cannot_hold_the_payload_is_named_as_the_reason():
    """A soft softening spring (a1 = 1 N m/rad, a3 < 0) cannot carry 0.2 kg between about 45 and 135 deg."""
    from fjr_opt.errors import ModelError
    from fjr_opt.reference import size_moves

    def soft(d):
        for k, v in (("a1", 1.0), ("a1_pos", 1.02), ("a1_neg", 0.98)):
            d["spring"][k].update(value=v)

    ps = _paper_variant(soft)
    fr = tuple(float(getattr(ps.friction["no_vibration"], k).nominal) for k in ("beta", "A", "B", "C"))
    with pytest.raises(ModelError, match=r"the spring cannot pass the 1\.[0-9]+ N m the link needs at this payload"):
        size_moves(param_vector(ps, "no_vibration"), (-150 * DEG, 150 * DEG), 17.5, 3.1, cases=[(fr, 0.2)])
    # at 90 deg and no payload it holds: the same spring sizes a table
    (t,) = size_moves(param_vector(ps, "no_vibration"), (-90 * DEG, 90 * DEG), 17.5, 3.1, cases=[(fr, 0.0)])
    assert t.checked_moves > 0 and t.v_peak <= 17.5


def test_a_motor_too_weak_to_hold_the_link_is_named_as_the_reason():
    """The SRV02 vertical link in its low gear (14:1): K_m i_max at the output is below the link's weight at 90 deg."""
    from fjr_opt.errors import ModelError
    from fjr_opt.reference import size_moves

    ps = _paper_variant(lambda d: d["motor"]["gear_ratio"].update(value=14.0), "srv02_vertical_link.toml")
    P = param_dict(param_vector(ps))
    hold = (P["m_L"] / 2 + P["m_P"]) * P["g"] * P["l"]
    assert hold > P["K_m"] * P["i_max"]  # the link at 90 deg with its nominal payload
    fr = tuple(float(getattr(ps.friction["no_vibration"], k).nominal) for k in ("beta", "A", "B", "C"))
    with pytest.raises(ModelError, match=r"the motor cannot give the [0-9.]+ N m .* saturates at K_m i_max = "
                                         f"{P['K_m'] * P['i_max']:.3g} N m"):
        size_moves(param_vector(ps, "no_vibration"), (-90 * DEG, 90 * DEG), 7.3, 0.6, cases=[(fr, 0.0)])


def test_the_default_feedback_budget_is_raised_where_a_heavy_payload_needs_it():
    """The paper's robot carrying up to 0.5 kg: no certificate at 6 V (a quarter of 24 V); the default
    budget tries the larger shares and records why; a budget given in the spec is used as it is."""
    from fjr_opt.design import FEEDBACK_RAISED, FEEDBACK_SHARES_MORE
    from fjr_opt.errors import InfeasibleError
    from fjr_opt.gainfile import gains_to_dict

    heavy = _paper_variant(lambda d: d["link"]["payload"].update(value=0.25, max=0.5))
    td = synthesize_tracking(heavy, DesignSpec(law="tracking", payload_bands=2))
    mu = td.law.feedback_budget
    assert mu in [pytest.approx(f * 24.0) for f in FEEDBACK_SHARES_MORE]
    assert td.spec.feedback_budget == pytest.approx(mu) and all(b.decay_rate > 0 for b in td.bands)
    (note,) = td.law_notes
    assert note.startswith(f"{FEEDBACK_RAISED} from 6 V (the default, 0.25 of 24 V) to {mu:.3g} V")
    doc = gains_to_dict(td)
    assert all(b["notes"][0] == note for b in doc["bands"])
    check_document(doc)  # the raised design's certificate holds
    # every budget below the one used was tried and failed: the same spec at the last of them is refused
    below = [f * 24.0 for f in (0.25,) + FEEDBACK_SHARES_MORE if f * 24.0 < mu - 1e-9]
    assert note.split("no certificate at ")[1].startswith(", ".join(f"{m:.3g}" for m in below) + " V")
    with pytest.raises(InfeasibleError, match="no tracking certificate exists"):
        synthesize_tracking(heavy, DesignSpec(law="tracking", payload_bands=2, feedback_budget=below[-1]))
    # (a refusal at every budget tried: test_the_default_budget_stops_at_a_failure_a_larger_budget_cannot_fix)


def test_the_default_budget_stops_at_a_failure_a_larger_budget_cannot_fix(params, monkeypatch):
    """A larger feedback budget leaves the feed-forward less; when that fails another way the refusal says both,
    and budgets below what the tolerances' static mismatch needs are not tried."""
    import fjr_opt.synthesis.tracking as T
    from fjr_opt.errors import InfeasibleError, ModelError

    tried = []

    def fake(script):
        def run(p, spec, progress):
            mu = 6.0 if spec.feedback_budget is None else spec.feedback_budget
            tried.append(mu)
            raise script[mu]
        return run

    band = InfeasibleError("no tracking certificate exists for the payload band [0, 0.05] kg", {"band": [0.0, 0.05]})
    monkeypatch.setattr(T, "_synthesize_tracking", fake({6.0: band, 8.0: ModelError("no move of 150 deg fits")}))
    with pytest.raises(InfeasibleError, match=r"no tracking certificate at the default feedback budget of 6 V "
                                              r"\(the payload band \[0, 0.05\] kg has none\), and at 8 V: no move") as e:
        T.synthesize_tracking(params, DesignSpec(law="tracking"))
    assert tried == [6.0, 8.0] and e.value.distance["feedback_budgets_tried"] == [6.0, 8.0]
    # every budget without a certificate: the refusal lists them
    tried.clear()
    monkeypatch.setattr(T, "_synthesize_tracking", fake({m: band for m in (6.0, 8.0, 10.0, 12.0)}))
    with pytest.raises(InfeasibleError, match=r"no feedback budget up to 12 V \(0.5 of 24 V\) gives a certificate "
                                              r"\(tried 6, 8, 10, 12 V\); at 12 V: no tracking certificate") as e:
        T.synthesize_tracking(params, DesignSpec(law="tracking"))
    assert tried == [6.0, 8.0, 10.0, 12.0] and e.value.distance["feedback_budgets_tried"] == tried
    # a static mismatch of 11 V: 8 and 10 V cannot work and are skipped
    tried.clear()
    mismatch = InfeasibleError("the static mismatch of the tolerances needs up to 11 V", {"feedback_budget_min": 11.0})
    monkeypatch.setattr(T, "_synthesize_tracking", fake({6.0: mismatch, 12.0: mismatch}))
    with pytest.raises(InfeasibleError, match=r"no feedback budget up to 12 V .*tried 6, 12 V\)"):
        T.synthesize_tracking(params, DesignSpec(law="tracking"))
    assert tried == [6.0, 12.0]
    tried.clear()
    monkeypatch.setattr(T, "_synthesize_tracking", fake({6.0: InfeasibleError("x", {"feedback_budget_min": 13.0})}))
    with pytest.raises(InfeasibleError, match=r"tried 6 V; the budgets above 6 V up to 12 V are below the 13 V"):
        T.synthesize_tracking(params, DesignSpec(law="tracking"))
    assert tried == [6.0]
    # a budget given in the spec is tried alone
    tried.clear()
    monkeypatch.setattr(T, "_synthesize_tracking", fake({7.0: band}))
    with pytest.raises(InfeasibleError, match="payload band"):
        T.synthesize_tracking(params, DesignSpec(law="tracking", feedback_budget=7.0))
    assert tried == [7.0]


# ---------------------------------------------------------------------------
# robust over the motor's tolerances (spec.robust)
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def servo():
    """A geared servo given motor-side with catalogue tolerances (k_t, R +-12 %), horizontal arm."""
    import warnings
    from pathlib import Path

    from fjr_opt.params import load_params

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its drive above the rating
        return load_params(Path(__file__).resolve().parents[1] / "models" / "quanser_rotflex.toml")


@pytest.fixture(scope="module")
def robust_servo(servo):
    spec = DesignSpec(law="tracking", payload_bands=1)
    return (synthesize_tracking(servo, spec),
            synthesize_tracking(servo, DesignSpec(law="tracking", payload_bands=1, robust=True)))


def test_a_robust_tracking_design_certifies_every_corner_of_the_motors_tolerances(servo, robust_servo):
    from fjr_opt.robust import lumped_intervals, parameter_box
    from fjr_opt.synthesis.tracking import ROBUST_MOTOR

    nominal, robust = robust_servo
    g = robust.bands[0]
    corners = {u.name: u for u in g.vertices.uncertain if not u.scheduled}
    assert set(corners) == {"Km/R", "KmKb/R", "1/J"}  # F_Va is exact in this file
    assert not any(not u.scheduled for u in nominal.bands[0].vertices.uncertain)
    # the corners are the coefficients' extremes over the tolerance box, found here by brute force
    m = servo.motor
    km = np.linspace(m.torque_constant.lo, m.torque_constant.hi, 41)
    R = np.linspace(m.resistance.lo, m.resistance.hi, 41)
    ratio = km[:, None] / R[None, :]
    assert corners["Km/R"].min == pytest.approx(ratio.min(), rel=1e-9)
    assert corners["Km/R"].max == pytest.approx(ratio.max(), rel=1e-9)
    assert {u.name for u in lumped_intervals(parameter_box(servo, tolerances=True, payload=None))
            if u.name in ROBUST_MOTOR} == set(corners)
    # the decay rate holds at every vertex, corners included: each rule's frozen closed loop
    vs, a = g.vertices, g.decay_rate
    for v in range(len(vs.vertices)):
        j = vs.rule_index[v]
        Acl = vs.A[v] - vs.B[v] @ g.K[j][None, :]
        assert np.max(np.linalg.eigvals(Acl).real) < -a, vs.vertices[v]
    # a robust claim costs decay rate, and the nominal gains do not hold at the weakest motor's corner
    assert a <= nominal.bands[0].decay_rate
    gn = nominal.bands[0]
    worst = max(np.max(np.linalg.eigvals(vs.A[v] - vs.B[v] @ gn.K[vs.rule_index[v]][None, :]).real)
                for v in range(len(vs.vertices)))
    assert worst > -gn.decay_rate
    # and the written document's certificate is re-checked independently
    assert all(r.ok for r in check_document(robust.to_dict()))


def test_the_feed_forward_current_leaves_the_weakest_motor_of_the_tolerances_within_the_limit(servo, robust_servo,
                                                                                             params):
    from fjr_opt.simulate import Scenario, simulate
    from fjr_opt.synthesis.tracking import torque_margin

    nominal, _ = robust_servo
    law, g = nominal.law, nominal.bands[0]
    # kappa stacks the catalogue factors of K_m,out = N eta_g eta_m k_t root-sum-square
    side = servo.motor_side
    tols = [1 - q.lo / q.nominal for q in (side.torque_constant, side.gear_efficiency, side.motor_efficiency)]
    kappa = torque_margin(servo)
    assert kappa == pytest.approx(1 - math.sqrt(sum(t * t for t in tols)), rel=1e-12) and kappa < 1
    # an output-side file: K_m's own tolerance
    assert params.motor_side is None
    km = params.motor.torque_constant
    assert torque_margin(params) == pytest.approx(km.lo / km.nominal)
    # a motor-side file whose K_m was replaced after loading (an identified value): its own interval counts
    from dataclasses import replace

    q = servo.motor.torque_constant
    known = replace(servo, motor=replace(servo.motor, torque_constant=replace(q, lo=0.98 * q.nominal,
                                                                              hi=1.02 * q.nominal)))
    assert torque_margin(known) == pytest.approx(0.98)
    # the feed-forward's current is sized for that motor, and the feedback's certified current is what it leaves
    m = servo.motor
    i_lim, mu, R = m.current_max.nominal, law.feedback_budget, m.resistance.nominal
    assert law.i_budget == pytest.approx(kappa * (i_lim - min(mu / R, mu / m.voltage_limit.nominal * i_lim)))
    from fjr_opt.certificate import check_reference_budget
    from fjr_opt.gainfile import gains_to_dict

    doc = gains_to_dict(nominal)
    i_peak = max(t.i_peak for pair in law.tables.values() for t in pair)
    assert check_reference_budget(doc).values["i_ff max, tables"] == pytest.approx(i_peak)
    assert g.certificate.current_bound["budget"] == pytest.approx(i_lim - i_peak / kappa)
    # a file whose feedback claims more current than the weakest motor leaves is refused by the re-check
    forged = copy.deepcopy(doc)
    forged["bands"][0]["certificate"]["current_bound"]["budget"] *= 1.01
    rep = check_reference_budget(forged, raise_on_failure=False)
    assert not rep.ok and "exceed the limit" in rep.failures[0]
    # the weakest motor follows the longest move at the heaviest payload within the current limit, on the
    # lab's encoders, where it needs 1 / kappa times the nominal current
    lo, hi = law.payload_range
    weak = {"K_m": kappa * float(param_dict(param_vector(servo))["K_m"])}
    runs = {name: simulate(servo, nominal.to_dict(), Scenario(setpoint=math.radians(90.0), duration=1.5,
                                                               payload=hi, overrides=tuple(ov.items())))
            for name, ov in (("nominal", {}), ("weak", weak))}
    assert runs["weak"].metrics.peak_current > runs["nominal"].metrics.peak_current * (1 + 0.5 * (1 / kappa - 1))
    assert runs["weak"].metrics.peak_current <= i_lim
    assert abs(runs["weak"].metrics.overshoot) <= 2.0


def test_the_ellipsoid_holds_the_integral_of_the_tube_over_one_period_of_the_link(servo, robust_servo,
                                                                                  monkeypatch):
    import fjr_opt.synthesis.tracking as T

    nominal, _ = robust_servo
    g = nominal.bands[0]
    P0 = param_dict(param_vector(servo))
    I1 = P0["I_L"] + 0.5 * sum(g.band) * P0["l"] ** 2
    omega = math.sqrt(P0["a1"] / I1)
    rho = nominal.law.tube
    point = np.zeros(5)
    point[4] = T.TUBE * rho * min(T.INTEGRATOR_SPAN / omega, T.INTEGRATOR_SPAN_MAX)
    assert point @ g.P @ point <= 1 + 1e-9
    assert T.INTEGRATOR_SPAN / omega < 0.5  # the link's period, not a fixed second: this link rings at 3 to 4 Hz
    # an integrator span of a fixed second caps the decay rate of this fast link well below its own
    monkeypatch.setattr(T, "INTEGRATOR_SPAN", omega * 1.0)
    slow = synthesize_tracking(servo, DesignSpec(law="tracking", payload_bands=1))
    assert slow.bands[0].decay_rate < 0.6 * g.decay_rate


def test_the_payload_bands_give_the_same_gains_in_forked_processes_as_here(servo, monkeypatch):
    import fjr_opt.synthesis.tracking as T

    spec = DesignSpec(law="tracking", payload_bands=3)
    three = T.payload_bands((0.0, 1.0), 3)
    chains = T._chains(three)
    assert len(chains) == 2 and sum(chains, ()) == tuple(three)  # contiguous, in band order
    assert T._chains(three[:1]) == [three[:1]]
    if T.WORKERS < 2:
        pytest.skip("one core: the bands run here only")
    import multiprocessing
    import threading

    assert "fork" in multiprocessing.get_all_start_methods()
    # earlier tests may leave idle threads behind (then synthesis runs the chains here, with the same
    # result); this test forks regardless, to check the forked path
    monkeypatch.setattr(threading, "active_count", lambda: 1)
    assert T._can_fork()
    records = []
    forked = T.synthesize_tracking(servo, spec, progress=records.append)
    assert forked.timing["band_processes"] == 2
    # every solve of the children reached the callback, here
    assert len(records) == sum(g.solver["n_solves"] for g in forked.bands) > 0
    monkeypatch.setattr(T, "WORKERS", 1)
    assert not T._can_fork()
    here = T.synthesize_tracking(servo, spec)
    assert "band_processes" not in here.timing
    assert [g.band for g in here.bands] == [g.band for g in forked.bands]
    for a, b in zip(forked.bands, here.bands):
        assert a.decay_rate == b.decay_rate and np.array_equal(a.K, b.K) and np.array_equal(a.P, b.P)


def test_a_lost_band_process_is_a_clear_failure_not_a_hang(servo, monkeypatch):
    import multiprocessing
    import os
    import threading

    import fjr_opt.synthesis.tracking as T
    from fjr_opt.errors import SolverFailure

    if T.WORKERS < 2 or "fork" not in multiprocessing.get_all_start_methods():
        pytest.skip("the bands run in this process here")
    monkeypatch.setattr(threading, "active_count", lambda: 1)

    def killed(bands):  # a child that dies as a killed or out-of-memory process does
        os._exit(9)

    killed.__module__, killed.__qualname__ = T.__name__, "_chain_in_child"
    monkeypatch.setattr(T, "_chain_in_child", killed)
    with pytest.raises(SolverFailure, match="process certifying payload bands was lost"):
        T.synthesize_tracking(servo, DesignSpec(law="tracking", payload_bands=2))
