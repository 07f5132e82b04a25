"""The reference generator of the tracking law: rest-to-rest link moves (DESIGN §8).

A move from ``theta_a`` to ``theta_a + delta`` is a *smoothed trapezoid* of
the link speed::

    dtheta_ref(t) = (delta / T_c) [S(t / T_a) - S((t - T_c) / T_a)],    0 <= t <= T_a + T_c

with ``S`` the 9th-order smooth step (``S(0) = 0``, ``S(1) = 1``, its first
four derivatives zero at both ends; ``S = 0`` before 0 and ``1`` after 1). The
speed rises over ``T_a`` to ``delta / T_c``, cruises, and falls over ``T_a``;
when ``T_c < T_a`` the phases overlap and the move is a single smooth bump
(``T_c -> 0`` gives the 9th-order polynomial step of duration ``T_a``). The
angle and its derivatives are closed forms (antiderivative of ``S`` for the
angle), so ``theta_ref`` is five times continuously differentiable: enough
for the flatness inverse with the armature inductance (:mod:`fjr_opt.flatness`).
It rests at ``theta_a`` before ``t = 0`` and at ``theta_a + delta`` from
``t = T_a + T_c`` on.

Move durations. How fast a move may go is limited by what the drive can
give: the feed-forward ``|V_ff| <= V_budget`` and ``|i_ff| <= i_budget``
(:class:`MoveTable`). A :class:`MoveTable` holds ``(T_a, T_c)`` on a grid of
step sizes from 0 to the largest move of the setpoint range, uniform in
``u = sqrt(|delta| / delta_max)`` (fine for small moves, whose duration
grows fastest); the law looks them up by linear interpolation in ``u`` with
an exact index (``lookup_mode = "exact"``: the time per sample does not grow
with the table). :func:`size_moves` makes the table: at each grid node the pair that
minimises ``T_a + T_c`` with the feed-forward within budget for moves of that
size from several start angles in both directions, every friction set and
payload the law may be given; then every move between the nodes (half-way
sizes, finer start angles) is checked with the interpolated durations and
the nodes around a violation are slowed down until none is left.

Everything evaluates on numpy arrays or CasADi expressions alike.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from .errors import ModelError
from .flatness import inverse

__all__ = [
    "SMOOTHSTEP",
    "family_moves",
    "family_peaks",
    "enforce_family",
    "smoothstep",
    "profile",
    "MoveTable",
    "size_moves",
    "move_peaks",
    "CRUISE_MAX",
]

#: Coefficients (ascending powers) of the 9th-order smooth step
#: ``S(s) = 126 s^5 - 420 s^6 + 540 s^7 - 315 s^8 + 70 s^9``.
SMOOTHSTEP: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 126.0, -420.0, 540.0, -315.0, 70.0)

#: Longest cruise (s) :func:`size_moves` tries before it calls a move infeasible. Its search starts
#: at 10 s and lengthens the cruise 4 times at a time only where no rise time fits the budget (a weak
#: drive or a heavy link: the paper's robot on a 12 V drive needs about 14 s for 169 deg at 0.2 kg).
CRUISE_MAX = 640.0
#: A move's feed-forward exists only where the inverse's spring deflection gives the link's torque
#: to this relative tolerance (N m per N m, plus 1e-6 N m): :func:`move_peaks` counts it over budget.
SPRING_MISS_TOL = 1e-6


def _deriv(c: np.ndarray) -> np.ndarray:
    return np.array([k * c[k] for k in range(1, len(c))])


_S = [np.array(SMOOTHSTEP)]
for _k in range(5):
    _S.append(_deriv(_S[-1]))
#: Antiderivative of S with I(0) = 0; I(1) = 1/2 (S is symmetric about 1/2).
_SI = np.concatenate([[0.0], _S[0] / np.arange(1, len(_S[0]) + 1)])


def _lib(*xs):
    return ca if any(isinstance(x, (ca.SX, ca.MX, ca.DM)) for x in xs) else np


def _horner(c: np.ndarray, s):
    out = 0.0 * s
    for a in c[::-1]:
        out = out * s + float(a)
    return out


def smoothstep(s, k: int = 0):
    """The ``k``-th derivative (``k`` = 0..5; ``k = -1``: antiderivative) of ``S`` at ``s``, clamped outside [0, 1]."""
    lib = _lib(s)
    lo, hi = (ca.fmax, ca.fmin) if lib is ca else (np.maximum, np.minimum)
    u = hi(lo(s, 0.0), 1.0)
    if k == -1:
        return _horner(_SI, u) + lo(s - 1.0, 0.0)
    return _horner(_S[k], u)


def profile(t, theta_a, delta, T_a, T_c, order: int = 5) -> list:
    """The link reference and its derivatives at time ``t`` after the move's start.

    Parameters
    ----------
    t : float, ndarray or casadi expression
        Time since the start of the move (s); before 0 the reference rests at
        ``theta_a``, after ``T_a + T_c`` at ``theta_a + delta``.
    theta_a, delta : start angle and signed size of the move (rad)
    T_a, T_c : float or expression
        Rise time of the speed and spacing of the rise and the fall (s), both
        positive.
    order : int
        Highest derivative returned (at most 5).

    Returns
    -------
    list
        ``[theta, dtheta, ..., d^order theta]``.
    """
    vp = delta / T_c
    s1 = t / T_a
    s2 = (t - T_c) / T_a
    out = [theta_a + vp * T_a * (smoothstep(s1, -1) - smoothstep(s2, -1))]
    for k in range(order):
        out.append(vp * T_a ** (-k) * (smoothstep(s1, k) - smoothstep(s2, k)))
    return out


# ---------------------------------------------------------------------------
# the move table
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class MoveTable:
    """Move durations ``(T_a, T_c)`` over the start angle and the step size.

    The design model is odd-symmetric (``theta -> -theta`` maps motions to
    motions), so a move from ``theta_a`` by ``delta < 0`` takes what the move
    from ``-theta_a`` by ``-delta`` takes: the table holds upward moves only,
    and a downward move is looked up at ``(-theta_a, |delta|)``.

    Attributes
    ----------
    theta_max : float
        The start-angle axis is uniform on ``[-theta_max, theta_max]`` (rad).
    delta_max : float
        The step axis is uniform in ``u = sqrt(|delta| / delta_max)`` on [0, 1]
        (fine for small moves, whose duration changes fastest).
    T_a, T_c : tuple of tuple of float
        Durations (s), ``[i][j]`` at start node ``i`` and step node ``j``
        (the step node 0 only anchors the interpolation of the smallest moves).
    v_budget, i_budget : float
        The budgets the durations were sized for.
    v_peak, i_peak : float
        The largest ``|V_ff|`` and ``|i_ff|`` the final check found (each
        within its budget).
    checked_moves : int
        How many moves the final check evaluated.
    phi_peak : float
        The largest spring deflection ``|phi_ref|`` the final check found (rad).
    """

    theta_max: float
    delta_max: float
    T_a: tuple[tuple[float, ...], ...]
    T_c: tuple[tuple[float, ...], ...]
    v_budget: float
    i_budget: float
    v_peak: float
    i_peak: float
    checked_moves: int
    phi_peak: float = 0.0

    def __post_init__(self):
        a, c = np.asarray(self.T_a, dtype=float), np.asarray(self.T_c, dtype=float)
        if a.ndim != 2 or a.shape != c.shape or min(a.shape) < 2:
            raise ModelError("move table: T_a and T_c must be equal-shaped 2-D tables, at least 2 x 2")
        if not (self.theta_max > 0 and self.delta_max > 0 and np.all(a > 0) and np.all(c > 0)
                and np.all(np.isfinite(a)) and np.all(np.isfinite(c))):
            raise ModelError("move table: theta_max, delta_max and every duration must be positive and finite")

    @property
    def theta_grid(self) -> np.ndarray:
        return np.linspace(-self.theta_max, self.theta_max, len(self.T_a))

    @property
    def u_grid(self) -> np.ndarray:
        return np.linspace(0.0, 1.0, len(self.T_a[0]))

    def _coords(self, theta_a, delta):
        theta_a, delta = np.broadcast_arrays(np.asarray(theta_a, dtype=float), np.asarray(delta, dtype=float))
        th = np.clip(np.where(delta < 0, -theta_a, theta_a), -self.theta_max, self.theta_max)
        u = np.sqrt(np.minimum(np.abs(delta), self.delta_max) / self.delta_max)
        return th, u

    def durations(self, theta_a, delta):
        """``(T_a, T_c)`` of moves from ``theta_a`` by ``delta`` (rad), bilinear interpolation (numpy)."""
        from scipy.interpolate import RegularGridInterpolator

        th, u = self._coords(theta_a, delta)
        pts = np.stack([th.ravel(), u.ravel()], axis=-1)
        out = []
        for tab in (self.T_a, self.T_c):
            f = RegularGridInterpolator((self.theta_grid, self.u_grid), np.asarray(tab, dtype=float))
            out.append(f(pts).reshape(th.shape))
        return out[0], out[1]

    def duration(self, theta_a, delta) -> np.ndarray:
        """Total duration ``T_a + T_c`` (s)."""
        a, c = self.durations(theta_a, delta)
        return a + c

    def interpolant(self, name: str = "move") -> ca.Function:
        """CasADi ``(theta, u) -> [T_a, T_c]``, bilinear with exact (O(1)) lookup on both axes.

        ``theta`` is the start angle of the upward move (mirrored for a
        downward one), ``u = sqrt(|delta| / delta_max)``.
        """
        a = np.asarray(self.T_a, dtype=float)
        c = np.asarray(self.T_c, dtype=float)
        # CasADi wants the values flattened column-major over the grid, outputs fastest
        vals = np.stack([a, c], axis=-1).transpose(1, 0, 2).reshape(-1)
        return ca.interpolant(name, "linear", [self.theta_grid.tolist(), self.u_grid.tolist()], vals.tolist(),
                              {"lookup_mode": ["exact", "exact"]})

    def to_dict(self) -> dict:
        return {"family": "smoothed-trapezoid-9", "theta_max": self.theta_max, "delta_max": self.delta_max,
                "T_a": [list(r) for r in self.T_a], "T_c": [list(r) for r in self.T_c],
                "v_budget": self.v_budget, "i_budget": self.i_budget, "v_peak": self.v_peak,
                "i_peak": self.i_peak, "checked_moves": self.checked_moves, "phi_peak": self.phi_peak}

    @classmethod
    def from_dict(cls, d: Mapping) -> "MoveTable":
        return cls(float(d["theta_max"]), float(d["delta_max"]),
                   tuple(tuple(float(v) for v in r) for r in d["T_a"]),
                   tuple(tuple(float(v) for v in r) for r in d["T_c"]),
                   float(d["v_budget"]), float(d["i_budget"]), float(d["v_peak"]), float(d["i_peak"]),
                   int(d["checked_moves"]), float(d["phi_peak"]))


def move_peaks(p: np.ndarray, starts, deltas, T_a, T_c, frictions, payloads, n_time: int = 120,
               phi: bool = False):
    """Largest ``|V_ff|`` and ``|i_ff|`` of moves (numpy, vectorised).

    Parameters
    ----------
    p : ndarray
        Parameter vector of the feed-forward.
    starts, deltas, T_a, T_c : arrays broadcasting to one shape ``M``
        The moves.
    frictions : (beta, A, B, C), each a scalar or an array broadcasting to ``M``
    payloads : float or array broadcasting to ``M``
    n_time : int
        Time points per move (uniform over its duration, ends included).

    phi : bool
        Also return the largest spring deflection ``|phi|``.

    Returns
    -------
    (V, i) or (V, i, phi) : ndarrays of shape ``M``
        The maxima over time; ``inf`` where the motor cannot give the torque.
    """
    arrs = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (starts, deltas, T_a, T_c, payloads,
                                                                     *frictions)))
    shape = arrs[0].shape
    col = [a.reshape(-1, 1) for a in arrs]
    st, dl, Ta, Tc, pl = col[:5]
    fr = tuple(col[5:9])
    s = np.linspace(0.0, 1.0, n_time)
    ref = profile((Ta + Tc) * s[None, :], st, dl, Ta, Tc)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        f = inverse(ref, p, fr, model="full", payload=pl)
        V = np.abs(f["V"]).max(axis=1)
        i = np.abs(f["i_a"]).max(axis=1)
        # the inverse's Newton steps on the spring end somewhere even where no deflection gives the
        # link's torque (a softening spring past its peak): such a move has no feed-forward either
        unmet = ~(_spring_miss(f, p) <= SPRING_MISS_TOL * (1.0 + np.abs(f["tau_link"]))).all(axis=1)
    bad = ~(np.isfinite(V) & np.isfinite(i)) | unmet
    V[bad] = np.inf
    i[bad] = np.inf
    if phi:
        return V.reshape(shape), i.reshape(shape), np.abs(f["phi"]).max(axis=1).reshape(shape)
    return V.reshape(shape), i.reshape(shape)


def _spring_miss(f: Mapping, p) -> np.ndarray:
    """``|U_c(phi) - tau_link|`` of an inverse's result: how far its spring deflection is from the torque needed."""
    from .plant import param_dict, spring_torque

    P = param_dict(p)
    return np.abs(spring_torque(f["phi"], P["a1"], P["a3"], P["a5"]) - f["tau_link"])


def _no_torque(p, starts, delta, T_a, T_c, friction, payload, n_time) -> str:
    """Why the feed-forward of the slowest moves is not finite: the spring or the motor cannot give the torque."""
    from .plant import param_dict

    s = np.linspace(0.0, 1.0, n_time)
    st = np.asarray(starts, dtype=float).reshape(-1, 1)
    ref = profile((T_a + T_c) * s[None, :], st, delta, T_a, T_c)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        f = inverse(ref, p, friction, model="full", payload=payload)
        P = param_dict(p)
        miss = _spring_miss(f, p)
    held = np.nan_to_num(np.abs(f["tau_link"]), nan=0.0).max()
    if not np.all(miss <= SPRING_MISS_TOL * (1.0 + np.abs(f["tau_link"]))):
        return (f"the spring cannot pass the {held:.3g} N m the link needs at this payload (no spring "
                "deflection gives it); narrow the setpoint range or the payload range")
    need = np.nan_to_num(np.abs(f["tau_motor"]), nan=np.inf).max()
    return (f"the motor cannot give the {need:.3g} N m the move needs at the gearbox output (its torque saturates "
            f"at K_m i_max = {float(P['K_m'] * P['i_max']):.3g} N m); narrow the setpoint range or the payload "
            "range, or use a stronger motor or gear")


def size_moves(p: np.ndarray, setpoints: tuple[float, float], v_budget: float, i_budget: float, *,
               cases: Sequence[tuple[Sequence[float], float]], theta_nodes: int = 7, u_nodes: int = 9,
               n_time: int = 40, check: bool = True) -> tuple[MoveTable, ...]:
    """The fastest move durations of the family within the feed-forward's budget, for each case.

    Parameters
    ----------
    p : ndarray
        Parameter vector of the feed-forward (nominal).
    setpoints : (lo, hi)
        The setpoint range (rad); moves go between any two angles in it.
    v_budget, i_budget : float
        ``|V_ff| <= v_budget`` (V), ``|i_ff| <= i_budget`` (A) on every move.
    cases : sequence of ((beta, A, B, C), payload)
        The friction set and payload of each table (the law picks the
        friction set by its vibration switch and interpolates between the
        payload range's ends).
    theta_nodes, u_nodes : int
        Grid nodes over the start angle and over ``u = sqrt(|delta| / delta_max)``.
    n_time : int
        Time points per move while sizing (the final check uses 6 times as many).
    check : bool
        Make the final check (below). False: the tables are the sized nodes
        as they are, with ``v_peak = i_peak = phi_peak = 0`` and
        ``checked_moves = 0``, for :func:`enforce_family` to check (it
        covers the interpolation between nodes and payloads, and fills the
        peaks in).

    Returns
    -------
    tuple of MoveTable
        One per case.

    Raises
    ------
    ModelError
        If even the slowest move of the search exceeds the budget (the
        message says whether the load at rest uses it up, the spring cannot
        pass the link's torque, or the motor cannot give its own), or the
        check cannot be satisfied.

    Notes
    -----
    Each node is sized for upward moves of its step from its start angle and
    the two half-way angles to its neighbours, so that the bilinear
    interpolation between nodes starts from an upper envelope. At the first
    step node every rise time of a geometric grid on [0.1, 4] s gets a
    bisection on ``T_c`` (geometric, 10 steps); at each further node the
    grid is 5 rise times around the previous node's best. The bisection's
    upper end is a 10 s cruise, lengthened 4 times at a time (up to
    :data:`CRUISE_MAX`) at the nodes where no rise time fits with it. Every (case, start
    node, rise time) is evaluated in one vectorised pass per bisection step.
    The final check evaluates every move in the range from the start nodes
    and the half-way start angles, with the step nodes and half-way steps,
    at the bilinearly interpolated durations; the four nodes around a
    violating move are slowed down by the factor that move needs (found by
    bisection), and the check is repeated.
    """
    lo, hi = float(setpoints[0]), float(setpoints[1])
    dmax = hi - lo
    if dmax <= 0:
        raise ModelError("a move table needs a setpoint range of positive width")
    tmax = max(abs(lo), abs(hi))
    thg = np.linspace(-tmax, tmax, theta_nodes)
    ug = np.linspace(0.0, 1.0, u_nodes)
    half = (thg[1] - thg[0]) / 2
    nC = len(cases)
    fr = np.array([c[0] for c in cases], dtype=float)            # (nC, 4)
    pl = np.array([c[1] for c in cases], dtype=float)            # (nC,)
    starts3 = np.stack([thg - half, thg, thg + half], axis=1)    # (nT, 3)

    def feasible(d, Ta, Tc, n=n_time):
        """Ta, Tc: (nC, nT, nA); all 3 starts must be feasible -> (nC, nT, nA)."""
        sh = (nC, theta_nodes, Ta.shape[2], 3)
        st = np.broadcast_to(starts3[None, :, None, :], sh)
        V, i = move_peaks(p, st, d, Ta[..., None], Tc[..., None],
                          tuple(np.broadcast_to(fr[:, k][:, None, None, None], sh) for k in range(4)),
                          np.broadcast_to(pl[:, None, None, None], sh), n)
        return ((V <= v_budget) & (i <= i_budget)).all(axis=3)

    T_a = np.zeros((nC, theta_nodes, u_nodes))
    T_c = np.zeros((nC, theta_nodes, u_nodes))
    prev = None
    for j in range(1, u_nodes):
        d = dmax * ug[j] ** 2
        if prev is None:
            cand = np.broadcast_to(np.geomspace(0.1, 4.0, 12), (nC, theta_nodes, 12)).copy()
            c_hi, c_lo, steps = np.full(cand.shape, 10.0), np.full(cand.shape, 1e-4), 10
        else:
            # around the previous node's best; the cruise needs at least a quarter of the previous
            # node's (a longer step), else the bisection ends at that quarter: slower, still within budget
            cand = prev[..., None] * np.geomspace(0.8, 1.4, 5)[None, None, :]
            c_hi = np.full(cand.shape, 10.0)
            c_lo, steps = np.maximum(0.25 * prev_c, 1e-4)[..., None] * np.ones(cand.shape), 8
        ok_hi = feasible(d, cand, c_hi)
        # a weak drive (or a heavy link) may need a longer cruise than the search's 10 s at some nodes:
        # lengthen it there, 4 times at a time, up to CRUISE_MAX
        stuck = ~ok_hi.any(axis=2)
        while stuck.any() and c_hi[stuck].max() < CRUISE_MAX:
            c_hi = np.where(stuck[..., None], np.minimum(4.0 * c_hi, CRUISE_MAX), c_hi)
            ok_hi = feasible(d, cand, c_hi)
            stuck = ~ok_hi.any(axis=2)
        # a lengthened cruise at the previous node can put its quarter above this node's 10 s: never
        # bisect above the upper end (the result would be slower than a cruise that fits)
        c_lo = np.minimum(c_lo, c_hi)
        for _ in range(steps):
            mid = np.sqrt(c_lo * c_hi)
            ok = feasible(d, cand, mid)
            c_hi = np.where(ok, mid, c_hi)
            c_lo = np.where(ok, c_lo, mid)
        tot = np.where(ok_hi, cand + c_hi, np.inf)
        k = np.argmin(tot, axis=2)
        if not np.all(np.isfinite(np.take_along_axis(tot, k[..., None], 2))):
            c, t = np.argwhere(~np.isfinite(np.take_along_axis(tot, k[..., None], 2))[..., 0])[0]
            slow_a, slow_c = float(cand[c, t].max()), float(c_hi[c, t].max())
            V, i = move_peaks(p, starts3[t], d, slow_a, slow_c, tuple(fr[c]), pl[c], 6 * n_time)
            what = (_no_torque(p, starts3[t], d, slow_a, slow_c, tuple(fr[c]), pl[c], 6 * n_time)
                    if not np.all(np.isfinite(V) & np.isfinite(i)) else
                    f"the slowest move tried needs {float(V.max()):.3g} V and {float(i.max()):.3g} A: the load "
                    "at rest (gravity, friction) uses up the budget")
            raise ModelError(
                f"no move of {math.degrees(d):.4g} deg from {math.degrees(thg[t]):.4g} deg (payload "
                f"{pl[c]:g} kg) keeps the feed-forward within {v_budget:.3g} V and {i_budget:.3g} A, even "
                f"taking {slow_a + slow_c:.3g} s: {what}")
        T_a[:, :, j] = np.take_along_axis(cand, k[..., None], 2)[..., 0]
        T_c[:, :, j] = np.take_along_axis(c_hi, k[..., None], 2)[..., 0]
        prev, prev_c = T_a[:, :, j], T_c[:, :, j]
    T_a[:, :, 0], T_c[:, :, 0] = T_a[:, :, 1], 1e-3
    if not check:
        return tuple(MoveTable(tmax, dmax, tuple(tuple(float(v) for v in r) for r in T_a[c]),
                               tuple(tuple(float(v) for v in r) for r in T_c[c]), v_budget, i_budget, 0.0, 0.0, 0)
                     for c in range(nC))
    # the final check
    ths = np.linspace(-tmax, tmax, 2 * theta_nodes - 1)
    us = np.linspace(0.0, 1.0, 2 * u_nodes - 1)[1:]
    TH, U = np.meshgrid(ths, us, indexing="ij")
    D = dmax * U ** 2
    # upward moves in the range, and the mirrors of the downward ones
    valid = ((TH >= lo - 1e-12) & (TH + D <= hi + 1e-12)) | ((-TH <= hi + 1e-12) & (-TH - D >= lo - 1e-12))
    st_all, dl_all = TH[valid], D[valid]
    out = []
    for c in range(nC):
        Ta_c, Tc_c = T_a[c].copy(), T_c[c].copy()
        for _ in range(8):
            table = MoveTable(tmax, dmax, tuple(map(tuple, Ta_c)), tuple(map(tuple, Tc_c)), v_budget, i_budget,
                              0.0, 0.0, 0)
            a_i, c_i = table.durations(st_all, dl_all)
            frc = tuple(fr[c])
            V, i, ph = move_peaks(p, st_all, dl_all, a_i, c_i, frc, pl[c], 6 * n_time, phi=True)
            bad = (V > v_budget) | (i > i_budget)
            if not bad.any():
                out.append(MoveTable(tmax, dmax, tuple(tuple(float(v) for v in r) for r in Ta_c),
                                     tuple(tuple(float(v) for v in r) for r in Tc_c), v_budget, i_budget,
                                     float(V.max()), float(i.max()), int(V.size), float(ph.max())))
                break
            # the slow-down each violating move needs
            sb, db, ab, cb = st_all[bad], dl_all[bad], a_i[bad], c_i[bad]
            s_lo, s_hi = np.ones(sb.shape), np.full(sb.shape, 3.0)
            for _ in range(10):
                m = 0.5 * (s_lo + s_hi)
                V2, i2 = move_peaks(p, sb, db, ab * m, cb * m, frc, pl[c], 6 * n_time)
                ok = (V2 <= v_budget) & (i2 <= i_budget)
                s_hi = np.where(ok, m, s_hi)
                s_lo = np.where(ok, s_lo, m)
            fac = np.ones_like(Ta_c)
            for th, dd, sc in zip(sb, db, s_hi * 1.002):
                it = int(np.clip(np.searchsorted(thg, th - 1e-12), 1, theta_nodes - 1))
                iu = int(np.clip(np.searchsorted(ug, math.sqrt(dd / dmax) - 1e-12), 1, u_nodes - 1))
                for a_ in (it - 1, it):
                    for b_ in (iu - 1, iu):
                        fac[a_, b_] = max(fac[a_, b_], sc)
            Ta_c *= fac
            Tc_c *= fac
            Ta_c[:, 0] = Ta_c[:, 1]
        else:
            raise ModelError("the move table could not be made to respect the budget between its nodes")
    return tuple(out)


def family_moves(setpoints: tuple[float, float], theta_points: int, size_points: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Start angles and signed steps of a grid of the moves between two angles of ``setpoints``.

    Start angles uniform over the range, step sizes uniform in ``u = sqrt(|delta| / width)``
    (the move table's axis), both directions, every move inside the range.
    """
    lo, hi = float(setpoints[0]), float(setpoints[1])
    th = np.linspace(lo, hi, theta_points)
    d = (hi - lo) * np.linspace(0.0, 1.0, size_points)[1:] ** 2
    TH, D = np.meshgrid(th, d, indexing="ij")
    up = TH + D <= hi + 1e-12
    down = TH - D >= lo - 1e-12
    return np.concatenate([TH[up], TH[down]]), np.concatenate([D[up], -D[down]])


def _law_durations(tables, payload_range, payload, st, dl):
    t_lo, t_hi = tables
    a_lo, c_lo = t_lo.durations(st, dl)
    a_hi, c_hi = t_hi.durations(st, dl)
    w = (payload - payload_range[0]) / (payload_range[1] - payload_range[0]) if payload_range[1] > payload_range[0] \
        else 0.0
    return (1 - w) * a_lo + w * a_hi, (1 - w) * c_lo + w * c_hi


def family_peaks(p: np.ndarray, setpoints: tuple[float, float], frictions: Mapping, tables: Mapping,
                 payload_range: tuple[float, float], *, theta_points: int = 25, size_points: int = 33,
                 payload_points: int = 3, n_time: int = 240) -> dict:
    """The feed-forward's largest voltage and current over a grid of the law's moves.

    Every move the law can make between two angles of ``setpoints``, on a
    grid of start angles and step sizes (both directions), for each friction
    set and for payloads across the range, with the durations the law
    computes (the tables of the friction set, interpolated between the
    payload range's two ends).

    Parameters
    ----------
    p : ndarray
        The feed-forward's parameter vector.
    frictions, tables : mappings by friction-set name
        ``(beta, A, B, C)`` and ``(table at payload lo, table at payload hi)``.
    theta_points, size_points, payload_points, n_time : int
        Grid sizes.

    Returns
    -------
    dict
        ``{"V": largest |V_ff|, "i": largest |i_ff|, "moves": moves evaluated,
        "worst": (friction set, payload, start, step) of the largest voltage}``.
    """
    st, dl = family_moves(setpoints, theta_points, size_points)
    pays = np.linspace(payload_range[0], payload_range[1], payload_points)
    out = {"V": 0.0, "i": 0.0, "moves": 0, "worst": None}
    cases = [(name, fr, float(m)) for name, fr in frictions.items() for m in pays]

    def peaks(case):
        name, fr, m = case
        Ta, Tc = _law_durations(tables[name], payload_range, m, st, dl)
        return move_peaks(p, st, dl, Ta, Tc, tuple(fr), m, n_time)

    # numpy over large arrays releases the GIL: two threads use two cores
    with ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1))) as ex:
        results = list(ex.map(peaks, cases))
    for (name, _, m), (V, i) in zip(cases, results):
        k = int(np.argmax(V))
        if V[k] > out["V"]:
            out["V"], out["worst"] = float(V[k]), (name, m, float(st[k]), float(dl[k]))
        out["i"] = max(out["i"], float(i.max()))
        out["moves"] += int(V.size)
    return out


def enforce_family(p: np.ndarray, setpoints: tuple[float, float], frictions: Mapping, tables: Mapping,
                   payload_range: tuple[float, float], v_budget: float, i_budget: float, *,
                   theta_points: int = 19, size_points: int = 25, payload_points: int = 3,
                   n_time: int = 160, rounds: int = 12) -> dict:
    """Slow the tables down where the law's interpolated durations break the budget.

    The law interpolates the durations between the table nodes (start angle,
    step) and between the payload range's two tables; :func:`size_moves`
    sizes the nodes. Here every move of a grid (:func:`family_moves`) is
    evaluated for each friction set at payloads across the range with the
    durations the law computes; for each move over budget the factor that
    brings it within budget is found by bisection and both payload tables'
    four nodes around the move are slowed by it (the largest factor per
    node); repeated until no move of the grid is over budget.

    Returns
    -------
    dict
        ``{name: (table lo, table hi)}``, the tables that hold, with
        ``v_peak``, ``i_peak``, ``phi_peak`` and ``checked_moves`` of the
        last (clean) round of their friction set.

    Raises
    ------
    ModelError
        If ``rounds`` rounds leave a move over budget.
    """
    st, dl = family_moves(setpoints, theta_points, size_points)
    pays = np.linspace(payload_range[0], payload_range[1], payload_points)
    out = {}
    for name, fr in frictions.items():
        t_lo, t_hi = tables[name]
        A = [np.array(t.T_a, dtype=float) for t in (t_lo, t_hi)]
        C = [np.array(t.T_c, dtype=float) for t in (t_lo, t_hi)]
        thg, ug = t_lo.theta_grid, t_lo.u_grid
        for _ in range(rounds):
            tabs = tuple(replace(t, T_a=tuple(map(tuple, a)), T_c=tuple(map(tuple, c)))
                         for t, a, c in zip((t_lo, t_hi), A, C))
            fac = [np.ones_like(A[0]), np.ones_like(A[1])]
            bad_any = False
            peaks = [0.0, 0.0, 0.0, 0]
            for m in pays:
                Ta, Tc = _law_durations(tabs, payload_range, m, st, dl)
                V, i, ph = move_peaks(p, st, dl, Ta, Tc, tuple(fr), m, n_time, phi=True)
                peaks = [max(peaks[0], float(V.max())), max(peaks[1], float(i.max())),
                         max(peaks[2], float(ph.max())), peaks[3] + int(V.size)]
                bad = (V > v_budget) | (i > i_budget)
                if not bad.any():
                    continue
                bad_any = True
                sb, db, ab, cb = st[bad], dl[bad], Ta[bad], Tc[bad]
                s_lo, s_hi = np.ones(sb.shape), np.full(sb.shape, 3.0)
                for _ in range(10):
                    mid = 0.5 * (s_lo + s_hi)
                    V2, i2 = move_peaks(p, sb, db, ab * mid, cb * mid, tuple(fr), m, n_time)
                    ok = (V2 <= v_budget) & (i2 <= i_budget)
                    s_hi = np.where(ok, mid, s_hi)
                    s_lo = np.where(ok, s_lo, mid)
                th_m = np.clip(np.where(db < 0, -sb, sb), -t_lo.theta_max, t_lo.theta_max)
                u_m = np.sqrt(np.minimum(np.abs(db), t_lo.delta_max) / t_lo.delta_max)
                for th, u, sc in zip(th_m, u_m, s_hi * 1.002):
                    it = int(np.clip(np.searchsorted(thg, th - 1e-12), 1, len(thg) - 1))
                    iu = int(np.clip(np.searchsorted(ug, u - 1e-12), 1, len(ug) - 1))
                    for k in range(2):
                        for a_ in (it - 1, it):
                            for b_ in (iu - 1, iu):
                                fac[k][a_, b_] = max(fac[k][a_, b_], sc)
            if not bad_any:
                out[name] = tuple(replace(t, v_peak=peaks[0], i_peak=peaks[1], phi_peak=peaks[2],
                                          checked_moves=peaks[3]) for t in tabs)
                break
            for k in range(2):
                A[k] *= fac[k]
                C[k] *= fac[k]
                A[k][:, 0] = A[k][:, 1]
        else:
            raise ModelError(f"the move tables ({name}) could not be made to respect the budget between "
                             f"their nodes in {rounds} rounds")
    return out
