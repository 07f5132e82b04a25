"""Synthetic lab logs with known parameters: for tests, studies and trying a fit.

The experiments of ``docs/logs.md`` on the simulated robot (the model file's
values with a chosen "truth" put in), as the columns of a log in SI units,
ready for :func:`fjr_opt.logs.write_log`:

* :func:`open_loop_log`: the full model under a given voltage (a staircase of
  plateaus for a friction sweep with the spring unhooked, a PRBS
  (:func:`prbs`) for a dynamics fit), simulated by
  :func:`~fjr_opt.identify.simulate_open_loop`;
* :func:`torque_deflection_log`: the link clamped, the gearbox turned slowly,
  the asymmetric spring (2.12) read by a load cell.

Without ``rng`` the values are exact; with it, the angles are read by
:func:`encoder` (the model file's resolution, ``noise`` counts of noise before
quantisation) and the current and torque get white noise. The random draws
are made in column order, so a seed gives the same log every time.
:func:`steady_speed` gives the exact steady speed of the gearbox alone.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
from scipy import optimize

from ..errors import SimulationError
from ..params import Params
from ..plant import PARAM_NAMES, PlantOptions, param_dict, param_vector, spring_torque
from .dynamics import simulate_open_loop

__all__ = ["encoder", "steady_speed", "prbs", "open_loop_log", "torque_deflection_log"]


def encoder(theta: np.ndarray, counts: float, *, noise: float = 0.0,
            rng: np.random.Generator | None = None) -> np.ndarray:
    """An incremental encoder's reading: angle plus noise, quantised to whole counts.

    Parameters
    ----------
    theta : ndarray
        True angle (rad).
    counts : float
        Counts per revolution.
    noise : float
        Standard deviation of the noise before quantisation, in counts.
    rng : numpy.random.Generator, optional
    """
    q = 2 * math.pi / counts
    th = np.asarray(theta, dtype=float)
    if noise > 0:
        th = th + (rng or np.random.default_rng()).normal(0.0, noise * q, th.shape)
    return np.round(th / q) * q


def steady_speed(p: np.ndarray, V: float, *, i_a: bool = False):
    """Steady gearbox speed (rad/s) of the gearbox alone at a constant voltage.

    Solves ``K_m i_max tanh(i/i_max) = F_Va w + U_Ca(w)``, ``i = (V - K_b w)/R``
    (smooth friction (2.8)); unique because the left side falls and the right
    side rises with ``w`` for the file's parameters. With ``i_a=True`` returns
    ``(w, i)``.
    """
    P = dict(zip(PARAM_NAMES, np.asarray(p, dtype=float)))

    def g(w):
        i = (V - P["K_b"] * w) / P["R"]
        return (P["K_m"] * P["i_max"] * math.tanh(i / P["i_max"]) - P["F_Va"] * w
                - P["beta"] * (math.tanh(P["C"] * w) + P["A"] * w / (1 + P["B"] * w * w)))

    wmax = abs(V) / P["K_b"] * 1.01 + 1e-9
    w = optimize.brentq(g, -wmax, wmax, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=500)
    return (w, (V - P["K_b"] * w) / P["R"]) if i_a else w


def prbs(samples: int, *, amplitude: float = 6.0, hold: tuple[int, int] = (10, 60),
         rng: np.random.Generator | None = None) -> np.ndarray:
    """A pseudo-random binary voltage ``+/- amplitude``, each level held 10 to 59 samples.

    Parameters
    ----------
    samples : int
        Length of the sequence.
    amplitude : float
        Voltage level (V).
    hold : (int, int)
        Each level is held for ``hold[0] <= n < hold[1]`` samples.
    rng : numpy.random.Generator, optional
    """
    rng = rng or np.random.default_rng()
    n = rng.integers(hold[0], hold[1], size=samples)
    return np.repeat(rng.choice([-float(amplitude), float(amplitude)], size=samples), n)[:samples]


def open_loop_log(params: Params, V: Sequence[float], dt: float, *,
                  truth: Mapping[str, float] | None = None, friction: str = "no_vibration",
                  payload: float | None = None, channels: Sequence[str] = ("theta1", "theta2"),
                  rng: np.random.Generator | None = None, noise: float = 0.5,
                  current_noise: float = 0.01, substeps: int | None = None,
                  opts: PlantOptions = PlantOptions()) -> dict[str, np.ndarray]:
    """The log of an open-loop experiment on the simulated robot.

    Parameters
    ----------
    params : Params
        The model file; ``truth`` replaces some of its values.
    V : sequence of float
        The voltage at each sample, held over the sample.
    dt : float
        Sample time (s).
    truth : mapping, optional
        ``{name: value}`` (:data:`~fjr_opt.plant.PARAM_NAMES`) of the simulated
        robot, e.g. ``{"a1": 0, "a3": 0, "a5": 0}`` for the spring unhooked.
    friction, payload
        Friction set and payload of the simulated robot.
    channels : sequence of {"theta1", "theta2", "i_a"}
        The measured columns, in this order.
    rng : numpy.random.Generator, optional
        Measure with encoders and noise (default: exact values).
    noise : float
        Encoder noise before quantisation (counts).
    current_noise : float
        Standard deviation of the current noise (A).
    substeps, opts
        RK4 steps per sample and plant structure (:func:`simulate_open_loop`).
        Default: 8, or more where the simulated robot's armature needs them
        (steps of at most a third of its ``L/R``, as the fit takes them).

    Returns
    -------
    dict of str to ndarray
        ``time, V`` and the channels, SI units.

    Raises
    ------
    SimulationError
        The simulation diverged (a non-finite state): too few ``substeps``.
    """
    V = np.asarray(V, dtype=float)
    p = param_vector(params, friction, payload, overrides=truth)
    if substeps is None:
        P = param_dict(p)
        tau_e = float(P["L"]) / float(P["R"])
        substeps = max(8, int(math.ceil(dt / (tau_e / 3)))) if tau_e > 0 else 8
    X = simulate_open_loop(p, V, dt, substeps=substeps, opts=opts)
    if not np.all(np.isfinite(X)):
        raise SimulationError(f"the synthetic log's simulation diverged with {substeps} RK4 steps per sample "
                              f"of {dt:g} s; give more substeps")
    counts = params.controller.encoder_counts.nominal
    cols = {"time": np.arange(len(V)) * dt, "V": V}
    index = {"theta1": 0, "theta2": 2, "i_a": 4}
    for c in channels:
        x = X[:, index[c]]
        if rng is None:
            cols[c] = x
        elif c == "i_a":
            cols[c] = x + rng.normal(0.0, current_noise, len(x))
        else:
            cols[c] = encoder(x, counts, noise=noise, rng=rng)
    return cols


def torque_deflection_log(params: Params, *, truth: Mapping[str, float] | None = None,
                          duration: float = 60.0, dt: float = 0.02,
                          amplitude: float = math.radians(30.0),
                          rng: np.random.Generator | None = None, noise: float = 0.5,
                          torque_noise: float = 0.005) -> dict[str, np.ndarray]:
    """The log of a spring experiment: link clamped, gearbox turned slowly, load cell.

    The gearbox angle is ``amplitude sin(4 pi t / duration)`` (two periods),
    the torque that of the asymmetric spring (2.12) with the model file's
    ``a_i^+/-`` (``truth`` replaces them).

    Parameters
    ----------
    params : Params
    truth : mapping, optional
        Spring coefficients ``a1_pos, ..., a5_neg`` of the simulated spring.
    duration, dt : float
        Length and sample time (s).
    amplitude : float
        Largest deflection (rad).
    rng : numpy.random.Generator, optional
        Measure with encoders and noise (default: exact values).
    noise : float
        Encoder noise before quantisation (counts).
    torque_noise : float
        Standard deviation of the load cell's noise (N m).

    Returns
    -------
    dict of str to ndarray
        ``time, theta1, theta2, torque``, SI units.
    """
    P = dict(zip(PARAM_NAMES, param_vector(params, overrides=truth)))
    t = np.arange(0.0, duration, dt)
    th2 = amplitude * np.sin(4 * math.pi * t / duration)
    tau = np.where(th2 > 0, spring_torque(th2, P["a1_pos"], P["a3_pos"], P["a5_pos"]),
                   spring_torque(th2, P["a1_neg"], P["a3_neg"], P["a5_neg"]))
    if rng is None:
        return {"time": t, "theta1": np.zeros_like(t), "theta2": th2, "torque": tau}
    counts = params.controller.encoder_counts.nominal
    return {"time": t, "theta1": encoder(np.zeros_like(t), counts, noise=noise, rng=rng),
            "theta2": encoder(th2, counts, noise=noise, rng=rng),
            "torque": tau + rng.normal(0.0, torque_noise, t.shape)}
