"""The shared data model of a design: what several stages hand each other.

:class:`DesignSpec` (what the gains must satisfy), :class:`VertexSet` (the
vertex models a design is proved for), :class:`Feedforward` (the rest state
over the setpoint range), :class:`GainSet` (certified gains and everything
they were proved for) and :func:`rule_memberships`; each has a ``to_dict``
and a ``from_dict`` (``GainSet.to_dict`` is the gain document's content,
:mod:`fjr_opt.gainfile` adds the format, time stamp, versions and checksum).
:data:`LAW` and :data:`VELOCITY_FILTER` are the two descriptions a gain
document carries (the law it states and its velocity estimator): they live
here because ``GainSet.to_dict`` writes the first and the synthesis puts the
second into a gain set's lab settings, and neither may import the gain file.

This module sits at the bottom of the import graph (DESIGN §9): the synthesis
package makes these objects, the gain file writes and reads them, and neither
imports the other. Nothing here solves or simulates; it imports numpy and the
light model modules only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Mapping, Sequence

import numpy as np

from ._io import jsonable
from .certificate import Certificate, CertificateReport, certificate_from_document
from .errors import DesignSpecError, GainFileError
from .fuzzy import Premise, Region
from .plant import DESIGN_STATES, INPUTS, PARAM_NAMES, STATE_UNITS
from .reference import MoveTable
from .robust import Uncertain

__all__ = [
    "CONDITIONS",
    "LAWS",
    "SOLVERS",
    "SATURATION",
    "PAPER_STEPS",
    "DEFAULT_STEPS",
    "DEFAULT_Q",
    "FF_SPACING",
    "DEFAULT_DAMPING",
    "DEFAULT_OMEGA_MAX",
    "OMEGA_MAX_SAMPLING",
    "LAW",
    "VELOCITY_FILTER",
    "DesignSpec",
    "VertexSet",
    "Feedforward",
    "GainSet",
    "TrackingLaw",
    "TrackingDesign",
    "FRICTION_SETS",
    "rule_memberships",
]

#: The control laws a design can make (DesignSpec.law).
LAWS: tuple[str, ...] = ("tracking", "setpoint")
#: The PDC condition sets (:mod:`fjr_opt.lmi`), from the most to the least conservative.
CONDITIONS: tuple[str, ...] = ("wtg", "tuan", "liu-zhang")

_DEG = math.pi / 180.0
#: The paper's test steps (rad), with their negatives.
PAPER_STEPS: tuple[float, ...] = tuple(s * d * _DEG for d in (45.0, 120.0, 150.0) for s in (1, -1))
#: Default steps: the paper's steps a quadratic PDC certificate reaches under +-24 V.
DEFAULT_STEPS: tuple[float, ...] = (45.0 * _DEG, -45.0 * _DEG)
#: Default LQ weights when only ``q6`` is given: link error and int e.
DEFAULT_Q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0)
#: Feed-forward table spacing (rad): linear interpolation error < 2.5e-5 V.
FF_SPACING = 0.5 * _DEG
#: Tracking law: the feedback's default share of the drive's voltage limit
#: (DesignSpec.feedback_budget = None), and of the motor's current limit where
#: that is the smaller share (the feed-forward is sized to the rest).
FEEDBACK_SHARE = 0.25
#: With the default budget (``feedback_budget = None``) and no certificate at :data:`FEEDBACK_SHARE`,
#: the tracking design tries these larger shares in turn (a heavy payload's tolerances need more of
#: the drive for the feedback: the paper's robot carrying up to 0.5 kg certifies at 10 V, not 6 V).
FEEDBACK_SHARES_MORE: tuple[float, ...] = (1.0 / 3.0, 5.0 / 12.0, 0.5)
#: The first words of the band note that records a raised default feedback budget.
FEEDBACK_RAISED = "feedback budget raised"

#: Default minimum damping ratio of the closed loop's poles (DesignSpec.damping): none.
#: Measured with ``fjr-opt verify --samples 20`` on the three robots of models/:
#: a sector is infeasible on the paper's robot from zeta = 0.08 (its link mode,
#: zeta about 0.1, cannot be damped within +-24 V), and on the two catalogue
#: robots it keeps the overshoot on parameter samples above 5 %: that comes
#: from the tolerances, not from the nominal poles (docs/gainfile.md, "Pole region").
DEFAULT_DAMPING = None
#: Default disk radius (DesignSpec.omega_max): none. ``"auto"`` (0.5 / T_s) is
#: inactive on the default designs of the three robots (fastest pole 0.13-0.2
#: of it) and takes four times the solver time on the paper's robot.
DEFAULT_OMEGA_MAX = None
#: ``omega_max = "auto"``: the pole region's disk has radius ``OMEGA_MAX_SAMPLING / T_s``.
OMEGA_MAX_SAMPLING = 0.5
#: Conic solvers a design may use.
SOLVERS: tuple[str, ...] = ("CLARABEL", "SCS")
#: Saturation handling (DesignSpec.saturation).
SATURATION = ("none", "hu-lin")
#: The control law a gain document states (its ``law`` field).
LAW = ("V = clip(V_ff(theta_d) - sum_i h_i(z) K_i e + dither(t), -voltage_limit, voltage_limit), "
       "e = [theta1 - theta_d, dtheta1, theta2 - theta2_ff(theta_d), dtheta2, int_e], "
       "int_e = integral of (theta_d - theta1)")
#: The velocity estimator a gain document states (``estimator.velocity_filter``).
VELOCITY_FILTER = ("first-order low-pass of the backward difference, a = exp(-2*pi*f_c*T_s): "
                   "w_k = a*w_{k-1} + (1-a)*(theta_k - theta_{k-1})/T_s")
#: The tracking law, as the gain file states it.
TRACKING_LAW = ("V = clip(V_ff(t + T_s/2) + clip(-sum_i h_i(z) K_i e, -mu, mu) + d(t), -voltage_limit, "
                "voltage_limit), e = [theta1 - theta1_ref, w1 - w1_ref, theta2 - theta2_ref, w2 - w2_ref, int_e], "
                "int_e = integral of (theta1_ref - theta1); the reference moves from the last target to a new "
                "one along the smoothed trapezoid of the move table; V_ff, theta2_ref from the flatness "
                "inverse at the declared payload; w*_ref the reference positions through the velocity "
                "estimator's filter; d(t) the vibration signal limited to the headroom "
                "voltage_limit - mu - |V_ff|")
#: The friction sets a tracking law's feed-forward picks from (by its vibration switch).
FRICTION_SETS: tuple[str, ...] = ("no_vibration", "vibration")


# ---------------------------------------------------------------------------
# specification
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class DesignSpec:
    """What the gains must satisfy. Angles in rad, SI units.

    Attributes
    ----------
    conditions : {"wtg", "tuan", "liu-zhang"}
        PDC relaxation (:mod:`fjr_opt.lmi`). Default ``wtg``: on the paper's
        robot all vertices share one input matrix, and the three sets certify
        the same decay rate to within the search tolerance (0.1786, 0.1769,
        0.1789 1/s measured by ``bench/synthesis.py``) while ``wtg`` is the
        only one within the 0.5 s target (0.40 s against 0.63 s for ``tuan``
        and 1.6 s for ``liu-zhang``). Choose ``liu-zhang`` where the input
        matrices differ between rules (the benchmark family of
        ``tests/test_lmi.py``).
    decay : float or "max"
        Guaranteed decay rate ``alpha`` (1/s, ``||e|| ~ exp(-alpha t)``), or
        the largest certifiable one.
    steps : tuple of float
        Setpoints of the declared steps from rest at 0 (rad).
    initial_errors : tuple of tuple
        Further initial errors ``e0`` (design coordinates) the ellipsoid must contain.
    setpoints : (float, float), optional
        Setpoint range of the design; default ``[min(0, steps), max(0, steps)]``.
    input_bound : bool
        Certify ``|V| <= v_max`` (feed-forward included) on the ellipsoid.
    v_max : float, optional
        Default: the drive's voltage limit.
    dither_reserve : bool
        Subtract half the dither's peak-to-peak amplitude from the budget.
    current_bound : bool
        Certify ``|i_a| <= current_limit`` (design model) on the ellipsoid.
    current_limit : float, optional
        Default: the motor's ``current_max``.
    region_bound : bool
        Keep the ellipsoid inside the region where the sector bounds hold.
    theta_max : float, optional
        Region ``|theta1| <= theta_max``; None (default) takes the parameter
        file's ``design.theta_max``, widened to ``min(180 deg, max|theta_d| +
        max|step| + 40 deg)`` where the declared steps do not fit in it (the
        gain set's ``region_notes`` say so; with ``g = 0`` there is no
        gravity premise and it bounds the setpoints only). At 180 deg the
        global gravity sector ``[-1, 1]`` is used.
    phi_max : float, optional
        Region ``|phi| <= phi_max`` for the spring sector; None (default)
        takes the parameter file's ``design.phi_max``. Where the file's
        region has no certificate, :func:`fjr_opt.synthesis.synthesize`
        widens the spring region to ``PHI_WIDE`` (60 deg), then tries the
        steps' narrower gravity region, and says so in ``region_notes``.
    friction_sector : {"global", "region"}
        ``global``: friction quotient in ``[0, max]`` for every speed;
        ``region``: the TS bounds on ``|dtheta2| <= dtheta2_max``, kept by a
        region constraint.
    q : tuple of 5 float, optional
        Diagonal LQ weights (``q[4]`` = the paper's Q6); ``None``: no cost.
    r : float
        LQ weight on ``u`` (1/V^2).
    robust : bool
        Robust over the parameter tolerances and the payload range. The
        tracking law is robust over the motor's tolerances (the lumped
        coefficients of :data:`fjr_opt.synthesis.tracking.ROBUST_MOTOR`);
        its payload is scheduled either way.
    payload : (float, float), optional
        Payload interval (kg) the design is robust over; default the file's
        range when ``robust``, else the nominal payload.
    margin : float
        Every LMI is imposed ``<= -margin I`` (scaled coordinates); the
        certificate re-checks them with half of it.
    decay_tol : float
        Relative tolerance of the decay-rate search.
    decay_max : float
        Upper end of the decay-rate search (1/s).
    solver : {"CLARABEL", "SCS"}
    saturation : {"none", "hu-lin"}
        ``none``: the voltage bound keeps ``|K e| <= mu`` (the clip never acts
        on a certified trajectory). ``hu-lin``: saturation-aware certificate
        with auxiliary gains ``H_j`` (:mod:`fjr_opt.synthesis.problem`); needs ``input_bound``.
    integrator_preset : bool
        Set-point law only: preset the integrator when a step is commanded
        (``int_e = -c s``, :func:`preset_gain_of`) and certify the preset
        initial errors, so the error area of the step is not paid back as
        overshoot (default on).
    law : {"tracking", "setpoint"}
        ``tracking`` (default, DESIGN §8): a reference move between any two
        setpoints of the range, the flatness feed-forward along it, and PDC
        feedback on the tracking error, certified on an ellipsoid around the
        reference (:mod:`fjr_opt.synthesis.tracking`). ``setpoint``: the PDC
        law around the rest state of each setpoint, certified for the
        declared steps from rest (DESIGN §4).
    feedback_budget : float or None
        Tracking law: the feedback's share of the drive's voltage ``mu`` (V);
        the feed-forward gets the rest, ``V_lim - mu``, and the vibration
        signal whatever the two leave. None (the default):
        :data:`FEEDBACK_SHARE` of the voltage limit (6 V of a 24 V drive),
        or, where no certificate exists with it, the first of
        :data:`FEEDBACK_SHARES_MORE` that has one (each band's notes say so).
    tube : float
        Tracking law: the half-width ``rho`` of the region around the
        reference where the sector bounds are taken (rad), on ``theta1`` and
        on the spring deflection; the ellipsoid lies inside it.
    payload_bands : int
        Tracking law: the payload range is split into this many equal bands,
        each with its own certified gains (the law uses the band of the
        declared payload); a single band is robust over the whole range.
    damping : float or None
        Minimum damping ratio ``zeta`` (``0 < zeta < 1``) of the closed
        loop's poles: the conic sector of half-angle ``arccos(zeta)`` (LMI
        region, Chilali & Gahinet 1996) for every frozen closed loop of the
        vertex set (:mod:`fjr_opt.synthesis.problem`). None (default,
        :data:`DEFAULT_DAMPING`): no sector.
    omega_max : float, "auto" or None
        Radius (1/s) of the disk centred at 0 that holds the closed loop's
        poles. ``"auto"``: ``OMEGA_MAX_SAMPLING / T_s`` from the parameter
        file's sample time (none when synthesised from a bare TSModel).
        None (default, :data:`DEFAULT_OMEGA_MAX`): no disk.
    """

    conditions: str = "wtg"
    decay: float | str = "max"
    steps: tuple[float, ...] = DEFAULT_STEPS
    initial_errors: tuple[tuple[float, ...], ...] = ()
    setpoints: tuple[float, float] | None = None
    input_bound: bool = True
    v_max: float | None = None
    dither_reserve: bool = True
    current_bound: bool = True
    current_limit: float | None = None
    region_bound: bool = True
    theta_max: float | None = None
    phi_max: float | None = None
    friction_sector: str = "global"
    q: tuple[float, ...] | None = None
    r: float = 0.01
    robust: bool = False
    payload: tuple[float, float] | None = None
    margin: float = 1e-6
    decay_tol: float = 0.02
    decay_max: float = 50.0
    solver: str = "CLARABEL"
    saturation: str = "none"
    integrator_preset: bool = True
    law: str = "tracking"
    feedback_budget: float | None = None
    payload_bands: int = 4
    tube: float = 5.0 * _DEG
    damping: float | None = DEFAULT_DAMPING
    omega_max: float | str | None = DEFAULT_OMEGA_MAX

    def __post_init__(self):
        def bad(msg):
            raise DesignSpecError(f"design spec: {msg}")

        if self.conditions not in CONDITIONS:
            bad(f"conditions must be one of {', '.join(CONDITIONS)}, got {self.conditions!r}")
        if isinstance(self.decay, str):
            if self.decay != "max":
                bad(f"decay must be a number >= 0 or 'max', got {self.decay!r}")
        else:
            d = float(self.decay)
            if not math.isfinite(d) or d < 0:
                bad(f"decay must be a finite number >= 0 or 'max', got {self.decay!r}")
            object.__setattr__(self, "decay", d)
        object.__setattr__(self, "steps", tuple(float(s) for s in self.steps))
        for s in self.steps:
            if not math.isfinite(s) or abs(s) > math.pi:
                bad(f"steps must be finite angles within +-180 deg, got {math.degrees(s):.6g} deg")
        object.__setattr__(self, "initial_errors",
                           tuple(tuple(float(v) for v in e) for e in self.initial_errors))
        for e in self.initial_errors:
            if len(e) != len(DESIGN_STATES) or not all(math.isfinite(v) for v in e):
                bad(f"each initial error needs {len(DESIGN_STATES)} finite numbers "
                    f"({', '.join(DESIGN_STATES)}), got {list(e)}")
        if self.setpoints is not None:
            sp = tuple(float(v) for v in self.setpoints)
            if len(sp) != 2 or sp[0] > sp[1] or not all(math.isfinite(v) for v in sp):
                bad(f"setpoints must be (lo, hi) with lo <= hi, got {self.setpoints!r}")
            object.__setattr__(self, "setpoints", sp)
        for name in ("v_max", "current_limit", "theta_max", "phi_max"):
            v = getattr(self, name)
            if v is not None and (not math.isfinite(float(v)) or float(v) <= 0):
                bad(f"{name} must be a positive number, got {v!r}")
        if self.theta_max is not None and self.theta_max > math.pi + 1e-12:
            bad(f"theta_max must be at most 180 deg, got {math.degrees(self.theta_max):.6g} deg")
        if self.friction_sector not in ("global", "region"):
            bad(f"friction_sector must be 'global' or 'region', got {self.friction_sector!r}")
        if self.q is not None:
            q = tuple(float(v) for v in self.q)
            if len(q) != len(DESIGN_STATES) or any((not math.isfinite(v)) or v < 0 for v in q):
                bad(f"q must be {len(DESIGN_STATES)} non-negative weights, got {self.q!r}")
            if not any(v > 0 for v in q):
                bad("q must have at least one positive weight")
            object.__setattr__(self, "q", q)
        if not (math.isfinite(self.r) and self.r > 0):
            bad(f"r must be a positive number, got {self.r!r}")
        if self.payload is not None:
            pl = tuple(float(v) for v in self.payload)
            if len(pl) != 2 or not 0 <= pl[0] <= pl[1]:
                bad(f"payload must be (lo, hi) kg with 0 <= lo <= hi, got {self.payload!r}")
            object.__setattr__(self, "payload", pl)
        if not (0 < self.margin < 1e-2):
            bad(f"margin must lie in (0, 0.01), got {self.margin!r}")
        if not (0 < self.decay_tol < 1):
            bad(f"decay_tol must lie in (0, 1), got {self.decay_tol!r}")
        if not (self.decay_max > 0):
            bad(f"decay_max must be positive, got {self.decay_max!r}")
        solver = str(self.solver).upper()
        if solver not in SOLVERS:
            bad(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        object.__setattr__(self, "solver", solver)
        if self.saturation not in SATURATION:
            bad(f"saturation must be one of {', '.join(SATURATION)}, got {self.saturation!r}")
        if self.saturation == "hu-lin" and not self.input_bound:
            bad("saturation 'hu-lin' needs the voltage bound (input_bound): it bounds |H e| <= mu")
        if self.law not in LAWS:
            bad(f"law must be one of {', '.join(LAWS)}, got {self.law!r}")
        if self.feedback_budget is not None:
            if not (isinstance(self.feedback_budget, (int, float)) and not isinstance(self.feedback_budget, bool)
                    and math.isfinite(self.feedback_budget) and self.feedback_budget > 0):
                bad(f"feedback_budget must be a positive voltage or None, got {self.feedback_budget!r}")
            object.__setattr__(self, "feedback_budget", float(self.feedback_budget))
        if not (isinstance(self.tube, (int, float)) and 0 < self.tube <= math.pi / 4):
            bad(f"tube must be an angle in (0, 45] deg, got {self.tube!r}")
        object.__setattr__(self, "tube", float(self.tube))
        if isinstance(self.payload_bands, bool) or not isinstance(self.payload_bands, int) or self.payload_bands < 1:
            bad(f"payload_bands must be a positive integer, got {self.payload_bands!r}")
        if self.damping is not None:
            z = self.damping
            if isinstance(z, bool) or not isinstance(z, (int, float)) or not (0.0 < float(z) < 1.0):
                bad(f"damping must be a damping ratio in (0, 1) or None, got {z!r}")
            object.__setattr__(self, "damping", float(z))
        w = self.omega_max
        if isinstance(w, str):
            if w != "auto":
                bad(f"omega_max must be a positive number (1/s), 'auto' or None, got {w!r}")
        elif w is not None:
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w > 0):
                bad(f"omega_max must be a positive number (1/s), 'auto' or None, got {w!r}")
            object.__setattr__(self, "omega_max", float(w))

    def to_dict(self) -> dict:
        """JSON form (lists instead of tuples); ``saturation`` only when not ``none``."""
        d = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "saturation" and v == "none":
                continue
            if f.name == "integrator_preset" and v:
                continue
            if isinstance(v, tuple):
                v = [list(x) if isinstance(x, tuple) else x for x in v]
            d[f.name] = v
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "DesignSpec":
        """Inverse of :meth:`to_dict`.

        A spec written before the pole region existed has no ``damping`` and
        no ``omega_max``: it had no pole region, and reads back as None.
        """
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise DesignSpecError(f"design spec: unknown field(s) {sorted(unknown)}")
        kw = {"damping": None, "omega_max": None}
        for k, v in d.items():
            if isinstance(v, list):
                v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
            kw[k] = v
        return cls(**kw)

    @property
    def has_cost(self) -> bool:
        return self.q is not None


# ---------------------------------------------------------------------------
# the vertex set
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class VertexSet:
    """The vertex models a design is proved for.

    Attributes
    ----------
    premises : tuple of Premise
        The TS premises with the bounds the design uses (possibly widened).
    uncertain : tuple of Uncertain
        Uncertain lumped coefficients (robust factors); empty for a nominal design.
    vertices : tuple of dict
        Every vertex, ``{factor: "min" | "max"}`` over premises then
        uncertain coefficients, in ``itertools.product`` order.
    A, B : ndarray
        ``(N, n, n)`` and ``(N, n, 1)``.
    rules : tuple of dict
        Vertices of the scheduled premises (one gain each), product order.
    rule_index, group_index : tuple of int
        For each vertex, its scheduled rule and its robust combination.
    region : Region
    p : ndarray
        Nominal parameter vector.
    notes : tuple of str
        What was widened and why.
    """

    premises: tuple[Premise, ...]
    uncertain: tuple[Uncertain, ...]
    vertices: tuple[Mapping[str, str], ...]
    A: np.ndarray
    B: np.ndarray
    rules: tuple[Mapping[str, str], ...]
    rule_index: tuple[int, ...]
    group_index: tuple[int, ...]
    region: Region
    p: np.ndarray
    notes: tuple[str, ...] = ()

    @property
    def scheduled(self) -> tuple[Premise, ...]:
        return tuple(pr for pr in self.premises if pr.scheduled)

    @property
    def n_groups(self) -> int:
        return max(self.group_index) + 1


    def to_dict(self) -> dict:
        """JSON form (the certificate's vertex matrices live in the gain file's ``certificate``)."""
        return {
            "premises": [pr.to_dict() for pr in self.premises],
            "uncertain": [u.to_dict() for u in self.uncertain],
            "vertices": [dict(v) for v in self.vertices],
            "A": np.asarray(self.A).tolist(),
            "B": np.asarray(self.B).tolist(),
            "rules": [dict(r) for r in self.rules],
            "rule_index": list(self.rule_index),
            "group_index": list(self.group_index),
            "region": self.region.to_dict(),
            "p": np.asarray(self.p).tolist(),
            "notes": list(self.notes),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "VertexSet":
        """Inverse of :meth:`to_dict`."""
        reg = d["region"]
        return cls(
            premises=tuple(Premise.from_dict(p) for p in d["premises"]),
            uncertain=tuple(Uncertain.from_dict(u) for u in d.get("uncertain", ())),
            vertices=tuple(dict(v) for v in d["vertices"]),
            A=np.asarray(d["A"], dtype=float),
            B=np.asarray(d["B"], dtype=float),
            rules=tuple(dict(r) for r in d["rules"]),
            rule_index=tuple(int(i) for i in d["rule_index"]),
            group_index=tuple(int(i) for i in d["group_index"]),
            region=Region.from_dict(reg),
            p=np.asarray(d["p"], dtype=float),
            notes=tuple(d.get("notes", ())),
        )


# ---------------------------------------------------------------------------
# feed-forward
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Feedforward:
    """Full-model rest state over a setpoint grid (linear interpolation).

    Attributes
    ----------
    theta_d, theta2, V, i_a : ndarray
    """

    theta_d: np.ndarray
    theta2: np.ndarray
    V: np.ndarray
    i_a: np.ndarray

    def at(self, theta_d: float) -> dict:
        """Interpolated ``{"theta2", "V", "i_a", "phi"}`` at a setpoint inside the grid."""
        if self.theta_d.size == 1:
            th2, v, ia = float(self.theta2[0]), float(self.V[0]), float(self.i_a[0])
        else:
            th2 = float(np.interp(theta_d, self.theta_d, self.theta2))
            v = float(np.interp(theta_d, self.theta_d, self.V))
            ia = float(np.interp(theta_d, self.theta_d, self.i_a))
        return {"theta2": th2, "V": v, "i_a": ia, "phi": th2 - theta_d}

    def to_dict(self) -> dict:
        return {"theta_d": self.theta_d.tolist(), "theta2": self.theta2.tolist(),
                "V": self.V.tolist(), "i_a": self.i_a.tolist()}


    @classmethod
    def from_dict(cls, d: Mapping) -> "Feedforward":
        """Inverse of :meth:`to_dict`."""
        return cls(*(np.asarray(d[k], dtype=float) for k in ("theta_d", "theta2", "V", "i_a")))


def rule_memberships(premises: Sequence[Premise], rules: Sequence[Mapping[str, str]],
                     z: Mapping[str, float]) -> np.ndarray:
    """Rule weights over the scheduled premises: product of ``M_label(z)``."""
    grades = {pr.name: pr.memberships(z[pr.name]) for pr in premises if pr.scheduled}
    h = []
    for rule in rules:
        w = 1.0
        for name, lab in rule.items():
            w = w * grades[name][lab]
        h.append(w)
    return np.array(h, dtype=float)



# ---------------------------------------------------------------------------
# the gain set
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class TrackingLaw:
    """What the tracking law needs besides the gains of its payload bands (DESIGN §8).

    Attributes
    ----------
    feedback_budget : float
        ``mu`` (V): the feedback is clipped to it; each band's certificate
        keeps ``|sum h K e| <= mu`` on its ellipsoid (less the static
        mismatch ``mismatch["dV_max"]``).
    v_budget, i_budget : float
        The feed-forward's budgets (V, A) the move tables were sized for.
    frictions : mapping
        ``{"no_vibration": (beta, A, B, C), "vibration": (...)}``: the smooth
        friction coefficients of the feed-forward, picked by the law's
        vibration switch.
    payload_range : (float, float)
        The payloads the law may be told (kg); the move durations are
        interpolated between the tables of the two ends.
    tables : mapping
        ``{friction set: (table at payload_range[0], table at payload_range[1])}``.
    parameters : ndarray
        The feed-forward's parameter vector (nominal; ``m_P`` is replaced by
        the declared payload at run time).
    tube : float
        The half-width ``rho`` (rad) of the region around the reference where
        the sector bounds are taken.
    mismatch : mapping
        The static mismatch of the tolerance corners at rest over the range:
        ``{"dphi_max" (rad), "dV_max" (V), "corners"}``, and
        ``"torque_margin"``: the weakest torque constant the feed-forward's
        current is sized for, over the nominal
        (:func:`fjr_opt.synthesis.tracking.torque_margin`).
    moves : tuple of (float, float)
        The default verification moves ``(from, to)`` (rad).
    """

    feedback_budget: float
    v_budget: float
    i_budget: float
    frictions: Mapping[str, tuple[float, float, float, float]]
    payload_range: tuple[float, float]
    tables: Mapping[str, tuple[MoveTable, MoveTable]]
    parameters: np.ndarray
    tube: float
    mismatch: Mapping
    moves: tuple[tuple[float, float], ...]

    def to_dict(self) -> dict:
        return {
            "feedback_budget": self.feedback_budget, "v_budget": self.v_budget, "i_budget": self.i_budget,
            "frictions": {k: list(v) for k, v in self.frictions.items()},
            "payload_range": list(self.payload_range),
            "move_tables": {k: [t.to_dict() for t in v] for k, v in self.tables.items()},
            "parameters": {n: float(v) for n, v in zip(PARAM_NAMES, self.parameters)},
            "tube": self.tube,
            "mismatch": dict(self.mismatch),
            "moves": [list(m) for m in self.moves],
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "TrackingLaw":
        return cls(
            float(d["feedback_budget"]), float(d["v_budget"]), float(d["i_budget"]),
            {k: tuple(float(x) for x in v) for k, v in d["frictions"].items()},
            tuple(float(v) for v in d["payload_range"]),
            {k: tuple(MoveTable.from_dict(t) for t in v) for k, v in d["move_tables"].items()},
            np.array([float(d["parameters"][n]) for n in PARAM_NAMES]),
            float(d["tube"]), dict(d["mismatch"]),
            tuple(tuple(float(x) for x in m) for m in d["moves"]),
        )


@dataclass(frozen=True, eq=False)
class GainSet:
    """Certified PDC gains and everything they were proved for.

    Attributes
    ----------
    K : ndarray, shape (r, 5)
        One gain per scheduled rule (``rules`` order), ``V = V* - sum h_i K_i e``.
    rules : tuple of dict
        The scheduled vertices.
    P : ndarray, shape (5, 5)
        Lyapunov matrix, ``V(e) = e^T P e``, certified ellipsoid ``V <= 1``.
    decay_rate : float
    vertices : VertexSet
    certificate : Certificate
    spec : DesignSpec
    feedforward : Feedforward
    model : dict
        ``{"name", "file", "sha256", "parameters"}``.
    solver : dict
    timing : dict
    lmis : tuple of (name, size)
    report : CertificateReport
    gamma : float or None
        Guaranteed LQ cost bound (if a cost was asked for).
    lab : dict or None
        Lab-loop settings from the Params (sample time, limits, estimator,
        dither) for the gain file; None when synthesised from a bare TSModel.
    integrator_preset : float
        The integrator preset gain ``c`` (s), 0 without a preset.
    region_notes : tuple of str
        Why the region differs from the parameter file's ``[design]`` region
        (one sentence each; empty when the file's region is used or the spec
        gave its own).
    problem : fjr_opt.synthesis.problem.Prepared or None
        What produced the gains: the frozen problem data of the synthesis
        pass that made them (spec as solved, TS model, vertex set, scaling,
        budgets). None for a gain set rebuilt from a gain file; never part
        of a document.
    tracking : TrackingLaw or None
        For one payload band of a tracking design: the law it belongs to
        (the reference, feed-forward and budget); None for the set-point law.
    band : (float, float) or None
        The payload band (kg) these gains are certified for (tracking law).
    """

    K: np.ndarray
    rules: tuple[Mapping[str, str], ...]
    P: np.ndarray
    decay_rate: float
    vertices: VertexSet
    certificate: Certificate
    spec: DesignSpec
    feedforward: Feedforward
    model: Mapping
    solver: Mapping
    timing: Mapping
    lmis: tuple[tuple[str, int], ...]
    report: CertificateReport
    gamma: float | None = None
    lab: Mapping | None = None
    integrator_preset: float = 0.0
    region_notes: tuple[str, ...] = ()
    problem: object = field(default=None, repr=False)
    tracking: TrackingLaw | None = None
    band: tuple[float, float] | None = None

    @property
    def extent_theta1(self) -> float:
        """The certified ellipsoid's half-width on ``theta1`` (rad)."""
        return float(math.sqrt(np.linalg.inv(self.P)[0, 0]))

    @property
    def kind(self) -> str:
        """``"tracking"`` or ``"setpoint"``: which law the gains are for."""
        return "setpoint" if self.tracking is None else "tracking"

    @property
    def premises(self) -> tuple[Premise, ...]:
        return self.vertices.premises

    @property
    def region(self) -> Region:
        return self.vertices.region

    def memberships(self, z: Mapping[str, float]) -> np.ndarray:
        """Rule weights ``h_i(z)`` from the scheduled premise values."""
        return rule_memberships(self.premises, self.rules, z)

    def to_dict(self) -> dict:
        """The gain document's content: every field but ``format``, ``created``, ``versions``, ``checksum``.

        Plain JSON values, in the order the gain file writes them
        (:func:`fjr_opt.gainfile.gains_to_dict` puts the four in front).

        Raises
        ------
        GainFileError
            If the gain set carries no lab settings (it was synthesised from a
            TSModel without the Params).
        """
        if self.lab is None:
            raise GainFileError("this gain set carries no lab settings (sample time, estimator, dither, "
                                "limits): synthesise it from the Params to write a gain file")
        vs = self.vertices
        par = dict(zip(PARAM_NAMES, (float(v) for v in vs.p)))
        scheduling = {pr.name: ({"a1": par["a1"], "a3": par["a3"], "a5": par["a5"]} if pr.name == "spring" else {})
                      for pr in vs.premises if pr.scheduled}
        cert = self.certificate.to_dict()
        cert["min_eigs"] = self.report.min_eigs_list()
        cert["check"] = {"grid_max": float(self.report.grid_max), "grid_points": int(self.report.grid_points),
                         "bounds": {k: float(v) for k, v in self.report.bounds.items()},
                         "time": float(self.report.time)}
        if self.report.pole_region:
            cert["check"]["pole_region"] = {k: float(v) for k, v in self.report.pole_region.items()}
        sizes: dict = {}
        for _, n in self.lmis:
            sizes[str(n)] = sizes.get(str(n), 0) + 1
        doc = {
            "kind": "setpoint",
            "model": {"name": self.model["name"], "file": self.model["file"], "sha256": self.model["sha256"],
                      "text": self.model.get("text", ""), "parameters": dict(self.model["parameters"])},
            "states": list(DESIGN_STATES),
            "state_units": [STATE_UNITS[s] for s in DESIGN_STATES],
            "inputs": list(INPUTS),
            "law": LAW,
            "sample_time": self.lab["sample_time"],
            "voltage_limit": self.lab["voltage_limit"],
            "current_limit": self.lab["current_limit"],
            "estimator": dict(self.lab["estimator"]),
            "dither": dict(self.lab["dither"]),
            "premises": [pr.to_dict() for pr in vs.premises],
            "scheduling": scheduling,
            "rules": [{"vertex": dict(rule), "K": [float(k) for k in self.K[i]]} for i, rule in enumerate(self.rules)],
            "feedforward": self.feedforward.to_dict(),
            "setpoints": list(vs.region.setpoints),
            "region": vs.region.to_dict(),
            "uncertainty": [u.to_dict() for u in vs.uncertain],
            "notes": list(vs.notes),
            "region_notes": list(self.region_notes),
            "spec": self.spec.to_dict(),
            "decay_rate": float(self.decay_rate),
            "cost_bound": None if self.gamma is None else float(self.gamma),
            "lmis": {"count": len(self.lmis), "sizes": sizes},
            "solver": dict(self.solver),
            "timing": dict(self.timing),
            "certificate": cert,
            **({"integrator_preset": {
                "gain": float(self.integrator_preset), "unit": "s",
                "rule": "int_e = -gain (theta_d - theta1_meas) at the first sample; "
                        "int_e -= gain (theta_d,k - theta_d,k-1) when the setpoint changes"}}
               if self.integrator_preset else {}),
        }
        return jsonable(doc)

    @classmethod
    def from_dict(cls, d: Mapping) -> "GainSet":
        """Inverse of :meth:`to_dict`, on a validated gain document.

        The certificate is not re-checked here (:func:`fjr_opt.gainfile.gains_from_document`
        does); ``report`` is the check the document records.
        """
        cert = certificate_from_document(d)
        premises = tuple(Premise.from_dict(p) for p in d["premises"])
        sched = [p.name for p in premises if p.scheduled]
        robust_names = [k for k in cert.vertices[0] if k not in sched]
        rule_of = {tuple(r[s] for s in sched): i for i, r in enumerate(cert.rules)}
        groups: dict = {}
        for vx in cert.vertices:
            groups.setdefault(tuple(vx[s] for s in robust_names), len(groups))
        vs = VertexSet(premises, tuple(Uncertain.from_dict(u) for u in d["uncertainty"]), cert.vertices,
                       cert.A, cert.B, cert.rules,
                       tuple(rule_of[tuple(vx[s] for s in sched)] for vx in cert.vertices),
                       tuple(groups[tuple(vx[s] for s in robust_names)] for vx in cert.vertices),
                       Region.from_dict(d["region"]),
                       np.array([float(d["model"]["parameters"][n]) for n in PARAM_NAMES]), tuple(d["notes"]))
        c = d["certificate"]
        chk = c["check"]
        report = CertificateReport(True, (), {m["lmi"]: float(m["max_eig"]) for m in c["min_eigs"]},
                                   float(chk["grid_max"]), int(chk["grid_points"]), dict(chk["bounds"]),
                                   float(chk["time"]), dict(chk.get("pole_region", {})))
        lmis = [("", int(size)) for size, count in d["lmis"]["sizes"].items() for _ in range(int(count))]
        lab = {k: d[k] for k in ("sample_time", "voltage_limit", "current_limit")}
        lab["estimator"] = dict(d["estimator"])
        lab["dither"] = dict(d["dither"])
        return cls(
            K=cert.K, rules=cert.rules, P=cert.P, decay_rate=float(d["decay_rate"]), vertices=vs,
            certificate=cert, spec=DesignSpec.from_dict(d["spec"]), feedforward=Feedforward.from_dict(d["feedforward"]),
            model=dict(d["model"]), solver=dict(d["solver"]), timing=dict(d["timing"]), lmis=tuple(lmis),
            report=report, gamma=d["cost_bound"], lab=lab,
            integrator_preset=float(d.get("integrator_preset", {}).get("gain", 0.0)),
            region_notes=tuple(d.get("region_notes", ())),
        )


@dataclass(frozen=True)
class TrackingDesign:
    """A tracking law and the certified gain sets of its payload bands.

    Attributes
    ----------
    law : TrackingLaw
    bands : tuple of GainSet
        One per payload band, in increasing payload order; each has
        ``tracking = law`` and its ``band``. The law uses the gains of the
        band that contains the declared payload.
    timing : dict
    """

    law: TrackingLaw
    bands: tuple[GainSet, ...]
    timing: Mapping = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return "tracking"

    @property
    def law_notes(self) -> tuple[str, ...]:
        """Notes on the law as a whole (a raised default feedback budget), from the first band's notes."""
        return tuple(n for n in self.bands[0].vertices.notes if n.startswith(FEEDBACK_RAISED))

    @property
    def spec(self) -> DesignSpec:
        return self.bands[0].spec

    def band_of(self, payload: float) -> GainSet:
        """The gain set of the band containing ``payload`` (kg)."""
        for g in self.bands:
            if g.band[0] - 1e-12 <= payload <= g.band[1] + 1e-12:
                return g
        raise DesignSpecError(f"payload {payload:g} kg lies outside the design's payload range "
                              f"[{self.law.payload_range[0]:g}, {self.law.payload_range[1]:g}] kg")

    def band_dict(self, g: GainSet) -> dict:
        """One band's entry of the gain document (its scheduling, rules, certificate)."""
        vs = g.vertices
        sched = []
        for f in tuple(vs.premises) + tuple(vs.uncertain):
            if f.scheduled:
                sched.append({"name": f.name, "min": float(f.min), "max": float(f.max),
                              "definition": f.definition, "unit": f.unit})
        cert = g.certificate.to_dict()
        cert["min_eigs"] = g.report.min_eigs_list()
        cert["check"] = {"grid_max": float(g.report.grid_max), "grid_points": int(g.report.grid_points),
                         "bounds": {k: float(v) for k, v in g.report.bounds.items()},
                         "time": float(g.report.time)}
        sizes: dict = {}
        for _, n in g.lmis:
            sizes[str(n)] = sizes.get(str(n), 0) + 1
        return jsonable({
            "payload": list(g.band),
            "scheduling": sched,
            "premises": [pr.to_dict() for pr in vs.premises],
            "uncertainty": [dict(u.to_dict(), scheduled=bool(u.scheduled)) for u in vs.uncertain],
            "rules": [{"vertex": dict(rule), "K": [float(k) for k in g.K[i]]} for i, rule in enumerate(g.rules)],
            "decay_rate": float(g.decay_rate),
            "extent_theta1_deg": math.degrees(g.extent_theta1),
            "notes": list(vs.notes),
            "lmis": {"count": len(g.lmis), "sizes": sizes},
            "solver": dict(g.solver),
            "timing": dict(g.timing),
            "certificate": cert,
        })

    def to_dict(self) -> dict:
        """The gain document's content (without ``format``, ``created``, ``versions``, ``checksum``)."""
        g0 = self.bands[0]
        if g0.lab is None:
            raise GainFileError("this design carries no lab settings: synthesise it from the Params")
        lo, hi = g0.vertices.region.setpoints
        return jsonable({
            "kind": "tracking",
            "model": {"name": g0.model["name"], "file": g0.model["file"], "sha256": g0.model["sha256"],
                      "text": g0.model.get("text", ""), "parameters": dict(g0.model["parameters"])},
            "states": list(DESIGN_STATES),
            "state_units": [STATE_UNITS[s] for s in DESIGN_STATES],
            "inputs": list(INPUTS),
            "law": TRACKING_LAW,
            "sample_time": g0.lab["sample_time"],
            "voltage_limit": g0.lab["voltage_limit"],
            "current_limit": g0.lab["current_limit"],
            "estimator": dict(g0.lab["estimator"]),
            "dither": dict(g0.lab["dither"]),
            "setpoints": [lo, hi],
            "tracking": self.law.to_dict(),
            "bands": [self.band_dict(g) for g in self.bands],
            "spec": g0.spec.to_dict(),
            "timing": dict(self.timing),
        })

    @classmethod
    def from_dict(cls, d: Mapping) -> "TrackingDesign":
        """Inverse of :meth:`to_dict`, on a validated gain document (certificates not re-checked)."""
        law = TrackingLaw.from_dict(d["tracking"])
        lab = {k: d[k] for k in ("sample_time", "voltage_limit", "current_limit")}
        lab["estimator"] = dict(d["estimator"])
        lab["dither"] = dict(d["dither"])
        spec = DesignSpec.from_dict(d["spec"])
        lo, hi = (float(v) for v in d["setpoints"])
        bands = []
        for b in d["bands"]:
            cert = certificate_from_document(b)
            premises = tuple(Premise.from_dict(p) for p in b["premises"])
            uncertain = tuple(Uncertain(u["name"], float(u["min"]), float(u["max"]), float(u["nominal"]),
                                        u["definition"], u["unit"], scheduled=bool(u.get("scheduled", False)))
                              for u in b["uncertainty"])
            sched = [s["name"] for s in b["scheduling"]]
            robust = [k for k in cert.vertices[0] if k not in sched]
            rule_of = {tuple(r[s] for s in sched): i for i, r in enumerate(cert.rules)}
            groups: dict = {}
            for vx in cert.vertices:
                groups.setdefault(tuple(vx[s] for s in robust), len(groups))
            reg = Region(theta_max=float(max(abs(lo), abs(hi))), phi_max=math.pi, dtheta2_max=1e3,
                         setpoints=(lo, hi))
            vs = VertexSet(premises, uncertain, cert.vertices, cert.A, cert.B, cert.rules,
                           tuple(rule_of[tuple(vx[s] for s in sched)] for vx in cert.vertices),
                           tuple(groups[tuple(vx[s] for s in robust)] for vx in cert.vertices), reg,
                           np.array([float(law.parameters[i]) for i in range(len(PARAM_NAMES))]), tuple(b["notes"]))
            c = b["certificate"]
            chk = c["check"]
            report = CertificateReport(True, (), {m["lmi"]: float(m["max_eig"]) for m in c["min_eigs"]},
                                       float(chk["grid_max"]), int(chk["grid_points"]), dict(chk["bounds"]),
                                       float(chk["time"]))
            lmis = [("", int(size)) for size, count in b["lmis"]["sizes"].items() for _ in range(int(count))]
            bands.append(GainSet(
                K=cert.K, rules=cert.rules, P=cert.P, decay_rate=float(b["decay_rate"]), vertices=vs,
                certificate=cert, spec=spec, feedforward=None, model=dict(d["model"]), solver=dict(b["solver"]),
                timing=dict(b["timing"]), lmis=tuple(lmis), report=report, gamma=None, lab=lab,
                tracking=law, band=tuple(float(v) for v in b["payload"])))
        return cls(law, tuple(bands), dict(d["timing"]))
