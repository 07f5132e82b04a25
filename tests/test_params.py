"""Parameter files: the shipped robot loads; each class of bad file is refused."""

from __future__ import annotations

import copy
import math
import tomllib
import warnings
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from fjr_opt.cli import main
from fjr_opt.errors import ParameterError, ParameterWarning
from fjr_opt.params import _SCHEMA, load_params, params_from_dict

ROOT = Path(__file__).resolve().parents[1]

#: The robots of models/ besides the paper's (catalogue robots).
CATALOGUE_MODELS = ("quanser_rotflex.toml", "srv02_vertical_link.toml")


@pytest.fixture(scope="module")
def doc(model_path):
    return tomllib.loads(model_path.read_text())


def _load(doc):
    return params_from_dict(copy.deepcopy(doc))


def test_shipped_file_loads_in_si(params):
    assert params.name == "Ahar lab FJR"
    assert params.motor.resistance.nominal == 9.0
    assert params.controller.sample_time.nominal == pytest.approx(0.010)       # ms -> s
    assert params.backlash.nominal == pytest.approx(math.radians(0.5))         # deg -> rad
    assert params.design.theta_max.nominal == pytest.approx(math.radians(150))
    # tolerances of Tables 1-2
    assert params.link.length.lo == pytest.approx(0.53 * 0.94)
    assert params.link.length.hi == pytest.approx(0.53 * 1.06)
    assert params.motor.inertia.rel_tol == pytest.approx(0.03)
    assert params.link.payload.lo == 0.0 and params.link.payload.hi == 0.2
    assert params.friction["vibration"].beta.nominal == 0.3
    assert len(params.sha256) == 64


def test_assumed_values_are_marked(params):
    q = params.quantities()
    for key in ("controller.sample_time", "controller.encoder_counts", "spring.a5",
                "link.payload", "backlash.width", "spring.a3_pos"):
        assert q[key].assumed, key
    for key in ("motor.resistance", "spring.a1", "link.mass"):
        assert not q[key].assumed, key


def test_asymmetric_spring_consistent_with_2_15(params):
    """a_i is the mean of a_i^+ and a_i^-, the tolerance their half-difference (2.15)."""
    s = params.spring
    for i in (1, 3):
        a, pos, neg = (getattr(s, f"a{i}{k}") for k in ("", "_pos", "_neg"))
        assert (pos.nominal + neg.nominal) / 2 == pytest.approx(a.nominal)
        assert abs((neg.nominal - pos.nominal) / (neg.nominal + pos.nominal)) == pytest.approx(a.rel_tol)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["link"].pop("inertia"), r"\[link\]: missing key 'inertia'"),
        (lambda d: d["link"].__setitem__("lenght", {"value": 1.0, "unit": "m"}), r"unknown key\(s\) lenght"),
        (lambda d: d.__setitem__("motr", {}), r"unknown section\(s\) \[motr\]"),
        (lambda d: d["motor"]["inertia"].__setitem__("value", "2.15"), r"motor.inertia.value: expected a number, got str"),
        (lambda d: d["motor"]["inertia"].__setitem__("value", float("nan")), r"motor.inertia.value: must be finite"),
        (lambda d: d["spring"]["a1"].__setitem__("value", float("inf")), r"spring.a1.value: must be finite"),
        (lambda d: d["motor"]["inertia"].__setitem__("value", -2.15), r"motor.inertia: must be positive"),
        (lambda d: d["link"]["mass"].__setitem__("value", 0.0), r"link.mass: must be positive"),
        (lambda d: d["link"]["length"].__setitem__("value", -0.5), r"link.length: must be positive"),
        (lambda d: d["motor"]["resistance"].__setitem__("value", 0), r"motor.resistance: must be positive"),
        (lambda d: d["link"]["mass"].__setitem__("tol", 1.0), r"link.mass.tol: relative tolerance must be in \[0, 1\)"),
        (lambda d: d["link"]["mass"].__setitem__("tol", -0.1), r"link.mass.tol: relative tolerance must be in \[0, 1\)"),
        (lambda d: d["link"]["payload"].update(min=0.3, max=0.1), r"link.payload: min \(0.3\) is greater than max \(0.1\)"),
        (lambda d: d["motor"]["inductance"].__setitem__("unit", "henry"), r"motor.inductance: unit 'henry' is not a unit of inductance"),
        (lambda d: d["motor"]["inductance"].pop("unit"), r"motor.inductance: missing field 'unit'"),
        (lambda d: d["link"].__setitem__("mass", 0.12), r"link.mass: expected a table"),
        (lambda d: d.pop("friction"), r"friction"),
        (lambda d: d["friction"]["vibration"].pop("beta"), r"\[friction.vibration\]: missing key 'beta'"),
        (lambda d: d["friction"]["no_vibration"]["kinetic"].__setitem__("value", 2.0), r"kinetic level .* exceeds static"),
        (lambda d: d["link"]["gravity"].update(value=-9.8, tol=0.0), r"link.gravity: must not be negative"),
        (lambda d: d["link"]["payload"].update(value=0.5), r"link.payload: value 0.5 lies outside"),
        (lambda d: d["meta"].__setitem__("format", "other/1"), r"meta.format: unknown format"),
    ],
)
def test_bad_file_refused_with_named_key(doc, mutate, message):
    d = copy.deepcopy(doc)
    mutate(d)
    with pytest.raises(ParameterError, match=message):
        _load(d)


_POSITIVE = [(sec, key) for sec, keys in _SCHEMA.items() if sec != "friction"
             for key, (_, c) in keys.items() if c == "pos"]


@settings(max_examples=60, deadline=None)
@given(
    field=st.sampled_from(_POSITIVE),
    value=st.one_of(st.floats(max_value=0.0, allow_nan=False, allow_infinity=False),
                    st.integers(max_value=0)),
)
def test_any_non_positive_physical_value_is_refused(doc, field, value):
    sec, key = field
    d = copy.deepcopy(doc)
    entry = d[sec][key]
    entry.pop("tol", None)
    entry.pop("min", None)
    entry.pop("max", None)
    entry["value"] = value
    with pytest.raises(ParameterError, match=rf"{sec}.{key}: must be positive"):
        _load(d)


@settings(max_examples=40, deadline=None)
@given(tol=st.floats(allow_nan=False, allow_infinity=False).filter(lambda t: not 0.0 <= t < 1.0))
def test_any_tolerance_outside_unit_interval_is_refused(doc, tol):
    d = copy.deepcopy(doc)
    d["motor"]["resistance"]["tol"] = tol
    with pytest.raises(ParameterError, match=r"motor.resistance.tol"):
        _load(d)


@settings(max_examples=40, deadline=None)
@given(tol=st.floats(min_value=0.0, max_value=0.99))
def test_valid_tolerances_give_the_interval(doc, tol):
    d = copy.deepcopy(doc)
    d["motor"]["resistance"]["tol"] = tol
    q = _load(d).motor.resistance
    assert q.lo == pytest.approx(9.0 * (1 - tol)) and q.hi == pytest.approx(9.0 * (1 + tol))


def test_motor_side_constants_are_referred_to_the_output(doc):
    d = copy.deepcopy(doc)
    d["motor"] = {
        "referred": "motor",
        "resistance": {"value": 9.0, "unit": "ohm"},
        "inductance": {"value": 100.0, "unit": "mH"},
        "torque_constant": {"value": 41.25, "unit": "mN m/A"},
        "backemf_constant": {"value": 56.2, "unit": "mV s/rad"},
        "rotor_inertia": {"value": 2.0e-4, "unit": "kg m^2", "tol": 0.03},
        "gear_inertia": {"value": 0.15, "unit": "kg m^2"},
        "gear_ratio": {"value": 100.0, "unit": "1"},
        "gear_efficiency": {"value": 0.8, "unit": "1"},
        "viscous": {"value": 1.43e-4, "unit": "N m s/rad"},
        "current_max": {"value": 4.0, "unit": "A"},
        "voltage_rated": {"value": 36.0, "unit": "V"},
    }
    m = _load(d).motor
    assert m.torque_constant.nominal == pytest.approx(100 * 0.8 * 0.04125)   # 3.3 N m/A
    assert m.backemf_constant.nominal == pytest.approx(100 * 0.0562)         # 5.62 V s/rad
    assert m.inertia.nominal == pytest.approx(100**2 * 2e-4 + 0.15)          # 2.15 kg m^2
    assert m.inertia.lo == pytest.approx(100**2 * 2e-4 * 0.97 + 0.15)
    assert m.viscous.nominal == pytest.approx(1.43)
    assert m.inductance.nominal == pytest.approx(0.1)


def test_motor_side_refuses_efficiency_above_one(doc):
    d = copy.deepcopy(doc)
    d["motor"] = {"referred": "motor", **{k: v for k, v in d["motor"].items() if k not in ("inertia",)}}
    d["motor"]["rotor_inertia"] = {"value": 2e-4, "unit": "kg m^2"}
    d["motor"]["gear_efficiency"] = {"value": 1.2, "unit": "1"}
    with pytest.raises(ParameterError, match="gear_efficiency: must be at most 1"):
        _load(d)


def test_not_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[link\nmass = 1")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_params(bad)
    with pytest.raises(ParameterError, match="no such parameter file"):
        load_params(tmp_path / "absent.toml")


def test_nominal_and_payload_variants(params):
    n = params.nominal()
    assert not any(q.uncertain for q in n.quantities().values())
    assert n.link.length.nominal == params.link.length.nominal
    w = params.with_payload(0.05)
    assert w.link.payload.nominal == w.link.payload.lo == 0.05


def test_cli_model_table(model_path, capsys):
    assert main(["model", str(model_path)]) == 0
    out = capsys.readouterr().out
    assert "motor.resistance" in out and "+/- 4 %" in out and "assumed" in out


def test_cli_bad_file_is_one_paragraph_exit_2(tmp_path, model_path, capsys):
    text = model_path.read_text().replace("inertia = { value = 2.15", "inertia = { value = -2.15")
    bad = tmp_path / "neg.toml"
    bad.write_text(text)
    assert main(["model", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "motor.inertia: must be positive" in " ".join(err.split())  # the paragraph wraps where the path ends
    assert "Traceback" not in err
    assert "\n\n" not in err.strip()


def test_horizontal_arm_gravity_zero_loads(doc):
    d = copy.deepcopy(doc)
    d["link"]["gravity"] = {"value": 0.0, "unit": "m/s^2"}
    g = _load(d).link.gravity
    assert g.nominal == g.lo == g.hi == 0.0


def _motor_side(doc, **extra):
    d = copy.deepcopy(doc)
    d["motor"] = {
        "referred": "motor",
        "resistance": {"value": 2.6, "unit": "ohm"},
        "inductance": {"value": 0.18, "unit": "mH"},
        "torque_constant": {"value": 7.68, "unit": "mN m/A", "tol": 0.12},
        "backemf_constant": {"value": 7.68, "unit": "mV s/rad"},
        "rotor_inertia": {"value": 4.6, "unit": "g cm^2"},
        "gear_ratio": {"value": 70.0, "unit": "1"},
        "gear_efficiency": {"value": 0.9, "unit": "1", "tol": 0.1},
        "current_max": {"value": 1.0, "unit": "A"},
        "voltage_rated": {"value": 36.0, "unit": "V"},
        **extra,
    }
    return d


def test_motor_efficiency_scales_the_torque_constant_only(doc):
    """Quanser's convention: load torque eta_g K_g eta_m k_t i_m; back-EMF k_m K_g (no efficiency)."""
    m0 = _load(_motor_side(doc)).motor
    m = _load(_motor_side(doc, motor_efficiency={"value": 0.69, "unit": "1", "tol": 0.05})).motor
    assert m.torque_constant.nominal == pytest.approx(70 * 0.9 * 0.69 * 7.68e-3)   # 0.33385 N m/A
    assert m.torque_constant.lo == pytest.approx(70 * 0.81 * 0.69 * 0.95 * 7.68e-3 * 0.88)
    assert m.torque_constant.hi == pytest.approx(70 * 0.99 * 0.69 * 1.05 * 7.68e-3 * 1.12)
    assert m.torque_constant.nominal == pytest.approx(0.69 * m0.torque_constant.nominal)
    assert m.backemf_constant.nominal == pytest.approx(70 * 7.68e-3) == m0.backemf_constant.nominal


def test_motor_efficiency_above_one_refused(doc):
    with pytest.raises(ParameterError, match="motor.motor_efficiency: must be at most 1"):
        _load(_motor_side(doc, motor_efficiency={"value": 0.95, "unit": "1", "tol": 0.1}))


def test_gear_viscous_is_given_at_the_output(doc):
    """F_Va,out = N^2 F_motor + F_gear; the motor-side viscous term is optional."""
    m = _load(_motor_side(doc, gear_viscous={"value": 0.015, "unit": "N m s/rad"})).motor
    assert m.viscous.nominal == pytest.approx(0.015)
    m = _load(_motor_side(doc, gear_viscous={"value": 0.015, "unit": "N m s/rad"},
                          viscous={"value": 1e-6, "unit": "N m s/rad"})).motor
    assert m.viscous.nominal == pytest.approx(70**2 * 1e-6 + 0.015)
    assert _load(_motor_side(doc)).motor.viscous.nominal == 0.0


def test_drive_above_the_motor_rating_warns(doc):
    d = copy.deepcopy(doc)
    d["drive"]["voltage_limit"]["value"] = 48.0
    with pytest.warns(ParameterWarning, match=r"voltage_limit \(48 V\) exceeds motor.voltage_rated \(36 V\)"):
        m = _load(d).motor
    assert m.voltage_limit.nominal == 48.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _load(doc)  # within the rating: no warning


def test_cli_prints_the_over_rating_warning_as_one_line(tmp_path, model_path, capsys):
    text = model_path.read_text().replace("voltage_limit = { value = 24.0", "voltage_limit = { value = 48.0")
    f = tmp_path / "hot.toml"
    f.write_text(text)
    assert main(["model", str(f)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: hot.toml: drive.voltage_limit (48 V) exceeds")


@pytest.mark.parametrize("name", CATALOGUE_MODELS)
def test_catalogue_model_files_load(name, capsys):
    path = ROOT / "models" / name
    with pytest.warns(ParameterWarning, match="exceeds motor.voltage_rated"):
        p = load_params(path)
    assert p.source == name and len(p.sha256) == 64
    assert p.motor.inductance.nominal / p.motor.resistance.nominal == pytest.approx(0.18e-3 / 2.6)
    assert p.controller.sample_time.nominal == pytest.approx(0.002)
    # every value without a source is marked, and the sourced motor constants are not
    q = p.quantities()
    assert not any(q[k].assumed for k in ("motor.resistance", "motor.torque_constant", "motor.gear_ratio"))
    assert main(["model", str(path)]) == 0
    assert main(["tsk", str(path)]) == 0
    out = capsys.readouterr().out
    assert "rules (vertex models)" in out


def test_identified_values_are_written_back_through_the_efficiencies(tmp_path):
    """A motor-side file with motor_efficiency and gear_viscous: K_m and F_Va written back
    motor-side (k_t = K_m / (N eta_g eta_m), viscous = (F_Va - F_gear) / N^2) load as identified."""
    import numpy as np

    from fjr_opt.identify import FitResult
    from fjr_opt.paramfile import render_params

    text = (ROOT / "models" / "quanser_rotflex.toml").read_text()
    text = text.replace('gear_viscous = { value = 0.015, unit = "N m s/rad" }',
                        'gear_viscous = { value = 0.015, unit = "N m s/rad" }\n'
                        'viscous = { value = 1.0e-6, unit = "N m s/rad" }')
    res = FitResult(kind="dynamics", names=("K_m", "F_Va"), estimate={"K_m": 0.30, "F_Va": 0.02},
                    stderr={"K_m": 0.003, "F_Va": 0.0002}, start={"K_m": 0.334, "F_Va": 0.0199},
                    covariance=np.eye(2), units={}, derived={}, derived_stderr={}, sigma=1.0,
                    residual_unit="1", n_data=100, dof=90, friction_set="no_vibration",
                    log_source="x.csv", log_sha256="0" * 64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ParameterWarning)
        new_text = render_params(text, res, model_name="q.toml")
        (tmp_path / "q.toml").write_text(new_text)
        m = load_params(tmp_path / "q.toml").motor
    assert m.torque_constant.nominal == pytest.approx(0.30, rel=1e-9)
    assert m.viscous.nominal == pytest.approx(0.02, rel=1e-9)
