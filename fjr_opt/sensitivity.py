"""Which tolerances a verification's failing runs grow with: a diagnosis, not part of the verdict.

When tolerance samples fail a criterion, the lab's question is which
parameter to measure better. :func:`tolerance_sensitivity` answers it from the
runs :func:`fjr_opt.verify.verify` has made, with no new simulation: for each
criterion some sample fails, it takes each sample's worst run against that
criterion (the run's value over its bound, above 1 a failure), counted from the
bound up: every passing sample ties at 1, a failing one ranks by how far it
exceeds the bound. It ranks the sampled parameters by the rank correlation of
their drawn values with that (Spearman's ``rho`` over the samples). So the
ranking is about the failures and their size, not about what moves the value
among the passing samples (a heavier declared payload slows every move, which
says nothing about the few samples that fail), and a run that never settles,
capped at :data:`SCORE_CAP`, is the worst rank, not an outlier that swamps the
rest. A parameter is named only where ``|rho|`` exceeds what ``m`` unrelated
parameters reach by chance: ``rho`` of an unrelated parameter over ``n``
independent samples is about normal with standard deviation
``1 / sqrt(n - 1)``, and the cutoff ``z(1 - 0.025 / m) / sqrt(n - 1)``
(Bonferroni over the ``m`` sampled parameters) names one of them by chance in
at most about 5 % of the criteria.

A parameter named here is one whose tolerance the failures depend on: narrowing
it (``fjr-opt identify`` fits it from a lab log, docs/logs.md) is where to
start. A correlation is not a proof of cause, and parameters drawn together
(a motor-side file's torque and back-EMF constants are one draw) share it.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
from scipy.stats import norm, rankdata

__all__ = ["MIN_SAMPLES", "SCORE_CAP", "cutoff", "tolerance_sensitivity", "sensitivity_text"]

#: Fewer tolerance samples than this give no ranking (a correlation over fewer means little).
MIN_SAMPLES = 8
#: A run's value over its bound is capped here (a run that never settles, or diverged, scores this).
SCORE_CAP = 10.0
#: At most this many parameters are named per criterion.
TOP = 4
#: Sampled quantities that are not tolerances: the payload is drawn from the range the law covers and is
#: declared to it (the plant's name for it, :data:`fjr_opt.plant.PARAM_NAMES`); identification does not narrow it.
NOT_TOLERANCES = {"m_P": "the payload, declared: not a tolerance"}


def tolerance_sensitivity(samples: Sequence[Mapping[str, float]],
                          scores: Mapping[str, Mapping[int, float]]) -> dict | None:
    """Rank the sampled parameters by their correlation with each failing criterion.

    Parameters
    ----------
    samples : sequence of mapping
        The verification's parameter samples (``samples[k]`` the drawn values
        of sample ``k``; the nominal plant's ``{}`` and any sample without
        draws are left out).
    scores : mapping of criterion name to {sample index: score}
        Each sample's worst run against the criterion: its value over its
        bound (above 1 fails), capped at :data:`SCORE_CAP`.

    Returns
    -------
    dict or None
        None with fewer than :data:`MIN_SAMPLES` drawn samples or no failing
        sample. Otherwise ``{"samples": n, "parameters_tested": m,
        "threshold": cutoff(n, m), "criteria": [...]}``, one entry per
        criterion some sample fails (most failing samples first):
        ``{"criterion", "failing_samples", "parameters": [{"name", "rho",
        "worse_when": "high" | "low", "failing_shift_pct"}, ...]}`` (empty
        when every sample scores alike) with ``|rho|`` above the cutoff (:func:`cutoff`), largest
        first, at most :data:`TOP`. ``failing_shift_pct`` is the failing
        samples' mean of the parameter against all samples' mean, in % (NaN
        when every sample fails).
    """
    drawn = [k for k, s in enumerate(samples) if s]
    if len(drawn) < MIN_SAMPLES:
        return None
    names = sorted({n for k in drawn for n in samples[k]})
    n = len(drawn)
    # the parameters that vary, each over the samples that draw it (its finite values: a parameter missing
    # from some samples still counts in the Bonferroni m)
    m = max(1, sum(1 for name in names if _spread([float(samples[k].get(name, math.nan)) for k in drawn]) > 0.0))
    out = []
    for crit, by_sample in scores.items():
        y = np.array([min(float(by_sample.get(k, math.nan)), SCORE_CAP) for k in drawn])
        ok = np.isfinite(y)
        fail = ok & (y > 1.0)
        y = np.where(ok, np.maximum(y, 1.0), y)  # the passing samples tie at the bound
        if not fail.any() or ok.sum() < MIN_SAMPLES:
            continue
        params = []
        if np.ptp(y[ok]) == 0.0:  # every sample scores alike: nothing to rank
            out.append({"criterion": crit, "failing_samples": int(fail.sum()), "parameters": []})
            continue
        for name in names:
            x = np.array([float(samples[k].get(name, math.nan)) for k in drawn])
            use = ok & np.isfinite(x)
            if use.sum() < MIN_SAMPLES or np.ptp(x[use]) == 0.0:
                continue
            r = float(np.corrcoef(rankdata(x[use]), rankdata(y[use]))[0, 1])
            if not (abs(r) >= cutoff(int(use.sum()), m)):
                continue
            mean = float(x[use].mean())
            # (undefined when every sample fails: the failing samples are all of them)
            shift = (100.0 * (float(x[use & fail].mean()) - mean) / abs(mean)
                     if mean != 0.0 and (use & fail).any() and not (use & fail).sum() == use.sum() else math.nan)
            params.append({"name": name, "rho": r, "worse_when": "high" if r > 0 else "low",
                           "failing_shift_pct": shift})
        params.sort(key=lambda d: -abs(d["rho"]))
        out.append({"criterion": crit, "failing_samples": int(fail.sum()), "parameters": params[:TOP]})
    if not out:
        return None
    out.sort(key=lambda d: -d["failing_samples"])
    return {"samples": n, "parameters_tested": m, "threshold": cutoff(n, m), "criteria": out}


def _spread(values) -> float:
    """``max - min`` of the finite values (0 with fewer than two)."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    return float(x.max() - x.min()) if x.size > 1 else 0.0


def cutoff(n: int, m: int) -> float:
    """The ``|rho|`` a parameter must reach over ``n`` samples to be named among ``m`` tested ones.

    ``z(1 - 0.025 / m) / sqrt(n - 1)``: two-sided 5 %, Bonferroni over the
    ``m`` parameters, for ``rho`` of unrelated draws about normal with
    standard deviation ``1 / sqrt(n - 1)``.
    """
    return float(norm.ppf(1.0 - 0.025 / max(1, m)) / math.sqrt(max(1, n - 1)))


def sensitivity_text(d: Mapping) -> str:
    """The report's line for :func:`tolerance_sensitivity`'s result.

    Parameters
    ----------
    d : mapping
        What :func:`tolerance_sensitivity` returned (not None).

    Returns
    -------
    str
        One line: per criterion, the named parameters with their direction,
        ``rho`` and the failing samples' shift.
    """
    parts = []
    for c in d["criteria"]:
        head = f"{c['criterion']} ({c['failing_samples']} of {d['samples']} samples fail)"
        if not c["parameters"]:
            parts.append(f"{head}: no parameter above the noise")
            continue
        named = ", ".join(
            f"{p['name']} {p['worse_when']} ("
            + (f"{NOT_TOLERANCES[p['name']]}; " if p["name"] in NOT_TOLERANCES else "")
            + f"rho = {p['rho']:+.2f}"
            + (f"; {p['failing_shift_pct']:+.1f} % in failing samples" if math.isfinite(p["failing_shift_pct"])
               else "") + ")" for p in c["parameters"])
        parts.append(f"{head}: worse with {named}")
    return (f"tolerance sensitivity (diagnosis, not part of the verdict; rank correlation over {d['samples']} samples, "
            f"|rho| < {d['threshold']:.2f} is what {d['parameters_tested']} unrelated parameters reach by chance): " + "; ".join(parts)
            + ". Narrowing a named tolerance (fjr-opt identify fits it from a lab log, docs/logs.md) is where to "
            "start")
