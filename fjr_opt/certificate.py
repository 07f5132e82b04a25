"""Independent re-check of a PDC certificate (numpy/scipy only, no solver).

A certificate states: with the Lyapunov matrix ``P`` and the gains ``K_j``,
``V(e) = e^T P e`` decays at least like ``exp(-2 alpha t)`` for the TS closed
loop of the vertex models ``A_v, B_v``, inside the ellipsoid ``V <= 1``, which
contains the declared initial errors, lies where the sector bounds hold and
keeps the input (and current) within their bounds. :func:`check_certificate`
re-derives every claim from the numbers alone, with code that shares nothing
with the synthesis (numpy only: its own copy of the conditions, no import of
:mod:`fjr_opt.lmi` or :mod:`fjr_opt.synthesis`), one function per claim, each
returning its part of the report (:class:`ClaimReport`):

1. :func:`check_lyapunov`: ``P = P^T > 0``; ``X = P^-1 >= margin I``
   (scaled coordinates).
2. :func:`check_conditions`: every LMI of the condition set (``wtg``,
   ``tuan``, ``liu-zhang`` with its stored slack matrices; with the
   guaranteed-cost border if a cost is claimed), rebuilt from
   ``A_v, B_v, X, M_j = K_j X`` and ``alpha``, has its largest eigenvalue at
   most ``-margin``.
3. :func:`check_membership_grid`: ``dV/dt <= -2 alpha V`` for the closed loop
   ``sum_v mu_v(z) (A_v - B_v sum_j h_j K_j)`` on a dense grid of the
   membership simplex: every scheduled premise's grade and the robust
   premises' grades on a grid (for many robust factors: their vertices, which
   is exact because for fixed scheduled grades the condition is affine in the
   robust weights).
4. :func:`check_ellipsoid_bounds`: ``e0^T P e0 <= 1`` for every declared
   initial error; ``c^T P^-1 c <= b^2`` for every region constraint;
   ``K_j P^-1 K_j^T <= mu^2`` (input) and the current bound.

5. :func:`check_pole_region` (a certificate that claims a pole region):
   the sector LMIs of the minimum damping ratio ``zeta`` and the disk LMIs
   of the radius ``omega_max`` (Chilali & Gahinet 1996) under the
   condition set, rebuilt from ``A_v, B_v, X, M_j``; and the eigenvalues of
   the closed loop: every vertex pair ``A_v - B_v K_j`` and the frozen
   closed loops on the membership grid, with the smallest damping ratio
   and the largest modulus found.

Claims 2-5 mean nothing without claim 1: on a ``P`` that is not positive
definite their functions raise :class:`~fjr_opt.errors.CertificateError`, and
:func:`check_certificate` reports the failure of claim 1 alone.

Saturation-aware certificates (``saturation = {"method": "hu-lin", "H": ...}``,
Hu, Lin & Chen 2002): the drive's clip at levels ``>= mu`` on both sides of
``V* + d`` puts the applied feedback between ``-sum h K e`` and ``-sum h H e``
whenever ``|sum h H e| <= mu`` (see :mod:`fjr_opt.synthesis`). Then item 2 is
checked for both branches (``K`` and ``H`` in place of ``K``), item 3 for
``K_eff = lam sum h K + (1 - lam) sum h H`` with ``lam`` on a grid of
``[0, 1]``, and item 4 bounds ``H_j P^-1 H_j^T <= mu^2`` instead of the ``K``
rows (which may saturate) and the current for both the ``K`` and ``H`` rows.

It runs on a :class:`Certificate` or on a gain file's document (as read by
:func:`fjr_opt.gainfile.read_gainfile`), so verification can call it on what
the lab loads.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .errors import CertificateError

__all__ = ["Certificate", "CertificateReport", "ClaimReport", "check_certificate", "check_lyapunov",
           "check_conditions", "check_membership_grid", "check_ellipsoid_bounds", "check_pole_region",
           "POLE_SUMMARY", "damping_ratios", "certificate_from_document", "check_document", "check_reference_budget"]

#: Robust factors that are TS premises (gridded); the others are uncertain
#: coefficients, checked at their corners.
_ROBUST_PREMISES = ("gravity", "spring", "friction")


@dataclass(frozen=True, eq=False)
class Certificate:
    """The numbers a PDC certificate consists of (design coordinates, SI units).

    Attributes
    ----------
    P : ndarray (n, n)
    K : ndarray (r, n)
        Gains of the scheduled rules, ``u = -sum_j h_j K_j e``.
    decay_rate : float
    conditions : str
    margin : float
        Certified margin: every LMI ``<= -margin I`` in scaled coordinates.
    A, B : ndarray (N, n, n), (N, n, 1)
    vertices : tuple of dict
        Full labels of each vertex (scheduled premises, robust premises,
        uncertain coefficients).
    rules : tuple of dict
        Scheduled vertex of each gain.
    scaling : ndarray (n,)
        ``e = diag(scaling) e_s``; the LMIs are stated for ``e_s``.
    slack : list or None
        ``liu-zhang`` slack matrices per robust group: ``slack[k][i][j]``
        (``i <= j``, scaled coordinates).
    cost : dict or None
        ``{"q": [...], "r": float, "gamma": float}``.
    initial_errors : ndarray (E, n)
    input_bound : float or None
        ``mu``: ``|sum_j h_j K_j e| <= mu`` on the ellipsoid.
    current_bound : dict or None
        ``{"K_b": [...], "R": float, "budget": float}``:
        ``|(K_j + K_b e_4^T) e| / R <= budget``.
    region : tuple of dict
        ``{"name", "c", "bound"}``: ``|c^T e| <= bound`` on the ellipsoid.
    saturation : dict or None
        The saturation-aware certificate (``{"method": "hu-lin", "H", ...}``).
    pole_region : dict or None
        ``{"damping": zeta or None, "disk": omega_max or None, "slack":
        {"sector": ..., "disk": ...} or None}``: every frozen closed loop of
        the unclipped law has its poles in the sector of damping ``>= zeta``
        and the disk ``|s| < omega_max``; ``slack`` holds the ``liu-zhang``
        slack matrices per robust group (as ``slack``).
    """

    P: np.ndarray
    K: np.ndarray
    decay_rate: float
    conditions: str
    margin: float
    A: np.ndarray
    B: np.ndarray
    vertices: tuple
    rules: tuple
    scaling: np.ndarray
    slack: list | None = None
    cost: Mapping | None = None
    initial_errors: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    input_bound: float | None = None
    current_bound: Mapping | None = None
    region: tuple = ()
    saturation: Mapping | None = None
    pole_region: Mapping | None = None

    def to_dict(self) -> dict:
        """The gain file's ``certificate`` entry (``K`` lives in its ``rules``)."""
        return {
            "P": np.asarray(self.P).tolist(),
            "decay_rate": float(self.decay_rate),
            "conditions": self.conditions,
            "margin": float(self.margin),
            "A": np.asarray(self.A).tolist(),
            "B": np.asarray(self.B).tolist(),
            "vertices": [dict(v) for v in self.vertices],
            "scaling": np.asarray(self.scaling).tolist(),
            "slack": self.slack,
            "cost": None if self.cost is None else dict(self.cost),
            "initial_errors": np.asarray(self.initial_errors).tolist(),
            "input_bound": None if self.input_bound is None else float(self.input_bound),
            "current_bound": None if self.current_bound is None else dict(self.current_bound),
            "region_constraints": [dict(r) for r in self.region],
            **({} if self.saturation is None else {"saturation": dict(self.saturation)}),
            **({} if self.pole_region is None else {"pole_region": dict(self.pole_region)}),
        }


def certificate_from_document(doc: Mapping) -> Certificate:
    """The :class:`Certificate` of a gain file's document (``rules`` + ``certificate``).

    Every entry :meth:`Certificate.to_dict` writes is read (``saturation``
    and ``pole_region`` only where the certificate has them).
    """
    c = doc["certificate"]
    rules = tuple(dict(r["vertex"]) for r in doc["rules"])
    K = np.array([r["K"] for r in doc["rules"]], dtype=float)
    return Certificate(
        P=np.array(c["P"], dtype=float), K=K, decay_rate=float(c["decay_rate"]),
        conditions=c["conditions"], margin=float(c["margin"]),
        A=np.array(c["A"], dtype=float), B=np.array(c["B"], dtype=float),
        vertices=tuple(dict(v) for v in c["vertices"]), rules=rules,
        scaling=np.array(c["scaling"], dtype=float),
        slack=c["slack"], cost=c["cost"],
        initial_errors=np.array(c["initial_errors"], dtype=float).reshape(-1, K.shape[1]),
        input_bound=c["input_bound"], current_bound=c["current_bound"],
        region=tuple(c["region_constraints"]), saturation=c.get("saturation"),
        pole_region=c.get("pole_region"),
    )


@dataclass(frozen=True)
class CertificateReport:
    """Result of :func:`check_certificate`.

    Attributes
    ----------
    ok : bool
    failures : tuple of str
        What failed, with the numbers.
    max_eigs : dict
        Largest eigenvalue of every LMI of the condition set (must be
        ``<= -margin``), ``"P"``: smallest eigenvalue of ``P`` (scaled).
    grid_max : float
        Largest eigenvalue of ``He(A_cl X) + 2 alpha X`` over the grid (<= 0).
    grid_points : int
    bounds : dict
        Worst ratios of the ellipsoid bounds (each must be <= 1).
    time : float
    pole_region : dict
        What :func:`check_pole_region` found (empty without a pole region):
        the smallest damping ratios and largest moduli of the closed-loop
        eigenvalues, and the largest eigenvalue of its LMIs.
    """

    ok: bool
    failures: tuple[str, ...]
    max_eigs: Mapping[str, float]
    grid_max: float
    grid_points: int
    bounds: Mapping[str, float]
    time: float
    pole_region: Mapping[str, float] = field(default_factory=dict)

    def min_eigs_list(self) -> list:
        return [{"lmi": k, "max_eig": float(v)} for k, v in self.max_eigs.items()]


@dataclass(frozen=True)
class ClaimReport:
    """What the check of one claim of a certificate found.

    Attributes
    ----------
    failures : tuple of str
        What failed, with the numbers.
    values : dict
        The numbers the claim rests on: the smallest eigenvalues of ``P`` and
        ``X`` (:func:`check_lyapunov`), the largest eigenvalue of every LMI
        (:func:`check_conditions`), ``"grid_max"`` (:func:`check_membership_grid`),
        the worst ratio of every bound (:func:`check_ellipsoid_bounds`).
    points : int
        Grid points checked (:func:`check_membership_grid`; 0 for the others).
    """

    failures: tuple[str, ...]
    values: Mapping[str, float]
    points: int = 0

    @property
    def ok(self) -> bool:
        return not self.failures


def _structure(cert: Certificate):
    A = np.asarray(cert.A, dtype=float)
    B = np.asarray(cert.B, dtype=float)
    K = np.asarray(cert.K, dtype=float)
    P = np.asarray(cert.P, dtype=float)
    n = P.shape[0]
    if P.shape != (n, n) or A.ndim != 3 or A.shape[1:] != (n, n) or B.shape[:2] != (A.shape[0], n):
        raise CertificateError(f"certificate: inconsistent shapes P {P.shape}, A {A.shape}, B {B.shape}")
    if K.ndim != 2 or K.shape[1] != n or K.shape[0] != len(cert.rules):
        raise CertificateError(f"certificate: {K.shape[0]} gains for {len(cert.rules)} rules of {n} states")
    if len(cert.vertices) != A.shape[0]:
        raise CertificateError(f"certificate: {len(cert.vertices)} vertex labels for {A.shape[0]} vertex matrices")
    sched = list(cert.rules[0].keys()) if cert.rules else []
    rkey = {tuple(r[s] for s in sched): i for i, r in enumerate(cert.rules)}
    if len(rkey) != len(cert.rules):
        raise CertificateError("certificate: duplicate rules")
    robust = [k for k in cert.vertices[0].keys() if k not in sched]
    groups: dict = {}
    rule_of, group_of = [], []
    for v, vx in enumerate(cert.vertices):
        if set(vx) != set(sched) | set(robust):
            raise CertificateError(f"certificate: vertex {v} has labels {sorted(vx)}")
        key = tuple(vx[s] for s in sched)
        if key not in rkey:
            raise CertificateError(f"certificate: vertex {v} ({vx}) matches no rule")
        gk = tuple(vx[s] for s in robust)
        groups.setdefault(gk, len(groups))
        rule_of.append(rkey[key])
        group_of.append(groups[gk])
    table = {}
    for v, (i, k) in enumerate(zip(rule_of, group_of)):
        if (i, k) in table:
            raise CertificateError(f"certificate: rule {i + 1} appears twice in a robust combination")
        table[(i, k)] = v
    if len(table) != len(cert.rules) * len(groups):
        raise CertificateError("certificate: the vertex set is not the product of rules and robust combinations")
    return A, B, K, P, sched, robust, list(groups), table


def _factor_labels(vertices, names):
    out = {}
    for name in names:
        labs = []
        for vx in vertices:
            if vx[name] not in labs:
                labs.append(vx[name])
        out[name] = sorted(labs)  # "max" < "min"
    return out


def _grade_grid(labels: Sequence[str], grid: int) -> np.ndarray:
    """Grades (points, labels) of one factor: the ``max`` grade runs over [0, 1]."""
    if len(labels) == 1:
        return np.ones((1, 1))
    t = np.linspace(0.0, 1.0, grid)
    g = {"max": t, "min": 1.0 - t}
    return np.stack([g[lab] for lab in labels], axis=1)


def _product_weights(vertices, names, grid, corners_only=frozenset()):
    """Weights (points, combos) over the product of factors, and the combo keys."""
    labs = _factor_labels(vertices, names)
    grids = [_grade_grid(labs[nm], 2 if nm in corners_only else grid) for nm in names]
    combos = list(itertools.product(*[labs[nm] for nm in names]))
    if not names:
        return np.ones((1, 1)), [()]
    pts = list(itertools.product(*[range(g.shape[0]) for g in grids]))
    W = np.ones((len(pts), len(combos)))
    for c, combo in enumerate(combos):
        for f, lab in enumerate(combo):
            col = labs[names[f]].index(lab)
            idx = np.array([pt[f] for pt in pts])
            W[:, c] *= grids[f][idx, col]
    return W, combos


def _eigmax(M: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(0.5 * (M + M.T))[-1])


@dataclass(frozen=True, eq=False)
class _Scaled:
    """A certificate's numbers, with the LMIs' scaled coordinates ``e = diag(s) e_s``."""

    cert: Certificate
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    P: np.ndarray
    sched: list
    robust: list
    groups: list
    table: dict
    s: np.ndarray
    Ps: np.ndarray
    Xs: np.ndarray | None       # None when P is not positive definite
    At: np.ndarray
    Bt: np.ndarray
    Kt: np.ndarray


def _scaled(cert) -> _Scaled:
    """Read (a document), check the structure, scale: what every claim starts from."""
    if isinstance(cert, _Scaled):
        return cert
    if not isinstance(cert, Certificate):
        try:
            cert = certificate_from_document(cert)
        except (KeyError, TypeError, ValueError) as exc:
            raise CertificateError(f"certificate: cannot read it ({exc})") from None
    A, B, K, P, sched, robust, groups, table = _structure(cert)
    s = np.asarray(cert.scaling, dtype=float)
    Ps = P * np.outer(s, s)
    Ps = 0.5 * (Ps + Ps.T)
    Xs = None
    if np.linalg.eigvalsh(Ps)[0] > 0:
        Xs = np.linalg.inv(Ps)
        Xs = 0.5 * (Xs + Xs.T)
    return _Scaled(cert, A, B, K, P, sched, robust, groups, table, s, Ps, Xs,
                   At=A * (1.0 / s)[None, :, None] * s[None, None, :], Bt=B * (1.0 / s)[None, :, None],
                   Kt=K * s[None, :])


def _x(sc: _Scaled) -> np.ndarray:
    """``X = P^-1`` (scaled); claims 2-4 need ``P > 0`` (claim 1)."""
    if sc.Xs is None:
        raise CertificateError("certificate: P is not positive definite, so no other claim can hold "
                               "(check_lyapunov)")
    return sc.Xs


def _saturation_gains(sc: _Scaled) -> np.ndarray | None:
    """The auxiliary gains ``H`` of a saturation-aware certificate (None without one)."""
    sat = sc.cert.saturation
    if sat is None:
        return None
    if not isinstance(sat, Mapping) or sat.get("method") != "hu-lin":
        raise CertificateError(f"certificate: unknown saturation certificate {sat!r}")
    missing = [k for k in ("H", "branches", "level", "slack") if k not in sat]
    if missing:
        raise CertificateError(f"certificate: the saturation certificate has no {', '.join(missing)}")
    H = np.asarray(sat["H"], dtype=float)
    if H.shape != sc.K.shape:
        raise CertificateError(f"certificate: saturation H has shape {H.shape}, expected {sc.K.shape}")
    if list(sat["branches"] or []) != ["K", "H"]:
        raise CertificateError(f"certificate: saturation branches must be ['K', 'H'], got {sat['branches']!r}")
    if sc.cert.input_bound is None:
        raise CertificateError("certificate: a saturation certificate needs the input bound mu (|H e| <= mu)")
    return H


def check_lyapunov(cert) -> ClaimReport:
    """Claim 1: ``P = P^T > 0`` and ``X = P^-1 >= margin I`` (scaled coordinates).

    Parameters
    ----------
    cert : Certificate or mapping
        A certificate, or a gain file's document.

    Returns
    -------
    ClaimReport
        ``values``: ``"P (min eig, scaled)"`` and, if ``P > 0``, ``"X>0 (min eig)"``.
    """
    sc = _scaled(cert)
    P = sc.P
    failures: list[str] = []
    eigs: dict[str, float] = {}
    if not np.allclose(P, P.T, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(P)))):
        failures.append("P is not symmetric")
    lam = float(np.linalg.eigvalsh(sc.Ps)[0])
    eigs["P (min eig, scaled)"] = lam
    if sc.Xs is None:
        failures.append(f"P is not positive definite (smallest eigenvalue {lam:.3g})")
        return ClaimReport(tuple(failures), eigs)
    eps = float(sc.cert.margin)
    lx = float(np.linalg.eigvalsh(sc.Xs)[0])
    eigs["X>0 (min eig)"] = lx
    if lx < eps * (1 - 1e-6):
        failures.append(f"X = P^-1 >= {eps:.3g} I fails (smallest eigenvalue {lx:.3g})")
    return ClaimReport(tuple(failures), eigs)


def _relaxation(U: Mapping, r: int, cond: str, slack, sfx: str, label: str, failures: list) -> list:
    """``(name, matrix)`` of every LMI of a condition set over the blocks ``U[i, j]``.

    ``wtg``: ``U_ii``, ``U_ij + U_ji`` (``i < j``); ``tuan``: ``U_ii``,
    ``2/(r-1) U_ii + U_ij + U_ji`` (``i != j``); ``liu-zhang``:
    ``U_ii - Q_ii``, ``U_ij + U_ji - He(Q_ij)`` and ``[Q] < 0`` of the
    stored slacks ``slack[i][j]`` (``i <= j``). A non-symmetric ``Q_11`` is
    appended to ``failures``. ``label`` names the blocks (``"Y"``; the
    slacks are ``Q`` for it, else ``Q`` + label).
    """
    Y = label
    q = "Q" if label == "Y" else "Q" + label
    checks = []
    if cond == "wtg" or r == 1:
        for i in range(r):
            checks.append((f"{Y}{i+1}{i+1}<0{sfx}", U[i, i]))
            for j in range(i + 1, r):
                checks.append((f"{Y}{i+1}{j+1}+{Y}{j+1}{i+1}<0{sfx}", U[i, j] + U[j, i]))
    elif cond == "tuan":
        c2 = 2.0 / (r - 1)
        for i in range(r):
            checks.append((f"{Y}{i+1}{i+1}<0{sfx}", U[i, i]))
            for j in range(r):
                if i != j:
                    checks.append((f"{c2:.3g}{Y}{i+1}{i+1}+{Y}{i+1}{j+1}+{Y}{j+1}{i+1}<0{sfx}",
                                   c2 * U[i, i] + U[i, j] + U[j, i]))
    else:
        if slack is None:
            raise CertificateError(f"certificate: liu-zhang needs its slack matrices ({label} blocks)")
        try:
            Q = {(i, j): np.asarray(slack[i][j], dtype=float) for i in range(r) for j in range(i, r)}
        except (IndexError, KeyError, TypeError, ValueError) as exc:
            raise CertificateError(f"certificate: malformed liu-zhang slack matrices ({label} blocks): {exc}") from None
        size = U[0, 0].shape
        if any(m.shape != size for m in Q.values()):
            raise CertificateError(f"certificate: liu-zhang slack matrices ({label} blocks) must be {size}")
        for i in range(r):
            checks.append((f"{Y}{i+1}{i+1}<{q}{i+1}{i+1}{sfx}", U[i, i] - Q[i, i]))
            for j in range(i + 1, r):
                checks.append((f"{Y}{i+1}{j+1}+{Y}{j+1}{i+1}<He({q}{i+1}{j+1}){sfx}",
                               U[i, j] + U[j, i] - Q[i, j] - Q[i, j].T))
        big = np.block([[Q[i, j] if i <= j else Q[j, i].T for j in range(r)] for i in range(r)])
        if not np.allclose(Q[0, 0], Q[0, 0].T, atol=1e-12 * max(1.0, np.max(np.abs(Q[0, 0])))):
            failures.append(f"slack {q}11 is not symmetric{sfx}")
        checks.append((f"[{q}]<0{sfx}", big))
    return checks


def check_conditions(cert) -> ClaimReport:
    """Claim 2: every LMI of the condition set has its largest eigenvalue at most ``-margin``.

    ``Upsilon_ij = He(A_v X - B_v M_j) + 2 alpha X`` (``v`` the vertex of rule
    ``i`` in each robust combination, ``M_j = K_j X``), with the
    guaranteed-cost border if a cost is claimed; ``wtg``: ``Upsilon_ii``,
    ``Upsilon_ij + Upsilon_ji`` (``i < j``); ``tuan``: ``Upsilon_ii``,
    ``2/(r-1) Upsilon_ii + Upsilon_ij + Upsilon_ji`` (``i != j``);
    ``liu-zhang``: ``Upsilon_ii - Q_ii``, ``Upsilon_ij + Upsilon_ji - He(Q_ij)``
    and the block matrix ``[Q] < 0`` of the stored slacks. A saturation-aware
    certificate: both branches, ``K`` and ``H`` in place of ``K``.

    Parameters
    ----------
    cert : Certificate or mapping

    Returns
    -------
    ClaimReport
        ``values``: the largest eigenvalue of every LMI, by name.

    Raises
    ------
    CertificateError
        ``P`` is not positive definite, an unknown condition set, missing
        slack matrices, a malformed saturation certificate.
    """
    sc = _scaled(cert)
    c = sc.cert
    Xs = _x(sc)
    n, r, s = sc.P.shape[0], sc.K.shape[0], sc.s
    alpha = float(c.decay_rate)
    eps = float(c.margin)
    failures: list[str] = []
    eigs: dict[str, float] = {}
    H = _saturation_gains(sc)
    branches = [("K", sc.Kt @ Xs, c.slack)]
    if H is not None:
        branches.append(("H", (H * s[None, :]) @ Xs, c.saturation["slack"]))
    cost = c.cost
    if cost is not None:
        q = np.asarray(cost["q"], dtype=float) * s ** 2
        qidx = [i for i in range(n) if q[i] > 0]
        qh = np.zeros((n, len(qidx)))
        for col, i in enumerate(qidx):
            qh[i, col] = np.sqrt(q[i])
        gam = float(cost["gamma"])
        rr = float(cost["r"])
        if not gam > 0:
            failures.append(f"cost bound gamma = {gam} is not positive")

    def ups(i, j, k, Mb):
        v = sc.table[(i, k)]
        Z = sc.At[v] @ Xs - sc.Bt[v] @ Mb[j:j + 1]
        core = Z + Z.T + 2 * alpha * Xs
        if cost is None:
            return core
        nq = qh.shape[1]
        RM = np.sqrt(rr) * Mb[j:j + 1]
        top = np.hstack([core, Xs @ qh, RM.T])
        mid = np.hstack([(Xs @ qh).T, -gam * np.eye(nq), np.zeros((nq, 1))])
        bot = np.hstack([RM, np.zeros((1, nq)), -gam * np.ones((1, 1))])
        return np.vstack([top, mid, bot])

    cond = c.conditions
    if cond not in ("wtg", "tuan", "liu-zhang"):
        raise CertificateError(f"certificate: unknown condition set {cond!r}")
    for (k, gkey), (bname, Mb, bslack) in itertools.product(enumerate(sc.groups), branches):
        tag = ", ".join(f"{nm}={lab}" for nm, lab in zip(sc.robust, gkey))
        if bname == "H":
            tag = "H-branch" + (f", {tag}" if tag else "")
        sfx = f" [{tag}]" if tag else ""
        U = {(i, j): ups(i, j, k, Mb) for i in range(r) for j in range(r)}
        if cond == "liu-zhang" and r > 1 and (bslack is None or len(bslack) != len(sc.groups)):
            raise CertificateError("certificate: liu-zhang needs its slack matrices for every robust "
                                   f"combination ({bname} branch)")
        checks = _relaxation(U, r, cond, bslack[k] if cond == "liu-zhang" and r > 1 else None, sfx, "Y",
                             failures)
        for name, Mx in checks:
            e = _eigmax(Mx)
            eigs[name] = e
            if e > -eps:
                failures.append(f"LMI {name}: largest eigenvalue {e:.3g} > -{eps:.3g}")
    return ClaimReport(tuple(failures), eigs)


def _grid_weights(sc: _Scaled, grid: int, max_grid_points: int):
    """The membership grid of claims 3 and 5.

    Returns ``Hw`` (points, rules): scheduled rule weights; ``Wg`` (points,
    groups): robust weights (robust premises on the grid, uncertain
    coefficients at their corners; above ``max_grid_points`` every robust
    factor at its vertices); ``Av``, ``Bv`` (rules, groups, ...): the scaled
    vertex matrices by rule and robust combination.
    """
    c = sc.cert
    n, r = sc.P.shape[0], sc.K.shape[0]
    groups = sc.groups
    Ws, scombos = _product_weights(c.vertices, sc.sched, grid)
    prem_names = [nm for nm in sc.robust if nm in _ROBUST_PREMISES]
    n_corner = len(groups)
    for nm in prem_names:
        n_corner //= max(1, len(_factor_labels(c.vertices, [nm])[nm]))
    if Ws.shape[0] * grid ** len(prem_names) * n_corner <= max_grid_points:
        Wr, rcombos = _product_weights(c.vertices, sc.robust, grid, corners_only=set(sc.robust) - set(prem_names))
    else:
        Wr, rcombos = np.eye(len(groups)), list(groups)
    rk = {tuple(rule[nm] for nm in sc.sched): i for i, rule in enumerate(c.rules)}
    Hw = np.zeros((Ws.shape[0], r))
    for col, combo in enumerate(scombos):
        Hw[:, rk[tuple(combo)]] += Ws[:, col]
    gkey_index = {g: k for k, g in enumerate(groups)}
    Wg = np.zeros((Wr.shape[0], len(groups)))
    for col, combo in enumerate(rcombos):
        Wg[:, gkey_index[tuple(combo)]] += Wr[:, col]
    Av = np.zeros((r, len(groups), n, n))
    Bv = np.zeros((r, len(groups), n, sc.B.shape[2]))
    for (i, k), v in sc.table.items():
        Av[i, k], Bv[i, k] = sc.At[v], sc.Bt[v]
    return Hw, Wg, Av, Bv


def check_membership_grid(cert, *, grid: int = 21, tol: float = 1e-9,
                          max_grid_points: int = 100_000) -> ClaimReport:
    """Claim 3: ``dV/dt <= -2 alpha V`` for the closed loop on a grid of the membership simplex.

    ``He(A_cl X) + 2 alpha X <= 0`` for ``A_cl = sum_v mu_v (A_v - B_v K_eff)``,
    ``K_eff = sum_j h_j K_j`` (saturation-aware: ``lam sum h K + (1 - lam) sum h H``
    with ``lam`` on a grid of ``[0, 1]``), every scheduled grade on a grid,
    robust premises on the grid and uncertain coefficients at their corners.

    Parameters
    ----------
    cert : Certificate or mapping
    grid : int
        Grid points per membership grade.
    tol : float
        Relative tolerance (of ``max |X|``) on the largest eigenvalue.
    max_grid_points : int
        Above this many points every robust factor is taken at its vertices
        only (exact: for fixed scheduled grades the condition is affine in the
        robust weights).

    Returns
    -------
    ClaimReport
        ``values["grid_max"]``: the largest eigenvalue over the grid;
        ``points``: how many were checked.
    """
    sc = _scaled(cert)
    c = sc.cert
    Xs = _x(sc)
    H = _saturation_gains(sc)
    alpha = float(c.decay_rate)
    Hw, Wg, Av, Bv = _grid_weights(sc, grid, max_grid_points)
    worst = -np.inf
    npts = 0
    # saturation: the applied gain is lam K + (1 - lam) H, lam on a grid of [0, 1]
    lams = np.linspace(0.0, 1.0, max(2, grid)) if H is not None else np.ones(1)
    Ht = H * sc.s[None, :] if H is not None else np.zeros_like(sc.Kt)
    chunk = max(1, 20000 // max(1, Wg.shape[0]))
    for start in range(0, Hw.shape[0], chunk):
        h = Hw[start:start + chunk]
        mu = h[:, None, :, None] * Wg[None, :, None, :]          # (a, b, r, G)
        Acl0 = np.einsum("abik,ikmn->abmn", mu, Av)
        Bcl = np.einsum("abik,ikmq->abmq", mu, Bv)
        Kh = np.einsum("ai,iq->aq", h, sc.Kt)                    # (a, n)
        Hh = np.einsum("ai,iq->aq", h, Ht)
        for lam in lams:
            Keff = lam * Kh + (1.0 - lam) * Hh
            Acl = Acl0 - Bcl @ Keff[:, None, None, :]
            Z = Acl @ Xs
            Lm = Z + np.swapaxes(Z, -1, -2) + 2 * alpha * Xs
            ev = np.linalg.eigvalsh(Lm)[..., -1]
            worst = max(worst, float(ev.max()))
            npts += ev.size
    failures = []
    if worst > tol * float(np.max(np.abs(Xs))):
        failures.append(f"closed loop on the membership grid: He(A_cl X) + 2 alpha X has eigenvalue "
                        f"{worst:.3g} > 0 (dV/dt <= -2 alpha V fails)")
    return ClaimReport(tuple(failures), {"grid_max": worst}, npts)


def check_ellipsoid_bounds(cert, *, tol: float = 1e-9) -> ClaimReport:
    """Claim 4: the ellipsoid ``e^T P e <= 1`` holds the initial errors and keeps the bounds.

    ``e0^T P e0 <= 1`` for every declared initial error; ``sqrt(c^T P^-1 c) <= b``
    for every region constraint; ``sqrt(K_j P^-1 K_j^T) <= mu`` (input; the
    ``H`` rows of a saturation-aware certificate, whose level must be ``mu``)
    and ``sqrt(w P^-1 w^T) / R <= budget`` with ``w = K_j + K_b e_4^T`` for
    every ``K_b`` (current; the ``K`` and the ``H`` rows).

    Parameters
    ----------
    cert : Certificate or mapping
    tol : float
        Relative tolerance on every bound.

    Returns
    -------
    ClaimReport
        ``values``: the ratio of every bound (each must be <= 1).
    """
    sc = _scaled(cert)
    c = sc.cert
    _x(sc)
    H = _saturation_gains(sc)
    P, K = sc.P, sc.K
    n, r = P.shape[0], K.shape[0]
    failures: list[str] = []
    bounds: dict[str, float] = {}
    Pinv = np.linalg.inv(0.5 * (P + P.T))
    for k, e0 in enumerate(np.asarray(c.initial_errors, dtype=float).reshape(-1, n)):
        val = float(e0 @ P @ e0)
        bounds[f"e0[{k+1}]^T P e0[{k+1}]"] = val
        if val > 1 + tol:
            failures.append(f"initial error {k+1} lies outside the ellipsoid (e0^T P e0 = {val:.6g} > 1)")
    for reg in c.region:
        cv = np.asarray(reg["c"], dtype=float)
        b = float(reg["bound"])
        val = float(np.sqrt(max(cv @ Pinv @ cv, 0.0)))
        bounds[f"region: {reg['name']}"] = val / b
        if val > b * (1 + tol):
            failures.append(f"ellipsoid leaves the region ({reg['name']}): reaches {val:.6g} > {b:.6g}")
    if c.input_bound is not None:
        mu_b = float(c.input_bound)
        # with saturation the K rows may saturate: the bound is on the auxiliary H rows
        bl, rows = ("H", H) if H is not None else ("K", K)
        if H is not None and abs(float(c.saturation["level"]) - mu_b) > 1e-12 * max(1.0, mu_b):
            failures.append(f"saturation level {c.saturation['level']} differs from the input bound {mu_b:.6g} V")
        for j in range(r):
            val = float(np.sqrt(max(rows[j] @ Pinv @ rows[j], 0.0)))
            bounds[f"|{bl}{j+1} e| / mu"] = val / mu_b
            if val > mu_b * (1 + tol):
                failures.append(f"input bound: |{bl}{j+1} e| reaches {val:.6g} V > {mu_b:.6g} V on the ellipsoid")
    if c.current_bound is not None:
        cb = c.current_bound
        for bl, rows in [("K", K)] + ([("H", H)] if H is not None else []):
            sfx = "" if bl == "K" else " H-branch"
            for j in range(r):
                for kb in cb["K_b"]:
                    w = rows[j].copy()
                    w[3] += float(kb)
                    val = float(np.sqrt(max(w @ Pinv @ w, 0.0))) / float(cb["R"])
                    bounds[f"|i_a - i*| rule {j+1} K_b={kb:.4g}{sfx} / budget"] = val / float(cb["budget"])
                    if val > float(cb["budget"]) * (1 + tol):
                        failures.append(f"current bound: rule {j+1}{sfx} reaches {val:.6g} A > "
                                        f"{float(cb['budget']):.6g} A")
    return ClaimReport(tuple(failures), bounds)


#: The numbers :func:`check_pole_region` finds from the eigenvalues (the gain file's ``check.pole_region``).
POLE_SUMMARY = ("min_damping_pairs_diagonal", "min_damping_pairs_cross", "min_damping_grid",
                "max_modulus_pairs_diagonal", "max_modulus_pairs_cross", "max_modulus_grid", "lmi_max_eig")


def damping_ratios(eigenvalues) -> np.ndarray:
    """Damping ratio ``-Re(s)/|s|`` of each eigenvalue ``s`` (0 at ``s = 0``, outside every open sector)."""
    s = np.asarray(eigenvalues)
    mod = np.abs(s)
    return np.where(mod > 0, -s.real / np.where(mod > 0, mod, 1.0), 0.0)


def _pole_region(sc: _Scaled):
    """``(zeta, radius, slack)`` of a certificate's pole region, checked; None without one."""
    pr = sc.cert.pole_region
    if pr is None:
        return None
    if not isinstance(pr, Mapping):
        raise CertificateError(f"certificate: the pole region must be an object, got {type(pr).__name__}")
    missing = [k for k in ("damping", "disk", "slack") if k not in pr]
    if missing:
        raise CertificateError(f"certificate: the pole region has no {', '.join(missing)}")
    zeta, radius = pr["damping"], pr["disk"]
    if zeta is not None and (isinstance(zeta, bool) or not isinstance(zeta, (int, float)) or not 0 < zeta < 1):
        raise CertificateError(f"certificate: pole region damping must lie in (0, 1), got {zeta!r}")
    if radius is not None and (isinstance(radius, bool) or not isinstance(radius, (int, float))
                               or not (np.isfinite(radius) and radius > 0)):
        raise CertificateError(f"certificate: pole region disk radius must be positive, got {radius!r}")
    if zeta is None and radius is None:
        raise CertificateError("certificate: a pole region needs a damping ratio or a disk radius")
    slack = pr["slack"]
    if slack is not None and not isinstance(slack, Mapping):
        raise CertificateError("certificate: pole region slack must be an object {sector, disk} or null")
    return (None if zeta is None else float(zeta)), (None if radius is None else float(radius)), (slack or {})


def check_pole_region(cert, *, grid: int = 21, eig_tol: float = 1e-6,
                      max_grid_points: int = 100_000) -> ClaimReport:
    """Claim 5: the closed loop's poles lie in the claimed region (damping ``>= zeta``, ``|s| < omega_max``).

    Two checks, both from the numbers alone:

    LMIs (what is certified)
        with ``Z_ij = A_v X - B_v M_j`` (``v`` the vertex of rule ``i`` in
        each robust combination, ``M_j = K_j X``, scaled coordinates), the
        sector block ``[[sin(t) He(Z), cos(t) (Z - Z^T)], [cos(t) (Z^T - Z),
        sin(t) He(Z)]]`` with ``t = arccos(zeta)`` and the disk block
        ``[[-r X, Z], [Z^T, -r X]]``, each under the certificate's condition
        set (``wtg``, ``tuan``, ``liu-zhang`` with the stored slacks), have
        their largest eigenvalue at most ``-margin``. The blocks are affine
        in ``Z``, so these pair conditions put the eigenvalues of every
        frozen closed loop ``sum_k w_k sum_ij h_i h_j (A_ik - B_ik K_j)``
        into the region, with one ``X`` for all.
    eigenvalues (a test of the LMIs' consequence)
        every vertex pair ``A_v - B_v K_j`` (design coordinates; ``j`` over
        the scheduled rules, ``v`` over every vertex) and the frozen closed
        loops on the membership grid of claim 3. The diagonal pairs (``j``
        the rule of ``v``) and the grid are frozen closed loops, so a damping
        ratio below ``zeta`` or a modulus above ``omega_max`` there fails
        the claim; the cross pairs (``j`` another rule) are not closed loops
        of any membership, and the condition sets constrain only their
        symmetric sums: they are reported, not judged. These eigenvalues
        are necessary for the claim, not sufficient; and the claim itself
        is about frozen memberships: for memberships that move along a
        trajectory, poles say nothing certain about overshoot (the decay
        rate of claims 2-3 is the time-domain statement).

    The region is claimed for the unclipped law (the ``K`` rows; the ``H``
    rows of a saturation-aware certificate are not constrained).

    Parameters
    ----------
    cert : Certificate or mapping
    grid : int
        Grid points per membership grade.
    eig_tol : float
        Absolute tolerance on the damping ratio and relative tolerance on
        the modulus of the eigenvalue checks.
    max_grid_points : int
        As for :func:`check_membership_grid` (robust factors then at their
        vertices: a sample of the frozen closed loops).

    Returns
    -------
    ClaimReport
        ``values``: the largest eigenvalue of every LMI by name, and the
        keys of :data:`POLE_SUMMARY` (``..._cross`` only with more than one
        rule); ``points``: grid points checked. Empty for a certificate
        without a pole region.
    """
    sc = _scaled(cert)
    pr = _pole_region(sc)
    if pr is None:
        return ClaimReport((), {})
    zeta, radius, slack = pr
    c = sc.cert
    Xs = _x(sc)
    r = sc.K.shape[0]
    eps = float(c.margin)
    cond = c.conditions
    if cond not in ("wtg", "tuan", "liu-zhang"):
        raise CertificateError(f"certificate: unknown condition set {cond!r}")
    lz = cond == "liu-zhang" and r > 1
    failures: list[str] = []
    values: dict[str, float] = {}
    Mk = sc.Kt @ Xs
    lmi_max = -np.inf
    parts = []
    if zeta is not None:
        sn, cs = float(np.sqrt(1.0 - zeta * zeta)), zeta

        def sector(Z):
            S = Z + Z.T
            D = Z - Z.T
            return np.block([[sn * S, cs * D], [-cs * D, sn * S]])

        parts.append(("sector", "Sec", sector, f"damping >= {zeta:.4g}"))
    if radius is not None:
        def disk(Z):
            return np.block([[-radius * Xs, Z], [Z.T, -radius * Xs]])

        parts.append(("disk", "Disk", disk, f"|s| < {radius:.4g} 1/s"))
    for key, label, block, what in parts:
        sl = slack.get(key) if lz else None
        if lz and (sl is None or len(sl) != len(sc.groups)):
            raise CertificateError(f"certificate: liu-zhang needs the pole region's {key} slack matrices for "
                                   "every robust combination")
        for k, gkey in enumerate(sc.groups):
            tag = ", ".join(f"{nm}={lab}" for nm, lab in zip(sc.robust, gkey))
            sfx = f" [{tag}]" if tag else ""
            U = {}
            for i in range(r):
                v = sc.table[(i, k)]
                for j in range(r):
                    U[i, j] = block(sc.At[v] @ Xs - sc.Bt[v] @ Mk[j:j + 1])
            for name, Mx in _relaxation(U, r, cond, sl[k] if lz else None, sfx, label, failures):
                e = _eigmax(Mx)
                values[name] = e
                lmi_max = max(lmi_max, e)
                if e > -eps:
                    failures.append(f"pole region ({what}): LMI {name}: largest eigenvalue {e:.3g} > -{eps:.3g}")
    values["lmi_max_eig"] = float(lmi_max)
    # eigenvalues of the vertex pairs (design coordinates)
    rule_of = {v: i for (i, k), v in sc.table.items()}
    zd, zx, md, mx = [], [], [], []
    for v in range(sc.A.shape[0]):
        for j in range(r):
            ev = np.linalg.eigvals(sc.A[v] - sc.B[v] @ sc.K[j:j + 1])
            (zd if j == rule_of[v] else zx).append(float(damping_ratios(ev).min()))
            (md if j == rule_of[v] else mx).append(float(np.abs(ev).max()))
    values["min_damping_pairs_diagonal"] = min(zd)
    values["max_modulus_pairs_diagonal"] = max(md)
    if zx:
        values["min_damping_pairs_cross"] = min(zx)
        values["max_modulus_pairs_cross"] = max(mx)
    # the frozen closed loops on the membership grid (scaled: the same eigenvalues)
    Hw, Wg, Av, Bv = _grid_weights(sc, grid, max_grid_points)
    zg, mg, npts = np.inf, 0.0, 0
    chunk = max(1, 20000 // max(1, Wg.shape[0]))
    for start in range(0, Hw.shape[0], chunk):
        h = Hw[start:start + chunk]
        mu = h[:, None, :, None] * Wg[None, :, None, :]
        Acl = (np.einsum("abik,ikmn->abmn", mu, Av)
               - np.einsum("abik,ikmq->abmq", mu, Bv) @ np.einsum("ai,iq->aq", h, sc.Kt)[:, None, None, :])
        ev = np.linalg.eigvals(Acl)
        zg = min(zg, float(damping_ratios(ev).min()))
        mg = max(mg, float(np.abs(ev).max()))
        npts += ev.shape[0] * ev.shape[1]
    values["min_damping_grid"] = zg
    values["max_modulus_grid"] = mg
    if zeta is not None:
        for key, where in (("min_damping_pairs_diagonal", "a vertex closed loop A_v - B_v K_i"),
                           ("min_damping_grid", "a frozen closed loop on the membership grid")):
            if values[key] < zeta - eig_tol:
                failures.append(f"pole region: {where} has damping ratio {values[key]:.4g} < {zeta:.4g}")
    if radius is not None:
        for key, where in (("max_modulus_pairs_diagonal", "a vertex closed loop A_v - B_v K_i"),
                           ("max_modulus_grid", "a frozen closed loop on the membership grid")):
            if values[key] > radius * (1 + eig_tol):
                failures.append(f"pole region: {where} has a pole of modulus {values[key]:.4g} > {radius:.4g} 1/s")
    return ClaimReport(tuple(failures), values, npts)


def check_certificate(cert, *, grid: int = 21, tol: float = 1e-9, raise_on_failure: bool = True,
                      max_grid_points: int = 100_000) -> CertificateReport:
    """Re-check a certificate from its numbers alone: the claims of the module docstring.

    :func:`check_lyapunov`, then (if ``P > 0``) :func:`check_conditions`,
    :func:`check_membership_grid`, :func:`check_ellipsoid_bounds` and
    :func:`check_pole_region` (which checks nothing for a certificate
    without a pole region).

    Parameters
    ----------
    cert : Certificate or mapping
        A certificate, or a gain file's document (``rules`` and ``certificate``).
    grid : int
        Grid points per membership grade (simplex grid of the memberships).
    tol : float
        Relative tolerance on the ellipsoid bounds and on the grid check.
    raise_on_failure : bool
        Raise :class:`~fjr_opt.errors.CertificateError` listing the failures.
    max_grid_points : int
        Robust premises are gridded, uncertain lumped coefficients taken at
        their corners; above this many points all robust factors are taken
        at their vertices only (exact: for fixed scheduled grades the
        condition is affine in the robust weights).

    Returns
    -------
    CertificateReport
    """
    t0 = time.perf_counter()
    sc = _scaled(cert)
    lyap = check_lyapunov(sc)
    if sc.Xs is None:  # P is not positive definite: no other claim can hold
        rep = CertificateReport(False, lyap.failures, dict(lyap.values), float("nan"), 0, {},
                                time.perf_counter() - t0)
        if raise_on_failure:
            raise CertificateError("certificate check failed: " + "; ".join(lyap.failures))
        return rep
    conditions = check_conditions(sc)
    on_grid = check_membership_grid(sc, grid=grid, tol=tol, max_grid_points=max_grid_points)
    bounds = check_ellipsoid_bounds(sc, tol=tol)
    poles = check_pole_region(sc, grid=grid, max_grid_points=max_grid_points)
    failures = lyap.failures + conditions.failures + on_grid.failures + bounds.failures + poles.failures
    pole_lmis = {k: v for k, v in poles.values.items() if k not in POLE_SUMMARY}
    summary = {k: v for k, v in poles.values.items() if k in POLE_SUMMARY}
    if summary:
        summary["grid_points"] = poles.points
    rep = CertificateReport(not failures, failures, {**lyap.values, **conditions.values, **pole_lmis},
                            on_grid.values["grid_max"], on_grid.points, dict(bounds.values),
                            time.perf_counter() - t0, summary)
    if failures and raise_on_failure:
        raise CertificateError(f"certificate check failed ({len(failures)} failure(s)): " + "; ".join(failures[:6]))
    return rep


def check_reference_budget(doc: Mapping, *, raise_on_failure: bool = True) -> ClaimReport:
    """Re-check a tracking law's claim that its feed-forward stays within budget on every move.

    The move tables are evaluated, with the durations the law computes
    (interpolated between the nodes and the payload range's two ends), on a
    grid of moves between two angles of the setpoint range that is denser
    than the one the synthesis sized them on (the synthesis evaluates it as well and slows the
    tables where it breaks the budget) (:func:`fjr_opt.reference.family_peaks`:
    25 start angles, 32 step sizes, both directions, 3 payloads, 240 time
    points, each friction set), through the same flatness inverse the law
    runs. The claim holds when ``|V_ff| <= v_budget`` and ``|i_ff| <= i_budget``
    everywhere on it: with the feedback clipped to ``mu = V_lim - v_budget``
    and the vibration signal to the headroom, the drive's clip then never acts.
    And, in a file that states ``kappa`` (``tracking.mismatch.torque_margin``:
    the weakest motor planned for), the current adds up: each band's
    certified feedback current plus the move tables' largest ``|i_ff|``
    (``i_peak``, found on their sizing grid) over ``kappa`` is within
    ``current_limit``. The denser grid's ``|i_ff|`` (``"i_ff max"``) may exceed
    the tables' peak by a little; it is held to ``i_budget`` only.

    Returns
    -------
    ClaimReport
        ``values``: ``"V_ff max"``, ``"i_ff max"``, ``"i_ff max, tables"``, ``"moves"``.
    """
    from .plant import PARAM_NAMES
    from .reference import MoveTable, family_peaks

    tr = doc["tracking"]
    p = np.array([float(tr["parameters"][n]) for n in PARAM_NAMES])
    frictions = {k: tuple(float(x) for x in v) for k, v in tr["frictions"].items()}
    tables = {k: tuple(MoveTable.from_dict(t) for t in v) for k, v in tr["move_tables"].items()}
    payload_range = tuple(float(v) for v in tr["payload_range"])
    v_budget, i_budget, mu = float(tr["v_budget"]), float(tr["i_budget"]), float(tr["feedback_budget"])
    lo, hi = (float(v) for v in doc["setpoints"])
    r = family_peaks(p, (lo, hi), frictions, tables, payload_range)
    failures = []
    if r["V"] > v_budget * (1 + 1e-9):
        name, m, st, dl = r["worst"]
        failures.append(f"reference budget: |V_ff| reaches {r['V']:.4g} V > {v_budget:.4g} V on the move "
                        f"from {np.degrees(st):.4g} deg by {np.degrees(dl):.4g} deg ({name}, payload {m:g} kg)")
    if r["i"] > i_budget * (1 + 1e-9):
        failures.append(f"reference budget: |i_ff| reaches {r['i']:.4g} A > {i_budget:.4g} A")
    if abs((float(doc["voltage_limit"]) - v_budget) - mu) > 1e-9 * float(doc["voltage_limit"]):
        failures.append(f"reference budget: the feed-forward's {v_budget:g} V and the feedback's "
                        f"{mu:g} V do not add up to the drive's {doc['voltage_limit']:g} V")
    # the current: the weakest motor planned for (torque constant kappa times the nominal) needs 1 / kappa
    # times the feed-forward's current, the tables' own peak; with each band's certified feedback current
    # that stays in the limit (a claim the files make since they state kappa)
    stated = tr.get("mismatch", {}).get("torque_margin")
    kappa, i_lim = float(stated if stated is not None else 1.0), float(doc["current_limit"])
    i_tab = max(t.i_peak for pair in tables.values() for t in pair)
    for k, band in enumerate(doc.get("bands", ()) if stated is not None else ()):
        cb = band.get("certificate", {}).get("current_bound")
        if cb is not None and float(cb["budget"]) + i_tab / kappa > i_lim * (1 + 1e-9):
            failures.append(f"reference budget: band {k + 1}'s feedback current {float(cb['budget']):.4g} A and "
                            f"the feed-forward's {i_tab:.4g} A / {kappa:.4g} exceed the limit {i_lim:g} A")
    rep = ClaimReport(tuple(failures), {"V_ff max": r["V"], "i_ff max": r["i"], "i_ff max, tables": i_tab,
                                        "moves": float(r["moves"])})
    if failures and raise_on_failure:
        raise CertificateError("certificate check failed: " + "; ".join(failures))
    return rep


def _with_failures(rep: CertificateReport, failures) -> CertificateReport:
    if not failures:
        return rep
    return CertificateReport(False, tuple(rep.failures) + tuple(failures), rep.max_eigs, rep.grid_max,
                             rep.grid_points, rep.bounds, rep.time)


def _band_claims(doc: Mapping, band: Mapping) -> list[str]:
    """A tracking band's stated figures against its certificate: E's extent on theta1, and the tube.

    The extent ``sqrt((P^-1)_11)`` (degrees) is what ``synthesize`` prints
    and the file states; the region constraints the certificate holds E in
    are the tube ``|e1| <= rho`` and ``|e3 - e1| <= rho`` of the law.
    """
    out = []
    cert = band["certificate"]
    P = np.asarray(cert["P"], dtype=float)
    try:
        ext = math.degrees(math.sqrt(np.linalg.inv(P)[0, 0]))
    except (np.linalg.LinAlgError, ValueError):
        return ["the certificate's P is singular"]
    said = float(band["extent_theta1_deg"])
    if not abs(said - ext) <= 1e-6 * max(1.0, ext):
        out.append(f"extent_theta1_deg says {said:.6g} deg, the certificate's P gives {ext:.6g} deg")
    rho = float(doc["tracking"]["tube"])
    bounds = [float(r["bound"]) for r in cert.get("region_constraints", ())]
    if len(bounds) != 2 or any(abs(b - rho) > 1e-12 * max(1.0, rho) for b in bounds):
        out.append(f"the ellipsoid's region constraints {bounds} are not the law's tube (two bounds of "
                   f"{rho:.6g} rad)")
    return out


def check_document(doc: Mapping, *, raise_on_failure: bool = True, **kw) -> tuple[CertificateReport, ...]:
    """Re-check every certificate of a gain document.

    A set-point document has one (:func:`check_certificate`); a tracking
    document one per payload band (each band's ``rules`` and
    ``certificate``), and the reference budget of its law
    (:func:`check_reference_budget`), whose failures are added to the first
    band's report.

    Returns
    -------
    tuple of CertificateReport
        One per certificate, in band order.
    """
    if doc.get("kind") != "tracking":
        return (check_certificate(doc, raise_on_failure=raise_on_failure, **kw),)
    reps = [check_certificate(band, raise_on_failure=False, **kw) for band in doc["bands"]]
    reps = [_with_failures(r, _band_claims(doc, band)) for r, band in zip(reps, doc["bands"])]
    budget = check_reference_budget(doc, raise_on_failure=False)
    if budget.failures:
        r0 = reps[0]
        reps[0] = CertificateReport(False, tuple(r0.failures) + tuple(budget.failures), r0.max_eigs, r0.grid_max,
                                    r0.grid_points, dict(r0.bounds, **{"reference V_ff / budget": budget.values[
                                        "V_ff max"]}), r0.time)
    failures = [f"band {b + 1}: {f}" for b, r in enumerate(reps) for f in r.failures]
    if failures and raise_on_failure:
        raise CertificateError(f"certificate check failed ({len(failures)} failure(s)): " + "; ".join(failures[:6]))
    return tuple(reps)
