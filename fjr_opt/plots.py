"""Matplotlib figures of simulations, verification reports and identification fits (Agg backend).

Each figure is rendered in memory and written by :mod:`fjr_opt._io`
(atomically; a report's figures as one set, complete or not at all). The
file type of a run's figure follows the suffix (:data:`FIGURE_SUFFIXES`); any
other suffix, or none, is refused before anything is drawn.
:func:`plot_fit` returns the figure of an identification fit (and writes it
if given a path), :func:`figure_png` renders a figure to PNG bytes. Nothing
is shown on screen and no global pyplot state is used.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from ._io import atomic_write, atomic_write_many
from .errors import OutputError

__all__ = ["FIGURE_SUFFIXES", "figure_format", "render_result", "plot_result", "plot_report",
           "report_figure_names", "render_report", "plot_envelope", "plot_memberships", "plot_fit",
           "figure_png"]

#: Figure file types, by suffix (matplotlib's Agg backend writes them without extra packages).
FIGURE_SUFFIXES: dict[str, str] = {".png": "png", ".pdf": "pdf", ".svg": "svg"}


def figure_format(path) -> str:
    """The figure format of ``path`` from its suffix.

    Raises
    ------
    OutputError
        No suffix, or one that is not in :data:`FIGURE_SUFFIXES`.
    """
    suffix = Path(path).suffix
    fmt = FIGURE_SUFFIXES.get(suffix.lower())
    if fmt is None:
        known = ", ".join(list(FIGURE_SUFFIXES)[:-1]) + " or " + list(FIGURE_SUFFIXES)[-1]
        what = f"the suffix {suffix!r} is not a figure type" if suffix else "it has no file suffix"
        raise OutputError(f"{path}: cannot write a figure there: {what}; give a file name ending in {known}")
    return fmt


def _figure(rows: int, height: float = 2.2):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, height * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    return fig, axes


def _render(fig, fmt: str = "png") -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=110)
    return buf.getvalue()


def _save(render, path) -> Path:
    """Render ``render(fmt)`` for ``path``'s figure type and write it atomically."""
    fmt = figure_format(path)
    return atomic_write(path, render(fmt))


def plot_result(result, path) -> Path:
    """One run: link and gearbox angle with the setpoint and the law's reference, V, V_ctrl and
    the feed-forward V_ff, i_a, memberships."""
    return _save(lambda fmt: render_result(result, fmt), path)


def render_result(result, fmt: str = "png") -> bytes:
    """The figure of :func:`plot_result` as file content (``fmt``: png, pdf or svg).

    A tracking run has a fifth panel: ``e^T P e`` against the boundary of the
    certified ellipsoid ``E``.
    """
    levels = result.info.get("levels")
    fig, ax = _figure(4 if levels is None else 5)
    t = result.t
    m = result.metrics
    ax[0].plot(t, np.degrees(result.theta_d), "k--", lw=1, label="theta_d")
    tk = t[:-1]
    ax[0].plot(t, np.degrees(result["theta1"]), lw=1.4, label="theta1 (link)")
    ax[0].plot(t, np.degrees(result["theta2"]), lw=1, alpha=0.7, label="theta2 (gearbox)")
    if len(result.ref) and result.info.get("law") == "tracking":
        # the reference move, drawn over the response (the set-point law's reference is theta_d)
        ax[0].plot(tk, np.degrees(result["theta1_ref"]), "k:", lw=1.2, label="theta1_ref (reference)")
    ax[0].set_ylabel("angle [deg]")
    ax[0].legend(loc="lower right", fontsize=8)
    settle = "unsettled" if math.isinf(m.settling_time) else f"{m.settling_time:.2f} s"
    ax[0].set_title(f"2% settling {settle}, overshoot {m.overshoot:.1f} %, "
                    f"sse {math.degrees(m.steady_state_error):.3f} deg"
                    + (f", DIVERGED at {m.diverged_at:.2f} s" if m.diverged else ""), fontsize=9)
    ax[1].step(tk, result.V, where="post", lw=0.8, label="V (applied)")
    ax[1].plot(tk, result.V_ctrl, lw=1, label="V_ctrl (law)")
    if len(result.ref):
        ax[1].plot(tk, result["V_ff"], "k:", lw=1.2, label="V_ff (feed-forward)")
    ax[1].set_ylabel("voltage [V]")
    ax[1].legend(loc="upper right", fontsize=8)
    ax[2].plot(t, result["i_a"], lw=1)
    ax[2].set_ylabel("i_a [A]")
    for i, lab in enumerate(result.rule_labels):
        ax[3].plot(tk, result.h[:, i], lw=1, label=lab)
    ax[3].set_ylabel("h_i")
    ax[3].set_ylim(-0.05, 1.05)
    ax[3].legend(loc="upper right", fontsize=7, ncol=2)
    if levels is not None:
        ax[4].semilogy(tk, np.maximum(levels, 1e-6), lw=1, label="e'Pe")
        ax[4].axhline(1.0, color="r", ls="--", lw=1, label="boundary of E")
        ax[4].set_ylabel("e'Pe")
        ax[4].legend(loc="best", fontsize=8)
    ax[-1].set_xlabel("t [s]")
    return _render(fig, fmt)


def plot_envelope(env, path) -> Path:
    """A (setpoint, dither) group: link angle, V and i_a with the Monte-Carlo envelope."""
    return _save(lambda fmt: _render_envelope(env, fmt), path)


def _render_envelope(env, fmt: str = "png") -> bytes:
    tracking = getattr(env, "start", None) is not None
    fig, ax = _figure(4 if tracking else 3)
    t = env.t
    tk = t[:-1]
    sp = math.degrees(env.setpoint)
    step = sp - (math.degrees(env.start) if tracking else 0.0)
    ax[0].axhline(sp, color="k", ls="--", lw=1, label="target")
    if tracking:
        ax[0].step(tk, np.degrees(env.theta1_ref_nom), where="post", color="k", lw=0.8, label="reference")
    ax[0].fill_between(t, np.degrees(env.theta1_lo), np.degrees(env.theta1_hi), alpha=0.3,
                       label=f"envelope ({env.runs} runs)")
    ax[0].plot(t, np.degrees(env.theta1_nom), lw=1.2, label="first run (nominal)")
    ax[0].axhspan(sp - 0.02 * abs(step), sp + 0.02 * abs(step), color="g", alpha=0.1, label="2 % band")
    ax[0].set_ylabel("theta1 [deg]")
    ax[0].legend(loc="best", fontsize=8)
    what = (f"move {math.degrees(env.start):.4g} -> {sp:.4g} deg" if tracking else f"step to {sp:g} deg")
    ax[0].set_title(f"{what}, vibration signal {'on' if env.dither else 'off'}", fontsize=9)
    if tracking:
        ax[3].semilogy(tk, np.maximum(env.level_hi, 1e-6), lw=0.8, alpha=0.6, label="max over the runs")
        ax[3].semilogy(tk, np.maximum(env.level_nom, 1e-6), lw=1.2, label="first run (nominal)")
        ax[3].axhline(1.0, color="r", ls="--", lw=1, label="boundary of E")
        ax[3].set_ylabel("e'Pe")
        ax[3].legend(loc="best", fontsize=8)
    ax[1].fill_between(tk, env.V_lo, env.V_hi, alpha=0.3, step="post")
    ax[1].step(tk, env.V_nom, where="post", lw=0.8)
    ax[1].set_ylabel("V [V]")
    ax[2].fill_between(t, env.ia_lo, env.ia_hi, alpha=0.3)
    ax[2].plot(t, env.ia_nom, lw=1)
    ax[2].set_ylabel("i_a [A]")
    ax[-1].set_xlabel("t [s]")
    return _render(fig, fmt)


def plot_memberships(env, path) -> Path:
    """Rule weights of a group's first (nominal) run."""
    return _save(lambda fmt: _render_memberships(env, fmt), path)


def _render_memberships(env, fmt: str = "png") -> bytes:
    fig, ax = _figure(1, height=2.6)
    tk = env.t[:-1]
    for i, lab in enumerate(env.rule_labels):
        ax[0].plot(tk, env.h_nom[:, i], lw=1, label=lab)
    ax[0].set_ylim(-0.05, 1.05)
    ax[0].set_ylabel("h_i")
    ax[0].set_xlabel("t [s]")
    ax[0].legend(loc="upper right", fontsize=7, ncol=2)
    what = (f"step to {math.degrees(env.setpoint):g} deg" if getattr(env, "start", None) is None
            else f"move {math.degrees(env.start):.4g} -> {math.degrees(env.setpoint):.4g} deg")
    ax[0].set_title(f"memberships, {what}, "
                    f"vibration {'on' if env.dither else 'off'} (nominal run)", fontsize=9)
    return _render(fig, fmt)


def _group_tag(setpoint: float, dither: bool, start: float | None = None) -> str:
    where = (f"{math.degrees(setpoint):g}deg" if start is None
             else f"{math.degrees(start):.4g}to{math.degrees(setpoint):.4g}deg")
    return f"{where}_{'dither' if dither else 'nodither'}".replace("-", "m")


def report_figure_names(setpoints, dither, moves=None) -> list[str]:
    """The file names :func:`plot_report` writes for these setpoints (rad) and dither settings.

    Two per (setpoint, dither) group, in the order of the report's groups
    (dither settings outer, setpoints inner): ``response_<tag>.png`` and
    ``memberships_<tag>.png``, with ``<tag>`` e.g. ``45deg_dither`` or
    ``m45deg_nodither``. A tracking report gives its ``moves``
    (``(from, to)`` pairs, rad) instead: tags such as ``0to45deg_dither``.
    """
    out = []
    for d in dither:
        for sp in (moves if moves is not None else setpoints):
            tag = _group_tag(sp[1], bool(d), sp[0]) if moves is not None else _group_tag(sp, bool(d))
            out += [f"response_{tag}.png", f"memberships_{tag}.png"]
    return out


def render_report(report) -> dict[str, bytes]:
    """The PNG figures of a verification report, ``{file name: content}`` (see :func:`report_figure_names`)."""
    files: dict[str, bytes] = {}
    for env in report.envelopes:
        tag = _group_tag(env.setpoint, env.dither, getattr(env, "start", None))
        files[f"response_{tag}.png"] = _render_envelope(env)
        files[f"memberships_{tag}.png"] = _render_memberships(env)
    return files


def plot_report(report, directory) -> list[Path]:
    """All figures of a verification report: per group, the envelope and the memberships.

    Every figure is rendered first (:func:`render_report`); then the set is
    written into ``directory`` (created if missing) by
    :func:`fjr_opt._io.atomic_write_many`: all of them or, on a failure, none.
    """
    files = render_report(report)
    if not files:
        raise OutputError(f"{directory}: the report has no runs to plot")
    return atomic_write_many({Path(directory) / name: data for name, data in files.items()})


# ---------------------------------------------------------------------------
# identification: residual plots
# ---------------------------------------------------------------------------
def plot_fit(result, path: str | Path | None = None):
    """The residual plot of an identification fit (matplotlib, Agg; no global pyplot state).

    Parameters
    ----------
    result : fjr_opt.identify.FitResult
    path : str or Path, optional
        Write a PNG there (atomically).

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.figure import Figure

    s = result.series
    res = (f"weighted residual std. {result.sigma:.3g}" if result.residual_unit == "1"
           else f"residual std. {result.sigma:.3g} {result.residual_unit}")
    title = f"{result.kind} fit of {', '.join(result.names)} ({result.log_source or 'log'}; {res})"
    if result.kind == "dynamics":
        chans = [c for c in ("theta1", "theta2", "i_a") if f"meas_{c}" in s]
        fig = Figure(figsize=(10, 2.6 * len(chans) + 0.6), layout="constrained")
        axes = fig.subplots(len(chans), 2, squeeze=False, sharex=True)
        unit = {"theta1": "rad", "theta2": "rad", "i_a": "A"}
        for k, c in enumerate(chans):
            a, b = axes[k]
            a.plot(s["time"], s[f"meas_{c}"], ".", ms=1.5, label="measured")
            a.plot(s["time"], s[f"fit_{c}"], "-", lw=1, label="model")
            a.set_ylabel(f"{c} [{unit[c]}]")
            b.plot(s["time"], s[f"meas_{c}"] - s[f"fit_{c}"], lw=0.6)
            b.set_ylabel(f"residual [{unit[c]}]")
            if k == 0:
                a.legend(loc="best", fontsize="small")
        axes[-1][0].set_xlabel("time [s]")
        axes[-1][1].set_xlabel("time [s]")
    elif result.kind == "friction":
        fig = Figure(figsize=(10, 4.2), layout="constrained")
        a, b = fig.subplots(1, 2)
        a.plot(s["omega"], s["torque"], "o", ms=4, label="plateaus: U_in - F_Va w")
        a.plot(s["omega_grid"], s["fit_grid"], "-", label="fitted U_Ca (2.8)")
        a.axhline(result.derived.get("S_f", np.nan), ls=":", c="gray", lw=0.8)
        a.axhline(-result.derived.get("S_f", np.nan), ls=":", c="gray", lw=0.8, label="+/- S_f")
        a.set_xlabel("gearbox speed w [rad/s]")
        a.set_ylabel("friction torque [N m]")
        a.legend(loc="best", fontsize="small")
        b.plot(s["omega"], s["residual"], "o", ms=4)
        b.axhline(0, c="k", lw=0.6)
        b.set_xlabel("gearbox speed w [rad/s]")
        b.set_ylabel("torque residual [N m]")
    else:
        fig = Figure(figsize=(10, 4.2), layout="constrained")
        a, b = fig.subplots(1, 2)
        a1 = float(s["a1_ref"][0])
        a.plot(s["phi"], s["torque"] - a1 * s["phi"], ".", ms=2, c="0.6", label="data")
        if s["fitted_smooth"][0]:
            a.plot(s["phi_grid"], s["smooth_grid"] - a1 * s["phi_grid"], "-", label="smooth (2.14)")
            b.plot(s["phi"], s["residual_smooth"], ".", ms=2, label="smooth (2.14)")
        if s["fitted_asym"][0]:
            a.plot(s["phi_grid"], s["asym_grid"] - a1 * s["phi_grid"], "--",
                   label="asymmetric (2.12)")
            b.plot(s["phi"], s["residual_asym"], ".", ms=2, label="asymmetric (2.12)")
        a.set_xlabel("deflection phi [rad]")
        a.set_ylabel(f"torque - a1 phi [N m]  (a1 = {a1:.4g})")
        a.legend(loc="best", fontsize="small")
        b.legend(loc="best", fontsize="small")
        b.axhline(0, c="k", lw=0.6)
        b.set_xlabel("deflection phi [rad]")
        b.set_ylabel("torque residual [N m]")
    fig.suptitle(title, fontsize="medium")
    if path is not None:
        atomic_write(path, figure_png(fig))
    return fig


def figure_png(fig, dpi: int = 110) -> bytes:
    """The PNG of a matplotlib figure, as bytes (to be written with the files it belongs to)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()
