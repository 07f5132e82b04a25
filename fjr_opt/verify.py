"""Monte-Carlo verification of a gain file on the full nonlinear plant (DESIGN §5).

``verify(gains, spec)`` does two things and passes only if both hold:

1. **The certificate re-check**: the gain file's Lyapunov certificate checked
   again, independently of the solver that produced it, by
   :mod:`fjr_opt.certificate` (:func:`certificate_status` is the hook).
2. **Monte-Carlo on the lab loop**: ``N`` parameter samples, each value drawn
   uniformly from its tolerance interval (parameter file, Tables 1–2, (3.4);
   for a motor-side file each catalogue value behind the referred motor
   constants from its own, and one draw for a torque and back-EMF constant
   the file gives as one: :func:`sample_parameters`)
   and the payload uniformly from its range, by a seeded
   :class:`numpy.random.Generator` (the same seed gives the same samples),
   plus the nominal plant; × the setpoints (default the paper's 45°, 120°,
   150°); × the vibration signal on and off (in a lab without one, amplitude
   0 and one friction set, the switch changes nothing: those runs are
   simulated once and reported for both settings). Every run is the sampled
   lab loop of :mod:`fjr_opt.simulate` from rest hanging down.

Pass criteria of one run of the set-point law (defaults, each changeable):

``max_settling_time`` = 15 s
    2 % settling within 15 s of a 20 s run. The paper's experiment settled
    45° in about 8 s (Fig 10) and its failure case still rings after 16 s;
    15 s leaves the last 5 s — including the 1 s steady-state window — to
    show the run stays settled.
``max_overshoot`` = 5 %
    The project's bar for the certified design (DESIGN, studies issue).
``max_steady_state_error`` = 0.1°
    Mean error over the last second: the project's bar, about one count of
    the 4096-count encoder (0.088°), i.e. the best a quantised loop can hold.
    On a coarser encoder the bound is one count of it
    (:data:`SSE_FLOOR_COUNTS`; 0.18° at 2048 counts, 0.35° at 1024): the
    loop cannot see an error inside the count it reads, and a limit cycle of
    +-1 count around the target averages anywhere within it.
``max_current`` = the gain file's ``current_limit``
    The voltage is bounded by the ±24 V clip by construction, so the
    current is what must be checked: ``max |i_a|`` over every integration
    substep, against the limit the design was made for (the motor's
    ``i_max`` = 4 A, Table 2).
not diverged
    No state non-finite or beyond :data:`fjr_opt.simulate.DIVERGENCE_BOUNDS`.

A tracking gain file (DESIGN §8) is verified on **moves** instead of steps
from rest at 0: by default the file's own (rest at 0 to the paper's 45, 120
and 150 deg of both signs, and back, as far as its range reaches) plus
``random_moves`` seeded random setpoint pairs, half of them small steps
(:func:`default_moves`); a move from another start first goes there from 0.
Every sample declares its payload to the law, as a lab declares what it
mounted. Its criteria (DESIGN §8):

``settling_ratio`` = 2
    2 % settling within 2 ``T_min`` of the move, ``T_min`` its minimum time on
    the nominal plant (:func:`min_times`, :func:`fjr_opt.mintime.min_time_step`).
``max_overshoot`` = 2 %
``max_steady_state_error`` = 0.1 deg (or one encoder count, whichever is larger) with the vibration signal on
    Without it, Coulomb friction and the integrator may hunt around the
    target (the paper's reason for the vibration signal): reported, not
    judged (``sse_with_vibration_only``).
``max_current`` as above.
``max_level`` = 1
    ``max e^T P e`` of the nominal run (:func:`fjr_opt.simulate.error_levels`):
    it never leaves the certified ellipsoid ``E``. The tolerance samples'
    ``e^T P e`` is reported, not judged: their feed-forward mismatch is a
    disturbance the certificate does not bound.

A small step is judged with a settling band and an overshoot allowance of
at least 1.5 encoder counts (:data:`fjr_opt.simulate.BAND_FLOOR_COUNTS`). A
separate row mounts each end of the payload range while the nominal payload
is declared (the undeclared payload): reported, not part of the verdict.

Numerics. A simulator must never present its own numerical failure as a
control failure. The RK4 substep count of each (setpoint, dither) group is
chosen once from the plant, for every parameter sample of the group
(:func:`fjr_opt.simulate.step_for`: stable and accurate for the stiffest
armature among them), or, when given, checked to be stable (an unstable
count is refused, exit 2). Before the Monte-Carlo, the nominal run of each
group (the first sample when the nominal plant is not included) is
cross-checked against CVODES on its first
:data:`fjr_opt.simulate.CROSSCHECK_WINDOW` = 2 s
(:func:`fjr_opt.simulate.crosscheck`: the fast path's voltages replayed on
CVODES; angles within 1e-4 rad, current within 1e-3 ``i_max``). If they
disagree, :func:`verify` raises :class:`~fjr_opt.errors.NumericalError`
(exit code 4, not 1): the simulator, not the controller, failed. On the
paper's robot the default verification's two checks (45 deg, dither on and
off) take 0.1 s each, about 0.2 s of its 2.5 s (measured; the report's
``numerics`` records each check's cost); on the Quanser rotary flexible joint
(2 ms samples, 58-65 substeps) 0.5-0.9 s each.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from ._io import atomic_write
from .certificate import check_document
from .controller import check_setpoint, law_kind, load_gains, setpoint_range
from .errors import FjrError, GainFileError, NumericalError, ParameterError, SimulationError
from .gainfile import validate_law
from .params import MotorSide, Params, load_params, params_from_text
from .plant import PARAM_NAMES
from .sensitivity import SCORE_CAP, sensitivity_text, tolerance_sensitivity
from .simulate import BAND_FLOOR_COUNTS, Metrics, Scenario, available_memory, band_floor, crosscheck, format_bytes, resolve_friction, step_for

__all__ = [
    "PAPER_SETPOINTS",
    "default_setpoints",
    "default_moves",
    "move_scenario",
    "min_times",
    "TRACKING_MAX_OVERSHOOT",
    "SETPOINT_MAX_OVERSHOOT",
    "SSE_FLOOR_COUNTS",
    "sse_floor",
    "VerifySpec",
    "RunRecord",
    "Envelope",
    "VerificationReport",
    "verify",
    "sample_parameters",
    "overrides_for",
    "certificate_status",
    "find_model",
    "find_model_file",
    "memory_estimate",
    "available_memory",
    "Progress",
]

#: Overshoot bounds (%) of the two laws' verification (DESIGN §8 for the tracking law).
TRACKING_MAX_OVERSHOOT = 2.0
SETPOINT_MAX_OVERSHOOT = 5.0
#: The steady-state error bound is never below this many encoder counts: the
#: loop cannot see an error inside the count it reads (:func:`sse_floor`).
SSE_FLOOR_COUNTS = 1.0
#: Random verification moves: the first half are small steps of this size range (rad).
SMALL_MOVE = (math.radians(1.0), math.radians(10.0))
#: A tracking run lasts at least ``settling_ratio * T_min + MOVE_MARGIN`` s after its last
#: target is sent (the settling bound, then 2 s more and the 1 s steady-state window) and at least
#: ``STEADY_DECAYS / alpha + 1`` s (``alpha`` the design's least certified decay rate): the steady
#: state is judged where the certified decay has taken ``exp(-STEADY_DECAYS)`` off the error, not
#: while a slow mode is still on its way (on the paper's robot a tolerance sample at 150 deg is
#: still 0.28 deg off 7 s after its target and 0.02 deg after 14 s).
MOVE_MARGIN = 3.0
STEADY_DECAYS = 8.0

#: The paper's test steps (Figs 10-12), rad.
PAPER_SETPOINTS: tuple[float, ...] = (math.radians(45.0), math.radians(120.0), math.radians(150.0))


def default_setpoints(gainfile_or_dict) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A set-point gain file's default verification steps (from rest at 0), and the paper's left out.

    The steps the design was made for (the gain file's ``spec.steps``, those
    in its setpoint range): the file's own moves, on any robot. A file
    without them gets the paper's setpoints that lie in its range, and the
    others are returned as left out; if none lies in the range, the range's
    end farthest from 0 is used.

    Returns
    -------
    (inside, outside) : tuple of tuple of float (rad)
    """
    gains = load_gains(gainfile_or_dict) if isinstance(gainfile_or_dict, (str, Path)) else gainfile_or_dict
    lo, hi = setpoint_range(gains)
    steps = (gains.get("spec") or {}).get("steps") or ()
    own = tuple(dict.fromkeys(float(v) for v in steps if v != 0 and lo - 1e-12 <= float(v) <= hi + 1e-12))
    if own:
        return tuple(sorted(own, key=lambda v: (abs(v), -v))), ()
    inside = tuple(s for s in PAPER_SETPOINTS if lo - 1e-12 <= s <= hi + 1e-12)
    outside = tuple(s for s in PAPER_SETPOINTS if s not in inside)
    if not inside:
        inside = (hi if abs(hi) >= abs(lo) else lo,)
    return inside, outside


def default_moves(gains: Mapping, random_moves: int = 4, seed: int = 0) -> tuple[tuple[float, float], ...]:
    """A tracking gain file's default verification moves (rad): its own, then random pairs.

    The gain file's ``tracking.moves`` (rest at 0 to the paper's 45, 120 and
    150 deg of both signs, and back, as far as the certified range reaches;
    written by :func:`fjr_opt.synthesis.tracking.verification_moves`), then
    ``random_moves`` setpoint pairs drawn uniformly in the range by a
    generator seeded with ``seed``: the first half small steps (a random
    start, a step of 1 to 10 deg in a random direction that stays in the
    range), the rest two independent setpoints. A range narrower than two
    degrees gets no random moves.
    """
    lo, hi = setpoint_range(gains)
    moves = [tuple(float(v) for v in m) for m in gains["tracking"]["moves"]]
    rng = np.random.default_rng([int(seed), 0x6D6F7665])  # "move": independent of the parameter sampler
    n_small = (random_moves + 1) // 2
    if hi - lo < 2.0 * SMALL_MOVE[0]:  # a range too narrow for a random move of at least 1 deg
        return tuple(moves)
    for k in range(random_moves):
        while True:
            a = float(rng.uniform(lo, hi))
            if k < n_small:
                b = a + float(rng.choice((-1.0, 1.0)) * rng.uniform(*SMALL_MOVE))
            else:
                b = float(rng.uniform(lo, hi))
            if lo <= b <= hi and abs(b - a) >= SMALL_MOVE[0]:
                break
        moves.append((a, b))
    return tuple(moves)


_MIN_TIMES: dict = {}


def min_times(params: Params, moves, *, progress: Callable[[int, int], None] | None = None) -> dict:
    """Minimum time ``T_min`` (s) of each rest-to-rest move on the nominal plant.

    :func:`fjr_opt.mintime.min_time_step` under the drive's voltage limit and
    the motor's ``i_max``, nominal parameters and payload, the friction set
    without the vibration signal; cached per parameter file and move.
    ``progress(done, total)`` is called after each move.

    Returns
    -------
    dict
        ``{(from, to): T_min}``.

    Raises
    ------
    SimulationError
        IPOPT finds no minimum-time move (the message names it).
    """
    from .errors import ModelError
    from .mintime import min_time_step

    out = {}
    moves = list(moves)
    for k, (a, b) in enumerate(moves):
        key = (params.sha256, round(a, 12), round(b, 12))
        if key not in _MIN_TIMES:
            try:
                _MIN_TIMES[key] = float(min_time_step(params, b, theta_0=a).T)
            except ModelError as exc:
                raise SimulationError(f"the minimum time of the move {math.degrees(a):g} -> {math.degrees(b):g} "
                                      f"deg, the yardstick of its settling bound, could not be computed: {exc}; "
                                      "give --moves without it") from None
        out[(a, b)] = _MIN_TIMES[key]
        if progress is not None:
            progress(k + 1, len(moves))
    return out


def move_scenario(spec: VerifySpec, move: tuple[float, float], t_min: float, t_min_first: float | None,
                  dither: bool, decay_rate: float = math.inf) -> Scenario:
    """The run of one tracking move: rest at ``move[0]``, then the target ``move[1]``.

    From rest at 0 the target is sent at ``t = 0``. From another start, the
    law first moves from rest at 0 to the start, the target follows after
    ``settling_ratio * t_min_first + MOVE_MARGIN`` s (``t_min_first`` the
    first move's ``T_min``), and the metrics are of the last move. The run
    ends ``max(settling_ratio * t_min + MOVE_MARGIN, STEADY_DECAYS /
    decay_rate + 1)`` s after the target is sent (``decay_rate`` the design's
    least certified one), or at ``spec.duration`` when that is given.
    """
    a, b = move
    tail = max(spec.settling_ratio * t_min + MOVE_MARGIN, STEADY_DECAYS / decay_rate + 1.0)
    if a == 0.0:
        prof, t1 = b, 0.0
    else:
        t1 = spec.settling_ratio * float(t_min_first) + MOVE_MARGIN
        prof = ((0.0, a), (t1, b))
    if spec.duration is not None and spec.duration <= t1 + 1.0:
        raise SimulationError(f"duration: {spec.duration:g} s is too short for the move {math.degrees(a):g} -> "
                              f"{math.degrees(b):g} deg, whose target is sent at {t1:.3g} s (after the move from "
                              f"0 to its start); give more than {t1 + 1.0:.3g} s, or leave --duration out")
    return spec.scenario(prof, dither, spec.duration if spec.duration is not None else t1 + tail)


_FRICTION_FIELDS = {"beta": "beta", "A": "A", "B": "B", "C": "C", "S_f": "static", "C_f": "kinetic"}
_FRICTION_SETS = ("no_vibration", "vibration")


# ---------------------------------------------------------------------------
# specification
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class VerifySpec:
    """What to verify and what counts as passing.

    Attributes
    ----------
    samples : int
        Number of random parameter samples ``N``.
    seed : int
        Seed of the sampler.
    include_nominal : bool
        Also run the nominal plant (sample index 0 in the report).
    setpoints : tuple of float
        Steps from rest (rad).
    dither : tuple of bool
        Vibration signal settings to run (default on and off).
    duration : float, optional
        Simulated time per run (s). Default 20 s for the set-point law; for
        the tracking law each move's own (:func:`move_scenario`).
    payload : float, optional
        A fixed payload (kg) instead of sampling the payload range.
    spring, coulomb, backlash, friction, delay, impacts, substeps :
        Truth options and loop options of every run (see
        :class:`fjr_opt.simulate.Scenario`).
    max_settling_time : float
        s (``inf`` disables); the set-point law's settling bound.
    max_overshoot : float, optional
        % of the step; default 2 % for the tracking law (the bar of DESIGN
        §8), 5 % for the set-point law.
    max_steady_state_error : float
        rad. A run passes when its ``|sse|`` is within this or
        ``sse_floor_counts`` encoder counts, whichever is larger.
    sse_floor_counts : float
        The steady-state error bound's floor in counts of the gain file's
        encoder (default :data:`SSE_FLOOR_COUNTS` = 1; 0 disables it).
    max_current : float, optional
        A; default the gain file's ``current_limit``.
    moves : tuple of (float, float), optional
        Tracking law: the moves to run, ``(from, to)`` pairs (rad), each from
        rest at ``from`` (reached by a first move from rest at 0). Default
        the gain file's own verification moves (``tracking.moves``: rest at 0
        to the paper's 45, 120 and 150 deg, both signs, and back, as far as
        the range reaches) plus ``random_moves`` random pairs.
    random_moves : int
        Tracking law, default moves: this many random setpoint pairs in the
        certified range (seeded by ``seed``); the first half of them small
        steps, 1 to 10 deg.
    settling_ratio : float
        Tracking law: a run passes when it settles within this multiple of
        its move's minimum time ``T_min`` (:func:`min_times`). The settling
        band is 2 % of the step or 1.5 encoder counts, whichever is wider
        (:data:`fjr_opt.simulate.BAND_FLOOR_COUNTS`), and an overshoot within
        1.5 counts passes too: a quantised loop may hold a limit cycle of
        +-1 count, so a tighter bound on a small step would judge the encoder.
    max_level : float
        Tracking law: largest ``e^T P e`` allowed along the nominal run (1: it
        never leaves the certified ellipsoid ``E``). ``E`` is certified for
        the design model at nominal parameters, any payload of the range
        declared; a tolerance sample's feed-forward mismatch is an additive
        disturbance that the certificate does not bound (DESIGN §8), so the
        samples' ``e^T P e`` is reported and not judged.
    sse_with_vibration_only : bool
        Tracking law: judge the steady-state error of the runs with the
        vibration signal on only (DESIGN §8's bar); without it the Coulomb
        friction and the integrator may hunt around the target (on the paper's
        robot a tolerance sample swings -0.07 to +0.11 deg with a period of
        about 6 s at 150 deg, still after 40 s): the paper's reason for the
        vibration signal. Their error is reported either way.
    undeclared : bool
        Tracking law: also run the robustness row for a payload that is not
        declared (the range's ends mounted, the nominal declared); reported,
        not part of the verdict.
    check_certificate : bool
        Re-check the gain file's certificate (False: report it as skipped).
    crosscheck : bool
        Cross-check each group's nominal run against CVODES before the
        Monte-Carlo (module docstring); False skips it (reported).
    threads : int
        Threads of the Monte-Carlo map.
    jit : bool, optional
        JIT-compile the sample step (default: when a C compiler works and the
        runs are many enough to repay the compile, see
        :data:`fjr_opt.simulate.JIT_MIN_SAMPLES`).
    progress : bool, optional
        Progress bar on stderr (default: when stderr is a terminal).
    executor : {"threads", "processes", "dask"}, optional
        Where the runs execute (:mod:`fjr_opt.distributed`): in this process
        with ``threads`` threads (the default), a local pool of ``workers``
        processes (the default when ``workers`` is given), or a Dask cluster
        (the default when ``scheduler`` is given). The results do not depend
        on it.
    workers : int, optional
        Process-pool size (default the number of CPUs).
    scheduler : str, optional
        Dask scheduler address, e.g. ``tcp://HOST:8786``.
    scheduler_timeout : float
        Seconds to wait for the scheduler.
    runs_per_task : int, optional
        Runs per task (default :func:`fjr_opt.distributed.run_plan`'s); the
        results do not depend on it.
    """

    samples: int = 50
    seed: int = 0
    include_nominal: bool = True
    setpoints: tuple = PAPER_SETPOINTS
    dither: tuple = (True, False)
    duration: float | None = None
    payload: float | None = None
    spring: str = "smooth"
    coulomb: str = "smooth"
    backlash: object = False
    friction: str = "auto"
    delay: bool = False
    impacts: tuple = ()
    substeps: int | None = None
    max_settling_time: float = 15.0
    max_overshoot: float | None = None
    max_steady_state_error: float = math.radians(0.1)
    sse_floor_counts: float = SSE_FLOOR_COUNTS
    max_current: float | None = None
    moves: tuple | None = None
    random_moves: int = 4
    settling_ratio: float = 2.0
    max_level: float = 1.0
    sse_with_vibration_only: bool = True
    undeclared: bool = True
    check_certificate: bool = True
    crosscheck: bool = True
    threads: int = 2
    jit: bool | None = None
    progress: bool | None = None
    executor: str | None = None
    workers: int | None = None
    scheduler: str | None = None
    scheduler_timeout: float = 10.0
    runs_per_task: int | None = None

    def __post_init__(self):
        set_ = object.__setattr__
        self._resolve_executor()
        if not isinstance(self.samples, int) or isinstance(self.samples, bool) or self.samples < 0:
            raise SimulationError(f"samples: expected a non-negative integer, got {self.samples!r}")
        if self.samples == 0 and not self.include_nominal:
            raise SimulationError("nothing to run: samples = 0 and include_nominal = False")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise SimulationError(f"seed: expected an integer >= 0 (numpy's seeds are non-negative), "
                                  f"got {self.seed!r}")
        sp = (self.setpoints,) if isinstance(self.setpoints, (int, float)) else tuple(self.setpoints)
        if not sp or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in sp):
            raise SimulationError(f"setpoints: expected finite angles (rad), got {self.setpoints!r}")
        set_(self, "setpoints", tuple(float(v) for v in sp))
        di = (self.dither,) if isinstance(self.dither, bool) else tuple(bool(d) for d in self.dither)
        if not di:
            raise SimulationError("dither: give at least one setting (True and/or False)")
        set_(self, "dither", di)
        for name in ("max_settling_time", "max_overshoot", "max_steady_state_error", "settling_ratio",
                     "max_level", "sse_floor_counts"):
            v = getattr(self, name)
            if v is None and name == "max_overshoot":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v < 0:
                raise SimulationError(f"{name}: expected a non-negative number, got {v!r}")
            if name == "sse_floor_counts" and math.isinf(v):
                raise SimulationError(f"{name}: expected a finite number of encoder counts, got {v!r}")
        if self.duration is not None and not (isinstance(self.duration, (int, float))
                                              and math.isfinite(self.duration) and self.duration > 0):
            raise SimulationError(f"duration: must be a positive number of seconds, got {self.duration!r}")
        if (isinstance(self.random_moves, bool) or not isinstance(self.random_moves, int)
                or self.random_moves < 0):
            raise SimulationError(f"random_moves: expected a non-negative integer, got {self.random_moves!r}")
        if self.moves is not None:
            try:
                mv = tuple((float(a), float(b)) for a, b in self.moves)
            except (TypeError, ValueError):
                raise SimulationError(f"moves: expected (from, to) pairs of angles (rad), got {self.moves!r}") \
                    from None
            if not mv or not all(math.isfinite(v) for m in mv for v in m):
                raise SimulationError(f"moves: expected finite (from, to) pairs (rad), got {self.moves!r}")
            if any(a == b for a, b in mv):
                raise SimulationError("moves: a move's start and target must differ")
            set_(self, "moves", mv)
        if self.max_current is not None and not (self.max_current > 0):
            raise SimulationError(f"max_current: expected a positive current (A), got {self.max_current!r}")
        if self.threads < 1:
            raise SimulationError(f"threads: expected at least 1, got {self.threads}")
        # scenario options are validated by building one
        self.scenario(self.setpoints[0], self.dither[0])

    def _resolve_executor(self) -> None:
        from .distributed import EXECUTORS

        ex = self.executor
        if ex is None:
            ex = "dask" if self.scheduler is not None else "processes" if self.workers is not None else "threads"
        if ex not in EXECUTORS:
            raise SimulationError(f"executor: expected one of {', '.join(EXECUTORS)}, got {ex!r}")
        if self.scheduler is not None and ex != "dask":
            raise SimulationError(f"scheduler: a Dask scheduler address needs executor 'dask', not {ex!r}")
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int)
                                         or self.workers < 1):
            raise SimulationError(f"workers: expected a positive integer, got {self.workers!r}")
        if self.runs_per_task is not None and (isinstance(self.runs_per_task, bool)
                                               or not isinstance(self.runs_per_task, int)
                                               or self.runs_per_task < 1):
            raise SimulationError(f"runs_per_task: expected a positive integer, got {self.runs_per_task!r}")
        if not (self.scheduler_timeout > 0):
            raise SimulationError(f"scheduler_timeout: expected a positive number of seconds, "
                                  f"got {self.scheduler_timeout!r}")
        object.__setattr__(self, "executor", ex)

    def scenario(self, setpoint, dither: bool, duration: float | None = None) -> Scenario:
        """The :class:`Scenario` of one run (before the parameter sample).

        ``setpoint`` a step or a staircase (:class:`Scenario`); ``duration``
        default the spec's (20 s when unset).
        """
        dur = duration if duration is not None else (self.duration if self.duration is not None else 20.0)
        return Scenario(setpoint=setpoint, duration=dur, spring=self.spring,
                        coulomb=self.coulomb, backlash=self.backlash, friction=self.friction,
                        dither=dither, impacts=self.impacts, payload=self.payload, delay=self.delay,
                        substeps=self.substeps)

    def criteria(self, gains: Mapping) -> dict:
        """The pass criteria in force for this gain document's law.

        The gain file's current limit is filled in. Set-point law: settling
        within ``max_settling_time``; tracking law: within ``settling_ratio``
        times each move's ``T_min``, and ``e^T P e <= max_level``.
        """
        tracking = law_kind(gains) == "tracking"
        c = {
            "law": law_kind(gains),
            "max_overshoot": float(self.max_overshoot if self.max_overshoot is not None
                                   else TRACKING_MAX_OVERSHOOT if tracking else SETPOINT_MAX_OVERSHOOT),
            "max_steady_state_error": self.max_steady_state_error,
            "sse_floor": sse_floor(float(gains["estimator"]["encoder_counts"]), self.sse_floor_counts),
            "sse_floor_counts": float(self.sse_floor_counts),
            "max_current": float(self.max_current if self.max_current is not None else gains["current_limit"]),
        }
        if tracking:
            c |= {"settling_ratio": self.settling_ratio, "max_level": self.max_level,
                  "sse_with_vibration_only": self.sse_with_vibration_only,
                  "overshoot_floor": band_floor(float(gains["estimator"]["encoder_counts"]))}
        else:
            c["max_settling_time"] = self.max_settling_time
        return c

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["setpoints_deg"] = [math.degrees(v) for v in self.setpoints]
        d["moves"] = None if self.moves is None else [list(m) for m in self.moves]
        d["moves_deg"] = None if self.moves is None else [[math.degrees(a), math.degrees(b)] for a, b in self.moves]
        d["setpoints"] = list(self.setpoints)
        d["dither"] = list(self.dither)
        d["impacts"] = [list(i) if not hasattr(i, "time") else [i.time, i.torque, i.width] for i in self.impacts]
        d["max_steady_state_error_deg"] = math.degrees(self.max_steady_state_error)
        return _json_safe(d)


# ---------------------------------------------------------------------------
# the Monte-Carlo sampler
# ---------------------------------------------------------------------------
def _quantity_table(params: Params) -> dict[str, object]:
    """``{sample key: Quantity}``; friction fields keyed ``"<set>:<name>"``."""
    from .plant import _source  # the single map from parameter names to the file's quantities

    src = _source(params)
    table = {n: src[n] for n in PARAM_NAMES if n not in _FRICTION_FIELDS}
    for fs in _FRICTION_SETS:
        for n, attr in _FRICTION_FIELDS.items():
            table[f"{fs}:{n}"] = getattr(params.friction[fs], attr)
    return table


def sample_parameters(params: Params, n: int, seed: int | np.random.Generator = 0, *,
                      payload: float | None = None) -> list[dict[str, float]]:
    """``n`` parameter samples, uniform in each tolerance interval and the payload range.

    A motor-side file (``referred = "motor"``) states the referred constants
    as products: ``K_m,out = N eta_gear eta_motor k_t``, ``K_b,out = N k_m``.
    Each factor is then drawn from its own interval, as the file gives it
    (the product's own interval, where every factor sits at the same end at
    once, is its extreme, not its spread), and where ``k_t`` and ``k_m`` are
    one constant (the same SI value and interval,
    :attr:`fjr_opt.params.MotorSide.tied`) both take one draw: a motor
    whose torque constant is 12 % low has a back-EMF constant 12 % low.

    One uniform number is drawn for every candidate parameter in a fixed order
    (:data:`fjr_opt.plant.PARAM_NAMES`, then each friction set's fields), so a
    seed gives the same samples whichever parameters are uncertain; only the
    uncertain ones (``lo < hi``) appear in a sample.

    Parameters
    ----------
    params : Params
    n : int
    seed : int or numpy.random.Generator
    payload : float, optional
        Fix the payload (kg) instead of sampling it.

    Returns
    -------
    list of dict
        ``{name: value}``; friction fields as ``"no_vibration:beta"`` etc.
        (see :func:`overrides_for`).
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    table = _quantity_table(params)
    keys = list(table)
    side = _motor_side(params)
    u = rng.random((int(n), len(keys) + (len(MotorSide.FIELDS) if side is not None else 0)))
    out = []
    for row in u:
        s = {}
        for k, uk in zip(keys, row):
            q = table[k]
            if k == "m_P" and payload is not None:
                continue
            if q.hi > q.lo:
                s[k] = float(q.lo + uk * (q.hi - q.lo))
        if side is not None:
            s.update(_referred_draw(params, side, row[len(keys):]))
        out.append(s)
    return out


#: The motor-side values a draw of a ``referred = "motor"`` file takes one by one.


def _motor_side(params: Params):
    """The file's :class:`~fjr_opt.params.MotorSide` if the referred constants are still made of it, else None.

    A Params whose referred constants were replaced after loading (their
    intervals no longer the products of the motor-side ones) is sampled on
    the referred intervals.
    """
    side = params.motor_side
    return side if side is not None and side.makes(params.motor) else None


def _referred_draw(params: Params, side, u) -> dict[str, float]:
    """``K_m`` and ``K_b`` of one draw of the motor-side values (uniform numbers ``u``, one per field).

    Each value is uniform in its own interval; a tied pair
    (:attr:`~fjr_opt.params.MotorSide.tied`) takes ``k_t``'s draw for both.
    """
    v = {}
    for f, uk in zip(MotorSide.FIELDS, u):
        q = getattr(side, f)
        v[f] = float(q.lo + uk * (q.hi - q.lo)) if q.hi > q.lo else float(q.nominal)
    if side.tied:
        v["backemf_constant"] = v["torque_constant"]
    km, kb = side.referred(v["torque_constant"], v["backemf_constant"], v["gear_efficiency"],
                           v["motor_efficiency"])
    out = {}
    if params.motor.torque_constant.uncertain:
        out["K_m"] = km
    if params.motor.backemf_constant.uncertain:
        out["K_b"] = kb
    return out


def overrides_for(sample: Mapping[str, float], friction: str) -> dict[str, float]:
    """A sample's parameter overrides for a run using the friction set ``friction``."""
    out = {}
    for k, v in sample.items():
        if ":" in k:
            fs, name = k.split(":", 1)
            if fs == friction:
                out[name] = v
        else:
            out[k] = v
    return out


# ---------------------------------------------------------------------------
# certificate hook
# ---------------------------------------------------------------------------
def certificate_status(gains: Mapping, params: Params | None = None) -> dict:
    """The status of the gain file's certificate, re-checked by :mod:`fjr_opt.certificate`.

    The hook between verification and the independent checker
    (:func:`fjr_opt.certificate.check_certificate`, numpy/scipy only, run on
    the gain file's document as the lab loads it).

    Returns
    -------
    dict
        ``{"status": "passed" | "failed" | "unavailable", "holds": bool,
        "message": str, "details": ...}``. ``unavailable``: the file carries
        no certificate (e.g. ``status: "uncertified"``), so it does not hold.
    """
    cert = gains.get("certificate") if gains.get("kind") != "tracking" else {"P": "bands"}
    if not isinstance(cert, Mapping) or cert.get("P") is None:
        status = cert.get("status") if isinstance(cert, Mapping) else None
        return {"status": "unavailable", "holds": False,
                "message": f"the gain file carries no certificate ({status or 'no P'})"}
    try:
        reps = check_document(gains, raise_on_failure=False)
        res = reps[0] if len(reps) == 1 else _merged(reps)
    except FjrError as exc:
        return {"status": "failed", "holds": False, "message": str(exc)}
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        return {"status": "failed", "holds": False, "message": f"the certificate cannot be read ({exc})"}
    holds = bool(res.ok)
    details = {k: getattr(res, k) for k in ("failures", "max_eigs", "grid_max", "grid_points", "bounds", "time")}
    msg = ("certificate re-checked: every LMI, the simplex grid and the ellipsoid bounds hold" if holds
           else "the certificate does not hold: " + "; ".join(res.failures or ("see details",)))
    return {"status": "passed" if holds else "failed", "holds": holds, "message": msg,
            "details": _json_safe(details)}


def _merged(reps):
    """One report of several (the bands of a tracking law): ok when all are, failures named by band."""
    from .certificate import CertificateReport

    fails = tuple(f"band {b + 1}: {f}" for b, r in enumerate(reps) for f in r.failures)
    return CertificateReport(not fails, fails, {f"band {b + 1}: {k}": v for b, r in enumerate(reps)
                                                for k, v in r.max_eigs.items()},
                             max(r.grid_max for r in reps), sum(r.grid_points for r in reps),
                             {f"band {b + 1}: {k}": v for b, r in enumerate(reps) for k, v in r.bounds.items()},
                             sum(r.time for r in reps))


# ---------------------------------------------------------------------------
# which robot
# ---------------------------------------------------------------------------
def _model_hints(gains: Mapping) -> tuple[list[str], str | None]:
    paths, sha = [], None
    for sec in (gains.get("model"), gains.get("provenance", {}).get("model")
                if isinstance(gains.get("provenance"), Mapping) else None, gains.get("provenance")):
        if isinstance(sec, str):
            paths.append(sec)
        elif isinstance(sec, Mapping):
            for k in ("path", "file", "source", "model", "name"):
                v = sec.get(k)
                if isinstance(v, str) and v.endswith(".toml"):
                    paths.append(v)
            for k in ("sha256", "model_sha256"):
                if isinstance(sec.get(k), str):
                    sha = sec[k]
    return paths, sha


def find_model(gains: Mapping, gain_path: str | Path | None = None,
               model: str | Path | Params | None = None) -> Params:
    """The robot a gain file was designed for.

    ``model`` (a Params or a parameter file) wins; a parameter file given
    must match the sha256 the gain file records. Otherwise the parameter
    file's text the gain file embeds (``model.text``, checked against that
    sha256 when the gain file was read), or, for a gain file without it, the
    file named in its provenance, looked up as given, next to the gain
    file, and in ``models/`` of the working directory.

    Raises
    ------
    ParameterError
        No model given or found, or a sha256 mismatch.
    """
    return find_model_file(gains, gain_path, model)[0]


def find_model_file(gains: Mapping, gain_path: str | Path | None = None,
                    model: str | Path | Params | None = None) -> tuple[Params, Path | None]:
    """:func:`find_model` and the parameter file it read (None for a given Params).

    The file is one of the command's inputs: no output may overwrite it.
    """
    paths, sha = _model_hints(gains)
    if isinstance(model, Params):
        return model, None
    if model is not None:
        p = load_params(model)
        if sha and p.sha256 and sha != p.sha256:
            raise ParameterError(
                f"{model}: sha256 {p.sha256[:12]} differs from the model the gains were "
                f"designed for ({sha[:12]})"
            )
        return p, Path(model)
    sec = gains.get("model")
    text = sec.get("text") if isinstance(sec, Mapping) else None
    if isinstance(text, str) and text:
        p = params_from_text(text, source=str(sec.get("file") or ""),
                             where=f"the parameter file embedded in the gain file ({sec.get('file') or 'model.text'})")
        if sha and p.sha256 != sha:
            raise ParameterError("the gain file's embedded parameter file does not match its model.sha256")
        return p, None
    cands = []
    for s in paths:
        s = Path(s)
        cands += [s, Path("models") / s.name]
        if gain_path is not None:
            cands += [Path(gain_path).parent / s, Path(gain_path).parent / s.name]
    for c in cands:
        if c.is_file():
            p = load_params(c)
            if sha and p.sha256 != sha:
                continue
            return p, c
    raise ParameterError(
        "cannot find the parameter file the gains were designed for"
        + (f" ({', '.join(paths)})" if paths else "") + "; give it with --model MODEL.toml"
    )


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------
def _json_safe(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (np.floating,)):
        return _json_safe(float(v))
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.ndarray):
        return [_json_safe(x) for x in v.tolist()]
    if isinstance(v, Mapping):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (str, int, bool)) or v is None:
        return v
    return repr(v)


@dataclass(frozen=True)
class RunRecord:
    """One Monte-Carlo run.

    Attributes
    ----------
    sample : int
        Parameter sample index (0 is the nominal plant when included).
    setpoint : float
        The (last) target, rad.
    dither : bool
    friction : str
        Friction set used.
    metrics : Metrics
    passed : bool
    failures : tuple of str
        Which criteria failed, with the values.
    start : float
        Tracking law: the move's start (rad; the run is at rest there first).
    t_min : float, optional
        Tracking law: the move's minimum time (s).
    """

    sample: int
    setpoint: float
    dither: bool
    friction: str
    metrics: object
    passed: bool
    failures: tuple
    start: float = 0.0
    t_min: float | None = None

    @property
    def settling_ratio(self) -> float | None:
        """Settling time over the move's ``T_min`` (tracking law), else None."""
        if self.t_min is None:
            return None
        return self.metrics.settling_time / self.t_min

    def to_dict(self) -> dict:
        d = {"sample": self.sample, "setpoint_deg": math.degrees(self.setpoint), "dither": self.dither,
             "friction": self.friction, "passed": self.passed, "failures": list(self.failures),
             "metrics": self.metrics.to_dict()}
        if self.t_min is not None:
            d |= {"start_deg": math.degrees(self.start), "t_min": self.t_min,
                  "settling_ratio": _json_safe(self.settling_ratio)}
        return d


@dataclass(frozen=True)
class Envelope:
    """The Monte-Carlo envelope of one (setpoint, dither) group, for plots.

    ``*_lo``/``*_hi`` are the pointwise min/max over the group's runs,
    ``*_nom`` the first run (the nominal plant when included). Tracking law:
    ``start`` the move's start (rad; None for the set-point law), the first
    run's reference ``theta1_ref_nom`` and ``e^T P e`` (``level_nom``), and
    the largest ``e^T P e`` over the runs (``level_hi``).
    """

    setpoint: float
    dither: bool
    t: np.ndarray
    theta1_lo: np.ndarray
    theta1_hi: np.ndarray
    theta1_nom: np.ndarray
    V_lo: np.ndarray
    V_hi: np.ndarray
    V_nom: np.ndarray
    ia_lo: np.ndarray
    ia_hi: np.ndarray
    ia_nom: np.ndarray
    h_nom: np.ndarray
    rule_labels: tuple
    runs: int
    start: float | None = None
    theta1_ref_nom: np.ndarray | None = None
    level_nom: np.ndarray | None = None
    level_hi: np.ndarray | None = None


def _envelope_from(e: Mapping, setpoint: float, dither: bool, start: float | None = None) -> Envelope:
    """An :class:`Envelope` from a merged envelope of :func:`fjr_opt.distributed.run_plan`."""
    from .controller import REF_OUTPUTS

    f = e["first"]
    ref = f.get("ref")
    tracking = start is not None and ref is not None
    return Envelope(setpoint, dither, f["t"], e["theta1_lo"], e["theta1_hi"], f["theta1"],
                    e["V_lo"], e["V_hi"], f["V"], e["ia_lo"], e["ia_hi"], f["ia"], f["h"],
                    tuple(f["rule_labels"]), int(e["runs"]), start,
                    ref[:, REF_OUTPUTS.index("theta1_ref")] if tracking else None,
                    f.get("levels") if tracking else None, e.get("level_hi") if tracking else None)


@dataclass(frozen=True)
class VerificationReport:
    """Everything :func:`verify` found.

    Attributes
    ----------
    spec : VerifySpec
    criteria : dict
        The pass criteria in force.
    certificate : dict
        The re-check's result (:func:`certificate_status`), or ``status``
        ``"skipped"``.
    runs : tuple of RunRecord
    samples : tuple of dict
        The parameter samples (index 0 the nominal ``{}`` when included).
    envelopes : tuple of Envelope
    model : dict
        Name and sha256 of the parameter file.
    elapsed : float
        Wall time (s).
    gains_checksum : str
    execution : dict
        How the runs were executed (:class:`fjr_opt.distributed.PlanResult`):
        ``executor``, ``workers``, ``tasks``, ``workers_lost``,
        ``resubmitted`` (tasks rerun after a lost worker), ``resubmitted_runs``
        and a ``note``. Not part of :attr:`summary`, which depends on the
        runs only.
    numerics : dict
        ``groups``: per (setpoint, dither) group its substep choice
        (:class:`fjr_opt.simulate.StepChoice`) and its CVODES cross-check
        (:class:`fjr_opt.simulate.CrossCheck`, None when skipped);
        ``crosscheck_seconds``: the checks' wall time.
    undeclared : tuple of dict
        Tracking law: the robustness row of a payload mounted but not declared
        (:func:`_undeclared_runs`), reported and not part of the verdict.
    encoder : dict or None
        Tracking law, when a nominal run leaves ``E``: the worst such run
        again with ideal encoders (:func:`_encoder_diagnosis`), which says
        whether the encoder's quantisation drove it out. Not part of the
        verdict.
    sensitivity : dict or None
        When tolerance samples fail: the sampled parameters their failures
        correlate with, per criterion
        (:func:`fjr_opt.sensitivity.tolerance_sensitivity`). Not part of the
        verdict.
    """

    spec: VerifySpec
    criteria: Mapping
    certificate: Mapping
    runs: tuple
    samples: tuple
    envelopes: tuple
    model: Mapping
    elapsed: float = 0.0
    gains_checksum: str = ""
    execution: Mapping = field(default_factory=dict)
    numerics: Mapping = field(default_factory=dict)
    undeclared: tuple = ()
    encoder: Mapping | None = None
    sensitivity: Mapping | None = None

    @property
    def tracking(self) -> bool:
        return self.criteria.get("law") == "tracking"

    @property
    def runs_passed(self) -> bool:
        return all(r.passed for r in self.runs)

    @property
    def certificate_holds(self) -> bool:
        return self.certificate.get("status") in ("passed", "skipped")

    @property
    def passed(self) -> bool:
        """Every run passed and the certificate holds (or its check was skipped on request)."""
        return self.runs_passed and self.certificate_holds

    @property
    def exit_code(self) -> int:
        """0 passed; 1 a run failed; 3 every run passed but the certificate does not hold."""
        if not self.runs_passed:
            return 1
        return 0 if self.certificate_holds else 3

    @property
    def summary(self) -> dict:
        """``passed``, ``runs``, ``failures`` and the worst values over all runs."""
        ms = [r.metrics for r in self.runs]

        def worst(attr, absval=False):
            vals = [getattr(m, attr) for m in ms]
            vals = [abs(v) if absval else v for v in vals if v is not None and not math.isnan(v)]
            return max(vals) if vals else math.nan

        return _json_safe({
            "passed": self.passed,
            "runs": len(self.runs),
            "failures": sum(not r.passed for r in self.runs),
            "diverged": sum(bool(m.diverged) for m in ms),
            "certificate": self.certificate.get("status"),
            "worst_settling_time": worst("settling_time"),
            "worst_overshoot": worst("overshoot"),
            "worst_steady_state_error": worst("steady_state_error", absval=True),
            "worst_steady_state_error_deg": math.degrees(worst("steady_state_error", absval=True)),
            "worst_V": worst("peak_V"),
            "worst_V_ctrl": worst("peak_V_ctrl"),
            "worst_i_a": worst("peak_current"),
            "worst_ise": worst("ise"),
            "exit_code": self.exit_code,
        } | ({"worst_settling_ratio": max((r.settling_ratio for r in self.runs
                                           if r.settling_ratio is not None and not math.isnan(r.settling_ratio)),
                                          default=math.nan),
              "worst_level": worst("max_level")} if self.tracking else {})
        ) | {"worst_settling_time_unsettled": any(math.isinf(m.settling_time) for m in ms)}

    def to_dict(self) -> dict:
        return _json_safe({
            "summary": self.summary,
            "criteria": dict(self.criteria),
            "certificate": dict(self.certificate),
            "spec": self.spec.to_dict(),
            "model": dict(self.model),
            "gains_checksum": self.gains_checksum,
            "elapsed_s": self.elapsed,
            "execution": dict(self.execution),
            "numerics": dict(self.numerics),
            "samples": list(self.samples),
            "runs": [r.to_dict() for r in self.runs],
            "undeclared_payload": list(self.undeclared),
            "encoder_diagnosis": None if self.encoder is None else dict(self.encoder),
            "tolerance_sensitivity": None if self.sensitivity is None else dict(self.sensitivity),
        })

    def json_text(self) -> str:
        """:meth:`to_dict` as JSON text (``inf``/``nan`` as ``null``)."""
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    def to_json(self, path: str | Path) -> Path:
        """Write :meth:`json_text` to ``path`` atomically (:func:`fjr_opt._io.atomic_write`).

        Raises
        ------
        OutputError
            The file cannot be written; ``path`` is left as it was.
        """
        return atomic_write(path, self.json_text().encode("utf-8"))

    def table(self) -> str:
        """A plain-text summary table: one row per (setpoint or move, dither) group."""
        if self.tracking:
            return self._tracking_table()
        rows = [("setpoint", "dither", "runs", "fail", "settle max s", "overshoot max %",
                 "|sse| max deg", "|V| max", "|i_a| max A")]
        groups: dict = {}
        for r in self.runs:
            groups.setdefault((r.setpoint, r.dither), []).append(r)
        f = _cell

        for (sp, d), rs in groups.items():
            ms = [r.metrics for r in rs]
            if any(m.diverged for m in ms):
                settle = math.inf
            else:
                settle = max(m.settling_time for m in ms)
            over = max((m.overshoot for m in ms if not math.isnan(m.overshoot)), default=math.nan)
            sse = max((abs(m.steady_state_error) for m in ms if not math.isnan(m.steady_state_error)),
                      default=math.nan)
            rows.append((f"{math.degrees(sp):g} deg", "on" if d else "off", str(len(rs)),
                         str(sum(not r.passed for r in rs)), f(settle, ".2f"), f(over, ".1f"),
                         f(math.degrees(sse) if not math.isnan(sse) else sse, ".3f"),
                         f(max(m.peak_V for m in ms), ".1f"), f(max(m.peak_current for m in ms), ".2f")))
        lines = _aligned(rows, 2)
        c = self.criteria
        lines.append("")
        lines.append(f"criteria: settling <= {c['max_settling_time']:g} s, overshoot <= {c['max_overshoot']:g} %, "
                     f"|sse| <= {_sse_text(c)}, "
                     f"|i_a| <= {c['max_current']:g} A, no divergence")
        if self.sensitivity is not None:
            lines.append(sensitivity_text(self.sensitivity))
        return "\n".join(lines + self._tail())

    def _tracking_table(self) -> str:
        rows = [("move deg", "dither", "runs", "fail", "T_min s", "settle max s", "/T_min max",
                 "nominal /T_min", "overshoot max %", "|sse| max deg", "|V| max", "|i_a| max A",
                 "e'Pe nominal", "e'Pe max")]
        groups: dict = {}
        for r in self.runs:
            groups.setdefault((r.start, r.setpoint, r.dither), []).append(r)
        f = _cell
        nominal = self.spec.include_nominal
        for (a, sp, d), rs in groups.items():
            ms = [r.metrics for r in rs]
            settle = math.inf if any(m.diverged for m in ms) else max(m.settling_time for m in ms)
            ratios = [r.settling_ratio for r in rs]
            over = max((m.overshoot for m in ms if not math.isnan(m.overshoot)), default=math.nan)
            sse = max((abs(m.steady_state_error) for m in ms if not math.isnan(m.steady_state_error)),
                      default=math.nan)
            rows.append((f"{math.degrees(a):.4g} -> {math.degrees(sp):.4g}", "on" if d else "off", str(len(rs)),
                         str(sum(not r.passed for r in rs)), f(rs[0].t_min, ".3f"), f(settle, ".2f"),
                         f(max(ratios), ".2f"), f(ratios[0], ".2f") if nominal else "-", f(over, ".2f"),
                         f(math.degrees(sse) if not math.isnan(sse) else sse, ".3f"),
                         f(max(m.peak_V for m in ms), ".1f"), f(max(m.peak_current for m in ms), ".2f"),
                         f(ms[0].max_level, ".3f") if nominal else "-", f(max(m.max_level for m in ms), ".3f")))
        lines = _aligned(rows, 2)
        c = self.criteria
        lines.append("")
        lines.append(f"criteria: settling <= {c['settling_ratio']:g} T_min of the move (the minimum-time limit on the "
                     f"nominal plant), overshoot <= {c['max_overshoot']:g} % (or {BAND_FLOOR_COUNTS:g} encoder "
                     f"counts, whichever is larger), "
                     f"|sse| <= {_sse_text(c)}"
                     + (" with the vibration signal on (reported without it: friction and the integrator may hunt)"
                        if c.get("sse_with_vibration_only") else "")
                     + f", |i_a| <= {c['max_current']:g} A, e'Pe <= {c['max_level']:g} on the nominal run (inside the certified ellipsoid E; the "
                     f"tolerance samples' e'Pe is reported, not judged: E does not bound their feed-forward "
                     f"mismatch), no divergence; the settling band is 2 % of the step or {BAND_FLOOR_COUNTS:g} "
                     f"encoder counts, whichever is wider")
        s = self.summary
        if self.runs:
            lines.append(f"worst over all runs: settling {_cell(s['worst_settling_ratio'], '.2f')} T_min, overshoot "
                         f"{_cell(s['worst_overshoot'], '.2f')} %, |sse| "
                         f"{_cell(s['worst_steady_state_error_deg'], '.3f')} deg, |V| {_cell(s['worst_V'], '.1f')} V, "
                         f"|i_a| {_cell(s['worst_i_a'], '.2f')} A, e'Pe {_cell(s['worst_level'], '.3f')}")
        for u in self.undeclared:
            m = u["metrics"]
            lines.append(f"undeclared payload (robustness, not part of the verdict): {u['mounted_kg']:g} kg mounted, "
                         f"{u['declared_kg']:g} kg declared, 0 -> {u['setpoint_deg']:g} deg: settling "
                         f"{_cell(u['settling_ratio'], '.2f')} T_min, overshoot {_cell(m['overshoot'], '.2f')} %, "
                         f"e'Pe max {_cell(m['max_level'], '.3g')}"
                         + ("" if u["would_pass"] else f" (would fail: {'; '.join(u['failures'])})"))
        if self.encoder is not None:
            lines.append(_encoder_text(self.encoder))
        if self.sensitivity is not None:
            lines.append(sensitivity_text(self.sensitivity))
        return "\n".join(lines + self._tail())

    def _tail(self) -> list[str]:
        lines = [f"certificate: {self.certificate.get('status')} ({self.certificate.get('message', '')})"]
        fails = [r for r in self.runs if not r.passed]
        for r in fails[:5]:
            move = (f"{math.degrees(r.start):g} -> {math.degrees(r.setpoint):.4g} deg" if r.t_min is not None
                    else f"{math.degrees(r.setpoint):g} deg")
            lines.append(f"  FAIL sample {r.sample}, {move}, dither "
                         f"{'on' if r.dither else 'off'}: {'; '.join(r.failures)}")
        if len(fails) > 5:
            lines.append(f"  ... and {len(fails) - 5} more failing runs")
        if self.execution.get("note"):
            lines.append(f"execution: {self.execution['note']}")
        rep = [g for g in self.numerics.get("groups", ()) if "same_as" in g]
        if rep:
            lines.append(f"vibration switch: {len(rep)} of {len(self.numerics['groups'])} groups repeat another "
                         "group's runs (no vibration signal, one friction set: the switch changes nothing); "
                         "they were simulated once")
        for g in _numerics_summary(self.numerics.get("groups", ())):
            st, cc = g["step"], g.get("crosscheck")
            how = "given" if st["explicit"] else f"chosen from the plant, max |lambda| = {st['rate']:.3g} 1/s"
            whose = "each group's" if "groups" in g else "the"
            chk = ("not cross-checked" if cc is None else
                   f"CVODES cross-check on {cc['window']:g} s of "
                   f"{whose} nominal run: |d theta| <= "
                   f"{cc['angle_error']:.1e} rad, |d i_a| <= {cc['current_error']:.1e} A ({cc['seconds']:.2f} s)")
            if "groups" in g:
                where = f"all {g['groups']} groups"
            elif "start_deg" in g:
                where = f"{g['start_deg']:.4g} -> {g['setpoint_deg']:.4g} deg, dither {'on' if g['dither'] else 'off'}"
            else:
                where = f"{g['setpoint_deg']:g} deg, dither {'on' if g['dither'] else 'off'}"
            lines.append(f"numerics {where}: RK4 {st['substeps']} substeps per sample ({how}); {chk}")
        lines.append(self.verdict())
        return lines

    def verdict(self) -> str:
        """The last line of :meth:`table`: the verdict, the certificate first, then the runs.

        For instance ``PASSED: certificate holds; 102/102 runs passed (41.2 s)`` or
        ``FAILED: certificate failed; 2/2 runs passed (0.3 s)``.
        """
        s = self.summary
        status = self.certificate.get("status")
        cert = {"passed": "certificate holds", "failed": "certificate failed",
                "skipped": "certificate not checked (on request)",
                "unavailable": "no certificate"}.get(status, f"certificate {status}")
        return (f"{'PASSED' if s['passed'] else 'FAILED'}: {cert}; {s['runs'] - s['failures']}/{s['runs']} "
                f"runs passed ({self.elapsed:.1f} s)")

    def plot(self, directory: str | Path) -> list[Path]:
        """PNG figures (responses with the envelope, V and i_a, memberships) into ``directory``.

        Rendered first, then written as one set (:func:`fjr_opt.plots.plot_report`):
        all of them or none; ``directory`` is created if missing.
        """
        from .plots import plot_report

        return plot_report(self, directory)


def _numerics_summary(groups) -> list:
    """The numerics lines of :meth:`VerificationReport.table`: one per group, or one for all.

    When every group has the same substep choice and every cross-check
    agreed, one line: the worst differences and the total time.
    """
    groups = list(groups)
    if len(groups) <= 3:
        return groups
    steps = {(g["step"]["substeps"], g["step"]["explicit"]) for g in groups}
    ccs = [g.get("crosscheck") for g in groups]
    if len(steps) != 1 or (any(c is None for c in ccs) and not all(c is None for c in ccs)):
        return groups
    first = groups[0]
    cc = None
    if ccs[0] is not None:
        cc = dict(ccs[0]) | {"angle_error": max(c["angle_error"] for c in ccs),
                             "current_error": max(c["current_error"] for c in ccs),
                             "seconds": sum(c["seconds"] for c in ccs)}
    return [{"groups": len(groups), "step": first["step"] | {"rate": max(g["step"]["rate"] for g in groups)},
             "crosscheck": cc}]


def _cell(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "unsettled"
    return format(v, fmt)


def _aligned(rows: list, left: int) -> list[str]:
    """Rows of cells as aligned lines (the first ``left`` columns left-aligned), a rule under the header."""
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.rjust(w[i]) if i >= left else c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    return lines


# ---------------------------------------------------------------------------
# progress
# ---------------------------------------------------------------------------
class Progress:
    """A progress bar (:mod:`tqdm`) as a ``progress(done, total)`` callable.

    Parameters
    ----------
    label : str
    stream : file, optional
        Default ``sys.stderr``.
    enabled : bool, optional
        Default: when ``stream`` is a terminal.
    unit : str
        What is counted (``"runs"``).
    """

    def __init__(self, label: str = "verify", stream=None, enabled: bool | None = None, unit: str = "runs"):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = bool(enabled)
        self.label = label
        self.unit = unit
        self._bar = None

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=self.label, file=self.stream, leave=True, dynamic_ncols=True,
                             bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                                        + self.unit + " [{elapsed}<{remaining}]")
        if total != self._bar.total:
            self._bar.total = total
        self._bar.update(done - self._bar.n)
        if done >= total:
            self.close()

    def close(self) -> None:
        """End the bar (its last state stays on the stream)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None


# ---------------------------------------------------------------------------
# memory guard
# ---------------------------------------------------------------------------
def _deep_size(obj, seen: set | None = None) -> int:
    """Bytes of ``obj`` and everything it holds (``sys.getsizeof``, shared objects once)."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    size = sys.getsizeof(obj)
    if isinstance(obj, Mapping):
        size += sum(_deep_size(k, seen) + _deep_size(v, seen) for k, v in obj.items())
    elif isinstance(obj, (list, tuple, set, frozenset)):
        size += sum(_deep_size(v, seen) for v in obj)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        size += sum(_deep_size(getattr(obj, f.name), seen) for f in dataclasses.fields(obj))
    return size


def memory_estimate(spec: VerifySpec, params: Params, gains: Mapping | None = None, *,
                    groups: int | None = None, duration: float | None = None) -> dict:
    """What a verification keeps in memory for its samples and runs, before it starts.

    Per parameter sample: its row of uniform numbers, its dictionary and one
    overrides dictionary per (setpoint, dither) group; per run: its
    :class:`RunRecord`, the record's entry in :meth:`VerificationReport.to_dict`
    and its JSON text. Each is measured (``sys.getsizeof``, deep) on a real
    sample and a record of this spec, not assumed. With ``gains``, also the
    trajectories being simulated at once (:func:`fjr_opt.simulate.run_memory`
    for each run of the ``threads`` tasks of up to 64 runs in flight).
    ``groups`` (number of (move, dither) groups) and ``duration`` (longest
    run, s) default to the set-point law's: the spec's setpoints and duration.

    Returns
    -------
    dict
        ``{"samples", "runs", "bytes_per_sample", "bytes_per_run",
        "trajectories", "bytes"}``.
    """
    n_samples = spec.samples + (1 if spec.include_nominal else 0)
    n_groups = groups if groups is not None else len(spec.setpoints) * len(spec.dither)
    sample = sample_parameters(params, 1, spec.seed, payload=spec.payload)[0]
    per_sample = (8 * len(_quantity_table(params)) + _deep_size(sample)
                  + n_groups * _deep_size(overrides_for(sample, "vibration")))
    nan = math.nan
    rec = RunRecord(1, float(spec.setpoints[0]), True, "vibration",
                    Metrics(nan, nan, nan, nan, nan, nan, nan, nan, False, None), False,
                    ("settling 99.99 s > 15 s", "overshoot 99.9 % > 5 %"))
    entry = _json_safe(rec.to_dict())
    per_run = _deep_size(rec) + _deep_size(entry) + len(json.dumps(entry, indent=2)) + 64
    runs = n_samples * n_groups
    traj = 0
    if gains is not None:
        from .simulate import run_memory

        ns = max(spec.scenario(spec.setpoints[0], d).n_substeps for d in spec.dither)
        from .controller import rule_labels

        dur = duration if duration is not None else spec.scenario(spec.setpoints[0], True).duration
        n = int(round(dur / float(gains["sample_time"])))
        traj = run_memory(n, ns, len(rule_labels(gains))) * min(runs, 64 * spec.threads)
    return {"samples": n_samples, "runs": runs, "bytes_per_sample": per_sample, "bytes_per_run": per_run,
            "trajectories": traj, "bytes": n_samples * per_sample + runs * per_run + traj}


def _check_memory(spec: VerifySpec, params: Params, gains: Mapping, *, groups: int | None = None,
                  duration: float | None = None) -> None:
    """Refuse a verification whose samples, runs and trajectories would not fit in the available memory."""
    limit = available_memory()
    if limit is None:
        return
    est = memory_estimate(spec, params, gains, groups=groups, duration=duration)
    if est["bytes"] <= 0.5 * limit:
        return
    if est["trajectories"] > 0.25 * limit:
        raise SimulationError(
            f"duration: runs of {duration if duration is not None else spec.scenario(0.0, True).duration:g} s "
            f"would need about {format_bytes(est['trajectories'])} of "
            f"memory for the trajectories simulated at once, more than a quarter of the "
            f"{format_bytes(limit)} available; give a shorter duration (or fewer threads)")
    n_groups = max(1, est["runs"] // max(1, est["samples"]))
    per = est["bytes_per_sample"] + n_groups * est["bytes_per_run"]
    fit = max(0, int(0.5 * limit // per) - (1 if spec.include_nominal else 0))
    raise SimulationError(
        f"samples: {spec.samples} samples ({est['runs']} runs) would need about {format_bytes(est['bytes'])} "
        f"of memory for their records alone, more than half of the {format_bytes(limit)} available; "
        f"give at most about {fit} samples"
    )


# ---------------------------------------------------------------------------
# verify
# ---------------------------------------------------------------------------
def sse_floor(encoder_counts: float, counts: float = SSE_FLOOR_COUNTS) -> float:
    """The steady-state error bound's floor (rad): ``counts`` counts of the encoder (0 if ideal)."""
    return counts * 2.0 * math.pi / encoder_counts if encoder_counts > 0 else 0.0


def sse_limit(crit: Mapping) -> float:
    """The ``|sse|`` bound in force (rad): ``max_steady_state_error`` or the encoder floor, the larger."""
    return max(float(crit["max_steady_state_error"]), float(crit.get("sse_floor", 0.0)))


def _counts(c: Mapping) -> str:
    n = float(c.get("sse_floor_counts", SSE_FLOOR_COUNTS))
    return f"{n:g} encoder count{'' if n == 1 else 's'}"


def _sse_text(c: Mapping) -> str:
    own = f"{math.degrees(c['max_steady_state_error']):.3g} deg"
    if not (c.get("sse_floor", 0.0) > c["max_steady_state_error"]):
        return own
    return own + f" (or {_counts(c)}, {math.degrees(c['sse_floor']):.3g} deg, whichever is larger)"


def _overshoot_bound(m, crit: Mapping) -> float:
    """The overshoot bound of one run (%): ``max_overshoot``, or the encoder floor over the step, the larger."""
    bound = crit["max_overshoot"]
    if crit.get("overshoot_floor") and m.step:
        bound = max(bound, 100.0 * crit["overshoot_floor"] / abs(m.step))
    return bound


def _scores(m, crit: Mapping, t_min: float | None = None, dither: bool = True) -> dict[str, float]:
    """Each criterion's value over its bound for one run (above 1 fails; the judged criteria of :func:`_judge`
    but ``e'Pe``, which only the nominal run is judged on): what :func:`fjr_opt.sensitivity.tolerance_sensitivity`
    correlates with the samples. A diverged run scores :data:`fjr_opt.sensitivity.SCORE_CAP` on ``diverged``
    alone (what :func:`_judge` reports for it), every other run 0 there."""
    if m.diverged:
        return {"diverged": SCORE_CAP}

    def over(v, bound):  # a zero bound (--max-overshoot 0): any excess is the worst
        return v / bound if bound > 0 else (math.inf if v > 0 else 0.0 if v == 0 else v)

    settle = over(m.settling_time, crit["settling_ratio"] * t_min if t_min is not None else crit["max_settling_time"])
    out = {"settling": settle, "overshoot": over(m.overshoot, _overshoot_bound(m, crit)),
           "|i_a|": over(m.peak_current, crit["max_current"]), "diverged": 0.0}
    if dither or not crit.get("sse_with_vibration_only"):
        out["|sse|"] = over(abs(m.steady_state_error), sse_limit(crit))
    return {k: (min(v, SCORE_CAP) if not math.isnan(v) else v) for k, v in out.items()}


def _sample_scores(runs) -> dict[str, dict[int, float]]:
    """Each tolerance sample's worst score per criterion over its runs (:func:`_scores`)."""
    out: dict[str, dict[int, float]] = {}
    for r, sc in runs:
        for k, v in sc.items():
            if not math.isnan(v):
                d = out.setdefault(k, {})
                d[r.sample] = max(d.get(r.sample, -math.inf), v)
    return out


def _judge(m, crit: Mapping, t_min: float | None = None, on_E: bool = True, dither: bool = True) -> tuple[str, ...]:
    f = []
    if m.diverged:
        return (f"diverged at t = {m.diverged_at:.2f} s",)
    if t_min is not None:
        bound = crit["settling_ratio"] * t_min
        if not (m.settling_time <= bound):
            f.append("not settled" if math.isinf(m.settling_time) else
                     f"settling {m.settling_time:.2f} s = {m.settling_time / t_min:.2f} T_min > "
                     f"{crit['settling_ratio']:g} T_min = {bound:.2f} s")
        if on_E and not (m.max_level <= crit["max_level"]):
            f.append(f"max e'Pe {m.max_level:.3g} > {crit['max_level']:g} (left the certified ellipsoid)")
    elif not (m.settling_time <= crit["max_settling_time"]):
        f.append("not settled" if math.isinf(m.settling_time) else
                 f"settling {m.settling_time:.2f} s > {crit['max_settling_time']:g} s")
    over_bound = _overshoot_bound(m, crit)
    if m.overshoot > over_bound:
        f.append(f"overshoot {m.overshoot:.2f} % > {over_bound:.3g} %")
    sse_bound = sse_limit(crit)
    if ((dither or not crit.get("sse_with_vibration_only"))
            and not (abs(m.steady_state_error) <= sse_bound)):
        f.append(f"|sse| {math.degrees(abs(m.steady_state_error)):.3f} deg > "
                 f"{math.degrees(sse_bound):.3g} deg"
                 + (f" ({_counts(crit)})" if sse_bound > crit["max_steady_state_error"] else ""))
    if not (m.peak_current <= crit["max_current"]):
        f.append(f"|i_a| {m.peak_current:.2f} A > {crit['max_current']:g} A")
    return tuple(f)


def verify(gainfile_or_dict, spec: VerifySpec = VerifySpec(), *, params: Params | str | Path | None = None,
           progress: Callable[[int, int], None] | None = None) -> VerificationReport:
    """Verify a gain file: certificate re-check and Monte-Carlo on the full plant.

    Parameters
    ----------
    gainfile_or_dict : str, Path or mapping
        A gain file (read with validation and checksum) or its content.
    spec : VerifySpec
    params : Params or path, optional
        The robot; default the parameter file named in the gain file
        (:func:`find_model`).
    progress : callable, optional
        ``progress(done, total)``; default a :class:`Progress` bar (tqdm) on
        stderr, shown when stderr is a terminal or ``spec.progress`` is True.

    Returns
    -------
    VerificationReport

    Raises
    ------
    GainFileError
        The gain file is missing, invalid or tampered with.
    SimulationError
        A setpoint lies outside the gain file's range, an explicit substep
        count is unstable for the plant, or the samples' records would not
        fit in half the available memory (:func:`memory_estimate`).
    ParameterError
        The robot's parameter file cannot be found or does not match.
    NumericalError
        The fast path and CVODES disagree on a group's nominal run: the
        simulator, not the controller, failed (exit code 4).
    """
    t0 = time.perf_counter()
    if isinstance(gainfile_or_dict, (str, Path)):
        gains = load_gains(gainfile_or_dict)
        gain_path = Path(gainfile_or_dict)
    elif isinstance(gainfile_or_dict, Mapping):
        gains = validate_law(gainfile_or_dict)
        gain_path = None
    else:
        raise GainFileError(f"expected a gain file path or a gain dictionary, got {type(gainfile_or_dict).__name__}")
    p = find_model(gains, gain_path, params)
    tracking = law_kind(gains) == "tracking"
    if tracking:
        moves = spec.moves if spec.moves is not None else default_moves(gains, spec.random_moves, spec.seed)
        check_setpoint(gains, np.array([v for m in moves for v in m]))
        tbar = Progress("T_min", enabled=spec.progress, unit="moves") if progress is None else None
        try:
            tmins = min_times(p, sorted(set(moves) | {(0.0, a) for a, _ in moves if a != 0.0}), progress=tbar)
        finally:
            if tbar is not None:
                tbar.close()
        alpha = _least_decay_rate(gains)
        runs_of = [(m, move_scenario(spec, m, tmins[m], tmins.get((0.0, m[0])), d, alpha)) for d in spec.dither
                   for m in moves]
    else:
        check_setpoint(gains, np.array(spec.setpoints))
        tmins = {}
        runs_of = [((0.0, sp), spec.scenario(sp, d)) for d in spec.dither for sp in spec.setpoints]
    _check_memory(spec, p, gains, groups=len(runs_of), duration=max(sc.duration for _, sc in runs_of))
    crit = spec.criteria(gains)
    cert = (certificate_status(gains, p) if spec.check_certificate
            else {"status": "skipped", "holds": False, "message": "not checked (on request)"})

    samples = ([{}] if spec.include_nominal else []) + sample_parameters(p, spec.samples, spec.seed,
                                                                         payload=spec.payload)
    from .distributed import Group, Plan, default_jit, run_plan

    groups, keys, numerics = [], [], []
    for (a, sp), sc in runs_of:
        d = bool(sc.dither)
        fr = resolve_friction(sc.friction, d, sc.coulomb)
        ovs = tuple(overrides_for(s, fr) for s in samples)
        # one substep count per group, fixed here: the results do not depend on the executor
        step = step_for(p, gains, sc, ovs)
        sc = replace(sc, substeps=step.substeps)
        groups.append(Group(sc, fr, ovs))
        keys += [(k, a, sp, d, fr) for k in range(len(samples))]
        numerics.append({"setpoint_deg": math.degrees(sp), "dither": d, "step": step.to_dict(),
                         "crosscheck": None} | ({"start_deg": math.degrees(a)} if tracking else {}))
    # a lab without a vibration signal (amplitude 0) and one friction set: the vibration switch changes
    # nothing, so a group that differs from an earlier one only in it is that group's runs again
    same = _repeated_groups(groups, gains, p)
    for g, num in enumerate(numerics):
        if same[g] is not None:
            num["same_as"] = same[g]
    t_cc = time.perf_counter()
    if spec.crosscheck:
        for g, num in zip(groups, numerics):
            if "same_as" in num:
                num["crosscheck"] = numerics[num["same_as"]]["crosscheck"]
                continue
            cc = crosscheck(p, gains, g.scenario, g.overrides[0])
            num["crosscheck"] = cc.to_dict()
            if not cc.agree:
                raise NumericalError(
                    f"the simulator, not the controller, failed: on the "
                    f"{'nominal' if spec.include_nominal else 'first sampled'} run to "
                    f"{num['setpoint_deg']:g} deg"
                    + (f" from {num['start_deg']:g} deg" if "start_deg" in num else "")
                    + f" (vibration signal {'on' if num['dither'] else 'off'}) the "
                    f"fast path (RK4, {cc.substeps} substeps per {1e3 * float(gains['sample_time']):g} ms sample) "
                    f"and CVODES driven by the same voltages differ by {cc.angle_error:.3g} rad and "
                    f"{cc.current_error:.3g} A by t = {cc.worst_at:.3g} s (tolerances {cc.angle_tol:g} rad, "
                    f"{cc.current_tol:.3g} A); a verdict on the gains from these runs would be meaningless. Give "
                    f"more --substeps (at least {num['step']['stable']} are stable here) or --reference for "
                    f"single runs",
                    {"crosscheck": cc.to_dict(), "step": num["step"]})
    t_cc = time.perf_counter() - t_cc
    ran = [i for i, src in enumerate(same) if src is None]
    run_groups = [groups[i] for i in ran]
    plan = Plan(p, dict(gains), tuple(run_groups), default_jit(run_groups, float(gains["sample_time"]), spec.jit),
                spec.threads)
    bar = Progress(enabled=spec.progress) if progress is None else None
    try:
        out = run_plan(plan, executor=spec.executor, workers=spec.workers, scheduler=spec.scheduler,
                       runs_per_task=spec.runs_per_task, timeout=spec.scheduler_timeout,
                       progress=progress if bar is None else bar)
    finally:
        if bar is not None:
            bar.close()
    # back to every group: the repeated ones take their source's runs
    n_s = len(samples)
    per = {gi: (list(out.metrics[j * n_s:(j + 1) * n_s]), out.envelopes[j]) for j, gi in enumerate(ran)}
    metrics_all, env_all = [], []
    for gi, src in enumerate(same):
        ms, env = per[gi if src is None else src]
        metrics_all += ms
        env_all.append(env)
    runs, scored = [], []
    for (k, a, sp, d, fr), m in zip(keys, metrics_all):
        tm = tmins[(a, sp)] if tracking else None
        # E is certified for the design model at nominal parameters: the tolerance samples' feed-forward
        # mismatch is a disturbance the certificate does not bound (DESIGN §8), so their e'Pe is reported only
        fails = _judge(m, crit, tm, on_E=spec.include_nominal and k == 0, dither=d)
        runs.append(RunRecord(k, sp, d, fr, m, not fails, fails, a, tm))
        scored.append((runs[-1], _scores(m, crit, tm, dither=d)))
    sensitivity = tolerance_sensitivity(samples, _sample_scores(scored))
    envs = tuple(_envelope_from(e, g.scenario.final_setpoint, bool(g.scenario.dither),
                                mv[0] if tracking else None)
                 for g, e, (mv, _) in zip(groups, env_all, runs_of))
    undeclared = _undeclared_runs(p, gains, spec, tmins, crit) if tracking and spec.undeclared else ()
    encoder = _encoder_diagnosis(p, gains, runs, zip(runs_of, groups), crit) if tracking else None
    return VerificationReport(
        spec=spec, criteria=crit, certificate=cert, runs=tuple(runs), samples=tuple(samples),
        envelopes=envs, model={"name": p.name, "source": p.source, "sha256": p.sha256},
        elapsed=time.perf_counter() - t0, gains_checksum=str(gains.get("checksum", "")),
        execution=out.execution, numerics={"groups": numerics, "crosscheck_seconds": t_cc},
        undeclared=undeclared, encoder=encoder, sensitivity=sensitivity,
    )


def _vibration_is_moot(gains: Mapping, params: Params) -> bool:
    """True when the vibration switch changes neither the law nor the plant.

    No vibration signal (amplitude 0), the parameter file's two friction sets
    equal and, for a tracking law, its two friction sets and move tables equal.
    """
    if float(gains["dither"]["amplitude_pp"]) != 0.0:
        return False
    if params.friction["vibration"] != params.friction["no_vibration"]:
        return False
    if law_kind(gains) == "tracking":
        tr = gains["tracking"]
        return (tr["frictions"]["vibration"] == tr["frictions"]["no_vibration"]
                and tr["move_tables"]["vibration"] == tr["move_tables"]["no_vibration"])
    return True


def _repeated_groups(groups, gains: Mapping, params: Params) -> list:
    """For each group, the index of an earlier group whose runs it repeats exactly, else None.

    A group repeats another when the vibration switch is moot
    (:func:`_vibration_is_moot`) and the two differ only in it: the same
    scenario otherwise, the same substeps and the same overrides for every
    sample (a friction set's sampled values are drawn per set).
    """
    out: list = [None] * len(groups)
    if not _vibration_is_moot(gains, params):
        return out
    for i, g in enumerate(groups):
        for j in range(i):
            h = groups[j]
            if (out[j] is None and replace(g.scenario, dither=None) == replace(h.scenario, dither=None)
                    and tuple(g.overrides) == tuple(h.overrides)):
                out[i] = j
                break
    return out


def _least_decay_rate(gains: Mapping) -> float:
    """The least certified decay rate over a tracking file's payload bands (1/s)."""
    return min(float(b["certificate"]["decay_rate"]) for b in gains["bands"])


def _encoder_diagnosis(p: Params, gains: Mapping, runs, moves_groups, crit: Mapping) -> dict | None:
    """Why a nominal run left ``E``: the worst such run again with ideal encoders (not part of the verdict).

    ``E`` is certified for the loop on the true state; the lab's loop reads
    quantised angles and differentiates them through its velocity filter, so
    one count of a coarse encoder can step the speed estimate by more than
    ``E``'s extent on the speeds. When the same run with ideal encoders stays
    inside ``E`` the quantisation drove it out, and the remedy is the
    encoder or the velocity filter (``[controller] velocity_filter_cutoff``),
    not the design. A diverged nominal run counts as one that left ``E``.
    The rerun is the group's own scenario (its substep count) with the
    encoders made ideal. None when no nominal run leaves ``E`` or the
    encoder is ideal already.
    """
    from .simulate import simulate_batch

    counts = float(gains["estimator"]["encoder_counts"])
    out = [r for r in runs if r.sample == 0
           and (r.metrics.diverged or any("max e'Pe" in f for f in r.failures))]
    if not out or not (counts > 0 and math.isfinite(counts)):
        return None
    worst = max(out, key=lambda r: math.inf if r.metrics.diverged else r.metrics.max_level)
    g = next(g for ((a, sp), _), g in moves_groups
             if a == worst.start and sp == worst.setpoint and bool(g.scenario.dither) == worst.dither)
    try:
        ideal = simulate_batch(p, gains, [replace(g.scenario, encoder_counts=math.inf)], [dict(g.overrides[0])],
                               threads=1)[0].metrics
    except FjrError as exc:  # a diagnosis: its own failure must not cost the report
        return {"runs_outside": len(out), "start_deg": math.degrees(worst.start),
                "setpoint_deg": math.degrees(worst.setpoint), "dither": worst.dither, "error": str(exc)}
    q = 2.0 * math.pi / counts
    fc = float(gains["estimator"]["velocity_filter_cutoff"])
    Ts = float(gains["sample_time"])
    # one count's step of the filtered difference's speed estimate (first-order low pass, rad/s)
    speed_step = q / Ts * (1.0 - math.exp(-2.0 * math.pi * fc * Ts))
    return {"runs_outside": len(out), "start_deg": math.degrees(worst.start),
            "setpoint_deg": math.degrees(worst.setpoint), "dither": worst.dither,
            "diverged": bool(worst.metrics.diverged), "max_level": worst.metrics.max_level,
            "max_level_ideal": ideal.max_level, "diverged_ideal": bool(ideal.diverged),
            "quantisation": bool(not ideal.diverged and ideal.max_level <= crit["max_level"]), "encoder_counts": counts,
            "count_deg": math.degrees(q), "velocity_filter_cutoff": fc, "speed_step_per_count": speed_step}


def _encoder_text(d: Mapping) -> str:
    head = (f"encoder (diagnosis, not part of the verdict): {d['runs_outside']} nominal run"
            f"{'s' if d['runs_outside'] != 1 else ''} left E; the worst, {d['start_deg']:.4g} -> "
            f"{d['setpoint_deg']:.4g} deg, dither {'on' if d['dither'] else 'off'}, ")
    if "error" in d:
        return head + f"could not be rerun with ideal encoders: {d['error']}"
    head += (("diverges" if d["diverged"] else f"reaches e'Pe {d['max_level']:.3g}") + ", and "
             + ("diverges" if d["diverged_ideal"] else f"{d['max_level_ideal']:.3g}") + " with ideal encoders")
    if d["quantisation"]:
        return (head + f": the encoder's quantisation drives it out (one count of a {d['encoder_counts']:g}-count "
                f"encoder is {d['count_deg']:.3g} deg and steps the speed estimate by "
                f"{d['speed_step_per_count']:.3g} rad/s through the {d['velocity_filter_cutoff']:g} Hz velocity "
                "filter); the remedy is a finer encoder or a lower velocity_filter_cutoff in the model file's "
                "[controller], not the design")
    return head + ": it leaves E with ideal encoders too, so the quantisation is not the cause"


def _undeclared_runs(p: Params, gains: Mapping, spec: VerifySpec, tmins: Mapping, crit: Mapping) -> tuple:
    """The robustness row: a payload mounted but not declared (not part of the verdict).

    The nominal plant with each end of the design's payload range mounted
    while the law is told the nominal payload, on the longest move from rest
    at 0 among the verified ones, with the first vibration setting.
    """
    from .simulate import simulate

    lo_m, hi_m = (float(v) for v in gains["tracking"]["payload_range"])
    nominal = float(p.link.payload.nominal)
    from0 = [m for m in tmins if m[0] == 0.0]
    if not from0:
        return ()
    move = max(from0, key=lambda m: (abs(m[1]), m[1]))
    out = []
    for mounted in (lo_m, hi_m):
        if abs(mounted - nominal) < 1e-12:
            continue
        alpha = _least_decay_rate(gains)
        sc = replace(move_scenario(spec, move, tmins[move], None, spec.dither[0], alpha), payload=mounted,
                     declared_payload=nominal)
        res = simulate(p, gains, sc)
        m = res.metrics
        fails = _judge(m, crit, tmins[move], dither=bool(spec.dither[0]))
        out.append({"mounted_kg": mounted, "declared_kg": nominal, "start_deg": 0.0,
                    "setpoint_deg": math.degrees(move[1]), "dither": bool(spec.dither[0]), "t_min": tmins[move],
                    "settling_ratio": _json_safe(m.settling_time / tmins[move]), "metrics": m.to_dict(),
                    "would_pass": not fails, "failures": list(fails)})
    return tuple(out)
