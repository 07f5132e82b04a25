"""The tolerance-sensitivity diagnosis of verify (fjr_opt.sensitivity): pure statistics over run records."""

import math

import numpy as np
import pytest
from scipy.stats import norm, rankdata

from fjr_opt.sensitivity import MIN_SAMPLES, SCORE_CAP, cutoff, sensitivity_text, tolerance_sensitivity


def _draws(n, seed=3):
    rng = np.random.default_rng(seed)
    samples = [{}]  # the nominal plant, no draws
    for _ in range(n):
        samples.append({"a1": 1.2 * (1 + 0.1 * rng.uniform(-1, 1)), "I_L": 2e-3 * (1 + 0.1 * rng.uniform(-1, 1)),
                        "R": 2.6 * (1 + 0.12 * rng.uniform(-1, 1)), "l": 0.3})
    return samples


def test_the_parameter_a_criterion_grows_with_is_named_with_its_direction_and_noise_is_not():
    samples = _draws(40)
    # overshoot over its bound: worse with a softer spring, nothing else matters
    over = {k: 1.0 + 8.0 * (1.2 - s["a1"]) / 1.2 for k, s in enumerate(samples) if s}
    # the current: worse with a larger inertia, and a run that diverged (capped)
    cur = {k: 0.9 + 3.0 * (s["I_L"] - 2e-3) / 2e-3 for k, s in enumerate(samples) if s}
    cur[5] = math.inf
    # settling never fails: not reported
    settle = {k: 0.5 for k, s in enumerate(samples) if s}
    d = tolerance_sensitivity(samples, {"overshoot": over, "|i_a|": cur, "settling": settle})
    # three drawn parameters vary (a1, I_L, R; l is constant): the cutoff is Bonferroni over three
    assert d["samples"] == 40 and d["parameters_tested"] == 3
    assert d["threshold"] == pytest.approx(cutoff(40, 3)) == pytest.approx(norm.ppf(1 - 0.025 / 3) / math.sqrt(39))
    crits = {c["criterion"]: c for c in d["criteria"]}
    assert set(crits) == {"overshoot", "|i_a|"}
    o = crits["overshoot"]
    assert o["failing_samples"] == sum(v > 1 for v in over.values())
    assert [p["name"] for p in o["parameters"]] == ["a1"]  # R and I_L are independent draws: noise
    p = o["parameters"][0]
    assert p["rho"] < -0.85 and p["worse_when"] == "low"
    fail = [s["a1"] for k, s in enumerate(samples) if s and over[k] > 1]
    allv = [s["a1"] for s in samples if s]
    assert p["failing_shift_pct"] == pytest.approx(100 * (np.mean(fail) - np.mean(allv)) / np.mean(allv))
    assert p["failing_shift_pct"] < 0
    i = crits["|i_a|"]["parameters"][0]
    assert i["name"] == "I_L" and i["worse_when"] == "high"
    # the diverged run entered capped, as the worst rank: the rank correlation is finite and still clear
    x = np.array([s["I_L"] for s in samples if s])
    y = np.array([max(min(cur[k], SCORE_CAP), 1.0) for k, s in enumerate(samples) if s])  # passing: tie at 1
    assert i["rho"] == pytest.approx(np.corrcoef(rankdata(x), rankdata(y))[0, 1])
    assert i["rho"] > 0.7
    assert "l" not in {q["name"] for c in d["criteria"] for q in c["parameters"]}  # not drawn: constant
    text = sensitivity_text(d)
    assert "overshoot (" in text and "a1 low (rho = -" in text and "I_L high" in text and "fjr-opt identify" in text
    assert "not part of the verdict" in text


def test_no_ranking_without_enough_samples_or_without_a_failing_sample():
    samples = _draws(MIN_SAMPLES - 1)
    over = {k: 2.0 * s["a1"] for k, s in enumerate(samples) if s}
    assert tolerance_sensitivity(samples, {"overshoot": over}) is None
    samples = _draws(30)
    assert tolerance_sensitivity(samples, {"overshoot": {k: 0.5 * s["a1"] / 1.3 for k, s in enumerate(samples)
                                                        if s}}) is None
    # the nominal run alone failing is no tolerance's doing
    assert tolerance_sensitivity(samples, {"overshoot": {0: 3.0}}) is None


def test_a_failing_criterion_with_no_parameter_above_the_noise_says_so():
    samples = _draws(30)
    # failures by sample parity: unrelated to every draw
    over = {k: 1.5 if k % 2 else 0.5 for k, s in enumerate(samples) if s}
    d = tolerance_sensitivity(samples, {"overshoot": over})
    c = d["criteria"][0]
    y = np.array([over[k] for k, s in enumerate(samples) if s])
    rs = {n: np.corrcoef(rankdata([s[n] for s in samples if s]), rankdata(y))[0, 1] for n in ("a1", "I_L", "R")}
    assert max(abs(r) for r in rs.values()) < d["threshold"]  # this draw has none above the noise
    assert c["failing_samples"] == 15 and c["parameters"] == []
    assert "overshoot (15 of 30 samples fail): no parameter above the noise" in sensitivity_text(d)


def test_what_moves_the_passing_samples_is_not_what_the_failures_grow_with():
    """A payload that slows every move raises the settling ratio of all samples, the few failures come from
    a soft spring: the ranking names the spring, not the payload (the passing samples tie at the bound)."""
    samples = _draws(50, seed=5)
    rng = np.random.default_rng(7)
    for s in samples[1:]:
        s["m_P"] = rng.uniform(0.0, 0.2)
    a1_lo = np.quantile([s["a1"] for s in samples[1:]], 0.16)
    settle = {k: (1.3 + 2.0 * (a1_lo - s["a1"]) if s["a1"] <= a1_lo else 0.3 + 3.0 * s["m_P"])
              for k, s in enumerate(samples) if s}
    # unclipped, the payload's effect on the passing samples would dominate the rank correlation
    y = np.array([settle[k] for k in range(1, 51)])
    raw = np.corrcoef(rankdata([s["m_P"] for s in samples[1:]]), rankdata(y))[0, 1]
    assert raw > 2 / math.sqrt(50)
    d = tolerance_sensitivity(samples, {"settling": settle})
    (c,) = d["criteria"]
    names = [p["name"] for p in c["parameters"]]
    assert names[0] == "a1" and c["parameters"][0]["worse_when"] == "low" and "m_P" not in names
    # the payload, when it is named, is said not to be a tolerance
    heavy = {k: (1.5 + s["m_P"] if s["m_P"] > 0.17 else 0.5) for k, s in enumerate(samples) if s}
    text = sensitivity_text(tolerance_sensitivity(samples, {"settling": heavy}))
    assert "m_P high (the payload, declared: not a tolerance; rho = +" in text
    assert c["failing_samples"] == sum(v > 1 for v in settle.values())


def test_the_run_scores_are_each_criterion_over_its_bound_and_survive_a_zero_bound():
    from fjr_opt.simulate import Metrics
    from fjr_opt.verify import _scores

    crit = {"settling_ratio": 2.0, "max_overshoot": 2.0, "overshoot_floor": 0.0, "max_current": 4.0,
            "max_steady_state_error": math.radians(0.1), "sse_floor": 0.0, "sse_with_vibration_only": True}
    m = Metrics(step=1.0, settling_time=1.5, overshoot=3.0, steady_state_error=math.radians(0.05), peak_V=5.0,
                peak_V_ctrl=5.0, peak_current=2.0, ise=0.0, diverged=False, diverged_at=None)
    sc = _scores(m, crit, t_min=0.5, dither=True)
    assert sc == pytest.approx({"settling": 1.5, "overshoot": 1.5, "|i_a|": 0.5, "|sse|": 0.5, "diverged": 0.0})
    assert "|sse|" not in _scores(m, crit, t_min=0.5, dither=False)  # judged with the vibration signal on only
    zero = dict(crit, max_overshoot=0.0)
    assert _scores(m, zero, t_min=0.5)["overshoot"] == SCORE_CAP
    still = Metrics(**{**m.__dict__, "overshoot": 0.0, "settling_time": math.inf})
    s2 = _scores(still, zero, t_min=0.5)
    assert s2["overshoot"] == 0.0 and s2["settling"] == SCORE_CAP
    gone = Metrics(**{**m.__dict__, "diverged": True, "diverged_at": 0.1})
    assert _scores(gone, crit, t_min=0.5) == {"diverged": SCORE_CAP}  # as _judge reports it: that alone


def test_many_unrelated_parameters_are_rarely_named_and_a_criterion_failed_alike_is_kept():
    """The cutoff is Bonferroni over the parameters tested: over 200 random failure patterns against 13
    unrelated draws, at most about 5 % of them name a parameter (2/sqrt(n) named one in about half)."""
    rng = np.random.default_rng(4)
    named = 0
    for trial in range(200):
        samples = [{}] + [{f"p{j}": rng.uniform(0.9, 1.1) for j in range(13)} for _ in range(50)]
        over = {k: (1.5 if rng.uniform() < 0.3 else 0.5) for k in range(1, 51)}
        d = tolerance_sensitivity(samples, {"overshoot": over})
        named += bool(d["criteria"][0]["parameters"])
    assert named <= 0.09 * 200
    # every sample never settles: the criterion is reported, with nothing to rank
    samples = _draws(20)
    d = tolerance_sensitivity(samples, {"settling": {k: math.inf for k in range(1, 21)},
                                        "overshoot": {k: (1.2 if k == 3 else 0.5) for k in range(1, 21)}})
    crits = {c["criterion"]: c for c in d["criteria"]}
    assert crits["settling"]["failing_samples"] == 20 and crits["settling"]["parameters"] == []
    assert crits["overshoot"]["failing_samples"] == 1


def test_a_parameter_missing_from_some_samples_still_counts_among_those_tested():
    samples = _draws(40)
    for k in (3, 7, 11):  # these samples did not draw R
        del samples[k]["R"]
    over = {k: 1.0 + 8.0 * (1.2 - s["a1"]) / 1.2 for k, s in enumerate(samples) if s}
    d = tolerance_sensitivity(samples, {"overshoot": over})
    # a1, I_L and R vary (R over the 37 samples that draw it); l is constant
    assert d["parameters_tested"] == 3 and d["threshold"] == pytest.approx(cutoff(40, 3))
    assert [p["name"] for p in d["criteria"][0]["parameters"]] == ["a1"]
