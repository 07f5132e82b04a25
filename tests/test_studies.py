"""The lead's studies run in quick mode and write what they promise."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]


def _run(name, out):
    proc = subprocess.run([sys.executable, str(ROOT / "studies" / f"{name}.py"), "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((out / "studies" / "results" / f"{name}.json").read_text())
    for fig in res["figures"]:
        f = (out / "studies" / fig).resolve()
        assert f.exists() and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
    md = (out / "studies" / "RESULTS.md").read_text()
    assert res["title"] in md
    return res, proc.stdout


def test_min_time_study(tmp_path):
    res, out = _run("min_time", tmp_path)
    T = {r["setpoint [deg]"]: r["T_min [s]"] for r in res["rows"]}
    assert set(T) == {45.0, 120.0, 150.0}
    assert 0 < T[45.0] < T[120.0] < T[150.0]
    assert all(r["IPOPT"] == "Solve_Succeeded" for r in res["rows"])


def test_paper_gains_study(tmp_path):
    res, out = _run("paper_gains", tmp_path)
    lit = [r for r in res["rows"] if r["reading"].startswith("u=-Kx (th1,dth1,th2,dth2) K/rad")
           and r["model"].startswith("gravity only")]
    assert lit and lit[0]["max Re, own rule"] > 0          # as printed: unstable
    sim = [r for r in res["rows"] if r["model"].startswith("full nonlinear")]
    assert len(sim) == 2 and sim[0]["diverged"]            # literal reading diverges on the plant


def test_package_exports_resolve():
    import fjr_opt

    for name in fjr_opt.__all__:
        assert getattr(fjr_opt, name) is not None, name


def test_seeds_study(tmp_path):
    res, out = _run("seeds", tmp_path)
    rows = res["rows"]
    assert [(r["design"], r["seed"]) for r in rows] == [("default (feedback 6 V)", 0), ("feedback 5 V", 0)]
    doc = json.loads((tmp_path / "gains" / "seeds_tracking.json").read_text())
    doc5 = json.loads((tmp_path / "gains" / "seeds_feedback_5V.json").read_text())
    assert doc["tracking"]["feedback_budget"] == 6.0 and doc5["tracking"]["feedback_budget"] == 5.0
    # the split's whole point: the feed-forward gets the volt the feedback gives up, and the longest move
    # without the vibration signal gets shorter
    assert doc5["tracking"]["v_budget"] == pytest.approx(doc["tracking"]["v_budget"] + 1.0)
    col = "nominal settling / T_min, 0 -> 150 deg, vibration off"
    assert 1.0 < rows[1][col] < rows[0][col]
    moves = 2  # quick mode: the longest move and a move back part-way (studies/seeds.py QUICK_MOVES)
    for r in rows:
        # every run of the file's moves and the random ones, vibration on and off, samples + the nominal plant
        assert r["runs"] == (r["samples"] + 1) * moves * 2
        # 3 samples are too few for verify's tolerance sensitivity (fjr_opt.sensitivity.MIN_SAMPLES)
        assert r["failures grow with (rank correlation over the samples)"] == "-"
        counted = 0 if r["failing moves (runs)"] == "-" else sum(
            int(part.rsplit("(", 1)[1].rstrip(")")) for part in r["failing moves (runs)"].split("; "))
        assert counted == r["failed runs"]
        assert (r["exit code"] == 0) == (r["failed runs"] == 0)
        assert 1.0 < r["worst settling / T_min"] < 3.0
        assert f"seed {r['seed']}: {r['runs'] - r['failed runs']}/{r['runs']} runs pass" in out


def test_variants_study(tmp_path):
    import tomllib

    res, out = _run("variants", tmp_path)
    rows = {r["variant"]: r for r in res["rows"]}
    assert set(rows) == {"encoder_1024"}
    folder = tmp_path / "gains" / "variants"
    # the variant's model file is its base with the one change, and its gain file is written
    enc = tomllib.loads((folder / "encoder_1024.toml").read_text())
    base = tomllib.loads((ROOT / "models" / "ahar_lab_fjr.toml").read_text())
    assert enc["controller"]["encoder_counts"]["value"] == 1024.0
    assert base["controller"]["encoder_counts"]["value"] == 4096.0
    enc["controller"]["encoder_counts"]["value"] = 4096.0
    assert enc == base
    for name, r in rows.items():
        assert r["synthesize"] == "certified" and (folder / f"{name}.json").exists()
        assert 0 <= r["passed"] <= r["runs"] and (r["exit code"] == 0) == (r["passed"] == r["runs"])
        assert f"{name}: {r['passed']}/{r['runs']} runs pass (exit {r['exit code']})" in out
    # the coarse encoder's nominal runs leave E, and the report says the quantisation drove them out
    assert "nominal runs leave E" in rows["encoder_1024"]["note"] and "(quantisation)" in rows["encoder_1024"]["note"]


def test_random_robots_study(tmp_path):
    import tomllib

    from fjr_opt.gainfile import read_gainfile

    res, out = _run("random_robots", tmp_path)
    [r] = res["rows"]
    assert r["variant"] == "robot_00_ahar" and r["base"] == "ahar_lab_fjr.toml"
    folder = tmp_path / "gains" / "random_robots"
    model = (folder / "robot_00_ahar.toml").read_text()
    assert model.startswith("# A variant of models/ahar_lab_fjr.toml written by studies/random_robots.py: ")
    doc, base = tomllib.loads(model), tomllib.loads((ROOT / "models" / "ahar_lab_fjr.toml").read_text())
    assert doc["spring"]["a1"]["value"] != base["spring"]["a1"]["value"]  # drawn, not the base's
    assert doc["motor"]["torque_constant"] == base["motor"]["torque_constant"]  # not drawn: as it was
    g = read_gainfile(folder / "robot_00_ahar.json")
    assert g["model"]["sha256"] == __import__("hashlib").sha256(model.encode()).hexdigest()
    # quick mode: the nominal runs only, and on this robot every one passes
    assert r["synthesize"] == "certified" and r["nominal passed"] == f"{r['runs']}/{r['runs']}" and r["exit code"] == 0
    assert f"robot_00_ahar: {r['runs']}/{r['runs']} runs pass (exit 0)" in out


def test_random_robots_are_reproducible_and_drawn_within_their_ranges():
    sys.path.insert(0, str(ROOT / "studies"))
    import random_robots as rr

    a, b = rr.robots(), rr.robots()
    assert [x[:3] for x in a] == [x[:3] for x in b] and len(a) == rr.ROBOTS
    assert [x[1] for x in a[:3]] == ["ahar_lab_fjr.toml", "quanser_rotflex.toml", "srv02_vertical_link.toml"]
    assert rr.robots(3, seed=1)[0][2] != a[0][2]
    for name, base, _, ch in a:
        ref = tomllib_load(ROOT / "models" / base)
        for (sec, key), lo_hi in ((("spring", "a1"), rr.SPRING), (("link", "mass"), rr.MASS),
                                  (("drive", "voltage_limit"), rr.DRIVE)):
            f = ch[(sec, key)]["value"] / ref[sec][key]["value"]
            assert lo_hi[0] <= f <= lo_hi[1], (name, key, f)
        assert ch[("controller", "sample_time")]["value"] in rr.SAMPLE_MS
        assert ch[("controller", "velocity_filter_cutoff")]["value"] <= 250.0 / ch[("controller", "sample_time")]["value"]


def tomllib_load(path):
    import tomllib

    return tomllib.loads(path.read_text())


def test_the_identified_catalogue_variants_narrow_only_what_a_lab_identifies(tmp_path):
    """The variants study's identified robots: the catalogue files with the tolerances verify's sensitivity
    points at narrowed, every other line as it was; the files load."""
    import tomllib
    import warnings

    sys.path.insert(0, str(ROOT / "studies"))
    import variants

    from fjr_opt.params import load_params

    rows = {v[0]: v for v in variants.VARIANTS}
    for name, base in (("quanser_identified", "quanser_rotflex.toml"), ("srv02_identified", "srv02_vertical_link.toml")):
        _, b, _, changes = rows[name]
        assert b == base
        text = variants.edit_model((ROOT / "models" / base).read_text(), changes)
        doc, ref = tomllib.loads(text), tomllib.loads((ROOT / "models" / base).read_text())
        assert doc["spring"]["a1"]["tol"] == 0.02 and "assumed" not in doc["spring"]["a1"]
        assert doc["motor"]["torque_constant"]["tol"] == 0.01 and ref["motor"]["torque_constant"]["tol"] == 0.12
        for (sec, key), fields in changes.items():
            for n, v in fields.items():
                if v is None:
                    ref[sec][key].pop(n, None)
                else:
                    ref[sec][key][n] = v
        assert doc == ref
        path = tmp_path / f"{name}.toml"
        path.write_text(text)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the drive above the motor's rating
            p = load_params(path)
        assert p.spring.a1.rel_tol == pytest.approx(0.02) and not p.spring.a1.assumed


def test_the_studies_name_what_the_failures_grow_with_as_verify_ranks_it():
    sys.path.insert(0, str(ROOT / "studies"))
    from _common import grows_with

    sens = {"samples": 50, "threshold": 0.28, "criteria": [
        {"criterion": "overshoot", "failing_samples": 24, "parameters": [
            {"name": "K_m", "rho": -0.62, "worse_when": "low", "failing_shift_pct": -6.8},
            {"name": "I_L", "rho": 0.5, "worse_when": "high", "failing_shift_pct": 2.9}]},
        {"criterion": "|i_a|", "failing_samples": 1, "parameters": []}]}
    assert grows_with(sens) == "overshoot with K_m low (-0.62), I_L high (+0.50)"
    assert grows_with(None) == ""


def test_identify_catalogue_study(tmp_path):
    """The catalogue robot's workflow in quick mode: a synthetic log, identify, the identified file with the
    identified K_m tolerance (the efficiencies written exact), its design and a nominal run."""
    import tomllib
    import warnings

    from fjr_opt.params import load_params

    res, out = _run("identify_catalogue", tmp_path)
    (row,) = res["rows"]
    assert row["model"] == "identified file" and row["passed"] == row["runs"] == 1 and row["exit code"] == 0
    assert row["K_m at the output, +/- [%]"] < 1.0  # identified, not the catalogue's +-29 % stack
    folder = tmp_path / "gains" / "identify_catalogue"
    for f in ("prbs.csv", "quanser_identified.toml", "identified.json"):
        assert (folder / f).exists()
    doc = tomllib.loads((folder / "quanser_identified.toml").read_text())
    assert "tol" not in doc["motor"]["gear_efficiency"] and "tol" not in doc["motor"]["motor_efficiency"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = load_params(folder / "quanser_identified.toml")
    assert 100 * p.motor.torque_constant.rel_tol == pytest.approx(row["K_m at the output, +/- [%]"])
    # the fit found the simulated robot's values (within 4 standard errors)
    for part in res["notes"][1].split(": ", 1)[1].rstrip(".").split("; "):
        z = float(part.rsplit(", ", 1)[1].split()[0])
        assert abs(z) < 4, part
    assert "identified file: 1/1 runs pass (exit 0)" in out
