"""The CLI against bad inputs and faults, through the real command line (subprocess).

Every case asserts the bar of the CLI-safety issue: the documented exit code
(2 bad input or an unwritable output, 3 a certificate that does not hold), a
one-paragraph message on stderr and no traceback, inputs byte-identical
afterwards, and every output either absent or complete and valid. The
``kill -9`` cases kill a command at 20 seeded random times over its run and
check that each output is the old file or a complete new one (a set of files
all old or all new).

Classes (the issue's numbering): 1 unwritable outputs, 2 an output that is an
input, 3 atomic outputs under ``kill -9``, 4 missing directories created, 5
negative numbers in list options, 6 resource and range guards, 7 hostile gain
files, 8 uncertified or forged content, 9 plot file names, 11 small UX.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "ahar_lab_fjr.toml"
ENV = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT)}
#: commands run concurrently (the machine has 2 cores)
POOL = 2
KILLS = 20


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "fjr_opt.cli", *map(str, args)]


def run(*args, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    """One ``fjr-opt`` command through ``python -m fjr_opt.cli``, stdin closed."""
    return subprocess.run(_cli(*args), cwd=cwd, env=ENV, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def run_many(cmds, cwd: Path) -> list[subprocess.CompletedProcess]:
    with ThreadPoolExecutor(POOL) as ex:
        return list(ex.map(lambda c: run(*c, cwd=cwd), cmds))


def snapshot(d: Path) -> dict[str, bytes]:
    """Every file below ``d``, by relative path (temporary files included)."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def assert_refused(res: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    """Exit ``code``, no traceback, one paragraph on stderr naming each needle; returns it unwrapped."""
    err = res.stderr.strip()
    assert res.returncode == code, (res.args, res.returncode, res.stderr, res.stdout[-500:])
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout, res.stderr
    assert err.startswith("fjr-opt"), err
    assert err and "\n\n" not in err, f"more than one paragraph: {err!r}"
    flat = " ".join(err.split())
    for n in needles:
        assert n in flat, (n, flat)
    return flat


# ---------------------------------------------------------------------------
# fixtures: one certified gain file per module, synthesised through the CLI
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("abuse")
    shutil.copy(MODEL, d / "m.toml")
    res = run("synthesize", "m.toml", "--law", "setpoint", "-o", "G.json", cwd=d)
    assert res.returncode == 0, res.stderr
    return d


@pytest.fixture()
def work(base, tmp_path) -> Path:
    """A fresh directory with the model ``m.toml`` and its certified gain file ``G.json``."""
    for name in ("m.toml", "G.json"):
        shutil.copy(base / name, tmp_path / name)
    (tmp_path / "afile").write_bytes(b"a regular file\n")
    return tmp_path


SIM = ("simulate", "G.json", "--model", "m.toml", "--setpoint", "45", "--duration", "2")
VER = ("verify", "G.json", "--model", "m.toml", "--setpoints", "45", "--dither-runs", "on",
       "--samples", "1", "--duration", "2", "--no-progress")


def _write_commands(target: str) -> list[tuple]:
    """Every command that writes, each writing into ``target`` (a directory path)."""
    return [
        ("export", "G.json", "--format", "csv", "-o", f"{target}/x.csv"),
        ("export", "G.json", "--format", "c", "-o", f"{target}/ctrl"),
        ("export", "G.json", "--format", "mat", "-o", f"{target}/x.mat"),
        (*VER, "--json", f"{target}/r.json"),
        (*VER, "--plots", f"{target}/figs"),
        (*SIM, "--plot", f"{target}/s.png"),
        (*SIM, "--csv", f"{target}/s.csv"),
        ("synthesize", "m.toml", "--law", "setpoint", "-o", f"{target}/g.json"),
    ]


# ---------------------------------------------------------------------------
# 1. unwritable outputs: exit 2, nothing written, no traceback
# ---------------------------------------------------------------------------
def test_1_unwritable_output_directories_exit_2(work):
    before = snapshot(work)
    targets = ["afile", "afile/sub"]  # below a regular file: ENOTDIR, even for root
    if os.geteuid() != 0:  # root writes into a read-only directory anyway
        ro = work / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        targets.append("ro")
        before = snapshot(work)
    cmds = [c for t in targets for c in _write_commands(t)]
    try:
        for cmd, res in zip(cmds, run_many(cmds, work)):
            assert_refused(res, 2, "cannot write")
    finally:
        if (work / "ro").exists():
            (work / "ro").chmod(0o700)
    assert snapshot(work) == before


# ---------------------------------------------------------------------------
# 2. an output that is an input is refused (unless --force)
# ---------------------------------------------------------------------------
def test_2_outputs_may_not_overwrite_inputs(work):
    before = snapshot(work)
    cmds = [
        ("synthesize", "m.toml", "--law", "setpoint", "-o", "m.toml"),
        ("synthesize", "m.toml", "--law", "setpoint", "-o", "./m.toml", "--progress"),
        ("export", "G.json", "--format", "csv", "-o", "G.json"),
        ("export", "G.json", "--format", "mat", "-o", "./G.json"),
        ("verify", "G.json", "--json", "G.json", "--samples", "0"),
        ("verify", "G.json", "--model", "m.toml", "--json", "m.toml", "--samples", "0"),
        ("simulate", "G.json", "--setpoint", "45", "--csv", "G.json"),
        # a parameter file given with --model is an input too (without it the gain file's embedded text is read)
        ("simulate", "G.json", "--setpoint", "45", "--model", "m.toml", "--csv", "m.toml"),
        ("simulate", "G.json", "--setpoint", "45", "--plot", "s.png", "--csv", "s.png"),
    ]
    for cmd, res in zip(cmds, run_many(cmds, work)):
        msg = assert_refused(res, 2)
        assert "would overwrite the input file" in msg or "two outputs" in msg, (cmd, msg)
    assert snapshot(work) == before
    # --force lets an output replace an input, as asked
    res = run("export", "G.json", "--format", "csv", "-o", "G.json", "--force", cwd=work)
    assert res.returncode == 0, res.stderr
    assert (work / "G.json").read_text().startswith("# fjr-opt gain file, CSV export")


# ---------------------------------------------------------------------------
# 3. kill -9 at random times: old file or complete new file, never half
# ---------------------------------------------------------------------------
def _kill_trials(cmd, prepare, check, work: Path, seed: int) -> list[str]:
    """Run ``cmd`` to completion (timing it), then kill it with SIGKILL at KILLS random times.

    ``prepare(d)`` lays the old outputs into a fresh copy ``d`` of ``work``;
    ``check(d)`` returns "old" or "new" (or fails). The trials run POOL at a
    time, so the run is timed the same way: POOL copies at once, the slowest
    giving the run time ``T``; the kill times are uniform in ``[0, 1.05 T]``.
    Returns the outcomes.
    """
    def timed(k: int) -> float:
        d = work / f"timing{k}"
        shutil.copytree(work, d, ignore=shutil.ignore_patterns("timing*", "kill*"))
        prepare(d)
        t0 = time.perf_counter()
        res = subprocess.run(_cli(*cmd), cwd=d, env=ENV, capture_output=True, text=True, timeout=300,
                             stdin=subprocess.DEVNULL)
        assert res.returncode in (0, 1), res.stderr
        assert check(d) == "new"
        return time.perf_counter() - t0

    with ThreadPoolExecutor(POOL) as ex:
        full = max(ex.map(timed, range(POOL)))
    times = np.random.default_rng(seed).uniform(0.0, 1.05 * full, KILLS)

    def trial(k: int) -> str:
        d = work / f"kill{k}"
        shutil.copytree(work, d, ignore=shutil.ignore_patterns("timing*", "kill*"))
        prepare(d)
        p = subprocess.Popen(_cli(*cmd), cwd=d, env=ENV, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        try:
            p.wait(timeout=times[k])
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGKILL)
            p.wait()
        inputs = {n: (d / n).read_bytes() for n in ("m.toml", "G.json")}
        assert inputs == {n: (work / n).read_bytes() for n in inputs}
        return check(d)

    with ThreadPoolExecutor(POOL) as ex:
        return list(ex.map(trial, range(KILLS)))


def _old_png(path: Path, value: float) -> None:
    import matplotlib.image

    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, np.full((4, 4), value), vmin=0, vmax=1)


def test_3_kill_simulate_csv(work):
    old = b"t,theta_d\n0,0\n"
    ts = json.loads((work / "G.json").read_text())["sample_time"]
    n_rows = int(round(30.0 / ts)) + 2  # the header, then n + 1 sample rows

    def prepare(d):
        (d / "s.csv").write_bytes(old)

    def check(d):
        data = (d / "s.csv").read_bytes()
        if data == old:
            return "old"
        rows = list(csv.reader(io.StringIO(data.decode("utf-8"))))
        assert len(rows) == n_rows and rows[0][:3] == ["t", "theta_d", "theta1"]
        assert all(len(r) == len(rows[0]) for r in rows)
        assert float(rows[-1][0]) == pytest.approx(30.0)
        np.array([[float(v) for v in r[:8]] for r in rows[1:]])  # every number parses
        return "new"

    cmd = ("simulate", "G.json", "--model", "m.toml", "--setpoint", "45", "--duration", "30", "--csv", "s.csv")
    outcomes = _kill_trials(cmd, prepare, check, work, seed=3)
    assert set(outcomes) <= {"old", "new"}


def test_3_kill_verify_plots(work):
    import matplotlib.image

    names = ["response_45deg_dither.png", "memberships_45deg_dither.png"]

    def prepare(d):
        for k, n in enumerate(names):
            _old_png(d / "figs" / n, 0.25 * (k + 1))

    def check(d):
        got = []
        for k, n in enumerate(names):
            img = matplotlib.image.imread(d / "figs" / n)  # a complete PNG, old or new
            got.append("old" if img.shape[:2] == (4, 4) else "new")
        assert len(set(got)) == 1, f"a mixed set of figures: {got}"
        return got[0]

    cmd = (*VER, "--plots", "figs")
    outcomes = _kill_trials(cmd, prepare, check, work, seed=5)
    assert set(outcomes) <= {"old", "new"}


def test_3_kill_export_c(work):
    names = ["ctrl.h", "ctrl.c", "ctrl_law.h", "ctrl_law.c"]
    ref = work / "ref"
    res = run("export", "G.json", "--format", "c", "-o", "ref/ctrl", cwd=work)
    assert res.returncode == 0, res.stderr
    new = {n: (ref / n).read_bytes() for n in names}
    shutil.rmtree(ref)

    def prepare(d):
        (d / "c").mkdir()
        for n in names:
            (d / "c" / n).write_bytes(f"/* old {n} */\n".encode())

    def check(d):
        got = {n: (d / "c" / n).read_bytes() for n in names}
        if all(got[n] == f"/* old {n} */\n".encode() for n in names):
            return "old"
        assert got == new, "a C set that is neither the old one nor the complete new one"
        return "new"

    outcomes = _kill_trials(("export", "G.json", "--format", "c", "-o", "c/ctrl"), prepare, check, work, seed=7)
    assert set(outcomes) <= {"old", "new"}


def test_3_kill_synthesize(work):
    from fjr_opt.gainfile import read_gainfile

    old = (work / "G.json").read_bytes()

    def prepare(d):
        (d / "out").mkdir()
        (d / "out" / "g.json").write_bytes(old)

    def check(d):
        data = (d / "out" / "g.json").read_bytes()
        if data == old:
            return "old"
        read_gainfile(d / "out" / "g.json")  # complete, checksummed and valid
        return "new"

    cmd = ("synthesize", "m.toml", "--law", "setpoint", "-o", "out/g.json", "--decay", "0.1", "--no-integrator-preset")
    outcomes = _kill_trials(cmd, prepare, check, work, seed=11)
    assert set(outcomes) <= {"old", "new"}


# ---------------------------------------------------------------------------
# 4. missing directories are created, by every command
# ---------------------------------------------------------------------------
def test_4_missing_directories_are_created(work):
    from fjr_opt.gainfile import read_gainfile

    cmds = _write_commands("new/a/b")
    for cmd, res in zip(cmds, run_many(cmds, work)):
        assert res.returncode in (0, 1), (cmd, res.stderr)  # 1: the short verify runs fail
        assert "Traceback" not in res.stderr
    out = work / "new" / "a" / "b"
    assert sorted(p.name for p in out.iterdir()) == ["ctrl.c", "ctrl.h", "ctrl_law.c", "ctrl_law.h", "figs",
                                                     "g.json", "r.json", "s.csv", "s.png", "x.csv", "x.mat"]
    read_gainfile(out / "g.json")
    assert json.loads((out / "r.json").read_text())["summary"]["runs"] == 2
    assert len(list((out / "figs").glob("*.png"))) == 2


# ---------------------------------------------------------------------------
# 5. negative numbers in list options
# ---------------------------------------------------------------------------
def test_5_negative_numbers_in_list_options(work):
    cmds = [
        ("verify", "G.json", "--setpoints", "-45,45", "--samples", "0", "--duration", "2", "--json", "a.json"),
        ("verify", "G.json", "--setpoints=-45,45", "--samples", "0", "--duration", "2", "--json", "b.json"),
        ("synthesize", "m.toml", "--law", "setpoint", "-o", "s.json", "--steps", "-45,30", "--progress"),
        ("simulate", "G.json", "--setpoint", "-30", "--duration", "2", "--json"),
    ]
    res = run_many(cmds, work)
    for cmd, r in zip(cmds, res):
        assert r.returncode in (0, 1), (cmd, r.stderr)
    for name in ("a.json", "b.json"):
        rep = json.loads((work / name).read_text())
        assert rep["spec"]["setpoints_deg"] == pytest.approx([-45.0, 45.0])
    steps = json.loads((work / "s.json").read_text())["spec"]["steps"]
    assert sorted(round(np.degrees(s)) for s in steps) == [-45, -30, 30, 45]
    assert "LMI solves" in res[2].stderr and "decay rate" in res[2].stderr  # --progress: tqdm on stderr
    assert json.loads(res[3].stdout)["scenario"]


# ---------------------------------------------------------------------------
# 6. resource and range guards
# ---------------------------------------------------------------------------
def test_6_resource_and_range_guards(work):
    before = snapshot(work)
    cases = [
        (("verify", "G.json", "--samples", "1000000000", "--json", "r.json"), ("memory", "available")),
        (("simulate", "G.json", "--setpoint", "45", "--duration", "1e9", "--csv", "s.csv"),
         ("duration", "memory", "available")),
        (("verify", "G.json", "--seed", "-1"), ("--seed", ">= 0")),
        (("verify", "G.json", "--setpoints", "45,,"), ("--setpoints", "degrees", "empty")),
        (("verify", "G.json", "--setpoints", ""), ("--setpoints", "degrees", "got nothing")),
        (("verify", "G.json", "--setpoints", "45,abc"), ("--setpoints", "degrees", "'abc'")),
        (("synthesize", "m.toml", "--law", "setpoint", "-o", "x.json", "--steps", ",30"), ("--steps", "degrees", "empty")),
        (("synthesize", "m.toml", "--law", "setpoint", "-o", "x.json", "--schedule-payload", "0"), ("--schedule-payload", ">= 2")),
        (("synthesize", "m.toml", "--law", "setpoint", "-o", "x.json", "--schedule-payload", "1"), ("--payload-range",)),
        (("synthesize", "m.toml", "--law", "setpoint", "-o", "x.json", "--schedule-payload", "-3"), ("--schedule-payload",)),
        (("synthesize", "m.toml", "--law", "setpoint", "-o", "x.json", "--phi-max", "-10"), ("--phi-max", "degrees")),
        (("verify", "G.json", "--samples", "-1"), ("--samples",)),
        (("verify", "G.json", "--threads", "0"), ("--threads",)),
        (("verify", "G.json", "--moves", "0:45"), ("--moves", "set-point law", "--setpoints")),
        (("verify", "G.json", "--moves", "0:45,"), ("--moves", "FROM:TO")),
        (("verify", "G.json", "--random-moves", "-1"), ("--random-moves",)),
        (("verify", "G.json", "--settling-ratio", "0"), ("--settling-ratio",)),
        (("simulate", "G.json", "--setpoint", "45", "--duration", "-2"), ("--duration",)),
    ]
    for (cmd, needles), res in zip(cases, run_many([c for c, _ in cases], work)):
        assert_refused(res, 2, *needles)
    assert snapshot(work) == before


# ---------------------------------------------------------------------------
# 7. hostile gain files
# ---------------------------------------------------------------------------
def test_7_hostile_gain_files(work):
    text = (work / "G.json").read_text()
    doc = json.loads(text)
    k = doc["rules"][0]["K"][1]
    (work / "deep.json").write_text("[" * 100_000)
    (work / "deepobj.json").write_text('{"a":' * 50_000)
    (work / "nan.json").write_text(text.replace(repr(k), "NaN", 1))
    (work / "inf.json").write_text(text.replace(repr(k), "Infinity", 1))
    (work / "minf.json").write_text(text.replace(repr(k), "-Infinity", 1))
    (work / "huge.json").write_text(text.replace(repr(k), "1e999", 1))
    (work / "bigint.json").write_text(text.replace(repr(k), "7" * 5000, 1))
    (work / "binary.json").write_bytes(b"\xff\xfe\x00garbage")
    (work / "dir.json").mkdir()
    before = snapshot(work)
    cases = []
    for f in ("deep.json", "deepobj.json"):
        cases += [(("verify", f), ("nested",)), (("export", f, "--format", "c", "-o", "c/"), ("nested",))]
    for f in ("nan.json", "inf.json", "minf.json", "huge.json"):
        cases.append((("verify", f, "--samples", "0"), (f, "rules[0].K[1]", "finite")))
    cases += [
        (("export", "nan.json", "--format", "csv", "-o", "x.csv"), ("nan.json", "rules[0].K[1]", "NaN")),
        (("simulate", "inf.json", "--setpoint", "45"), ("inf.json", "rules[0].K[1]", "Infinity")),
        (("verify", "bigint.json"), ("bigint.json", "number")),
        (("verify", "binary.json"), ("binary.json", "UTF-8")),
        (("export", "dir.json", "--format", "mat", "-o", "x.mat"), ("dir.json", "directory")),
    ]
    for (cmd, needles), res in zip(cases, run_many([c for c, _ in cases], work)):
        assert_refused(res, 2, *needles)
    assert snapshot(work) == before


# ---------------------------------------------------------------------------
# 8. uncertified or forged content
# ---------------------------------------------------------------------------
def _forge(work: Path) -> Path:
    """K edited and the checksum recomputed: intact by its checksum, uncertified in fact."""
    from fjr_opt.gainfile import content_checksum

    doc = json.loads((work / "G.json").read_text())
    doc["rules"][0]["K"] = [3 * v for v in doc["rules"][0]["K"]]
    doc["checksum"] = content_checksum(doc)
    (work / "forged.json").write_text(json.dumps(doc, indent=1))
    return work / "forged.json"


def test_8_forged_and_uncertified_content(work, params):
    from fjr_opt.controller import lqr_reference_gains
    from fjr_opt.gainfile import write_gainfile

    _forge(work)
    write_gainfile(work / "standin.json", lqr_reference_gains(params))
    before = snapshot(work)
    cmds = [("export", "forged.json", "--format", f, "-o", out)
            for f, out in (("c", "c/"), ("csv", "x.csv"), ("mat", "x.mat"))]
    cmds += [("export", "standin.json", "--format", "c", "-o", "c/"),
             ("verify", "forged.json", "--setpoints", "45", "--dither-runs", "on", "--samples", "0",
              "--duration", "2", "--no-progress")]
    res = run_many(cmds, work)
    for r in res[:3]:
        assert_refused(r, 3, "forged.json", "certificate does not hold", "nothing is written")
    assert_refused(res[3], 3, "standin.json", "uncertified", "--allow-uncertified")
    # verify's verdict puts the certificate first
    assert res[4].returncode in (1, 3) and "Traceback" not in res[4].stderr
    assert res[4].stdout.strip().splitlines()[-1].startswith("FAILED: certificate failed; ")
    assert snapshot(work) == before
    # a stand-in is exported when asked, and every export says so
    cmds = [("export", "standin.json", "--format", "c", "-o", "c/", "--allow-uncertified"),
            ("export", "standin.json", "--format", "csv", "-o", "u.csv", "--allow-uncertified"),
            ("export", "G.json", "--format", "c", "-o", "ok/")]
    res = run_many(cmds, work)
    assert [r.returncode for r in res] == [0, 0, 0], [r.stderr for r in res]
    assert "uncertified" in res[0].stderr
    h = (work / "c" / "fjr_ctrl.h").read_text()
    assert '#define FJR_CTRL_CERTIFICATE "uncertified"' in h and "UNCERTIFIED" in h
    assert "certificate,uncertified" in (work / "u.csv").read_text().splitlines()
    h = (work / "ok" / "fjr_ctrl.h").read_text()
    assert '#define FJR_CTRL_CERTIFICATE "passed"' in h and "Certificate: passed" in h


# ---------------------------------------------------------------------------
# 9. plot file names
# ---------------------------------------------------------------------------
def test_9_plot_suffixes(work):
    before = snapshot(work)
    cmds = [(*SIM, "--plot", "x.txt", "--csv", "s.csv"), (*SIM, "--plot", "noext")]
    res = run_many(cmds, work)
    assert_refused(res[0], 2, "x.txt", ".png")
    assert_refused(res[1], 2, "noext", "no file suffix")
    assert snapshot(work) == before
    res = run(*SIM, "--plot", "s.svg", cwd=work)
    assert res.returncode == 0 and "wrote s.svg" in res.stdout
    assert b"<svg" in (work / "s.svg").read_bytes()[:2000]


# ---------------------------------------------------------------------------
# 11. small UX
# ---------------------------------------------------------------------------
def test_11_version_help_and_file_names(work):
    from importlib.metadata import version

    cmds = [("--version",), ("verify", "--help"), ("synthesize", "--help"), ("export", "--help"),
            ("verify", "nope.json"), ("export", "sub/nope.json", "--format", "csv", "-o", "x.csv")]
    res = run_many(cmds, work)
    assert res[0].returncode == 0 and res[0].stdout.strip() == f"fjr-opt {version('fjr_opt')}"
    vh = " ".join(res[1].stdout.split())
    assert "(default 50)" in vh and "certified setpoint range" in vh and "-45,45" in vh
    assert "created if missing" in " ".join(res[2].stdout.split())
    assert "--allow-uncertified" in res[3].stdout and "--force" in res[3].stdout
    # files are named as the user gave them
    assert_refused(res[4], 2, "nope.json: no such gain file")
    assert_refused(res[5], 2, "sub/nope.json: no such gain file")


def test_11_synthesis_reports_every_solve(params):
    """The progress hook of the synthesis API: one call per LMI solve, in order."""
    from fjr_opt.design import DesignSpec
    from fjr_opt.synthesis import synthesize

    seen = []
    g = synthesize(params, DesignSpec(law="setpoint", integrator_preset=False), progress=seen.append)
    n = g.solver["n_solves"]
    assert n > 1
    # the solves of the final region are the gain set's; a region tried first (and given up) reports its own
    assert [r["alpha"] for r in seen[-n:]] == [r["alpha"] for r in g.solver["solves"]]
    assert (len(seen) > n) == (g.timing.get("region_attempts", 0) > 0)
