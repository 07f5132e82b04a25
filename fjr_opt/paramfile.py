"""Writing parameter files: a model file with identified values put in.

:mod:`~fjr_opt.params` reads a parameter file (``fjr-opt/model/1``); this
module writes the new one that ``fjr-opt identify`` makes from it. The model
file is edited with tomlkit, which keeps its comments and layout: only the
inline table of each identified value is replaced, by ::

    { value = ..., unit = "<the file's unit>", tol = <coverage * sigma / |value|>,
      note = "identified ..." }

(``min``/``max`` when that interval reaches zero; ``assumed`` is dropped), and a
provenance comment (date, model and log hashes, fit kind, every estimate with
its standard error) goes on top. Motor constants of a file with
``referred = "motor"`` are converted back to the motor side, and the motor-side
factors that enter only the identified constant (the efficiencies of ``K_m``,
the gear's inertia and damping of ``J`` and ``F_Va``: :data:`FOLDED`) are written
exact, so that the new file's referred constant has the identified tolerance.

:func:`write_params` renders everything in memory, checks the new file by
loading it back, and writes it (with the residual plot, if asked for) as one
set of files through :func:`fjr_opt._io.atomic_write_many`: on any error,
nothing is written. It refuses, unless ``force``: an output that exists, an
output that is the model file, and estimates that differ from the model
file's values by more than :data:`SUSPECT_FACTOR` (:func:`suspect_changes`).

The fit results come from :mod:`fjr_opt.identify` (a
:class:`~fjr_opt.identify.FitResult`); this module does not import it, so that
the identification stages can use the parameter locations defined here.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from datetime import datetime, timezone
from pathlib import Path
from typing import Mapping

import tomlkit
from tomlkit.exceptions import TOMLKitError
from tomlkit.items import InlineTable

from ._io import atomic_write, atomic_write_many, check_outputs
from .errors import OutputExistsError, ParameterError, SuspectEstimateError
from .params import _MOTOR_SIDE, _SCHEMA, UNITS, Params, Quantity, params_from_dict

__all__ = [
    "FOLDED",
    "LOCATION",
    "SUSPECT_FACTOR",
    "param_quantity",
    "suspect_changes",
    "render_params",
    "write_params",
]

_FRICTION_KEYS = {"beta": "beta", "A": "A", "B": "B", "C": "C", "S_f": "static", "C_f": "kinetic"}

#: Plant parameter name (:data:`~fjr_opt.plant.PARAM_NAMES`) -> (section, key)
#: in an output-referred parameter file (friction keys lie in the friction set's
#: section, ``[friction.<set>]``).
LOCATION: Mapping[str, tuple[str, str]] = {
    "m_L": ("link", "mass"), "l": ("link", "length"), "I_L": ("link", "inertia"),
    "g": ("link", "gravity"), "F_VL": ("link", "viscous"), "F_CL": ("link", "coulomb"),
    "c_CL": ("link", "coulomb_slope"), "m_P": ("link", "payload"),
    **{n: ("spring", n) for n in _SCHEMA["spring"]},
    "R": ("motor", "resistance"), "L": ("motor", "inductance"),
    "K_m": ("motor", "torque_constant"), "K_b": ("motor", "backemf_constant"),
    "J": ("motor", "inertia"), "F_Va": ("motor", "viscous"), "i_max": ("motor", "current_max"),
    **{n: ("friction", k) for n, k in _FRICTION_KEYS.items()},
    "backlash": ("backlash", "width"),
}

#: An estimate more than this factor above or below the model file's value is suspect.
SUSPECT_FACTOR = 10.0


def param_quantity(params: Params, name: str, friction: str = "no_vibration") -> Quantity:
    """The :class:`~fjr_opt.params.Quantity` of plant parameter ``name`` in ``params``.

    Parameters
    ----------
    params : Params
    name : str
        A key of :data:`LOCATION`.
    friction : str
        The friction set friction parameters are taken from.
    """
    sec, key = LOCATION[name]
    if sec == "friction":
        return getattr(params.friction[friction], key)
    if sec == "backlash":
        return params.backlash
    return getattr({"link": params.link, "spring": params.spring, "motor": params.motor}[sec], key)


def suspect_changes(params: Params, result, factor: float = SUSPECT_FACTOR
                    ) -> dict[str, tuple[float, float]]:
    """The estimates that differ from the model file's values by more than ``factor``.

    A value is suspect when ``|estimate| > factor |prior|`` or
    ``|estimate| < |prior| / factor``, with ``prior`` the model file's nominal
    value (SI, referred to the gearbox output). A prior of zero has no scale
    to compare with and is never flagged.

    Parameters
    ----------
    params : Params
        The model file the fit started from.
    result : FitResult
        Its fitted (``estimate``) and derived (``derived``) values count.
    factor : float

    Returns
    -------
    dict
        ``{name: (prior, estimate)}``, in the result's order.
    """
    fs = result.friction_set or "no_vibration"
    out = {}
    for n, v in result.values().items():
        prior = param_quantity(params, n, fs).nominal
        if prior != 0.0 and not (abs(prior) / factor <= abs(v) <= factor * abs(prior)):
            out[n] = (float(prior), float(v))
    return out


def _fmt_tol(x: float) -> float:
    """A relative tolerance rounded up to 3 significant digits."""
    if x <= 0:
        return 0.0
    e = math.floor(math.log10(x)) - 2
    return float(f"{math.ceil(x / 10.0**e - 1e-9) * 10.0**e:.3g}")


#: Motor-side fields that enter only the referred constant fitted as a whole (``K_m,out = N eta_g eta_m k_t``,
#: ``J_out = N^2 J_rotor + J_gear``, ``F_Va,out = N^2 F_rotor + F_gear``): once that constant is identified their
#: own tolerances no longer apply (a draw of them would spread the identified constant again), so
#: :func:`render_params` writes them exact.
FOLDED: Mapping[str, tuple[str, ...]] = {"K_m": ("gear_efficiency", "motor_efficiency"), "J": ("gear_inertia",),
                                        "F_Va": ("gear_viscous",)}


def _file_targets(doc: Mapping, result):
    """For each value to write: (name, section path, key, value, std. error, motor-side?).

    Value and error are SI, converted to the motor side for a motor-referred file.
    """
    motor_side = isinstance(doc.get("motor"), dict) and doc["motor"].get("referred") == "motor"
    out = []
    for n, v in result.values().items():
        e = result.errors()[n]
        sec, key = LOCATION[n]
        path = (sec, result.friction_set) if sec == "friction" else (sec,)
        a, b = 1.0, 0.0
        if sec == "motor" and motor_side:
            m = doc["motor"]

            def si(k, default):
                if k not in m:
                    return default
                t = m[k]
                return float(t["value"]) * UNITS[_MOTOR_SIDE[k][0]][t["unit"]]

            N = si("gear_ratio", 1.0)
            eta = si("gear_efficiency", 1.0) * si("motor_efficiency", 1.0)
            conv = {"J": ("rotor_inertia", N * N, si("gear_inertia", 0.0)),
                    "F_Va": ("viscous", N * N, si("gear_viscous", 0.0)),
                    "K_m": ("torque_constant", N * eta, 0.0),
                    "K_b": ("backemf_constant", N, 0.0)}
            key, a, b = conv.get(n, (key, 1.0, 0.0))
        out.append((n, path, key, (v - b) / a, e / a, motor_side and sec == "motor"))
    return out


def _dimension(path, key, motor_side: bool) -> tuple[str, str]:
    if motor_side:
        return _MOTOR_SIDE[key]
    return _SCHEMA[path[0]][key]


def _one_line(s) -> str:
    """``s`` as text fit for a one-line comment."""
    return " ".join(str(s).splitlines())


def _section(doc, path):
    """The (tomlkit or plain) table at ``path`` in ``doc``, or None."""
    t = doc
    for p in path:
        if not isinstance(t, Mapping) or p not in t:
            return None
        t = t[p]
    return t if isinstance(t, Mapping) else None


def _put(table, key: str, fields: Mapping[str, object]) -> None:
    """Replace ``table[key]`` by a table of ``fields``, keeping its comment and layout.

    An inline table is replaced by a new one (tomlkit keeps the comment after
    it); a table written as a section or with dotted keys is edited in place.
    """
    old = table[key]
    if isinstance(old, InlineTable):
        pairs = ", ".join(f"{k} = {tomlkit.item(v).as_string()}" for k, v in fields.items())
        table[key] = tomlkit.parse(f"x = {{ {pairs} }}")["x"]
        return
    for k in [k for k in old if k not in fields]:
        del old[k]
    for k, v in fields.items():
        old[k] = v


def render_params(model_text: str, result, *, model_name: str = "",
                  model_sha256: str = "", coverage: float = 2.0, date: str | None = None) -> str:
    """The text of a new parameter file: the model file with the fitted values replaced.

    Each fitted (and derived) value's table becomes
    ``{ value = ..., unit = "<the file's unit>", tol = <coverage * sigma / |value|>,
    note = "identified ..." }`` (``min``/``max`` when the interval reaches
    zero), ``assumed`` is dropped, and a provenance comment (date, model and
    log hashes, fit kind, estimates with standard errors) goes on top. Every
    other line of the model file, comments included, is kept as it is. The
    text is checked by loading it back before it is returned.

    Parameters
    ----------
    model_text : str
        The model file's text (TOML, ``fjr-opt/model/1``).
    result : FitResult
    model_name, model_sha256 : str
        For the provenance (file name only, never a path).
    coverage : float
        The written uncertainty interval is ``+/- coverage`` standard errors.
    date : str, optional
        ISO time for the provenance (default: now, UTC).

    Raises
    ------
    ParameterError
        The model file is not TOML or lacks a value to replace, or the
        estimates do not make a valid parameter file (e.g. a positive
        parameter whose interval reaches zero).
    """
    name = model_name or "model"
    try:
        plain = tomllib.loads(model_text)
        doc = tomlkit.parse(model_text)
    except (tomllib.TOMLDecodeError, TOMLKitError) as exc:
        raise ParameterError(f"{name}: not valid TOML ({exc})") from None
    if not coverage > 0:
        raise ParameterError(f"coverage must be positive, got {coverage}")
    date = date or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    short = (result.log_sha256 or "")[:12]
    old_motor = plain.get("motor", {}) if isinstance(plain.get("motor"), dict) else {}
    for n, path, key, v, e, motor_side in _file_targets(plain, result):
        label = ".".join(path) + "." + key
        old, table = _section(plain, path), _section(doc, path)
        if old is None or table is None or not isinstance(old.get(key), dict):
            raise ParameterError(f"{name}: cannot find {label} (write it as "
                                 f"{key} = {{ value = ..., unit = ... }} under [{'.'.join(path)}])")
        old = old[key]
        dim, constraint = _dimension(path, key, motor_side)
        unit = old.get("unit")
        if unit not in UNITS[dim]:
            raise ParameterError(f"{name}: {label}: unit {unit!r} is not a unit of {dim}")
        f = UNITS[dim][unit]
        vf, ef = float(v / f), float(e / f)
        half = coverage * ef
        if not (math.isfinite(vf) and math.isfinite(half)):
            raise ParameterError(f"{label}: the estimate or its standard error is not finite")
        note = (f"identified ({result.kind} fit of {result.log_source or 'log'} {short}, "
                f"{date[:10]}): {vf:.6g} +/- {ef:.3g} {unit} (1 sigma); file value was "
                f"{old.get('value')!r}")
        fields: dict[str, object] = {"value": vf, "unit": unit}
        if half == 0.0:
            pass
        elif vf != 0.0 and _fmt_tol(half / abs(vf)) < 1.0:
            fields["tol"] = _fmt_tol(half / abs(vf))
        else:
            lo, hi = vf - half, vf + half
            if constraint == "nonneg":
                lo = max(lo, 0.0)
            if constraint == "pos" and lo <= 0.0:
                raise ParameterError(
                    f"{label} = {vf:.6g} +/- {ef:.3g} {unit}: the log determines it too poorly to "
                    f"write a valid parameter file (its {coverage:g}-sigma interval reaches 0); "
                    f"fit fewer parameters or use a more exciting log"
                )
            fields.update(min=float(lo), max=float(hi))
        fields["note"] = note
        _put(table, key, fields)
        if motor_side:
            for fk in FOLDED.get(n, ()):
                f_old = old_motor.get(fk)
                if isinstance(f_old, dict) and any(k in f_old for k in ("tol", "min", "max", "assumed")):
                    exact = {k: v for k, v in f_old.items() if k not in ("tol", "min", "max", "note", "assumed")}
                    exact["note"] = (f"exact since {n} at the gearbox output was identified as a whole "
                                     f"({result.kind} fit of {result.log_source or 'log'} {short}, {date[:10]}); "
                                     f"its tolerance was folded into {n}'s")
                    _put(table, fk, exact)
    fit_set = f" (friction set {result.friction_set})" if result.kind == "friction" else ""
    residuals = (" (residuals weighted by each channel's noise level)"
                 if result.residual_unit == "1" else f" {result.residual_unit}")
    head = [
        f"---- fjr-opt identify, {date} " + "-" * max(0, 40 - len(date)),
        f"model: {model_name or '?'} (sha256 {model_sha256 or '?'})",
        f"log:   {result.log_source or '?'} (sha256 {result.log_sha256 or '?'})",
        f"fit:   {result.kind}{fit_set} of {', '.join(result.names)}; {result.n_data} "
        f"residuals, residual std. {result.sigma:.3g}{residuals}",
    ]
    for n in result.names:
        head.append(f"  {n} = {result.estimate[n]:.6g} +/- {result.stderr[n]:.3g} "
                    f"{result.units.get(n, '')} (1 sigma; start {result.start[n]:.6g})")
    for n, v in result.derived.items():
        head.append(f"  {n} = {v:.6g} +/- {result.derived_stderr[n]:.3g} "
                    f"{result.units.get(n, '')} (derived by (2.9))")
    head.append(f"written tolerances are +/- {coverage:g} standard errors (SI values above)")
    head.append("-" * 60)
    text = "".join(f"# {_one_line(h)}\n" for h in head) + tomlkit.dumps(doc)
    if not text.endswith("\n"):
        text += "\n"
    # the check: the new file loads and carries the estimates
    try:
        new = params_from_dict(tomllib.loads(text), source=model_name)
    except tomllib.TOMLDecodeError as exc:  # pragma: no cover - tomlkit wrote it
        raise ParameterError(f"internal error: the new parameter file is not TOML ({exc})") from None
    except ParameterError as exc:
        raise ParameterError(f"the estimates do not make a valid parameter file: {exc}") from None
    fs = result.friction_set or "no_vibration"
    for n, v in result.values().items():
        got = param_quantity(new, n, fs).nominal
        if not math.isclose(got, v, rel_tol=1e-9, abs_tol=1e-12 * max(1.0, abs(v))):
            raise ParameterError(f"internal error: {n} reads back as {got!r}, not {v!r}")
    return text


def write_params(model_path: str | Path, result, out_path: str | Path, *,
                 force: bool = False, coverage: float = 2.0, date: str | None = None,
                 plot: str | Path | None = None) -> Path:
    """Write the identified parameter file (and its residual plot) as one set of files.

    Everything is rendered in memory first (the new file is checked by
    loading it back, the plot rendered to PNG bytes); only then are the files
    written, together, through :func:`fjr_opt._io.atomic_write_many`: the set
    appears complete or not at all. A missing output directory is created.

    Parameters
    ----------
    model_path : str or Path
        The model file the fit started from.
    result : FitResult
    out_path : str or Path
        The new parameter file.
    force : bool
        Overwrite ``out_path`` and ``plot`` if they exist (even if one is the
        model file), and write estimates that :func:`suspect_changes` flags.
    coverage, date
        See :func:`render_params`.
    plot : str or Path, optional
        Also write the residual plot (PNG, :func:`fjr_opt.plots.plot_fit`) there.

    Raises
    ------
    OutputExistsError
        ``out_path`` or ``plot`` exists and ``force`` is false.
    OutputError
        An output is the model file (without ``force``), both outputs are
        the same file, or a file cannot be written.
    SuspectEstimateError
        An estimate differs from the model file's value by more than
        :data:`SUSPECT_FACTOR` and ``force`` is false.
    ParameterError
        The model file cannot be read, or see :func:`render_params`.
    """
    model_path, out_path = Path(model_path), Path(out_path)
    outputs = [out_path] + ([Path(plot)] if plot is not None else [])
    check_outputs(outputs, [model_path], force=force)
    for path in outputs:
        if path.exists() and not force:
            raise OutputExistsError(f"{path}: exists; refusing to overwrite it (use --force)")
    try:
        data = model_path.read_bytes()
        model_text = data.decode("utf-8")
    except OSError as exc:
        raise ParameterError(f"{model_path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ParameterError(f"{model_path}: not a UTF-8 text file") from None
    text = render_params(model_text, result, model_name=model_path.name,
                         model_sha256=hashlib.sha256(data).hexdigest(), coverage=coverage, date=date)
    if not force:
        prior = params_from_dict(tomllib.loads(model_text), source=model_path.name)
        suspect = suspect_changes(prior, result)
        if suspect:
            raise SuspectEstimateError(
                f"{model_path}: the {result.kind} fit of {result.log_source or 'the log'} gives "
                + "; ".join(f"{n} = {v:.6g} {result.units.get(n, '')}, {_times(v, p)} this "
                            f"file's {p:.6g}" for n, (p, v) in suspect.items())
                + f" (more than {SUSPECT_FACTOR:g}x off: is the log in the units its header "
                  f"says?); nothing written (give --force to write it all the same)",
                suspect)
    if plot is None:
        atomic_write(out_path, text.encode("utf-8"))
    else:
        from .plots import figure_png, plot_fit

        atomic_write_many({out_path: text.encode("utf-8"), Path(plot): figure_png(plot_fit(result))})
    return out_path


def _times(v: float, prior: float) -> str:
    """``v`` relative to ``prior`` in words: ``"1e+06 times"`` or ``"1/50 of"``."""
    r = abs(v / prior)
    return f"{r:.3g} times" if r >= 1 else f"1/{1 / r:.3g} of" if r > 0 else "0 times"
