"""Closed-loop simulation of the lab loop on the full nonlinear plant (DESIGN §5).

The loop, every sample ``t_k = k T_s``:

1. the encoders read ``theta1(t_k)``, ``theta2(t_k)``, rounded to the nearest
   count (:func:`fjr_opt.controller.quantise`);
2. the controller step Function (:func:`fjr_opt.controller.controller_function`,
   the same Function that is exported to C; the set-point law or the tracking
   law, by the gain document's ``kind``) returns the voltage ``V_k`` and the
   reference (:data:`fjr_opt.controller.REF_OUTPUTS`). Its two lab inputs are
   constants of a run: the payload the lab declares
   (:attr:`Scenario.declared_payload`, default the payload actually mounted)
   and the vibration switch (:attr:`Scenario.dither`);
3. the full 6-state plant (:func:`fjr_opt.plant.full_model`) is integrated
   over ``[t_k, t_(k+1))`` with ``V_k`` held (zero-order hold) by ``substeps``
   classical RK4 steps, the disturbance torque constant over each substep (its
   exact mean over the substep).

Integration step, chosen from the plant. Classical RK4 is stable on a mode
``lambda`` while ``h lambda`` lies in its stability region (``h |lambda| <=
2.785`` on the negative real axis, ``2.83`` on the imaginary axis) and accurate
while ``h |lambda|`` is small. The stiffest mode of the full model is the
armature, ``lambda ~ -R/L``: 11 ms on the paper's robot, but 69 us on a Quanser
SRV02 servo (2.6 ohm, 0.18 mH), where a fixed 10 substeps of a 2 ms sample
(``h/tau = 2.9``) blow up within the first sample. So, unless a run gives
``substeps`` itself, the count is chosen from the eigenvalues of the full
model's Jacobian (:func:`plant_rates`: the truth options of the run and the
smooth, play-free model, at the run's start state and at rest at each of its
setpoints), for the parameter vector actually simulated (each Monte-Carlo
sample; a batch takes the worst case of its runs)::

    substeps = max(floor, ceil(T_s max|lambda| / STEP_ACCURACY))

with ``STEP_ACCURACY = 0.5`` (``h |lambda| <= 0.5``, well inside the stability
region, so the count is stable by construction) and ``floor`` = 10 (20 for the
stick–slip truth). Rest is where the rates peak: the friction slope, the
motor's ``tanh`` torque slope and a softening spring are steepest there.
Measured (ideal encoders, against CVODES at tolerances 1e-10):

* the paper's robot: ``T_s max|lambda|`` = 0.89, so the floor holds and nothing
  changes: 10 substeps (``h`` = 1 ms) keep a 20 s closed-loop trajectory
  within about 1e-8 rad and 1e-6 A (``tests/test_simulate.py`` asserts
  1e-6 rad, 1e-5 rad/s and 1e-5 A, and fourth-order convergence);
* the same robot with a 20 us armature at ``T_s`` = 10 ms: 1000 substeps,
  1.5e-8 rad and 1.6e-8 A over 3 s (the test asserts 1e-6 rad);
* the Quanser rotary flexible joint (69 us, ``T_s`` = 2 ms): 58 substeps,
  2.8e-7 rad and 3.6e-5 A over 5 s of a step that saturates the drive
  (29 substeps, ``h |lambda|`` = 1, gave 7.6e-6 rad).

The stick–slip truth brings a stuck gearbox to rest with the time constant
``STICK_TAU`` = 2 ms; its floor of 20 substeps (``h`` = 0.5 ms,
``h/STICK_TAU`` = 0.25) leaves margin. An explicit ``substeps`` that is
unstable on any of those eigenvalues (``|R(h lambda)| > 1`` for a decaying
mode, ``R`` the RK4 stability polynomial) is refused with a
:class:`~fjr_opt.errors.SimulationError` naming the smallest stable count
(:func:`stable_substeps`). :func:`crosscheck` compares a run with CVODES
driven by the same voltages; :func:`fjr_opt.verify.verify` runs it on every
group's nominal run.

Why RK4 with more substeps and not an exponential integrator for the
armature (which is linear in ``i_a`` for a given voltage and speed): an
ETD-RK4 (Cox–Matthews) prototype on the 20 us armature showed the stiff order
reduction such schemes have (second order in ``h`` here: 200 substeps for
1.6e-7 rad, 2.5x fewer than RK4 needs for the same error, but far from the 10
of a non-stiff plant), while it would change the step that every other
consumer of the fast path (the C floor of ``bench/``, the fourth-order tests)
relies on, and gain nothing on the paper's robot. Up to :data:`UNROLL_MAX` = 64
substeps (20 when JIT-compiled) the sample step is one unrolled SX expression;
beyond, the substeps are a ``mapaccum`` loop over one RK4 step, so that even a
very stiff armature builds (and compiles) a small Function quickly.

Friction set. The smooth friction model (2.8) has two coefficient sets, without
and with the vibration signal (Table 3); with the vibration signal on, the
"with vibration" coefficients are the *effective* friction the gearbox shows,
so ``friction="auto"`` (the default) takes the ``vibration`` set when the
dither is on and ``no_vibration`` when it is off; ``"no_vibration"`` and
``"vibration"`` force a set. The stick–slip truth models the friction
mechanism itself, so it always uses the no-vibration static and kinetic
levels (Tables 4–5, first column) and lets the simulated dither voltage act.

Fast path: the sample step (encoders + controller + RK4 substeps) is one
Function (SX; an MX around a looped SX step beyond :data:`UNROLL_MAX`
substeps), optionally JIT-compiled to C (only this Function: the unrolled
trajectory would make huge C files); ``mapaccum`` repeats it over the samples
and ``map(..., "thread")`` runs Monte-Carlo samples in parallel.
``method="cvodes"`` integrates each sample with CVODES at tight tolerances
instead: the accuracy reference.
"""

from __future__ import annotations

import atexit
import csv
import hashlib
import io
import json
import math
import multiprocessing.util
import os
import pickle
import shutil
import tempfile
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from .controller import (
    REF_OUTPUTS,
    Controller,
    check_payload,
    check_setpoint,
    controller_function,
    initial_cstate,
    law_document,
    law_kind,
    quantise,
    rule_labels,
)
from ._io import atomic_write
from .errors import FjrError, SimulationError
from .params import Params
from .plant import PARAM_NAMES, STATES, PlantOptions, full_model, param_vector, rk4

__all__ = [
    "Impact",
    "Scenario",
    "Metrics",
    "available_memory",
    "run_memory",
    "check_run_memory",
    "SimResult",
    "simulate",
    "simulate_batch",
    "sample_step_function",
    "jit_available",
    "compute_metrics",
    "error_levels",
    "band_floor",
    "BAND_FLOOR_COUNTS",
    "resolve_friction",
    "DIVERGENCE_BOUNDS",
    "JIT_MIN_SAMPLES",
    "STEP_ACCURACY",
    "UNROLL_MAX",
    "StepChoice",
    "plant_rates",
    "stable_substeps",
    "choose_substeps",
    "step_for",
    "CrossCheck",
    "crosscheck",
    "CROSSCHECK_WINDOW",
    "CROSSCHECK_ANGLE_TOL",
    "CROSSCHECK_CURRENT_TOL",
]

_IDX = {n: i for i, n in enumerate(PARAM_NAMES)}

#: :func:`simulate_batch` JIT-compiles by default when a group of runs has at
#: least this many samples (40 runs of 20 s: the compile time is then repaid).
JIT_MIN_SAMPLES = 80_000

#: Smallest settling band, in encoder counts (:func:`compute_metrics`).
BAND_FLOOR_COUNTS = 1.5

#: A run counts as diverged at the first sample where a state is not finite or
#: exceeds these bounds (|angle| in rad, |speed| in rad/s, |current| in A).
DIVERGENCE_BOUNDS = {"angle": 4 * math.pi, "speed": 200.0, "current": 100.0}

#: Accuracy target of the automatic step: ``h max|lambda| <= STEP_ACCURACY``
#: (module docstring).
STEP_ACCURACY = 0.5

#: Largest substep count unrolled into one SX expression on the virtual
#: machine (JIT-compiled: 20); more run as a ``mapaccum`` loop over one RK4 step.
UNROLL_MAX = 64
_UNROLL_MAX_JIT = 20

#: Substep floor of the automatic choice: smooth truths / stick-slip.
_FLOOR = {"smooth": 10, "stick_slip": 20}


# ---------------------------------------------------------------------------
# scenario
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Impact:
    """An impact on the link (the paper's Fig 16): a rectangular torque pulse.

    Attributes
    ----------
    time : float
        Start (s).
    torque : float
        Size (N m), positive in the direction of increasing ``theta1``.
    width : float
        Duration (s).
    """

    time: float
    torque: float
    width: float = 0.05

    def __post_init__(self):
        for n in ("time", "torque", "width"):
            v = getattr(self, n)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SimulationError(f"impact.{n}: expected a finite number, got {v!r}")
        if self.width <= 0:
            raise SimulationError(f"impact.width: must be positive, got {self.width}")
        if self.time < 0:
            raise SimulationError(f"impact.time: must not be negative, got {self.time}")


def _as_profile(sp) -> tuple[tuple[float, float], ...]:
    if isinstance(sp, (int, float)):
        return ((0.0, float(sp)),)
    try:
        prof = tuple((float(t), float(v)) for t, v in sp)
    except (TypeError, ValueError):
        raise SimulationError(
            f"setpoint: expected an angle (rad) or a sequence of (time, angle) pairs, got {sp!r}"
        ) from None
    if not prof:
        raise SimulationError("setpoint: empty setpoint profile")
    ts = [t for t, _ in prof]
    if ts[0] != 0.0:
        prof = ((0.0, prof[0][1]),) + prof if ts[0] > 0 else prof
    if any(b <= a for a, b in zip([t for t, _ in prof], [t for t, _ in prof][1:])):
        raise SimulationError("setpoint: the step times must be strictly increasing")
    if prof[0][0] < 0:
        raise SimulationError("setpoint: step times must not be negative")
    return prof


@dataclass(frozen=True)
class Scenario:
    """One closed-loop experiment.

    Attributes
    ----------
    setpoint : float or sequence of (time, angle)
        A step to this angle at ``t = 0`` (rad), or a staircase: the setpoint
        takes ``angle`` from ``time`` on (normalised to a tuple of pairs; a
        profile starting after 0 holds its first value from 0).
    duration : float
        Simulated time (s).
    spring : {"smooth", "asymmetric"}
        Spring truth (2.14) or (2.12).
    coulomb : {"smooth", "stick_slip"}
        Actuator Coulomb friction truth (2.8) or stick–slip (2.7).
    backlash : bool or float
        Gear backlash: ``False`` none, ``True`` the parameter file's width, a
        number the total play (rad).
    friction : {"auto", "no_vibration", "vibration"}
        Smooth friction coefficient set (see the module docstring).
    dither : bool, optional
        Vibration signal on/off: the law's ``vibration`` input, and with
        ``friction="auto"`` the friction set (default: the Controller's
        setting, else on when the gain file's amplitude is non-zero).
    impacts : tuple of Impact
        Disturbance torques on the link.
    payload : float, optional
        Payload mass (kg) mounted on the simulated robot; default the
        parameter file's nominal (a Monte-Carlo sample's ``m_P`` overrides it).
    declared_payload : float, optional
        The payload the lab declares to the law (kg): its ``payload`` input.
        Default the run's true payload (the lab declares what it mounted; a
        different value is the "undeclared payload" case). The set-point law
        ignores it; the tracking law refuses one outside its payload range.
    overrides : mapping of str to float
        Parameter values replacing the nominal ones (one Monte-Carlo sample;
        names from :data:`fjr_opt.plant.PARAM_NAMES`). Stored as sorted pairs.
    delay : bool
        One-sample delay between measurement and applied voltage.
    substeps : int, optional
        RK4 steps per sample. Default: chosen from the plant (see the module
        docstring; at least 10, 20 for the stick–slip truth). An explicit
        count that is unstable for the plant is refused when the run starts.
    x0 : tuple of 6 floats, optional
        Initial plant state (default rest hanging down: all zeros).
    encoder_counts : float, optional
        Encoder resolution (counts/rev; default the gain file's, 0 = ideal).
    """

    setpoint: object = 0.0
    duration: float = 20.0
    spring: str = "smooth"
    coulomb: str = "smooth"
    backlash: object = False
    friction: str = "auto"
    dither: bool | None = None
    impacts: tuple = ()
    payload: float | None = None
    declared_payload: float | None = None
    overrides: object = ()
    delay: bool = False
    substeps: int | None = None
    x0: tuple | None = None
    encoder_counts: float | None = None

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "setpoint", _as_profile(self.setpoint))
        if not (isinstance(self.duration, (int, float)) and math.isfinite(self.duration)
                and self.duration > 0):
            raise SimulationError(f"duration: must be a positive number of seconds, got {self.duration!r}")
        PlantOptions(spring=self.spring, coulomb=self.coulomb)  # validates
        if self.friction not in ("auto", "no_vibration", "vibration"):
            raise SimulationError(
                f"friction: expected 'auto', 'no_vibration' or 'vibration', got {self.friction!r}"
            )
        imps = tuple(i if isinstance(i, Impact) else Impact(*i) for i in self.impacts)
        set_(self, "impacts", imps)
        ov = self.overrides
        items = sorted((ov.items() if isinstance(ov, Mapping) else tuple(ov)))
        for k, v in items:
            if k not in _IDX:
                raise SimulationError(f"overrides: unknown parameter {k!r}; expected one of {', '.join(PARAM_NAMES)}")
            if not math.isfinite(float(v)):
                raise SimulationError(f"overrides.{k}: must be finite, got {v!r}")
        set_(self, "overrides", tuple((str(k), float(v)) for k, v in items))
        if self.substeps is not None and (not isinstance(self.substeps, int) or self.substeps < 1):
            raise SimulationError(f"substeps: expected a positive integer, got {self.substeps!r}")
        if self.x0 is not None:
            x0 = tuple(float(v) for v in self.x0)
            if len(x0) != len(STATES):
                raise SimulationError(f"x0: expected {len(STATES)} values ({', '.join(STATES)}), got {len(x0)}")
            set_(self, "x0", x0)
        bl = self.backlash
        if not isinstance(bl, bool) and (not isinstance(bl, (int, float)) or bl < 0 or not math.isfinite(bl)):
            raise SimulationError(f"backlash: expected true/false or a non-negative width (rad), got {bl!r}")
        for name in ("payload", "declared_payload"):
            v = getattr(self, name)
            if v is None:
                continue
            try:
                ok = not isinstance(v, bool) and math.isfinite(float(v)) and float(v) >= 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise SimulationError(f"{name}: expected a non-negative mass (kg), got {v!r}")

    @property
    def plant_options(self) -> PlantOptions:
        return PlantOptions(spring=self.spring, coulomb=self.coulomb,
                            backlash=bool(self.backlash) if isinstance(self.backlash, bool) else self.backlash > 0)

    @property
    def n_substeps(self) -> int:
        """The explicit substep count, or the floor of the automatic choice."""
        if self.substeps is not None:
            return self.substeps
        return _FLOOR[self.coulomb]

    @property
    def final_setpoint(self) -> float:
        return self.setpoint[-1][1]

    def setpoint_at(self, t: np.ndarray) -> np.ndarray:
        """The setpoint (rad) at times ``t``."""
        t = np.asarray(t, dtype=float)
        times = np.array([s for s, _ in self.setpoint])
        vals = np.array([v for _, v in self.setpoint])
        idx = np.searchsorted(times, t, side="right") - 1
        return vals[np.clip(idx, 0, len(vals) - 1)]

    def to_dict(self) -> dict:
        return {
            "setpoint": [list(s) for s in self.setpoint], "duration": self.duration,
            "spring": self.spring, "coulomb": self.coulomb, "backlash": self.backlash,
            "friction": self.friction, "dither": self.dither,
            "impacts": [[i.time, i.torque, i.width] for i in self.impacts],
            "payload": self.payload, "declared_payload": self.declared_payload,
            "overrides": dict(self.overrides), "delay": self.delay,
            "substeps": self.substeps, "x0": list(self.x0) if self.x0 else None,
            "encoder_counts": self.encoder_counts,
        }


def resolve_friction(friction: str, dither: bool, coulomb: str = "smooth") -> str:
    """The friction set a run uses (see the module docstring)."""
    if coulomb == "stick_slip":
        return "no_vibration"
    if friction == "auto":
        return "vibration" if dither else "no_vibration"
    return friction


# ---------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Metrics:
    """Performance of one run, on the true link angle.

    Attributes
    ----------
    step : float
        Size of the last setpoint step (rad): final setpoint minus the link
        angle when it was commanded.
    settling_time : float
        2 % settling time (s) after the last step: from then on
        ``|theta_d - theta1| <= 0.02 |step|`` until the end; ``inf`` if the
        run was not inside the band for at least the final second (the
        steady-state window) or diverged; ``nan`` for a zero step.
    overshoot : float
        Largest excursion beyond the setpoint in the step's direction, in % of
        the step (0 if none).
    steady_state_error : float
        Mean of ``theta_d - theta1`` over the last second (rad).
    peak_V, peak_V_ctrl : float
        ``max |V|`` applied and ``max |V_ctrl|`` (before dither and clip) (V).
    peak_current : float
        ``max |i_a|`` over every integration substep (A).
    ise : float
        Integral of ``(theta_d - theta1)^2`` (rad^2 s).
    diverged : bool
    diverged_at : float or None
        Time of divergence (s): a state not finite or beyond :data:`DIVERGENCE_BOUNDS`.
    max_level : float
        Tracking law: ``max e^T P e`` along the run (:func:`error_levels`;
        at most 1 while the run stays in the certified ellipsoid ``E``);
        None for the set-point law.
    """

    step: float
    settling_time: float
    overshoot: float
    steady_state_error: float
    peak_V: float
    peak_V_ctrl: float
    peak_current: float
    ise: float
    diverged: bool
    diverged_at: float | None
    max_level: float | None = None

    def to_dict(self) -> dict:
        """JSON-safe (``inf``/``nan`` become ``null``)."""
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v
        return {k: clean(getattr(self, k)) for k in self.__dataclass_fields__}


#: :data:`DIVERGENCE_BOUNDS` per state of :data:`fjr_opt.plant.STATES` (inf: a state with no bound).
_BOUND_OF = {"theta1": "angle", "theta2": "angle", "dtheta1": "speed", "dtheta2": "speed", "i_a": "current"}
_STATE_BOUNDS = np.array([DIVERGENCE_BOUNDS[_BOUND_OF[n]] if n in _BOUND_OF else np.inf for n in STATES])
_UNBOUNDED = ~np.isfinite(_STATE_BOUNDS)


def _divergence_index(x: np.ndarray) -> int | None:
    """The first sample with a non-finite state or one beyond :data:`DIVERGENCE_BOUNDS`, or None."""
    # NaN compares False, so a non-finite state fails "<=" like one out of bounds; a state without a
    # bound (inf <= inf holds) is tested for finiteness
    with np.errstate(invalid="ignore"):
        ok = np.abs(x) <= _STATE_BOUNDS
        ok[:, _UNBOUNDED] &= np.isfinite(x[:, _UNBOUNDED])
    if ok.all():
        return None
    return int(np.flatnonzero(~ok.all(axis=1))[0])


def compute_metrics(t: np.ndarray, theta_d: np.ndarray, x: np.ndarray, V: np.ndarray,
                    V_ctrl: np.ndarray, ia_peak: np.ndarray, step_time: float = 0.0,
                    band: float = 0.02, window: float = 1.0, band_floor: float = 0.0) -> Metrics:
    """Metrics of one run (see :class:`Metrics`).

    Parameters
    ----------
    t : ndarray (n+1,)
        Sample times ``t_0 .. t_n``.
    theta_d : ndarray (n+1,)
        Setpoint at those times.
    x : ndarray (n+1, 6)
        Plant states at those times.
    V, V_ctrl, ia_peak : ndarray (n,)
        Per-sample applied voltage, law output, and peak |i_a| over the sample.
    step_time : float
        Time of the last setpoint step.
    band : float
        Settling band relative to the step (0.02: 2 %).
    window : float
        Steady-state window at the end (s).
    band_floor : float
        Smallest settling band (rad): the band is ``max(band |step|,
        band_floor)``. The simulations pass :data:`BAND_FLOOR_COUNTS` encoder
        counts: a quantised loop may hold a limit cycle of +-1 count around
        its target, which leaves the true angle within 1.5 counts, so a band
        narrower than that (2 % of a step below about 6.6 deg on a 4096-count
        encoder) would judge the encoder, not the law.
    """
    n = len(t) - 1
    div = _divergence_index(x)
    end = n if div is None else div  # last valid state index
    e = theta_d - x[:, 0]
    k0 = int(np.searchsorted(t, step_time - 1e-12))
    step = float(theta_d[-1] - x[k0, 0]) if div is None else float(theta_d[k0] - x[k0, 0])
    with np.errstate(invalid="ignore"):
        peak_V = float(np.nanmax(np.abs(V[:max(end, 1)]))) if n else 0.0
        peak_Vc = float(np.nanmax(np.abs(V_ctrl[:max(end, 1)]))) if n else 0.0
        peak_i = float(np.nanmax(np.abs(ia_peak[:max(end, 1)]))) if n else 0.0
    Ts = float(t[1] - t[0]) if n else 0.0
    if div is not None:
        return Metrics(step, math.inf, math.nan, math.nan, peak_V, peak_Vc, peak_i,
                       math.inf, True, float(t[div]))
    ise = float(np.sum(e[:-1] ** 2) * Ts)
    if step == 0.0:
        settle = math.nan
        over = math.nan
    else:
        tol = max(band * abs(step), band_floor)
        out = np.flatnonzero(np.abs(e[k0:]) > tol)
        if out.size == 0:
            settle = 0.0
        elif out[-1] + k0 >= n or t[out[-1] + k0 + 1] > t[-1] - window + 1e-12:
            settle = math.inf  # not seen inside the band for the final window
        else:
            settle = float(t[out[-1] + k0 + 1] - t[k0])
        excess = -e[k0:] * math.copysign(1.0, step)
        over = max(0.0, float(np.max(excess))) / abs(step) * 100.0
    last = t >= t[-1] - window - 1e-12
    sse = float(np.mean(e[last]))
    return Metrics(step, settle, over, sse, peak_V, peak_Vc, peak_i, ise, False, None)


def band_floor(encoder_counts: float) -> float:
    """The smallest settling band (rad): :data:`BAND_FLOOR_COUNTS` counts of the encoder (0 if ideal)."""
    return BAND_FLOOR_COUNTS * 2.0 * math.pi / encoder_counts if encoder_counts > 0 else 0.0


def error_levels(gains: Mapping, x: np.ndarray, ref: np.ndarray) -> np.ndarray | None:
    """``e^T P e`` at every sample of a tracking-law run; None for the set-point law.

    ``e = (theta1 - theta1_ref, dtheta1 - dtheta1_ref, theta2 - theta2_ref,
    dtheta2 - dtheta2_ref, int_e)``: the true plant state against the law's
    reference (``int_e`` the law's integrator), and ``P`` the certified
    ellipsoid ``E = {e^T P e <= 1}`` of the payload band the law used at
    that sample (the reference's ``band`` output).

    Parameters
    ----------
    gains : mapping
        The gain document.
    x : ndarray (n+1, 6) or (n, 6)
        Plant states at the sample times (the first ``n`` are used).
    ref : ndarray (n, len(REF_OUTPUTS))
        The law's reference outputs.
    """
    if law_kind(gains) != "tracking":
        return None
    col = {name: i for i, name in enumerate(REF_OUTPUTS)}
    n = ref.shape[0]
    xs = x[:n]
    e = np.column_stack([xs[:, 0] - ref[:, col["theta1_ref"]], xs[:, 1] - ref[:, col["dtheta1_ref"]],
                         xs[:, 2] - ref[:, col["theta2_ref"]], xs[:, 3] - ref[:, col["dtheta2_ref"]],
                         ref[:, col["int_e"]]])
    Ps = [np.asarray(b["certificate"]["P"], dtype=float) for b in gains["bands"]]
    with np.errstate(invalid="ignore"):
        band = np.clip(np.nan_to_num(np.rint(ref[:, col["band"]]), nan=0.0), 0, len(Ps) - 1).astype(int)
        first = int(band[0]) if n else 0
        if n and np.all(band == first):  # one band for the whole run (the payload is declared once)
            return np.sum((e @ Ps[first]) * e, axis=1)
        out = np.empty(n)
        for k in np.unique(band):
            m = band == k
            out[m] = np.sum((e[m] @ Ps[int(k)]) * e[m], axis=1)
        return out


# ---------------------------------------------------------------------------
# result
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class SimResult:
    """The signals and metrics of one closed-loop run.

    Attributes
    ----------
    t : ndarray (n+1,)
        Sample times; states are given at each.
    theta_d : ndarray (n+1,)
        Setpoint.
    x : ndarray (n+1, 6)
        Plant states (order :data:`fjr_opt.plant.STATES`).
    V, V_ctrl : ndarray (n,)
        Applied voltage over ``[t_k, t_(k+1))`` and the law's output at ``t_k``.
    h : ndarray (n, r)
        Rule weights at ``t_k``.
    ref : ndarray (n, 8)
        The law's reference at ``t_k``, columns
        :data:`fjr_opt.controller.REF_OUTPUTS` (``theta1_ref, dtheta1_ref,
        theta2_ref, dtheta2_ref, V_ff, int_e, moving, band``); by name with
        :attr:`reference` or ``result["V_ff"]`` (``result["int_e"]`` is the
        plant's state; the law's integrator is ``result.reference["int_e"]``).
    ia_peak : ndarray (n,)
        ``max |i_a|`` over the substeps of each sample.
    rule_labels : tuple of str
    scenario : Scenario
    metrics : Metrics
    method : str
        ``"rk4"`` or ``"cvodes"``.
    info : dict
        The law (``"setpoint"`` or ``"tracking"``), the resolved friction
        set, substeps, dither (the vibration input), the declared payload and
        the parameter vector; for the fast path also ``step``, the
        :class:`StepChoice` as a dict.
    """

    t: np.ndarray
    theta_d: np.ndarray
    x: np.ndarray
    V: np.ndarray
    V_ctrl: np.ndarray
    h: np.ndarray
    ref: np.ndarray
    ia_peak: np.ndarray
    rule_labels: tuple
    scenario: Scenario
    metrics: Metrics
    method: str = "rk4"
    info: Mapping = field(default_factory=dict)

    @property
    def states(self) -> dict[str, np.ndarray]:
        """``{state name: samples}``."""
        return {n: self.x[:, i] for i, n in enumerate(STATES)}

    @property
    def reference(self) -> dict[str, np.ndarray]:
        """``{REF_OUTPUTS name: samples}``: the law's reference at each ``t_k``."""
        return {n: self.ref[:, i] for i, n in enumerate(REF_OUTPUTS)}

    def __getitem__(self, name: str) -> np.ndarray:
        """A plant state, ``t``, ``theta_d``, ``V``, ``V_ctrl``, ``ia_peak`` or a reference entry by name."""
        if name in STATES:
            return self.x[:, STATES.index(name)]
        if name in ("t", "theta_d", "V", "V_ctrl", "ia_peak"):
            return getattr(self, name)
        if name in REF_OUTPUTS:
            return self.ref[:, REF_OUTPUTS.index(name)]
        raise KeyError(name)

    @property
    def memberships(self) -> dict[str, np.ndarray]:
        """``{rule label: h_i samples}``."""
        return {lab: self.h[:, i] for i, lab in enumerate(self.rule_labels)}

    def csv_text(self) -> str:
        """The signals as CSV text (one row per sample; SI units in the header).

        The last row holds the final state; its per-sample columns
        (``V``, ``V_ctrl``, ``i_a_peak``, ``h_*`` and the reference) are empty.
        The reference columns are named as :data:`~fjr_opt.controller.REF_OUTPUTS`,
        except the law's integrator, ``int_e_ctrl`` (``int_e`` is the plant's
        state). A tracking run ends with ``ePe``, ``e^T P e`` at each sample
        (:func:`error_levels`).
        """
        levels = self.info.get("levels")
        head = (["t", "theta_d"] + list(STATES) + ["V", "V_ctrl", "i_a_peak"]
                + [f"h[{lab}]" for lab in self.rule_labels]
                + [f"{r}_ctrl" if r in STATES else r for r in REF_OUTPUTS]
                + (["ePe"] if levels is not None else []))
        n = len(self.V)
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(head)
        for k in range(n + 1):
            row = [self.t[k], self.theta_d[k], *self.x[k]]
            if k < n:
                row += [self.V[k], self.V_ctrl[k], self.ia_peak[k], *self.h[k], *self.ref[k]]
                row += [levels[k]] if levels is not None else []
            else:
                row += [""] * (3 + self.h.shape[1] + self.ref.shape[1] + (levels is not None))
            w.writerow([f"{v:.10g}" if isinstance(v, (float, np.floating)) else v for v in row])
        return buf.getvalue()

    def to_csv(self, path: str | Path) -> Path:
        """Write :meth:`csv_text` to ``path`` atomically (:func:`fjr_opt._io.atomic_write`).

        Raises
        ------
        OutputError
            The file cannot be written; ``path`` is left as it was.
        """
        return atomic_write(path, self.csv_text().encode("utf-8"))

    def plot(self, path: str | Path) -> Path:
        """A figure of the response and its reference, voltage and feed-forward, current and
        memberships (PNG, PDF or SVG by suffix), written atomically; an unsupported suffix is an
        :class:`~fjr_opt.errors.OutputError`."""
        from .plots import plot_result

        return plot_result(self, path)

    def to_dict(self) -> dict:
        """The metrics, scenario and run information, JSON-safe; the signals (``info["levels"]`` of
        a tracking run among them) are left to :meth:`to_csv`."""
        return {"metrics": self.metrics.to_dict(), "scenario": self.scenario.to_dict(),
                "method": self.method,
                "info": {k: v for k, v in self.info.items() if k != "p" and not isinstance(v, np.ndarray)}}


# ---------------------------------------------------------------------------
# the integration step, from the plant
# ---------------------------------------------------------------------------
_JAC: dict = {}
#: plant_rates results by (p, setpoints, x0, options): repeated runs of one plant pay once
_RATES: dict = {}
_RATES_LOCK = threading.Lock()


def _jacobian(opts: PlantOptions) -> ca.Function:
    """``jac(x[6], V, theta_d, tau, p) -> d xdot / d x`` of the full model (cached)."""
    f = _JAC.get(opts)
    if f is None:
        model = full_model(opts)
        x = ca.SX.sym("x", len(STATES))
        V, td, tau = ca.SX.sym("V"), ca.SX.sym("theta_d"), ca.SX.sym("tau")
        p = ca.SX.sym("p", len(PARAM_NAMES))
        J = ca.jacobian(model(x, V, td, tau, p), x)
        f = ca.Function(f"fjr_jac_{opts.tag}", [x, V, td, tau, p], [J], ["x", "V", "theta_d", "tau", "p"], ["J"])
        _JAC[opts] = f
    return f


def plant_rates(p: np.ndarray, setpoints: Sequence[float], x0: Sequence[float] | None = None,
                opts: PlantOptions = PlantOptions()) -> np.ndarray:
    """Eigenvalues (1/s) of the full model's Jacobian where a run's rates peak.

    At the start state ``x0`` (default rest at 0) and at rest at each
    setpoint, for the truth options ``opts`` and for the smooth, play-free
    model (a dead zone removes the spring's stiffness inside the play; the
    engaged spring is the stiffer case). A setpoint the motor cannot hold
    contributes its start state only.

    Parameters
    ----------
    p : ndarray
        Parameter vector (:func:`fjr_opt.plant.param_vector`).
    setpoints : sequence of float
        rad.
    x0 : sequence of 6 floats, optional
    opts : PlantOptions

    Returns
    -------
    ndarray of complex
    """
    from .plant import equilibrium

    p = np.asarray(p, dtype=float)
    start = np.zeros(len(STATES)) if x0 is None else np.asarray(x0, dtype=float)
    key = (p.tobytes(), tuple(float(v) for v in setpoints), start.tobytes(), opts)
    with _RATES_LOCK:
        hit = _RATES.get(key)
    if hit is not None:
        return hit.copy()
    points = [(start, float(setpoints[0]) if len(setpoints) else 0.0)]
    for td in sorted({float(v) for v in setpoints}):
        try:
            points.append((equilibrium(p, td, model="full", opts=opts).x, td))
        except FjrError:
            continue
    eigs = []
    for o in {opts, PlantOptions(spring=opts.spring)}:
        jac = _jacobian(o)
        for x, td in points:
            J = np.array(jac(x, 0.0, td, 0.0, p), dtype=float)
            if not np.all(np.isfinite(J)):
                raise SimulationError("the plant's Jacobian is not finite at rest: check the parameters")
            eigs.append(np.linalg.eigvals(J))
    out = np.concatenate(eigs)
    with _RATES_LOCK:
        if len(_RATES) >= 256:
            _RATES.pop(next(iter(_RATES)), None)
        _RATES[key] = out
    return out.copy()


def _rk4_gain(z: np.ndarray) -> np.ndarray:
    """``|R(z)|``, ``R`` the stability polynomial of classical RK4."""
    return np.abs(1 + z * (1 + z * (1 / 2 + z * (1 / 6 + z / 24))))


def _rk4_stable(h: float, eigs: np.ndarray) -> bool:
    lam = eigs[(eigs.real <= 0) & (np.abs(eigs) > 0)]
    return bool(np.all(_rk4_gain(h * lam) <= 1.0 + 1e-12))


def stable_substeps(eigs: np.ndarray, sample_time: float) -> int:
    """The smallest RK4 substep count per sample that is stable on every decaying mode.

    A mode with ``Re lambda <= 0`` (and ``lambda != 0``) needs ``|R(h
    lambda)| <= 1``; physically unstable modes (``Re lambda > 0``) set no
    stability limit (their accuracy is :data:`STEP_ACCURACY`'s business).
    """
    eigs = np.asarray(eigs, dtype=complex)
    lam = eigs[(eigs.real <= 0) & (np.abs(eigs) > 0)]
    if lam.size == 0:
        return 1
    lam = np.unique(np.round(lam, 9))
    lam = lam[np.abs(lam) > 0]
    if lam.size == 0:
        return 1
    # largest stable h|lambda| along each eigenvalue's ray: a coarse scan, then bisection
    u = lam / np.abs(lam)
    r = np.linspace(0.0, 3.0, 301)[1:]
    bad = _rk4_gain(r[None, :] * u[:, None]) > 1.0 + 1e-12
    first = np.argmax(bad, axis=1)
    hit = bad[np.arange(lam.size), first]
    hi = np.where(hit, r[first], 3.0)
    lo = np.where(hit & (first > 0), r[np.maximum(first - 1, 0)], 0.0)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        ok = _rk4_gain(mid * u) <= 1.0 + 1e-12
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    hmax = np.where(hit, lo, 3.0) / np.abs(lam)
    n = max(1, int(math.ceil(sample_time / float(np.min(hmax)) - 1e-9)))
    while not _rk4_stable(sample_time / n, lam):
        n += 1
    return n


@dataclass(frozen=True)
class StepChoice:
    """The RK4 substep count of a group of runs and why.

    Attributes
    ----------
    substeps : int
        RK4 steps per sample.
    stable : int or None
        The smallest stable count over the runs (None: not computed; the
        chosen count is stable).
    rate : float
        ``max |lambda|`` over the runs (1/s).
    explicit : bool
        The count was given, not chosen.
    """

    substeps: int
    stable: int | None
    rate: float
    explicit: bool

    def to_dict(self) -> dict:
        return {"substeps": self.substeps, "stable": self.stable, "rate": self.rate, "explicit": self.explicit}


def choose_substeps(scenario: "Scenario", sample_time: float, ps: Sequence[np.ndarray], *,
                    smallest: bool = False) -> StepChoice:
    """The substep count for runs of ``scenario`` with the parameter vectors ``ps``.

    The automatic count (``scenario.substeps`` None) is the worst case over
    ``ps`` of the rule in the module docstring; it is stable by construction
    (``h |lambda| <= STEP_ACCURACY`` lies inside RK4's stability region). An
    explicit count is checked.

    Parameters
    ----------
    scenario : Scenario
    sample_time : float
    ps : sequence of ndarray
        Parameter vectors of the runs.
    smallest : bool
        Also compute the smallest stable count (:attr:`StepChoice.stable`;
        otherwise it is computed only for an unstable explicit count).

    Raises
    ------
    SimulationError
        An explicit count is unstable for one of the parameter vectors.
    """
    setpoints = [v for _, v in scenario.setpoint]
    eigs = [plant_rates(p, setpoints, scenario.x0, scenario.plant_options) for p in ps]
    eigs = np.concatenate(eigs) if eigs else np.zeros(0, dtype=complex)
    rate = float(np.max(np.abs(eigs))) if eigs.size else 0.0
    auto = max(_FLOOR[scenario.coulomb], int(math.ceil(sample_time * rate / STEP_ACCURACY - 1e-9)))
    n = auto if scenario.substeps is None else scenario.substeps
    ok = _rk4_stable(sample_time / n, eigs)
    stable = stable_substeps(eigs, sample_time) if (smallest or not ok) else None
    if not ok and scenario.substeps is None:  # not reached: auto is inside the stability region
        n = auto = max(auto, stable)
    if not ok and scenario.substeps is not None:
        raise SimulationError(
            f"substeps: {n} RK4 steps per sample (h = {1e6 * sample_time / n:.4g} us) are unstable for "
            f"this plant: its fastest mode decays at {rate:.4g} 1/s (the armature's R/L and the "
            f"linearised full model), which needs at least {stable} substeps per {1e3 * sample_time:g} ms "
            f"sample; give {stable} or more, or leave substeps out to have them chosen "
            f"({max(auto, stable)} for accuracy)")
    return StepChoice(n, stable, rate, scenario.substeps is not None)


def step_for(params: Params, controller_or_gains, scenario: "Scenario",
             samples: Sequence[Mapping[str, float]] = ({},)) -> StepChoice:
    """:func:`choose_substeps` for runs of ``scenario`` with parameter ``samples`` (overrides).

    What :func:`simulate_batch` does for a group of runs, for callers that fix
    one count for runs spread over several batches (verification on a
    process pool or a cluster, so that the results do not depend on the split).
    """
    prep = _prepare(_as_law(controller_or_gains), scenario)
    ps = [_param_vec(params, scenario, prep.friction, smp) for smp in samples]
    return choose_substeps(scenario, prep.sample_time, ps, smallest=True)


# ---------------------------------------------------------------------------
# the compiled sample step
# ---------------------------------------------------------------------------
_JIT_STATE: dict = {}
_JIT_LOCK = threading.RLock()


def _jit_dir() -> str:
    d = _JIT_STATE.get("dir")
    if d is None or not os.path.isdir(d):
        d = tempfile.mkdtemp(prefix="fjr_opt_jit_")
        _JIT_STATE["dir"] = d
        atexit.register(shutil.rmtree, d, True)
        # worker processes of a multiprocessing pool (and Dask's) leave through
        # os._exit, skipping atexit; their finalizers still run
        multiprocessing.util.Finalize(None, shutil.rmtree, args=(d, True), exitpriority=0)
    return d


def _jit_function(name, ins, outs, names_in, names_out) -> ca.Function:
    """Build a JIT-compiled SX Function; the compiler's files go to a temp directory.

    CasADi's shell compiler writes its source, object and library next to the
    working directory (it prefixes every file name with it), so the build runs
    with the working directory switched to a private temporary directory.
    """
    # the files are removed with the directory at exit (CasADi's own cleanup
    # would run after that and warn)
    opts = {"cse": True, "jit": True, "compiler": "shell", "jit_name": f"{name}_src", "jit_temp_suffix": True,
            "jit_cleanup": False,
            "jit_options": {"flags": ["-O2"], "name": f"{name}_lib", "verbose": False, "cleanup": False}}
    with _JIT_LOCK:
        old = os.getcwd()
        os.chdir(_jit_dir())
        try:
            return ca.Function(name, ins, outs, names_in, names_out, opts)
        finally:
            os.chdir(old)


def jit_available() -> bool:
    """True if CasADi can JIT-compile here (a working C compiler); tested once."""
    with _JIT_LOCK:
        if "ok" not in _JIT_STATE:
            try:
                x = ca.SX.sym("x")
                f = _jit_function("fjr_jit_probe", [x], [x * x + 1], ["x"], ["y"])
                _JIT_STATE["ok"] = abs(float(f(2.0)) - 5.0) < 1e-12
            except Exception:  # noqa: BLE001 - any compiler failure means: no JIT
                _JIT_STATE["ok"] = False
        return _JIT_STATE["ok"]


def sample_step_function(ctrl: ca.Function, plant: ca.Function, sample_time: float,
                         substeps: int, encoder_counts: float = 0.0, *, jit: bool = False,
                         name: str = "fjr_sample") -> ca.Function:
    """One controller sample with its zero-order hold, as one Function.

    Up to :data:`UNROLL_MAX` substeps (20 with ``jit``) the substeps are
    unrolled into one SX expression; beyond, they are a ``mapaccum`` loop over
    one RK4 step inside an MX Function (the same arithmetic, built and
    compiled in a time that does not grow with the count).

    Parameters
    ----------
    ctrl : casadi.Function
        A controller step Function (signature of
        :func:`fjr_opt.controller.controller_function`).
    plant : casadi.Function
        ``(x[6], V, theta_d, tau, p) -> xdot[6]`` (e.g. :func:`fjr_opt.plant.full_model`;
        any plant with that signature, for known-answer tests).
    sample_time : float
        ``T_s`` (s).
    substeps : int
        RK4 steps per sample.
    encoder_counts : float
        Encoder resolution applied to ``x[0]`` and ``x[2]`` (0 = ideal).
    jit : bool
        Compile to C (needs a C compiler; see :func:`jit_available`).

    Returns
    -------
    casadi.Function
        ``name(x[6], cstate[c], theta_d, t, tau[substeps], p, lab[2]) ->
        (x_next[6], cstate_next[c], y[3 + r + 8])`` with ``lab = [payload,
        vibration]`` (the law's lab inputs) and ``y = [V, V_ctrl, max |i_a|
        over the sample, h_1 .. h_r, ref]`` (``ref`` the 8 entries of
        :data:`fjr_opt.controller.REF_OUTPUTS`).
    """
    nx = plant.size1_in(0)
    if substeps > (min(UNROLL_MAX, _UNROLL_MAX_JIT) if jit else UNROLL_MAX):
        return _looped_step_function(ctrl, plant, sample_time, substeps, encoder_counts, jit=jit, name=name)
    x = ca.SX.sym("x", nx)
    cs = ca.SX.sym("cstate", ctrl.size1_in(0))
    td = ca.SX.sym("theta_d")
    t = ca.SX.sym("t")
    tau = ca.SX.sym("tau", substeps)
    p = ca.SX.sym("p", plant.size1_in(4))
    lab = ca.SX.sym("lab", 2)
    th1m = quantise(x[0], encoder_counts)
    th2m = quantise(x[2], encoder_counts)
    V, Vc, cs1, h, ref = ctrl(cs, th1m, th2m, td, t, lab[0], lab[1])
    dt = sample_time / substeps
    xk = x
    ipk = ca.fabs(x[4]) if nx > 4 else ca.SX(0)
    for j in range(substeps):
        xk = rk4(lambda z, j=j: plant(z, V, td, tau[j], p), xk, dt, 1)
        if nx > 4:
            ipk = ca.fmax(ipk, ca.fabs(xk[4]))
    y = ca.vertcat(V, Vc, ipk, h, ref)
    args = (name, [x, cs, td, t, tau, p, lab], [xk, cs1, y],
            ["x", "cstate", "theta_d", "t", "tau", "p", "lab"], ["x_next", "cstate_next", "y"])
    if jit:
        return _jit_function(*args)
    # common subexpressions (the parameter-only terms of the 4 x substeps plant
    # calls, ...) merged once: ~15 % fewer instructions, ~25 % faster on the
    # virtual machine, bit-identical results (bench/simulate.py)
    return ca.Function(*args, {"cse": True})


def _looped_step_function(ctrl, plant, sample_time, substeps, encoder_counts, *, jit, name):
    """:func:`sample_step_function` with the substeps as a ``mapaccum`` loop over one RK4 step."""
    nx = plant.size1_in(0)
    dt = sample_time / substeps
    xs, ips = ca.SX.sym("x", nx), ca.SX.sym("ipk")
    Vs, tds, taus = ca.SX.sym("V"), ca.SX.sym("theta_d"), ca.SX.sym("tau")
    ps = ca.SX.sym("p", plant.size1_in(4))
    xn = rk4(lambda z: plant(z, Vs, tds, taus, ps), xs, dt, 1)
    ipn = ca.fmax(ips, ca.fabs(xn[4])) if nx > 4 else ips
    one = ca.Function(f"{name}_rk4", [xs, ips, Vs, tds, taus, ps], [xn, ipn], {"cse": True})
    loop = one.mapaccum(f"{name}_loop", substeps, 2)
    x = ca.MX.sym("x", nx)
    cs = ca.MX.sym("cstate", ctrl.size1_in(0))
    td = ca.MX.sym("theta_d")
    t = ca.MX.sym("t")
    tau = ca.MX.sym("tau", substeps)
    p = ca.MX.sym("p", plant.size1_in(4))
    lab = ca.MX.sym("lab", 2)
    V, Vc, cs1, h, ref = ctrl(cs, quantise(x[0], encoder_counts), quantise(x[2], encoder_counts), td, t,
                              lab[0], lab[1])
    ip0 = ca.fabs(x[4]) if nx > 4 else ca.MX(0)
    X, IP = loop(x, ip0, ca.repmat(V, 1, substeps), ca.repmat(td, 1, substeps), tau.T,
                 ca.repmat(p, 1, substeps))
    y = ca.vertcat(V, Vc, IP[-1], h, ref)
    args = (name, [x, cs, td, t, tau, p, lab], [X[:, -1], cs1, y],
            ["x", "cstate", "theta_d", "t", "tau", "p", "lab"], ["x_next", "cstate_next", "y"])
    if jit:
        return _jit_function(*args)
    return ca.Function(*args)


#: Fields of a gain document (and of each tracking band) that the law does not read: the
#: certificate, the provenance and the records. The engine cache's key leaves them out, so that
#: a call does not hash the whole document (a tracking file's certificates are most of it).
_NOT_LAW = frozenset({"certificate", "solver", "timing", "model", "notes", "region_notes", "lmis", "created",
                      "versions", "checksum", "uncertainty", "spec", "provenance"})


def _law_fields(d: Mapping) -> dict:
    out = {k: v for k, v in d.items() if k not in _NOT_LAW}
    if isinstance(out.get("bands"), list):
        out["bands"] = [_law_fields(b) if isinstance(b, Mapping) else b for b in out["bands"]]
    return out


def _gains_key(gains: Mapping) -> str:
    """The engine cache's key: a hash of what the law reads (edits of those fields make a new engine).

    The fields are serialised with :mod:`pickle` (a tenth of the time of JSON on a tracking
    file's move tables: 0.03 against 0.42 ms). Different content always pickles differently;
    equal content in another key order only misses the cache. Content that does not pickle is
    hashed as sorted JSON.
    """
    fields = _law_fields(gains)
    try:
        data = pickle.dumps(fields, protocol=5)
    except (pickle.PicklingError, TypeError, AttributeError):
        data = json.dumps(fields, sort_keys=True, default=str).encode()
    return hashlib.sha256(data).hexdigest()


_ENGINES: dict = {}
_ENGINE_LOCK = threading.RLock()
_MAX_ENGINES = 16


@dataclass(frozen=True)
class _Engine:
    """The compiled pieces for one (gains, options) combination."""

    controller: ca.Function
    step: ca.Function
    n_rules: int
    trajectories: dict = field(default_factory=dict)  # n -> traj Function

    def trajectory(self, n: int) -> ca.Function:
        """``traj(x0, cs0, theta_d[1 x n], t[1 x n], tau[ns x n], p, lab[2]) -> (X, Y)``, p and lab held."""
        f = self.trajectories.get(n)
        if f is None:
            acc = self.step.mapaccum("fjr_sim_acc", n, 2)
            x0 = ca.MX.sym("x0", self.step.size1_in(0))
            c0 = ca.MX.sym("c0", self.step.size1_in(1))
            td = ca.MX.sym("theta_d", 1, n)
            t = ca.MX.sym("t", 1, n)
            tau = ca.MX.sym("tau", self.step.size1_in(4), n)
            p = ca.MX.sym("p", self.step.size1_in(5))
            lab = ca.MX.sym("lab", self.step.size1_in(6))
            X, _, Y = acc(x0, c0, td, t, tau, ca.repmat(p, 1, n), ca.repmat(lab, 1, n))
            f = ca.Function("fjr_sim", [x0, c0, td, t, tau, p, lab], [X, Y],
                            ["x0", "c0", "theta_d", "t", "tau", "p", "lab"], ["X", "Y"])
            if len(self.trajectories) > 8:
                self.trajectories.clear()
            self.trajectories[n] = f
        return f

    def batch(self, n: int, t: np.ndarray, tau: np.ndarray, m: int, threads: int) -> ca.Function:
        """``batch(X0[6 x m], C0[c x m], TD[1 x n m], P[np x m], LAB[2 x m]) -> (X, Y)``: m runs sharing t, tau."""
        traj = self.trajectory(n)
        x0 = ca.MX.sym("x0", traj.size1_in(0))
        c0 = ca.MX.sym("c0", traj.size1_in(1))
        td = ca.MX.sym("theta_d", 1, n)
        p = ca.MX.sym("p", traj.size1_in(5))
        lab = ca.MX.sym("lab", traj.size1_in(6))
        X, Y = traj(x0, c0, td, ca.DM(t[None, :]), ca.DM(tau), p, lab)
        one = ca.Function("fjr_run", [x0, c0, td, p, lab], [X, Y])
        if m == 1:
            return one
        return one.map(m, "thread", max(1, int(threads)))


def _call(f: ca.Function, *args: np.ndarray) -> list[np.ndarray]:
    """Evaluate ``f`` numerically without DM conversions (CasADi's buffer interface).

    Returns each output as a ``(size2, size1)`` array (the column-major data
    of the ``size1 x size2`` output; transpose for the matrix itself).
    """
    buf, trigger = f.buffer()
    keep = []
    for i, a in enumerate(args):
        a = np.ascontiguousarray(np.asarray(a, dtype=float).reshape(-1, order="F"))
        if a.size != f.nnz_in(i):
            raise SimulationError(f"internal: input {i} of {f.name()} has {a.size} values, expected {f.nnz_in(i)}")
        keep.append(a)
        buf.set_arg(i, memoryview(a))
    outs = []
    for i in range(f.n_out()):
        o = np.zeros(f.nnz_out(i))
        buf.set_res(i, memoryview(o))
        outs.append(o)
    trigger()
    return [o.reshape(f.size2_out(i), f.size1_out(i)) for i, o in enumerate(outs)]


def _engine(gains: Mapping, delay: bool, opts: PlantOptions, substeps: int,
            counts: float, jit: bool) -> _Engine:
    """The compiled pieces of one law and plant; the vibration switch and the declared
    payload are inputs (``lab``), so runs with and without vibration share them."""
    key = (_gains_key(gains), delay, opts, substeps, float(counts), jit)
    with _ENGINE_LOCK:
        eng = _ENGINES.get(key)
        if eng is not None:
            return eng
        ctrl = controller_function(gains, delay=delay)
        step = sample_step_function(ctrl, full_model(opts), float(gains["sample_time"]), substeps,
                                    counts, jit=jit, name=f"fjr_sample_{key[0][:8]}_{len(_ENGINES)}")
        eng = _Engine(ctrl, step, ctrl.size1_out(3))
        if len(_ENGINES) >= _MAX_ENGINES:
            _ENGINES.pop(next(iter(_ENGINES)))
        _ENGINES[key] = eng
        return eng


# ---------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _Law:
    """A run's law: the gain document and the Controller's options (None: not set there)."""

    gains: dict
    vibration: bool | None = None
    delay: bool = False
    payload: float | None = None


def _as_law(controller_or_gains) -> _Law:
    """The law of a Controller (its vibration, delay and given payload), a gain dictionary or a file."""
    if isinstance(controller_or_gains, Controller):
        c = controller_or_gains
        return _Law(c.gains, c.vibration, c.delay, c.payload if c.payload_given else None)
    if isinstance(controller_or_gains, Mapping):
        return _Law(law_document(controller_or_gains))
    if isinstance(controller_or_gains, (str, Path)):
        from .controller import load_gains

        return _Law(load_gains(controller_or_gains))
    raise SimulationError(
        f"expected a Controller, a gain dictionary or a gain file path, got {type(controller_or_gains).__name__}"
    )


@dataclass(frozen=True)
class _Prepared:
    gains: dict
    dither: bool
    delay: bool
    opts: PlantOptions
    substeps: int
    counts: float
    n: int
    t: np.ndarray          # (n+1,)
    theta_d: np.ndarray    # (n+1,)
    tau: np.ndarray        # (substeps, n)
    x0: np.ndarray
    friction: str
    step_time: float
    labels: tuple
    declared: float | None  # the declared payload, None: the run's true payload

    @property
    def sample_time(self) -> float:
        return float(self.gains["sample_time"])

    def lab(self, p: np.ndarray) -> np.ndarray:
        """The law's lab inputs of a run with parameter vector ``p``: ``[payload, vibration]``.

        Raises
        ------
        SimulationError
            The declared payload lies outside the tracking law's payload range.
        """
        m = float(p[_IDX["m_P"]]) if self.declared is None else self.declared
        try:
            check_payload(self.gains, m)
        except SimulationError as exc:
            how = "" if self.declared is not None else " (the run's payload, declared by default)"
            raise SimulationError(f"{exc}{how}") from None
        return np.array([m, 1.0 if self.dither else 0.0])


def _torque_samples(t: np.ndarray, Ts: float, ns: int, impacts) -> np.ndarray:
    """The disturbance torque per substep, ``(ns, n)``: each impact's exact mean over the substep."""
    tau = np.zeros((ns, len(t) - 1))
    if impacts:
        h = Ts / ns
        lo = (t[:-1, None] + h * np.arange(ns)[None, :])  # (n, ns)
        hi = lo + h
        for imp in impacts:
            ov = np.clip(np.minimum(hi, imp.time + imp.width) - np.maximum(lo, imp.time), 0.0, None)
            tau += (imp.torque * ov / h).T
    return tau


def _with_substeps(prep: _Prepared, scenario: Scenario, ns: int) -> _Prepared:
    """``prep`` with ``ns`` substeps per sample (the torque samples follow)."""
    if ns == prep.substeps:
        return prep
    return replace(prep, substeps=int(ns), tau=_torque_samples(prep.t, prep.sample_time, int(ns), scenario.impacts))


def available_memory() -> int | None:
    """Bytes of memory available to this process now (``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def format_bytes(n: float) -> str:
    """``1.23 GB``: decimal units."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:.3g} PB"  # pragma: no cover


def run_memory(n: int, substeps: int, n_rules: int) -> int:
    """Bytes of the arrays one run of ``n`` samples holds.

    Float64 arrays of ``n + 1`` entries: the time grid and the setpoint, the
    disturbance torque per substep, the states and the outputs (``V``,
    ``V_ctrl``, the current peak, the rule weights and the reference), each
    twice (the integrator's output and the result's copy).
    """
    per_sample = 2 + substeps + 2 * (len(STATES) + 3 + n_rules + len(REF_OUTPUTS))
    return 8 * per_sample * (int(n) + 1)


#: Runs whose arrays (:func:`run_memory`) need at most this many bytes are not checked against the
#: available memory (a 20 s run of the paper's robot needs about 6 MB).
MEMORY_UNCHECKED = 32 * 2**20


def check_run_memory(n: int, substeps: int, n_rules: int, duration: float) -> None:
    """Refuse a run whose arrays (:func:`run_memory`) would exceed half the available memory.

    Runs of at most :data:`MEMORY_UNCHECKED` bytes pass without reading the
    system's figure (it costs a file read per run).

    Raises
    ------
    SimulationError
        With the estimate, the memory available and the longest duration that fits.
    """
    need = run_memory(n, substeps, n_rules)
    if need <= MEMORY_UNCHECKED:
        return  # no machine this runs on lacks twice this much: skip reading the system's figure
    limit = available_memory()
    if limit is None:
        return
    if need <= 0.5 * limit:
        return
    raise SimulationError(
        f"duration: {duration:g} s ({n} samples) would need about {format_bytes(need)} of memory, more "
        f"than half of the {format_bytes(limit)} available; give at most about "
        f"{duration * 0.5 * limit / need:.3g} s"
    )


def _prepare(law: _Law, scenario: Scenario, labels: tuple | None = None,
             substeps: int | None = None) -> _Prepared:
    if not isinstance(scenario, Scenario):
        raise SimulationError(f"expected a Scenario, got {type(scenario).__name__}")
    gains = law.gains
    if scenario.dither is not None:
        dither = bool(scenario.dither)
    elif law.vibration is not None:
        dither = law.vibration
    else:
        dither = float(gains["dither"]["amplitude_pp"]) > 0
    delay = bool(scenario.delay or law.delay)
    declared = scenario.declared_payload if scenario.declared_payload is not None else law.payload
    declared = None if declared is None else float(declared)
    labels = tuple(labels) if labels is not None else tuple(rule_labels(gains))
    Ts = float(gains["sample_time"])
    n = int(round(scenario.duration / Ts))
    if n < 1:
        raise SimulationError(f"duration {scenario.duration} s is shorter than one sample ({Ts} s)")
    check_run_memory(n, scenario.n_substeps, len(labels), scenario.duration)
    t = np.arange(n + 1) * Ts
    td = scenario.setpoint_at(t)
    check_setpoint(gains, td)
    ns = scenario.n_substeps if substeps is None else int(substeps)
    tau = _torque_samples(t, Ts, ns, scenario.impacts)
    counts = scenario.encoder_counts
    if counts is None:
        counts = float(gains["estimator"]["encoder_counts"])
    x0 = np.zeros(len(STATES)) if scenario.x0 is None else np.array(scenario.x0)
    fr = resolve_friction(scenario.friction, dither, scenario.coulomb)
    times = [s for s, _ in scenario.setpoint if s < scenario.duration]
    return _Prepared(gains, dither, delay, scenario.plant_options, ns, float(counts), n, t, td, tau,
                     x0, fr, float(times[-1]) if times else 0.0, labels, declared)


def _param_vec(params: Params, scenario: Scenario, friction: str,
               extra: Mapping[str, float] | None = None) -> np.ndarray:
    ov = dict(extra or {})
    ov.update(dict(scenario.overrides))
    if not isinstance(scenario.backlash, bool):
        ov["backlash"] = float(scenario.backlash)
    try:
        return param_vector(params, friction, payload=scenario.payload, overrides=ov)
    except FjrError as exc:
        raise SimulationError(str(exc)) from None


def _result(prep: _Prepared, scenario: Scenario, X: np.ndarray, Y: np.ndarray, method: str,
            p: np.ndarray, lab: np.ndarray, step: StepChoice | None = None) -> SimResult:
    x = np.vstack([prep.x0[None, :], X.T])
    nr = len(REF_OUTPUTS)
    V, Vc, ipk = Y[0], Y[1], Y[2]
    h = Y[3:-nr].T
    ref = Y[-nr:].T
    floor = band_floor(prep.counts)
    m = compute_metrics(prep.t, prep.theta_d, x, V, Vc, ipk, prep.step_time, band_floor=floor)
    levels = error_levels(prep.gains, x, ref)
    if levels is not None:
        with np.errstate(invalid="ignore"):
            m = replace(m, max_level=float(np.max(levels)) if levels.size and np.all(np.isfinite(levels))
                        else math.inf)
    info = {"law": law_kind(prep.gains), "friction": prep.friction, "substeps": prep.substeps,
            "dither": prep.dither, "declared_payload": float(lab[0]),
            "delay": prep.delay, "encoder_counts": prep.counts,
            "sample_time": prep.sample_time, "p": p, "levels": levels, "band_floor": floor}
    if step is not None:
        info["step"] = step.to_dict()
    return SimResult(prep.t, prep.theta_d, x, V, Vc, h, ref, ipk, prep.labels, scenario, m, method, info)


def simulate(params: Params, controller_or_gains, scenario: Scenario, *, method: str = "rk4",
             jit: bool | None = None) -> SimResult:
    """Simulate the sampled lab loop on the full nonlinear plant.

    Parameters
    ----------
    params : Params
        The robot (nominal values; the scenario's payload and overrides apply).
    controller_or_gains : Controller, mapping or path
        The controller, a gain dictionary (either law), or a gain file. A
        Controller's vibration and delay settings, and the payload it was
        given, apply unless the scenario sets them.
    scenario : Scenario
    method : {"rk4", "cvodes"}
        Fast fixed-step path, or CVODES at tolerances 1e-10 (the reference).
    jit : bool, optional
        JIT-compile the sample step (default off: for one run the compile
        time, about a second, exceeds the run; a missing compiler falls back
        to the CasADi virtual machine).

    Returns
    -------
    SimResult
        Divergence is a result (``metrics.diverged``), not an exception.

    Raises
    ------
    SimulationError
        An inconsistent request: a setpoint outside the gain file's range, a
        declared payload outside the tracking law's payload range, an unknown
        parameter name, a non-positive duration, an explicit substep count
        that is unstable for the plant.
    """
    prep = _prepare(_as_law(controller_or_gains), scenario)
    gains = prep.gains
    p = _param_vec(params, scenario, prep.friction)
    lab = prep.lab(p)
    if method not in ("rk4", "cvodes"):
        raise SimulationError(f"method: expected 'rk4' or 'cvodes', got {method!r}")
    if method == "cvodes":
        # CVODES chooses its own steps; the substeps only split the impact torque
        eng = _engine(gains, prep.delay, prep.opts, prep.substeps, prep.counts, False)
        X, Y = _run_cvodes(prep, eng.controller, p, lab)
        return _result(prep, scenario, X, Y, "cvodes", p, lab)
    step = choose_substeps(scenario, prep.sample_time, [p])
    prep = _with_substeps(prep, scenario, step.substeps)
    use_jit = bool(jit) and jit_available()
    eng = _engine(gains, prep.delay, prep.opts, prep.substeps, prep.counts, use_jit)
    traj = eng.trajectory(prep.n)
    X, Y = _call(traj, prep.x0, initial_cstate(gains), prep.theta_d[:-1], prep.t[:-1], prep.tau, p, lab)
    return _result(prep, scenario, X.T, Y.T, "rk4", p, lab, step)


def simulate_batch(params: Params, controller_or_gains, scenarios: Sequence[Scenario],
                   samples: Sequence[Mapping[str, float]] | None = None, *, threads: int = 2,
                   jit: bool | None = None, chunk: int = 32, progress=None) -> list[SimResult]:
    """Many runs on the fast path: ``map(..., "thread")`` over runs.

    Parameters
    ----------
    params : Params
    controller_or_gains : Controller, mapping or path
    scenarios : sequence of Scenario
        One per run. Runs that share the dither, delay, truth options,
        substeps, duration, encoder and impacts are evaluated together, with
        one substep count: the given one (checked for every run), or the
        automatic choice's worst case over them.
    samples : sequence of mapping, optional
        Per-run parameter overrides (Monte-Carlo samples), combined with each
        scenario's own overrides (the scenario's win).
    threads : int
        Threads for ``map(..., "thread")``.
    jit : bool, optional
        JIT-compile the sample step. Default: for each group of runs that
        share a compiled step, when the group has at least
        :data:`JIT_MIN_SAMPLES` samples in all (below that, compiling costs
        more than it saves) and a compiler works.
    chunk : int
        Runs per mapped call (bounds memory: about ``chunk * n * 8`` doubles).
    progress : callable, optional
        ``progress(done, total)`` after each chunk.

    Returns
    -------
    list of SimResult
        In the order of ``scenarios``.
    """
    scenarios = list(scenarios)
    if samples is None:
        samples = [{}] * len(scenarios)
    samples = list(samples)
    if len(samples) != len(scenarios):
        raise SimulationError(f"{len(samples)} parameter samples for {len(scenarios)} scenarios")
    law = _as_law(controller_or_gains)
    gains = law.gains
    labels = tuple(rule_labels(gains))
    preps = []
    labs = []
    groups: dict = {}
    for i, (sc, smp) in enumerate(zip(scenarios, samples)):
        prep = _prepare(law, sc, labels)
        p = _param_vec(params, sc, prep.friction, smp)
        preps.append((prep, p))
        labs.append(prep.lab(p))
        key = (prep.dither, prep.delay, prep.opts, sc.substeps, prep.counts, prep.n, sc.impacts)
        groups.setdefault(key, []).append(i)
    # one substep count per group: the worst case over its runs (module docstring)
    steps = {}
    for key, idx in groups.items():
        by_sc: dict = {}
        for i in idx:
            by_sc.setdefault(scenarios[i], []).append(preps[i][1])
        choices = [choose_substeps(sc, preps[idx[0]][0].sample_time, ps) for sc, ps in by_sc.items()]
        ns = max(c.substeps for c in choices)
        stab = [c.stable for c in choices if c.stable is not None]
        steps[key] = StepChoice(ns, max(stab) if stab else None, max(c.rate for c in choices),
                                choices[0].explicit)
        for i in idx:
            preps[i] = (_with_substeps(preps[i][0], scenarios[i], ns), preps[i][1])
    results: list = [None] * len(scenarios)
    done = 0
    total = len(scenarios)
    if progress is not None:
        progress(0, total)
    for key, idx in groups.items():
        prep0 = preps[idx[0]][0]
        # compiling takes about 0.6 s and saves about 15 ms per 20 s run
        want = (len(idx) * prep0.n >= JIT_MIN_SAMPLES) if jit is None else bool(jit)
        use_jit = want and jit_available()
        eng = _engine(gains, prep0.delay, prep0.opts, prep0.substeps, prep0.counts, use_jit)
        n = prep0.n
        fns: dict = {}
        for s in range(0, len(idx), chunk):
            part = idx[s:s + chunk]
            m = len(part)
            if m not in fns:
                fns[m] = eng.batch(n, prep0.t[:-1], prep0.tau, m, threads)
            X0 = np.column_stack([preps[i][0].x0 for i in part])
            C0 = np.tile(initial_cstate(gains)[:, None], (1, m))
            TD = np.concatenate([preps[i][0].theta_d[:-1] for i in part])[None, :]
            P = np.column_stack([preps[i][1] for i in part])
            LAB = np.column_stack([labs[i] for i in part])
            X, Y = _call(fns[m], X0, C0, TD, P, LAB)  # (n m, 6), (n m, 3 + r + 8)
            for j, i in enumerate(part):
                prep, p = preps[i]
                results[i] = _result(prep, scenarios[i], X[j * n:(j + 1) * n].T, Y[j * n:(j + 1) * n].T,
                                     "rk4", p, labs[i], steps[key])
            done += m
            if progress is not None:
                progress(done, total)
    return results


# ---------------------------------------------------------------------------
# the CVODES reference
# ---------------------------------------------------------------------------
_CVODES: dict = {}


def _cvodes_integrator(opts: PlantOptions):
    if opts in _CVODES:
        return _CVODES[opts]
    f = full_model(opts)
    x = ca.SX.sym("x", len(STATES))
    q = ca.SX.sym("q", 4 + len(PARAM_NAMES))  # V, theta_d, tau, dt, p
    ode = q[3] * f(x, q[0], q[1], q[2], q[4:])
    I = ca.integrator("fjr_ref", "cvodes", {"x": x, "p": q, "ode": ode}, 0.0, 1.0,
                      {"abstol": 1e-10, "reltol": 1e-10, "max_num_steps": 100000})
    _CVODES[opts] = I
    return I


def _cvodes_sample(I, x: np.ndarray, V: float, theta_d: float, tau: np.ndarray, h: float,
                   p: np.ndarray) -> tuple[np.ndarray, float]:
    """One sample interval on CVODES (split where the impact torque changes): ``(x_next, max |i_a|)``."""
    ipk = abs(x[4])
    ns = len(tau)
    j = 0
    while j < ns:
        j1 = j + 1
        while j1 < ns and tau[j1] == tau[j]:
            j1 += 1
        q = np.concatenate([[V, theta_d, tau[j], (j1 - j) * h], p])
        try:
            x = np.array(I(x0=x, p=q)["xf"]).ravel()
        except RuntimeError:
            return np.full_like(x, np.nan), math.nan
        ipk = max(ipk, abs(x[4]))
        j = j1
    return x, ipk


def _run_cvodes(prep: _Prepared, f: ca.Function, p: np.ndarray,
                lab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sampled loop with CVODES between samples (interval split where the impact torque changes).

    The same law Function as the fast path, called sample by sample with the
    run's lab inputs ``lab = [payload, vibration]``.
    """
    I = _cvodes_integrator(prep.opts)
    n, ns = prep.n, prep.substeps
    Ts = prep.sample_time
    x = prep.x0.copy()
    cs = initial_cstate(prep.gains)
    X = np.full((len(STATES), n), np.nan)
    Y = np.full((3 + f.size1_out(3) + len(REF_OUTPUTS), n), np.nan)
    h = Ts / ns
    for k in range(n):
        th1m = quantise(x[0], prep.counts)
        th2m = quantise(x[2], prep.counts)
        V, Vc, cs1, hh, ref = f(cs, th1m, th2m, prep.theta_d[k], prep.t[k], lab[0], lab[1])
        V = float(V)
        cs = np.array(cs1).ravel()
        x, ipk = _cvodes_sample(I, x, V, float(prep.theta_d[k]), prep.tau[:, k], h, p)
        X[:, k] = x
        Y[:, k] = np.concatenate([[V, float(Vc), ipk], np.array(hh).ravel(), np.array(ref).ravel()])
        if not np.all(np.isfinite(x)):
            break
    return X, Y


# ---------------------------------------------------------------------------
# the cross-check of the fast path against CVODES
# ---------------------------------------------------------------------------
#: Length (s) of the start of a run that :func:`crosscheck` replays on CVODES.
CROSSCHECK_WINDOW = 2.0
#: :func:`crosscheck` tolerance on the angles (rad): 1/17 of verify's 0.1 deg
#: steady-state bound, far above the fast path's error (1e-8 .. 1e-6 rad).
CROSSCHECK_ANGLE_TOL = 1e-4
#: :func:`crosscheck` tolerance on the armature current, relative to ``i_max``.
CROSSCHECK_CURRENT_TOL = 1e-3


@dataclass(frozen=True)
class CrossCheck:
    """The fast path's run against CVODES driven by the same voltages.

    Attributes
    ----------
    agree : bool
        Every sample within the tolerances (both relative 1e-6 besides).
    window : float
        Seconds compared (the start of the run).
    substeps : int
        RK4 substeps of the fast path.
    angle_error, current_error : float
        ``max |theta_fast - theta_cvodes|`` over ``theta1`` and ``theta2``
        (rad) and ``max |i_fast - i_cvodes|`` (A); ``inf`` if the fast path
        left the finite numbers where CVODES did not.
    angle_tol, current_tol : float
        rad, A.
    worst_at : float
        Time (s) of the largest violation (or of the largest angle error).
    seconds : float
        Wall time of the check.
    samples : int
        Samples compared.
    """

    agree: bool
    window: float
    substeps: int
    angle_error: float
    current_error: float
    angle_tol: float
    current_tol: float
    worst_at: float
    seconds: float
    samples: int = 0

    def to_dict(self) -> dict:
        return {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                for k, v in self.__dict__.items()}


def crosscheck(params: Params, controller_or_gains, scenario: Scenario, sample: Mapping[str, float] | None = None,
               *, window: float = CROSSCHECK_WINDOW, jit: bool | None = False) -> CrossCheck:
    """Cross-check the fast path against CVODES on the start of one run.

    The run (``scenario`` with the parameter ``sample``, its first ``window``
    seconds) goes through the fast path; then the voltages it applied are
    replayed on CVODES (tolerances 1e-10) from the same initial state, sample
    by sample with the same zero-order hold and impacts. Replaying the
    voltages, rather than closing the loop again, compares the integration
    alone: a closed loop through quantised encoders may legitimately branch
    on one count. The fast path agrees if every sample's angles lie within
    :data:`CROSSCHECK_ANGLE_TOL` and its current within
    :data:`CROSSCHECK_CURRENT_TOL` ``* i_max`` of CVODES (plus 1e-6 of the
    value), up to where the fast path diverges (a divergence CVODES does not
    share is a disagreement).

    Returns
    -------
    CrossCheck
    """
    import time

    t0 = time.perf_counter()
    sc = replace(scenario, duration=min(float(scenario.duration), float(window)))
    res = simulate_batch(params, controller_or_gains, [sc], [dict(sample or {})], threads=1, jit=jit)[0]
    prep = _with_substeps(_prepare(_as_law(controller_or_gains), sc), sc, res.info["substeps"])
    p = res.info["p"]
    I = _cvodes_integrator(prep.opts)
    h = prep.sample_time / prep.substeps
    i_max = float(p[_IDX["i_max"]])
    a_tol, i_tol = CROSSCHECK_ANGLE_TOL, CROSSCHECK_CURRENT_TOL * i_max
    x = prep.x0.copy()
    worst, worst_at, a_err, i_err, m = 0.0, 0.0, 0.0, 0.0, 0
    for k in range(prep.n):
        xf = res.x[k + 1]
        V = float(res.V[k])
        if not np.isfinite(V):
            break
        x, _ = _cvodes_sample(I, x, V, float(prep.theta_d[k]), prep.tau[:, k], h, p)
        if not np.all(np.isfinite(x)):
            break  # the exact response itself leaves the numbers: nothing left to compare
        if _divergence_index(x[None, :]) is not None:
            break  # both far outside the run's bounds
        if not np.all(np.isfinite(xf)):
            a_err = i_err = worst = math.inf
            worst_at = float(prep.t[k + 1])
            break
        da = float(max(abs(xf[0] - x[0]), abs(xf[2] - x[2])))
        di = float(abs(xf[4] - x[4]))
        a_err, i_err, m = max(a_err, da), max(i_err, di), m + 1
        v = max(da / (a_tol + 1e-6 * max(abs(x[0]), abs(x[2]))), di / (i_tol + 1e-6 * abs(x[4])))
        if v > worst:
            worst, worst_at = v, float(prep.t[k + 1])
        if _divergence_index(xf[None, :]) is not None:
            break
    return CrossCheck(bool(worst <= 1.0), float(sc.duration), int(prep.substeps), a_err, i_err, a_tol, i_tol,
                      worst_at, time.perf_counter() - t0, m)
