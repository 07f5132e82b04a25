"""Parameter files: TOML → validated, frozen dataclasses in SI units.

A parameter file describes one robot. Each quantity is an inline table
``{ value = ..., unit = "...", tol = ... }`` (or ``min``/``max`` instead of
``tol``; ``assumed = true`` marks a value the source does not give). The loader
converts every value to SI, checks it, and returns a :class:`Params`.

Motor constants may be given referred to the gearbox output (as the paper's
Table 2 does) or motor-side, in a ``[motor]`` section with ``referred = "motor"``,
a gear ratio and efficiencies; the loader then refers them to the output::

    K_m,out  = N * eta_gear * eta_motor * K_m,motor      K_b,out = N * K_b,motor
    J_out    = N^2 * J_rotor + J_gear
    F_Va,out = N^2 * F_Va,motor + F_gear

``gear_efficiency`` (eta_gear) and ``motor_efficiency`` (eta_motor, both
optional, default 1, at most 1) scale the torque only, never the back-EMF:
this is the convention of Quanser's SRV02 servo (User Manual, Table 3.1, and
its ``d_model_param.m``: load torque ``eta_g K_g eta_m k_t i_m``, back-EMF
``k_m K_g dtheta_load``). ``gear_inertia`` (J_gear) and ``gear_viscous``
(F_gear, both optional, default 0) are given at the output, as catalogues
give the gear train's inertia and the equivalent damping "as seen at the
load"; ``viscous`` (motor side) is optional too (default 0). Quanser also
multiplies the rotor inertia by eta_g; the loader does not (a reflected
inertia is ``N^2 J``, whatever the losses).

The motor-side values behind the two referred constants are kept
(:class:`MotorSide`, ``Params.motor_side``) so that a Monte-Carlo draw can
take each catalogue value from its own interval, as the file states them,
rather than the product's interval (:func:`fjr_opt.verify.sample_parameters`).
A motor-side file whose torque and back-EMF constants are the same number
in SI units with the same interval states one constant of the motor
(``tau = k i`` and ``e = k omega`` are one constant by the power balance
``tau omega = e i``): a draw then takes the same value for both.

Gravity ``link.gravity`` may be 0: a horizontal arm. The gravity premise of
the TS model then drops out (:func:`fjr_opt.fuzzy.build_ts`).

A drive voltage ``drive.voltage_limit`` above ``motor.voltage_rated`` is
accepted with a :class:`~fjr_opt.errors.ParameterWarning` (labs run servos
above their rating for short moves); the CLI prints it as one ``warning:``
line.

Examples
--------
>>> p = load_params("models/ahar_lab_fjr.toml")          # doctest: +SKIP
>>> p.motor.resistance.nominal
9.0
"""

from __future__ import annotations

import hashlib
import math
import tomllib
import warnings
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar, Mapping

from .errors import ParameterError, ParameterWarning

__all__ = [
    "Quantity",
    "Link",
    "Spring",
    "Motor",
    "FrictionSet",
    "Dither",
    "ControllerSettings",
    "DesignRegion",
    "Params",
    "load_params",
    "params_from_text",
    "params_from_dict",
    "UNITS",
]

# ---------------------------------------------------------------------------
# units: for each dimension, the accepted spellings and their factor to SI
# ---------------------------------------------------------------------------
_DEG = math.pi / 180.0
UNITS: dict[str, dict[str, float]] = {
    "mass": {"kg": 1.0, "g": 1e-3},
    "length": {"m": 1.0, "cm": 1e-2, "mm": 1e-3},
    "inertia": {"kg m^2": 1.0, "kg*m^2": 1.0, "g cm^2": 1e-7},
    "acceleration": {"m/s^2": 1.0},
    "rot_damping": {"N m s/rad": 1.0, "N*m*s/rad": 1.0},
    "torque": {"N m": 1.0, "N*m": 1.0, "mN m": 1e-3},
    "stiffness1": {"N m/rad": 1.0, "N*m/rad": 1.0},
    "stiffness3": {"N m/rad^3": 1.0, "N*m/rad^3": 1.0},
    "stiffness5": {"N m/rad^5": 1.0, "N*m/rad^5": 1.0},
    "resistance": {"ohm": 1.0, "Ohm": 1.0},
    "inductance": {"H": 1.0, "mH": 1e-3},
    "torque_constant": {"N m/A": 1.0, "N*m/A": 1.0, "mN m/A": 1e-3},
    "backemf_constant": {"V s/rad": 1.0, "V*s/rad": 1.0, "mV s/rad": 1e-3},
    "current": {"A": 1.0, "mA": 1e-3},
    "voltage": {"V": 1.0},
    "ratio": {"1": 1.0, "": 1.0},
    "slope": {"s/rad": 1.0},
    "slope2": {"s^2/rad^2": 1.0},
    "frequency": {"Hz": 1.0},
    "time": {"s": 1.0, "ms": 1e-3},
    "counts": {"1/rev": 1.0},
    "angle": {"rad": 1.0, "deg": _DEG},
    "speed": {"rad/s": 1.0, "deg/s": _DEG},
}


# ---------------------------------------------------------------------------
# data classes
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Quantity:
    """One parameter value in SI units with its uncertainty interval.

    Attributes
    ----------
    nominal : float
        Nominal value (SI).
    lo, hi : float
        The interval the true value lies in (``lo == hi == nominal`` if exact).
    unit : str
        SI unit, for display.
    assumed : bool
        True when the source gives no value and the file's author chose one.
    """

    nominal: float
    lo: float
    hi: float
    unit: str = ""
    assumed: bool = False

    @staticmethod
    def exact(value: float, unit: str = "") -> "Quantity":
        return Quantity(float(value), float(value), float(value), unit)

    @property
    def uncertain(self) -> bool:
        return self.hi > self.lo

    @property
    def rel_tol(self) -> float:
        """Half-width of the interval relative to the nominal value (0 if exact)."""
        if not self.uncertain:
            return 0.0
        if self.nominal == 0.0:
            return math.inf
        return max(self.hi - self.nominal, self.nominal - self.lo) / abs(self.nominal)

    def at(self, w: float) -> float:
        """Value at normalised deviation ``w`` in [-1, 1] (-1 → lo, 0 → nominal, 1 → hi)."""
        if w >= 0:
            return self.nominal + w * (self.hi - self.nominal)
        return self.nominal + w * (self.nominal - self.lo)


@dataclass(frozen=True)
class Link:
    mass: Quantity
    length: Quantity
    inertia: Quantity
    gravity: Quantity
    viscous: Quantity
    coulomb: Quantity
    coulomb_slope: Quantity
    payload: Quantity


@dataclass(frozen=True)
class Spring:
    a1: Quantity
    a3: Quantity
    a5: Quantity
    a1_pos: Quantity
    a1_neg: Quantity
    a3_pos: Quantity
    a3_neg: Quantity
    a5_pos: Quantity
    a5_neg: Quantity


@dataclass(frozen=True)
class Motor:
    """Motor and gearbox, referred to the gearbox output."""

    resistance: Quantity
    inductance: Quantity
    torque_constant: Quantity
    backemf_constant: Quantity
    inertia: Quantity
    gear_ratio: Quantity
    viscous: Quantity
    current_max: Quantity
    voltage_rated: Quantity
    voltage_limit: Quantity


@dataclass(frozen=True)
class MotorSide:
    """The motor-side values behind ``K_m,out`` and ``K_b,out`` of a ``referred = "motor"`` file.

    ``K_m,out = N eta_gear eta_motor k_t`` and ``K_b,out = N k_m``: the
    referred constants' intervals are the products' (their extremes); this
    record lets a Monte-Carlo draw take each factor from its own interval.

    Attributes
    ----------
    torque_constant, backemf_constant : Quantity
        ``k_t`` (N m/A) and ``k_m`` (V s/rad), motor side.
    gear_efficiency, motor_efficiency : Quantity
        ``eta_gear`` and ``eta_motor`` (exact 1 when the file gives none).
    gear_ratio : float
        ``N``.
    """

    torque_constant: Quantity
    backemf_constant: Quantity
    gear_efficiency: Quantity
    motor_efficiency: Quantity
    gear_ratio: float

    #: The uncertain fields, in the order :meth:`referred` takes their values.
    FIELDS: ClassVar[tuple[str, ...]] = ("torque_constant", "backemf_constant", "gear_efficiency",
                                         "motor_efficiency")

    @property
    def tied(self) -> bool:
        """True when ``k_t`` and ``k_m`` are one constant: the same SI value and the same interval."""
        a, b = self.torque_constant, self.backemf_constant
        return all(math.isclose(x, y, rel_tol=1e-12, abs_tol=0.0)
                   for x, y in ((a.nominal, b.nominal), (a.lo, b.lo), (a.hi, b.hi)))

    def referred(self, k_t: float, k_m: float, eta_gear: float, eta_motor: float) -> tuple[float, float]:
        """``(K_m,out, K_b,out)`` of one set of motor-side values."""
        n = self.gear_ratio
        return n * eta_gear * eta_motor * k_t, n * k_m

    def makes(self, motor: "Motor") -> bool:
        """True when ``motor``'s referred constants are still this record's products at every end.

        False for a Params whose ``K_m`` or ``K_b`` was replaced after
        loading (an identified value, say): its intervals are then its own.
        """
        for end in ("lo", "hi", "nominal"):
            km, kb = self.referred(*(getattr(getattr(self, f), end) for f in self.FIELDS))
            if not (math.isclose(km, getattr(motor.torque_constant, end), rel_tol=1e-9)
                    and math.isclose(kb, getattr(motor.backemf_constant, end), rel_tol=1e-9)):
                return False
        return True


@dataclass(frozen=True)
class FrictionSet:
    """Actuator Coulomb friction: smooth model (2.8) and stick-slip levels (2.7)."""

    beta: Quantity
    A: Quantity
    B: Quantity
    C: Quantity
    static: Quantity
    kinetic: Quantity


@dataclass(frozen=True)
class Dither:
    frequency: Quantity
    amplitude_pp: Quantity


@dataclass(frozen=True)
class ControllerSettings:
    sample_time: Quantity
    encoder_counts: Quantity
    velocity_filter_cutoff: Quantity


@dataclass(frozen=True)
class DesignRegion:
    theta_max: Quantity
    phi_max: Quantity
    dtheta2_max: Quantity


@dataclass(frozen=True)
class Params:
    """A robot's parameters, SI units, referred to the gearbox output.

    Attributes
    ----------
    name : str
    link, spring, motor : Link, Spring, Motor
    friction : dict[str, FrictionSet]
        ``"no_vibration"`` and ``"vibration"``.
    dither, controller, design : Dither, ControllerSettings, DesignRegion
    backlash : Quantity
        Total gear play (rad) used by the backlash simulation truth.
    sha256 : str
        Hash of the file the parameters were read from ("" if built in code).
    source : str
        The file's name ("" if built in code).
    text : str
        The file's text ("" if built in code): the gain file embeds it, so
        that a gain file alone names its robot exactly.
    motor_side : MotorSide or None
        The motor-side values of a ``referred = "motor"`` file (None for an
        output-side file).
    """

    name: str
    link: Link
    spring: Spring
    motor: Motor
    friction: Mapping[str, FrictionSet]
    dither: Dither
    controller: ControllerSettings
    design: DesignRegion
    backlash: Quantity
    sha256: str = ""
    source: str = ""
    text: str = field(default="", repr=False, compare=False)
    motor_side: MotorSide | None = None

    def with_payload(self, m_p: float) -> "Params":
        """The same robot with a fixed, exactly known payload (kg)."""
        q = Quantity(float(m_p), float(m_p), float(m_p), "kg", self.link.payload.assumed)
        return replace(self, link=replace(self.link, payload=q))

    def nominal(self) -> "Params":
        """The same robot with every uncertain value fixed at its nominal value."""
        return _map_quantities(self, lambda path, q: Quantity.exact(q.nominal, q.unit))

    def quantities(self) -> dict[str, Quantity]:
        """Flat ``{"section.key": Quantity}`` of every value in the file order."""
        out: dict[str, Quantity] = {}
        for sec, keys in _SCHEMA.items():
            if sec == "friction":
                for fname, fset in self.friction.items():
                    for f in fields(FrictionSet):
                        out[f"friction.{fname}.{f.name}"] = getattr(fset, f.name)
                continue
            obj = _section_obj(self, sec)
            for key in keys:
                out[f"{sec}.{key}"] = obj if sec == "backlash" else getattr(obj, key)
        return out


def _section_obj(p: Params, sec: str):
    return {
        "link": p.link,
        "spring": p.spring,
        "motor": p.motor,
        "drive": p.motor,
        "dither": p.dither,
        "controller": p.controller,
        "design": p.design,
        "backlash": p.backlash,
    }[sec]


def _map_quantities(p: Params, fn) -> Params:
    def conv(obj, prefix):
        kw = {f.name: fn(f"{prefix}.{f.name}", getattr(obj, f.name)) for f in fields(obj)}
        return replace(obj, **kw)

    return replace(
        p,
        link=conv(p.link, "link"),
        spring=conv(p.spring, "spring"),
        motor=conv(p.motor, "motor"),
        friction={k: conv(v, f"friction.{k}") for k, v in p.friction.items()},
        dither=conv(p.dither, "dither"),
        controller=conv(p.controller, "controller"),
        design=conv(p.design, "design"),
        backlash=fn("backlash.width", p.backlash),
        motor_side=None if p.motor_side is None else replace(
            p.motor_side, **{f.name: fn(f"motor_side.{f.name}", getattr(p.motor_side, f.name))
                             for f in fields(p.motor_side) if f.name != "gear_ratio"}),
    )


# ---------------------------------------------------------------------------
# schema: section -> key -> (dimension, constraint)
#   constraint: "pos"  strictly positive      "nonneg"  >= 0      "any"
# ---------------------------------------------------------------------------
_SCHEMA: dict[str, dict[str, tuple[str, str]]] = {
    "link": {
        "mass": ("mass", "pos"),
        "length": ("length", "pos"),
        "inertia": ("inertia", "pos"),
        "gravity": ("acceleration", "nonneg"),
        "viscous": ("rot_damping", "nonneg"),
        "coulomb": ("torque", "nonneg"),
        "coulomb_slope": ("slope", "pos"),
        "payload": ("mass", "nonneg"),
    },
    "spring": {
        "a1": ("stiffness1", "pos"),
        "a3": ("stiffness3", "any"),
        "a5": ("stiffness5", "any"),
        "a1_pos": ("stiffness1", "pos"),
        "a1_neg": ("stiffness1", "pos"),
        "a3_pos": ("stiffness3", "any"),
        "a3_neg": ("stiffness3", "any"),
        "a5_pos": ("stiffness5", "any"),
        "a5_neg": ("stiffness5", "any"),
    },
    "motor": {
        "resistance": ("resistance", "pos"),
        "inductance": ("inductance", "pos"),
        "torque_constant": ("torque_constant", "pos"),
        "backemf_constant": ("backemf_constant", "pos"),
        "inertia": ("inertia", "pos"),
        "gear_ratio": ("ratio", "pos"),
        "viscous": ("rot_damping", "nonneg"),
        "current_max": ("current", "pos"),
        "voltage_rated": ("voltage", "pos"),
    },
    "drive": {"voltage_limit": ("voltage", "pos")},
    "friction": {
        "beta": ("torque", "nonneg"),
        "A": ("slope", "nonneg"),
        "B": ("slope2", "nonneg"),
        "C": ("slope", "pos"),
        "static": ("torque", "nonneg"),
        "kinetic": ("torque", "nonneg"),
    },
    "dither": {"frequency": ("frequency", "pos"), "amplitude_pp": ("voltage", "nonneg")},
    "controller": {
        "sample_time": ("time", "pos"),
        "encoder_counts": ("counts", "pos"),
        "velocity_filter_cutoff": ("frequency", "pos"),
    },
    "backlash": {"width": ("angle", "nonneg")},
    "design": {
        "theta_max": ("angle", "pos"),
        "phi_max": ("angle", "pos"),
        "dtheta2_max": ("speed", "pos"),
    },
}

# motor-side alternative for [motor] (referred = "motor")
_MOTOR_SIDE: dict[str, tuple[str, str]] = {
    "referred": ("", ""),
    "resistance": ("resistance", "pos"),
    "inductance": ("inductance", "pos"),
    "torque_constant": ("torque_constant", "pos"),
    "backemf_constant": ("backemf_constant", "pos"),
    "rotor_inertia": ("inertia", "pos"),
    "gear_inertia": ("inertia", "nonneg"),
    "gear_ratio": ("ratio", "pos"),
    "gear_efficiency": ("ratio", "pos"),
    "motor_efficiency": ("ratio", "pos"),
    "viscous": ("rot_damping", "nonneg"),
    "gear_viscous": ("rot_damping", "nonneg"),
    "current_max": ("current", "pos"),
    "voltage_rated": ("voltage", "pos"),
}
_OPTIONAL_MOTOR_SIDE = {"gear_inertia", "gear_efficiency", "motor_efficiency", "viscous", "gear_viscous"}
_QTY_KEYS = {"value", "unit", "tol", "min", "max", "assumed", "note"}
_SECTIONS = set(_SCHEMA) | {"meta"}
_SI_UNIT = {dim: next(iter(units)) for dim, units in UNITS.items()}
_SI_UNIT["angle"] = "rad"
_SI_UNIT["speed"] = "rad/s"
_SI_UNIT["time"] = "s"
_SI_UNIT["inductance"] = "H"


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _quantity(where: str, raw: Any, dim: str, constraint: str) -> Quantity:
    if not isinstance(raw, dict):
        raise ParameterError(
            f"{where}: expected a table like {{ value = ..., unit = \"{_SI_UNIT[dim]}\" }}, "
            f"got {type(raw).__name__} {raw!r}"
        )
    unknown = set(raw) - _QTY_KEYS
    if unknown:
        raise ParameterError(
            f"{where}: unknown field(s) {sorted(unknown)}; allowed are {sorted(_QTY_KEYS)}"
        )
    if "value" not in raw:
        raise ParameterError(f"{where}: missing field 'value'")
    if "unit" not in raw:
        raise ParameterError(
            f"{where}: missing field 'unit' (expected one of {sorted(UNITS[dim])})"
        )
    unit = raw["unit"]
    if not isinstance(unit, str) or unit not in UNITS[dim]:
        raise ParameterError(
            f"{where}: unit {unit!r} is not a unit of {dim.replace('_', ' ')}; "
            f"expected one of {sorted(UNITS[dim])}"
        )
    factor = UNITS[dim][unit]
    for k in ("value", "tol", "min", "max"):
        if k in raw:
            v = raw[k]
            if not _is_number(v):
                raise ParameterError(
                    f"{where}.{k}: expected a number, got {type(v).__name__} {v!r}"
                )
            if not math.isfinite(v):
                raise ParameterError(f"{where}.{k}: must be finite, got {v!r}")
    if "assumed" in raw and not isinstance(raw["assumed"], bool):
        raise ParameterError(f"{where}.assumed: expected true or false, got {raw['assumed']!r}")
    if "note" in raw and not isinstance(raw["note"], str):
        raise ParameterError(f"{where}.note: expected a string")
    value = float(raw["value"])
    if "tol" in raw and ("min" in raw or "max" in raw):
        raise ParameterError(f"{where}: give either 'tol' or 'min'/'max', not both")
    if ("min" in raw) != ("max" in raw):
        raise ParameterError(f"{where}: 'min' and 'max' must be given together")
    if "tol" in raw:
        tol = float(raw["tol"])
        if not 0.0 <= tol < 1.0:
            raise ParameterError(f"{where}.tol: relative tolerance must be in [0, 1), got {tol}")
        lo, hi = sorted((value * (1 - tol), value * (1 + tol)))
    elif "min" in raw:
        lo, hi = float(raw["min"]), float(raw["max"])
        if lo > hi:
            raise ParameterError(f"{where}: min ({lo}) is greater than max ({hi})")
        if not lo <= value <= hi:
            raise ParameterError(f"{where}: value {value} lies outside [min, max] = [{lo}, {hi}]")
    else:
        lo = hi = value
    value, lo, hi = value * factor, lo * factor, hi * factor
    if constraint == "pos" and lo <= 0.0:
        raise ParameterError(
            f"{where}: must be positive (over its whole tolerance range), got {lo if lo != value else value}"
        )
    if constraint == "nonneg" and lo < 0.0:
        raise ParameterError(f"{where}: must not be negative, got {lo}")
    return Quantity(value, lo, hi, _SI_UNIT[dim], bool(raw.get("assumed", False)))


def _section(doc: Mapping, name: str, schema: Mapping[str, tuple[str, str]],
             optional: set[str] = frozenset(), prefix: str | None = None) -> dict[str, Quantity]:
    where = prefix or name
    raw = doc.get(name)
    if raw is None:
        raise ParameterError(f"missing section [{where}]")
    if not isinstance(raw, dict):
        raise ParameterError(f"[{where}] must be a table, got {type(raw).__name__}")
    unknown = set(raw) - set(schema)
    if unknown:
        hint = ", ".join(sorted(unknown))
        raise ParameterError(
            f"[{where}]: unknown key(s) {hint}; expected keys are {', '.join(schema)}"
        )
    out = {}
    for key, (dim, constraint) in schema.items():
        if not dim:
            continue
        if key not in raw:
            if key in optional:
                continue
            raise ParameterError(f"[{where}]: missing key '{key}'")
        out[key] = _quantity(f"{where}.{key}", raw[key], dim, constraint)
    return out


def _motor(doc: Mapping) -> dict[str, Quantity]:
    raw = doc.get("motor")
    if isinstance(raw, dict) and raw.get("referred", "output") == "motor":
        q = _section(doc, "motor", _MOTOR_SIDE, optional=_OPTIONAL_MOTOR_SIDE)
        n = q.pop("gear_ratio")
        if n.uncertain:
            raise ParameterError("motor.gear_ratio: a gear ratio is exact; give no tolerance")
        N = n.nominal
        eta = q.pop("gear_efficiency", Quantity.exact(1.0))
        eta_m = q.pop("motor_efficiency", Quantity.exact(1.0))
        for key, e in (("gear_efficiency", eta), ("motor_efficiency", eta_m)):
            if e.hi > 1.0:
                raise ParameterError(f"motor.{key}: must be at most 1, got {e.hi}")
        jg = q.pop("gear_inertia", Quantity.exact(0.0, "kg m^2"))
        jr = q.pop("rotor_inertia")
        fv = q.pop("viscous", Quantity.exact(0.0, "N m s/rad"))
        fg = q.pop("gear_viscous", Quantity.exact(0.0, "N m s/rad"))

        def scale(x: Quantity, f: float, add: float = 0.0, unit: str | None = None) -> Quantity:
            return Quantity(x.nominal * f + add, x.lo * f + add, x.hi * f + add, unit or x.unit, x.assumed)

        km = q["torque_constant"]
        km_out = Quantity(km.nominal * N * eta.nominal * eta_m.nominal, km.lo * N * eta.lo * eta_m.lo,
                          km.hi * N * eta.hi * eta_m.hi, km.unit, km.assumed or eta.assumed or eta_m.assumed)
        side = MotorSide(km, q["backemf_constant"], eta, eta_m, float(N))
        return {
            "motor_side": side,
            "resistance": q["resistance"],
            "inductance": q["inductance"],
            "torque_constant": km_out,
            "backemf_constant": scale(q["backemf_constant"], N),
            "inertia": Quantity(jr.nominal * N**2 + jg.nominal, jr.lo * N**2 + jg.lo,
                                jr.hi * N**2 + jg.hi, jr.unit, jr.assumed),
            "gear_ratio": n,
            "viscous": Quantity(fv.nominal * N**2 + fg.nominal, fv.lo * N**2 + fg.lo, fv.hi * N**2 + fg.hi,
                                fv.unit, fv.assumed or fg.assumed),
            "current_max": q["current_max"],
            "voltage_rated": q["voltage_rated"],
        }
    if isinstance(raw, dict) and raw.get("referred", "output") != "output":
        raise ParameterError(
            f"motor.referred: expected \"output\" or \"motor\", got {raw.get('referred')!r}"
        )
    schema = dict(_SCHEMA["motor"])
    schema = {"referred": ("", ""), **schema}
    return _section(doc, "motor", schema)


def params_from_dict(doc: Mapping, *, source: str = "", sha256: str = "") -> Params:
    """Validate a parsed parameter document and build :class:`Params`.

    Raises
    ------
    ParameterError
        Naming the offending key and what is wrong with it.
    """
    if not isinstance(doc, Mapping):
        raise ParameterError("a parameter file must be a TOML table")
    unknown = set(doc) - _SECTIONS
    if unknown:
        raise ParameterError(
            f"unknown section(s) {', '.join('[' + u + ']' for u in sorted(unknown))}; "
            f"expected {', '.join('[' + s + ']' for s in sorted(_SECTIONS))}"
        )
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise ParameterError("[meta] must be a table")
    name = meta.get("name", Path(source).stem if source else "robot")
    if not isinstance(name, str):
        raise ParameterError("meta.name: expected a string")
    fmt = meta.get("format", "fjr-opt/model/1")
    if fmt != "fjr-opt/model/1":
        raise ParameterError(f"meta.format: unknown format {fmt!r}; expected 'fjr-opt/model/1'")

    link = Link(**_section(doc, "link", _SCHEMA["link"]))
    spring = Spring(**_section(doc, "spring", _SCHEMA["spring"]))
    motor_q = _motor(doc)
    motor_side = motor_q.pop("motor_side", None)
    drive = _section(doc, "drive", _SCHEMA["drive"])
    motor = Motor(**motor_q, **drive)
    fr = doc.get("friction")
    if not isinstance(fr, dict):
        raise ParameterError("missing section [friction.no_vibration] and [friction.vibration]")
    extra = set(fr) - {"no_vibration", "vibration"}
    if extra:
        raise ParameterError(
            f"[friction]: unknown friction set(s) {sorted(extra)}; expected 'no_vibration' and 'vibration'"
        )
    friction = {
        k: FrictionSet(**_section(fr, k, _SCHEMA["friction"], prefix=f"friction.{k}"))
        for k in ("no_vibration", "vibration")
    }
    for k, fs in friction.items():
        if fs.kinetic.nominal > fs.static.nominal:
            raise ParameterError(
                f"friction.{k}: kinetic level ({fs.kinetic.nominal}) exceeds static level "
                f"({fs.static.nominal}); (2.7) needs C_f <= S_f"
            )
    dither = Dither(**_section(doc, "dither", _SCHEMA["dither"]))
    ctrl = ControllerSettings(**_section(doc, "controller", _SCHEMA["controller"]))
    design = DesignRegion(**_section(doc, "design", _SCHEMA["design"]))
    if design.theta_max.nominal > math.pi + 1e-12:
        raise ParameterError(
            f"design.theta_max: at most 180 deg, got {math.degrees(design.theta_max.nominal):.6g} deg"
        )
    backlash = _section(doc, "backlash", _SCHEMA["backlash"])["width"]
    vlim = motor.voltage_limit.nominal
    if vlim > motor.voltage_rated.nominal:
        warnings.warn(
            f"{source or name}: drive.voltage_limit ({vlim:g} V) exceeds motor.voltage_rated "
            f"({motor.voltage_rated.nominal:g} V); accepted (short moves above the rating), but check the "
            f"motor's thermal limits",
            ParameterWarning, stacklevel=2,
        )
    return Params(
        name=name,
        link=link,
        spring=spring,
        motor=motor,
        friction=friction,
        dither=dither,
        controller=ctrl,
        design=design,
        motor_side=motor_side,
        backlash=backlash,
        sha256=sha256,
        source=source,
    )


def load_params(path: str | Path) -> Params:
    """Read, validate and convert a TOML parameter file.

    Parameters
    ----------
    path : str or Path
        The ``.toml`` file.

    Returns
    -------
    Params

    Raises
    ------
    ParameterError
        The file is missing, is not TOML, or a value is missing, unknown,
        of the wrong type or unit, not finite, or physically impossible.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ParameterError(f"{path}: no such parameter file") from None
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ParameterError(f"{path}: not a UTF-8 text file") from None
    return params_from_text(text, source=path.name, where=str(path))


def params_from_text(text: str, *, source: str = "", where: str | None = None) -> Params:
    """Validate and convert the text of a TOML parameter file (as :func:`load_params` does a file).

    Parameters
    ----------
    text : str
        The file's text (a gain file embeds it: ``model.text``).
    source : str
        The file's name, for the Params and the messages.
    where : str, optional
        What to name in messages (default ``source``).

    Returns
    -------
    Params
        With ``sha256`` the hash of the text's UTF-8 bytes (the file's own
        hash) and ``text`` the text.

    Raises
    ------
    ParameterError
    """
    where = where or source or "parameter text"
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{where}: not valid TOML ({exc})") from None
    try:
        p = params_from_dict(doc, source=source, sha256=hashlib.sha256(text.encode("utf-8")).hexdigest())
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from None
    return replace(p, text=text)
