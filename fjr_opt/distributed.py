"""Executors of the Monte-Carlo verification: in-process threads, a local process pool, Dask.

:func:`fjr_opt.verify.verify` describes its runs (parameter samples ×
setpoints × vibration signal on/off) as a :class:`Plan` and hands it to
:func:`run_plan`, which cuts it into tasks of consecutive runs, executes them
with one of three executors and assembles the results in run order:

``"threads"`` (the default)
    In this process, task after task; inside a task the runs go through
    CasADi's ``map(..., "thread")`` with ``threads`` threads.
``"processes"``
    A local pool of ``workers`` processes (started by a fork server, or
    ``spawn`` where there is none; each builds and caches its own CasADi
    Functions). A worker process that dies
    breaks the pool; the tasks not yet returned are resubmitted to a fresh
    pool (at most :data:`MAX_POOL_RESTARTS` times).
``"dask"``
    A Dask distributed cluster at a scheduler address (optional extra:
    ``pip install "fjr_opt[dask]"``). Tasks are submitted with deterministic
    keys and ``retries``; when a worker dies the scheduler reruns the tasks it
    was running (or whose results it held) elsewhere. Those resubmissions are
    counted from the scheduler's ``remove-worker`` events.

Reproducibility. The samples are drawn once, by the caller, from the seed;
each run's parameters travel with its task, so a run's result depends only on
its own sample, setpoint, vibration setting and declared payload — not on the chunking, the
executor or the worker that ran it. The one mode switch that could change the
last bits, JIT-compiled C versus the CasADi virtual machine, is decided once
per plan (:attr:`Plan.jit`) from the total number of runs, exactly as the
in-process path decides it, and sent with every task. The Monte-Carlo
envelopes are pointwise minima and maxima, which do not depend on the order
in which partial results are merged.

Tasks are pure and idempotent: :func:`run_task` takes plain data (the gain
dictionary as a plain dict, the robot's :class:`~fjr_opt.params.Params`, the
scenarios and the per-run parameter overrides) and returns plain data; the
CasADi Functions are rebuilt on the worker side and cached per process by
:mod:`fjr_opt.simulate`.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import math
import multiprocessing
import os
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from .errors import DistributedError, FjrError
from .simulate import JIT_MIN_SAMPLES, Scenario, simulate_batch

__all__ = [
    "EXECUTORS",
    "MAX_POOL_RESTARTS",
    "DASK_RETRIES",
    "DistributedError",
    "Group",
    "Plan",
    "PlanResult",
    "dask_available",
    "default_jit",
    "make_tasks",
    "run_task",
    "merge_envelopes",
    "run_plan",
]

#: Executors :func:`run_plan` knows.
EXECUTORS: tuple[str, ...] = ("threads", "processes", "dask")
#: How often a broken process pool is replaced before the run gives up.
MAX_POOL_RESTARTS = 3
#: ``retries=`` of every Dask task (reruns after an exception in the task;
#: reruns after a lost worker are the scheduler's, up to its
#: ``distributed.scheduler.allowed-failures``).
DASK_RETRIES = 2


# ---------------------------------------------------------------------------
# the plan
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Group:
    """Runs sharing one scenario: one setpoint and one vibration setting.

    Attributes
    ----------
    scenario : Scenario
        The run's scenario before its parameter sample.
    friction : str
        The friction set the runs use (selects the sample's friction fields).
    overrides : tuple of dict
        Per-sample parameter overrides, in sample order.
    """

    scenario: Scenario
    friction: str
    overrides: tuple


@dataclass(frozen=True)
class Plan:
    """Every run of a verification, in report order (group by group, sample by sample).

    Attributes
    ----------
    params : Params
    gains : dict
        The gain dictionary (plain JSON data).
    groups : tuple of Group
    jit : tuple of bool
        Per group: JIT-compile the sample step (decided once, see
        :func:`default_jit`).
    threads : int
        Threads of the CasADi map inside a task (in-process executor).
    """

    params: object
    gains: dict
    groups: tuple
    jit: tuple
    threads: int = 1

    @property
    def n_runs(self) -> int:
        return sum(len(g.overrides) for g in self.groups)

    def run(self, i: int) -> tuple[int, int]:
        """``(group index, sample index)`` of run ``i``."""
        for gi, g in enumerate(self.groups):
            if i < len(g.overrides):
                return gi, i
            i -= len(g.overrides)
        raise IndexError(i)


def default_jit(groups: Sequence[Group], sample_time: float, jit: bool | None) -> tuple[bool, ...]:
    """The JIT decision per group, as :func:`fjr_opt.simulate.simulate_batch` makes it in one call.

    Runs that :func:`~fjr_opt.simulate.simulate_batch` evaluates together
    (the vibration setting and every truth option; the setpoint, the
    parameters and the law's lab inputs, declared payload and vibration
    switch, are inputs of the compiled step) count together; a group is
    compiled when they have at least :data:`fjr_opt.simulate.JIT_MIN_SAMPLES`
    samples in all. ``jit`` True/False forces the choice.
    """
    if jit is not None:
        return tuple(bool(jit) for _ in groups)

    def key(g: Group):
        sc = g.scenario
        return (sc.dither, sc.delay, sc.plant_options, sc.n_substeps, sc.encoder_counts, sc.duration,
                sc.impacts)

    count: dict = {}
    for g in groups:
        n = int(round(g.scenario.duration / sample_time))
        count[key(g)] = count.get(key(g), 0) + len(g.overrides) * n
    return tuple(count[key(g)] >= JIT_MIN_SAMPLES for g in groups)


def make_tasks(plan: Plan, runs_per_task: int, threads: int | None = None) -> list[dict]:
    """Cut a plan into tasks of at most ``runs_per_task`` consecutive runs.

    Returns
    -------
    list of dict
        Plain data for :func:`run_task`: ``index``, ``params``, ``gains``,
        ``runs`` (``[run index, group index, overrides]``), ``groups`` (the
        scenarios, friction sets and JIT flags of the groups the task
        touches), ``first`` (run indices whose signals the task returns: the
        first run of each group) and ``threads``.
    """
    if runs_per_task < 1:
        raise DistributedError(f"runs per task: expected at least 1, got {runs_per_task}")
    flat = [(gi, k) for gi, g in enumerate(plan.groups) for k in range(len(g.overrides))]
    starts, i = {}, 0
    for gi, g in enumerate(plan.groups):
        starts[gi] = i
        i += len(g.overrides)
    tasks = []
    for t, s in enumerate(range(0, len(flat), runs_per_task)):
        part = list(range(s, min(s + runs_per_task, len(flat))))
        gis = sorted({flat[r][0] for r in part})
        tasks.append({
            "index": t,
            "params": plan.params,
            "gains": plan.gains,
            "runs": [[r, flat[r][0], dict(plan.groups[flat[r][0]].overrides[flat[r][1]])] for r in part],
            "groups": {gi: {"scenario": plan.groups[gi].scenario, "friction": plan.groups[gi].friction,
                            "jit": bool(plan.jit[gi])} for gi in gis},
            "first": [starts[gi] for gi in gis if starts[gi] in part],
            "threads": int(threads if threads is not None else plan.threads),
        })
    return tasks


# ---------------------------------------------------------------------------
# one task (runs on a worker)
# ---------------------------------------------------------------------------
def run_task(task: Mapping) -> dict:
    """Simulate the runs of one task; return their metrics and envelope parts.

    Pure and idempotent: the result depends on the task's content only.

    Returns
    -------
    dict
        ``index``; ``metrics``: ``[[run index, Metrics]]``; ``envelopes``:
        ``{group index: {"runs", "theta1_lo", "theta1_hi", "V_lo", "V_hi",
        "ia_lo", "ia_hi"}}`` (pointwise min/max over the task's runs of the
        group); ``first``: ``{run index: {"t", "theta1", "V", "ia", "h",
        "ref", "levels", "rule_labels"}}`` (``ref`` the law's reference,
        :data:`fjr_opt.controller.REF_OUTPUTS` columns); ``jit``: JIT flags
        per group; ``pid``.
    """
    params, gains = task["params"], task["gains"]
    by_group: dict = {}
    for r, gi, ov in task["runs"]:
        by_group.setdefault(gi, []).append((r, ov))
    metrics, envs, first = [], {}, {}
    first_set = set(task["first"])
    for gi, items in by_group.items():
        g = task["groups"][gi]
        sc = g["scenario"]
        res = simulate_batch(params, gains, [sc] * len(items), [ov for _, ov in items],
                             threads=task["threads"], jit=g["jit"])
        th = np.array([x["theta1"] for x in res])
        V = np.array([x.V for x in res])
        ia = np.array([x["i_a"] for x in res])
        envs[gi] = {"runs": len(res),
                    "theta1_lo": np.fmin.reduce(th, axis=0), "theta1_hi": np.fmax.reduce(th, axis=0),
                    "V_lo": np.fmin.reduce(V, axis=0), "V_hi": np.fmax.reduce(V, axis=0),
                    "ia_lo": np.fmin.reduce(ia, axis=0), "ia_hi": np.fmax.reduce(ia, axis=0)}
        if res and res[0].info.get("levels") is not None:
            envs[gi]["level_hi"] = np.fmax.reduce(np.array([x.info["levels"] for x in res]), axis=0)
        for (r, _), x in zip(items, res):
            metrics.append([r, x.metrics])
            if r in first_set:
                first[r] = {"t": x.t, "theta1": x["theta1"], "V": x.V, "ia": x["i_a"], "h": x.h,
                            "ref": x.ref, "levels": x.info.get("levels"), "rule_labels": tuple(x.rule_labels)}
    metrics.sort(key=lambda m: m[0])
    return {"index": task["index"], "metrics": metrics, "envelopes": envs, "first": first,
            "jit": {gi: g["jit"] for gi, g in task["groups"].items()}, "pid": os.getpid()}


def merge_envelopes(parts: Sequence[Mapping]) -> dict:
    """Merge envelope parts of one group (``fmin``/``fmax``: exact and order-independent)."""
    out = None
    for p in parts:
        if out is None:
            out = {k: (np.array(v, copy=True) if k != "runs" else v) for k, v in p.items()}
            continue
        out["runs"] += p["runs"]
        for k in ("theta1", "V", "ia"):
            out[f"{k}_lo"] = np.fmin(out[f"{k}_lo"], p[f"{k}_lo"])
            out[f"{k}_hi"] = np.fmax(out[f"{k}_hi"], p[f"{k}_hi"])
        if "level_hi" in out:
            out["level_hi"] = np.fmax(out["level_hi"], p["level_hi"])
    return out


# ---------------------------------------------------------------------------
# executors
# ---------------------------------------------------------------------------
@dataclass
class PlanResult:
    """Everything :func:`run_plan` returns.

    Attributes
    ----------
    metrics : list of Metrics
        One per run, in run order.
    envelopes : list of dict
        Per group: merged envelope (see :func:`run_task`) plus ``first``, the
        signals of the group's first run.
    execution : dict
        ``executor``, ``workers``, ``tasks``, ``runs_per_task``,
        ``resubmitted`` (task executions repeated because a worker was lost),
        ``resubmitted_runs``, ``workers_lost``, ``worker_processes`` (distinct
        processes that returned results), ``jit``, ``note``; Dask adds
        ``scheduler``.
    """

    metrics: list
    envelopes: list
    execution: dict = field(default_factory=dict)


def dask_available() -> bool:
    """True if ``distributed`` (the optional ``dask`` extra) can be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def _task_key(task: Mapping, digest: str) -> str:
    return f"fjr-opt-verify-{digest}-{task['index']:06d}"


def _plan_digest(tasks: Sequence[Mapping]) -> str:
    """A content hash of the tasks (deterministic Dask keys: the same work has the same keys)."""
    h = hashlib.sha256()
    for t in tasks:
        h.update(json.dumps({"gains": t["gains"], "runs": t["runs"], "threads": t["threads"],
                             "groups": {str(k): [repr(v["scenario"]), v["friction"], v["jit"]]
                                        for k, v in t["groups"].items()},
                             "params": getattr(t["params"], "sha256", repr(t["params"]))},
                            sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _run_threads(tasks, fn, progress):
    out = []
    for t in tasks:
        out.append(fn(t))
        progress(len(t["runs"]))
    return out, {"resubmitted": 0, "resubmitted_runs": 0, "workers_lost": 0}


def _pool_context():
    """``forkserver`` with this module preloaded where the platform has it, else ``spawn``.

    Both start workers from a clean, single-threaded process (plain ``fork``
    of a process running CasADi's or Dask's threads can deadlock). The fork
    server imports fjr_opt once and forks the workers from it: a first pool
    starts in about half the time of ``spawn``, later pools in this process
    almost at once.
    """
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])
        return ctx
    return multiprocessing.get_context("spawn")


def _run_processes(tasks, fn, workers, progress):
    """A local process pool; a broken pool is replaced and its unreturned tasks resubmitted."""
    ctx = _pool_context()
    results: dict = {}
    pending = list(tasks)
    lost = resub = resub_runs = 0
    for attempt in range(MAX_POOL_RESTARTS + 1):
        broken = False
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futs = {pool.submit(fn, t): t for t in pending}
            try:
                for f in cf.as_completed(futs):
                    t = futs[f]
                    try:
                        results[t["index"]] = f.result()
                    except cf.process.BrokenProcessPool:
                        broken = True
                        break
                    progress(len(t["runs"]))
            finally:
                if broken:
                    for f in futs:
                        f.cancel()
        if not broken:
            break
        lost += 1
        pending = [t for t in pending if t["index"] not in results]
        resub += len(pending)
        resub_runs += sum(len(t["runs"]) for t in pending)
        if attempt == MAX_POOL_RESTARTS:
            raise DistributedError(
                f"a worker process died {lost} times; {len(pending)} tasks could not be completed "
                f"(the last pool was the {MAX_POOL_RESTARTS + 1}th)")
    return [results[t["index"]] for t in tasks], {"resubmitted": resub, "resubmitted_runs": resub_runs,
                                                  "workers_lost": lost}


def _connect(address, timeout: float):
    """A Dask Client for ``address`` (a scheduler address or a ``distributed.Client``)."""
    try:
        import distributed
    except ImportError:
        raise DistributedError(
            "--scheduler needs Dask distributed, the optional extra: pip install \"fjr_opt[dask]\""
        ) from None
    if isinstance(address, distributed.Client):
        return address, False
    if not isinstance(address, str) or not address.strip():
        raise DistributedError(f"scheduler: expected an address such as tcp://HOST:8786, got {address!r}")
    try:
        _probe(address, timeout)
        client = distributed.Client(address, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DistributedError(f"cannot connect to the Dask scheduler at {address!r}: {why}") from None
    return client, True


def _probe(address: str, timeout: float) -> None:
    """Open and close one connection to ``address``: a malformed or unreachable address fails here.

    A ``distributed.Client`` that fails to start leaves a half-built client
    behind whose clean-up blocks and warns at exit; probing first avoids it.
    """
    import asyncio

    from distributed.comm import connect

    async def go():
        comm = await connect(address, timeout=timeout)
        await comm.close()

    try:
        asyncio.get_running_loop()
    except RuntimeError:
        asyncio.run(go())  # no event loop running here (the CLI, scripts)


def _events(client) -> list:
    try:
        return list(client.get_events("all"))
    except Exception:  # noqa: BLE001 - an old or restricted scheduler: no events, no count
        return []


def _last_event_time(client) -> float:
    """The scheduler-clock time of its latest event (our client's ``add-client`` at least)."""
    ev = _events(client)
    return max((float(ts) for ts, _ in ev), default=-math.inf)


def _removed_worker_events(client, since: float) -> list[dict]:
    """The scheduler's ``remove-worker`` events logged after ``since`` (scheduler clock)."""
    return [msg for ts, msg in _events(client)
            if float(ts) > since and isinstance(msg, Mapping) and msg.get("action") == "remove-worker"]


def _run_dask(client, tasks, fn, progress):
    import distributed

    digest = _plan_digest(tasks)
    keys = {_task_key(t, digest): t for t in tasks}
    since = _last_event_time(client)
    futs = [client.submit(fn, t, key=k, pure=True, retries=DASK_RETRIES) for k, t in keys.items()]
    results: dict = {}
    ok = False
    try:
        for f in distributed.as_completed(futs, loop=client.loop):
            t = keys[f.key]
            try:
                results[t["index"]] = f.result()
            except distributed.KilledWorker as exc:
                raise DistributedError(
                    f"task {t['index']} killed every worker that ran it ({exc}); giving up") from None
            except FjrError:
                raise
            except Exception as exc:  # noqa: BLE001 - a worker-side failure after its retries
                raise DistributedError(f"task {t['index']} failed on the cluster: {exc!r}") from None
            progress(len(t["runs"]))
        # resubmissions: tasks the scheduler reran because the worker running them
        # (or holding their result) left
        ours = set(keys)
        rerun: set = set()
        lost = 0
        for ev in _removed_worker_events(client, since):
            hit = {str(k) for k in (*ev.get("processing-tasks", ()), *ev.get("lost-computed-tasks", ()))}
            hit &= ours
            if hit or not ev.get("expected", False):
                lost += 1
            rerun |= hit
        ok = True
    finally:
        if not ok:  # stop what is left of a failed run; on success the futures are simply released
            client.cancel(futs)
    info = {"resubmitted": len(rerun), "resubmitted_runs": sum(len(keys[k]["runs"]) for k in rerun),
            "workers_lost": lost}
    return [results[t["index"]] for t in tasks], info


def _cluster_width(client) -> int:
    """Total worker threads of a cluster (at least 1)."""
    try:
        return max(1, sum(client.nthreads().values()))
    except Exception:  # noqa: BLE001
        return 1


def run_plan(plan: Plan, *, executor: str = "threads", workers: int | None = None,
             scheduler=None, runs_per_task: int | None = None, timeout: float = 10.0,
             progress: Callable[[int, int], None] | None = None,
             task_function: Callable[[Mapping], dict] | None = None) -> PlanResult:
    """Execute a plan and assemble its results in run order.

    Parameters
    ----------
    plan : Plan
    executor : {"threads", "processes", "dask"}
    workers : int, optional
        Process-pool size (default ``os.cpu_count()``).
    scheduler : str or distributed.Client, optional
        Dask scheduler address (``tcp://HOST:PORT``), for ``executor="dask"``.
    runs_per_task : int, optional
        Runs per task (default: 64 in-process; for a pool or a cluster about
        four tasks per worker, between 8 and 64). Results do not depend on it.
    timeout : float
        Seconds to wait for the scheduler to answer.
    progress : callable, optional
        ``progress(done, total)`` runs.
    task_function : callable, optional
        Replaces :func:`run_task` (tests); must be importable by the workers.

    Returns
    -------
    PlanResult

    Raises
    ------
    DistributedError
        Unknown executor, Dask missing, an unreachable scheduler, or tasks
        that fail on every retry.
    """
    if executor not in EXECUTORS:
        raise DistributedError(f"executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    fn = task_function or run_task
    total = plan.n_runs
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise DistributedError(f"workers: expected a positive integer, got {workers!r}")
    n_workers = 1 if executor == "threads" else (workers or os.cpu_count() or 1)
    client = own = None
    if executor == "dask":
        if scheduler is None:
            raise DistributedError("executor 'dask' needs a scheduler address (--scheduler tcp://HOST:PORT)")
        client, own = _connect(scheduler, timeout)
    try:
        if client is not None:
            n_workers = _cluster_width(client)
        if runs_per_task is None:
            if executor == "threads":
                runs_per_task = 64
            else:
                runs_per_task = int(min(64, max(8, math.ceil(total / (4 * n_workers)))))
        threads = plan.threads if executor == "threads" else 1
        tasks = make_tasks(plan, runs_per_task, threads)
        done = [0]

        def tick(k: int) -> None:
            done[0] += k
            if progress is not None:
                progress(done[0], total)

        if progress is not None:
            progress(0, total)
        if executor == "threads":
            outs, info = _run_threads(tasks, fn, tick)
        elif executor == "processes":
            outs, info = _run_processes(tasks, fn, n_workers, tick)
        else:
            outs, info = _run_dask(client, tasks, fn, tick)
            info["scheduler"] = str(client.scheduler.address)
        info["workers"] = n_workers
    finally:
        if own:
            client.close()

    metrics: list = [None] * total
    parts: dict = {}
    firsts: dict = {}
    jit_used: set = set()
    for o in outs:
        for r, m in o["metrics"]:
            metrics[r] = m
        for gi, e in o["envelopes"].items():
            parts.setdefault(int(gi), []).append(e)
        firsts.update({int(k): v for k, v in o["first"].items()})
        jit_used |= {bool(v) for v in o["jit"].values()}
    missing = [i for i, m in enumerate(metrics) if m is None]
    if missing:  # pragma: no cover - an executor bug, never a user error
        raise DistributedError(f"internal: {len(missing)} runs came back without results")
    envelopes, start = [], 0
    for gi, g in enumerate(plan.groups):
        env = merge_envelopes(parts[gi])
        env["first"] = firsts[start]
        envelopes.append(env)
        start += len(g.overrides)
    pids = {o.get("pid") for o in outs}
    info.update({"executor": executor, "tasks": len(tasks), "runs_per_task": runs_per_task,
                 "worker_processes": len(pids), "jit": sorted(jit_used)})
    info["note"] = _note(info, total)
    return PlanResult(metrics, envelopes, info)


def _note(info: Mapping, total: int) -> str:
    where = {"threads": "in this process", "processes": f"on a pool of {info.get('workers')} processes",
             "dask": f"on a Dask cluster of {info.get('workers')} worker threads"}[info["executor"]]
    nt = info["tasks"]
    s = f"{total} run{'s' if total != 1 else ''} in {nt} task{'s' if nt != 1 else ''} {where}"
    if info.get("workers_lost") or info.get("resubmitted"):
        wl = info.get("workers_lost", 0)
        s += (f"; {wl} worker{'s' if wl != 1 else ''} lost, {info.get('resubmitted', 0)} task"
              f"{'s' if info.get('resubmitted', 0) != 1 else ''} ({info.get('resubmitted_runs', 0)} "
              f"run{'s' if info.get('resubmitted_runs', 0) != 1 else ''}) "
              f"resubmitted; no runs lost")
    else:
        s += "; no worker lost"
    return s
