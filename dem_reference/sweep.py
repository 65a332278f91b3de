"""Sweeps of DEM chute runs over (θ, N), serial, on local cores, or on a Dask cluster.

Every task is one :func:`~dem_reference.chute.run_chute` with a
:class:`~dem_reference.coarse_graining.CoarseGraining` accumulator attached (widths 0.05 and
1 by default, Δz = 0.05); a steady run writes its own profiles file
``<directory>/<name>.h5`` atomically (``rheology.profiles`` schema, with the run's full
provenance), and every run keeps its checkpoint in ``<directory>/<name>/`` so an interrupted
sweep resumes where it stopped (finished runs are not recomputed).

Executors (no home-made scheduler):

- ``workers=1``: serial, in this process;
- ``workers=k > 1``: :class:`concurrent.futures.ProcessPoolExecutor` with k processes;
- ``scheduler="tcp://host:8786"`` (or a ``distributed.Client``): Dask distributed
  (optional extra ``pip install .[cluster]``), ``client.map`` + ``client.gather``.

Results do not depend on the executor: each task runs its engine and its coarse graining with
a fixed number of numba threads (``threads_per_task``, default 1), the DEM is deterministic
for a seed and a thread count, and tasks share nothing.

A sweep holds the lock of its directory (:func:`rheology.atomic.exclusive_directory`), each
task that of its work directory. SIGINT or SIGTERM stops a sweep like a single run: with
local processes, the workers (in their own process groups, so that a terminal's Ctrl-C
reaches only the sweep) are sent one SIGTERM, each running task checkpoints and stops, and
the tasks not yet started are cancelled; a second signal kills the workers at once (their
last periodic checkpoints stay). With Dask the tasks not yet started are cancelled.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import json
import os
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from rheology.atomic import atomic_write_text, exclusive_directory
from rheology.base import check_number

from .insertion import bagnold_initial_configuration, start_description

# shared with `chute dem` (grid, accumulator, provenance, profiles file of one run)
from .profiles_run import coarse_graining_range, make_coarse_graining, run_provenance, write_run_profiles

#: Seconds to wait for a Dask scheduler before giving up (it is either there or not).
SCHEDULER_TIMEOUT = 5.0

__all__ = [
    "SCHEDULER_TIMEOUT",
    "SweepTask",
    "SweepOutcome",
    "sweep_tasks",
    "run_task",
    "run_sweep",
    "checkpointed_state",
    "coarse_graining_range",
    "bagnold_initial_configuration",
]


@dataclass(frozen=True)
class SweepTask:
    """One chute run of a sweep and where its files go.

    Parameters
    ----------
    params : ChuteParams
        The run (its ``n_threads`` is overridden by ``threads_per_task``).
    name : str
        File stem: profiles in ``directory/name.h5``, checkpoint in ``directory/name/``.
    directory : str
        Output directory of the sweep.
    widths : tuple of float
        Coarse-graining widths (paper: 0.05 and 1).
    dz : float
        Coarse-graining grid spacing (paper: 0.05).
    threads_per_task : int
        numba threads of the engine and of the coarse graining in this task, >= 1.
    checkpoint_every : float or None
        Simulated time between checkpoints.
    progress : bool
        tqdm bar of the run (off for parallel sweeps).
    extra_provenance : dict
        Added to the profiles file's root attributes.
    bagnold_velocity_scale : float or None
        If given, start from the seeded base and random insertion of ``params`` but with the
        flowing particles moving at this fraction of the μ(I) Bagnold velocity of their
        (compacted) height (:func:`bagnold_initial_configuration`), which shortens the
        approach to steady state; None: at rest (the paper's start).
    """

    params: Any
    name: str
    directory: str
    widths: tuple[float, ...] = (0.05, 1.0)
    dz: float = 0.05
    threads_per_task: int = 1
    checkpoint_every: float | None = 50.0
    progress: bool = False
    extra_provenance: dict = field(default_factory=dict)
    bagnold_velocity_scale: float | None = None

    def __post_init__(self):
        if not self.name or "/" in self.name:
            raise ValueError(f"SweepTask: name must be non-empty without '/', got {self.name!r}")
        check_number("threads_per_task", self.threads_per_task, low=1, integer=True, owner="SweepTask")

    @property
    def profiles_path(self) -> Path:
        return Path(self.directory) / f"{self.name}.h5"

    @property
    def work_directory(self) -> Path:
        return Path(self.directory) / self.name


@dataclass(frozen=True)
class SweepOutcome:
    """What one task produced.

    Attributes
    ----------
    name : str
    theta_deg : float
    n_flow : int
    status : str
        ``steady``, ``accelerating``, ``arrested`` or ``unsteady``.
    message : str
    profiles_path : str or None
        The profiles file (steady runs only).
    steady_time : float or None
    n_snapshots : int
    wall_time : float
        Seconds of wall time of the DEM run (summed over resumed segments).
    steps_per_second : float
    """

    name: str
    theta_deg: float
    n_flow: int
    status: str
    message: str
    profiles_path: str | None
    steady_time: float | None
    n_snapshots: int
    wall_time: float
    steps_per_second: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _provenance(task: SweepTask, result) -> dict[str, Any]:
    out = run_provenance(result)
    out.update({
        "threads": int(task.threads_per_task),
        "run_name": task.name,
        "initial_state": start_description(task.bagnold_velocity_scale),
        "label": task.name,
    })
    out.update(task.extra_provenance)
    return out


def _outcome(task: SweepTask, result, path: str | None) -> SweepOutcome:
    return SweepOutcome(task.name, float(result.params.theta_deg), int(result.params.n_flow),
                        result.status.value, result.message, path, result.steady_time,
                        int(result.n_snapshots), float(result.wall_time),
                        float(result.steps_per_second))


def checkpointed_state(stored: Mapping[str, Any]) -> dict:
    """A CoarseGraining state as ``get_state`` gives it, from a task's checkpoint
    (``read_checkpoint(...)["accumulators"][0]``): text entries decoded."""
    import numpy as np

    decoded = {}
    for key, value in stored.items():
        if key.startswith("text:"):
            decoded[key[5:]] = np.array(bytes(np.asarray(value, dtype=np.uint8)).decode())
        else:
            decoded[key] = value
    return decoded


class _CheckpointedAccumulator:
    """Wraps a CoarseGraining so that its state survives the chute's HDF5 checkpoints:
    string entries (the configuration) are stored as uint8 bytes and decoded on restore."""

    def __init__(self, accumulator):
        self.accumulator = accumulator

    def accumulate(self, snapshot) -> None:
        self.accumulator.accumulate(snapshot)

    def get_state(self) -> dict:
        import numpy as np

        state = {}
        for key, value in self.accumulator.get_state().items():
            array = np.asarray(value)
            if array.dtype.kind == "U":
                state["text:" + key] = np.frombuffer(str(array[()]).encode(), dtype=np.uint8).copy()
            else:
                state[key] = value
        return state

    def set_state(self, state) -> None:
        self.accumulator.set_state(checkpointed_state(state))


def run_task(task: SweepTask) -> SweepOutcome:
    """Run one task (any process): DEM + coarse graining, then write the profiles file.

    Resumes from ``task.work_directory/checkpoint.h5`` if present; a finished run is not
    recomputed (its stored result and accumulator are reused). Top-level, so that process
    pools and Dask can pickle it.
    """
    import warnings

    import numba

    from .chute import NeverSteadyWarning, RunInterrupted, run_chute

    if _stop_requested:  # this worker was told to stop: no further task
        raise RunInterrupted(_stop_requested[0])
    previous = numba.get_num_threads()
    numba.set_num_threads(task.threads_per_task)  # fixes the CG slot layout and the engine
    try:
        params = dataclasses.replace(task.params, n_threads=task.threads_per_task)
        cg = make_coarse_graining(params, widths=task.widths, dz=task.dz, n_threads=task.threads_per_task)
        os.makedirs(task.directory, exist_ok=True)
        initial = (None if task.bagnold_velocity_scale is None else
                   bagnold_initial_configuration(params, scale=task.bagnold_velocity_scale))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NeverSteadyWarning)  # run_sweep warned, once
            result = run_chute(params, [_CheckpointedAccumulator(cg)], output=task.work_directory,
                               checkpoint_every=task.checkpoint_every, resume=True,
                               progress=task.progress, initial=initial)
    except RunInterrupted as interrupt:
        _stop_requested.append(interrupt.signum)
        raise
    finally:
        numba.set_num_threads(previous)
    written = write_run_profiles(cg, result, task.profiles_path, _provenance(task, result))
    path = None if written is None else str(written)
    summary = task.work_directory / "outcome.json"
    outcome = _outcome(task, result, path)
    atomic_write_text(summary, json.dumps(outcome.to_dict(), indent=2))
    return outcome


_stop_requested: list[int] = []


def _note_stop(signum, frame) -> None:
    _stop_requested.append(signum)


def _start_worker() -> None:
    """Initializer of a local worker process: its own process group (a terminal's Ctrl-C goes
    to the sweep only, which passes one SIGTERM on), and a SIGTERM between two tasks only
    stops the next task (during a task, run_chute checkpoints and stops)."""
    os.setpgrp()
    signal.signal(signal.SIGTERM, _note_stop)


def _interrupt(signum, frame):
    """In the sweep's own process, SIGINT and SIGTERM raise RunInterrupted at once (the runs
    checkpoint themselves: in this process within run_chute, elsewhere when told)."""
    from .chute import RunInterrupted

    raise RunInterrupted(signum)


def _connect(scheduler):
    """A distributed.Client for an address (ValueError within SCHEDULER_TIMEOUT if unreachable),
    or the given client; and whether this function made it."""
    try:
        from distributed import Client
    except ImportError:  # pragma: no cover - optional extra
        raise ValueError("--scheduler needs Dask distributed: pip install .[cluster]") from None
    if isinstance(scheduler, Client):
        return scheduler, False
    try:
        return Client(scheduler, timeout=SCHEDULER_TIMEOUT), True
    except (OSError, TimeoutError, ValueError, TypeError) as error:
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise ValueError(f"cannot reach the Dask scheduler {scheduler!r} within {SCHEDULER_TIMEOUT:g} s "
                         f"({reason}); is it running (dask scheduler)?") from None


def _run_processes(tasks, workers: int, bar, runner) -> list:
    """Tasks on ``workers`` local processes; on an interrupt, stop them as the module says."""
    import multiprocessing

    from .chute import RunInterrupted

    # spawn, not fork: numba's OpenMP threading layer must not be forked
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start_worker)
    futures = [pool.submit(runner, task) for task in tasks]
    outcomes = []
    try:
        for future in concurrent.futures.as_completed(futures):
            outcomes.append(future.result())
            bar.update()
    except RunInterrupted:
        processes = list(getattr(pool, "_processes", {}).values())
        for future in futures:
            future.cancel()
        for process in processes:
            process.terminate()  # SIGTERM: the task checkpoints and stops
        try:
            concurrent.futures.wait(futures)
        except RunInterrupted:
            for process in processes:
                process.kill()
            raise
        raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    return outcomes


def sweep_tasks(thetas_deg: Iterable[float], n_flows: Iterable[int], base_params,
                directory: str | os.PathLike, **task_options) -> list[SweepTask]:
    """The tasks of a sweep over the product θ × N (other parameters from ``base_params``).

    Names are ``theta<θ>_n<N>_seed<seed>``.
    """
    tasks = []
    for theta in thetas_deg:
        for n_flow in n_flows:
            params = dataclasses.replace(base_params, theta_deg=float(theta), n_flow=int(n_flow))
            name = f"theta{float(theta):g}_n{int(n_flow)}_seed{params.seed}"
            tasks.append(SweepTask(params, name, os.fspath(directory), **task_options))
    if not tasks:
        raise ValueError("sweep_tasks: empty sweep (no inclinations or no particle numbers)")
    return tasks


def run_sweep(tasks: Sequence[SweepTask], workers: int = 1, scheduler=None,
              progress: bool = True, runner=None) -> list[SweepOutcome]:
    """Run ``tasks`` and return their outcomes in task order.

    Parameters
    ----------
    tasks : sequence of SweepTask
        Or any tasks with a unique ``name`` that ``runner`` takes.
    workers : int
        Local processes (1: serial in this process). Ignored with ``scheduler``.
    scheduler : str or distributed.Client, optional
        Address of a Dask scheduler (``tcp://host:8786``) or a connected client.
    progress : bool
        tqdm bar over finished tasks.
    runner : callable, optional
        Top-level function task -> outcome (with the task's ``name``); default
        :func:`run_task` (e.g. :func:`dem_reference.stopping.run_stopping_task`).
    """
    runner = run_task if runner is None else runner
    tasks = list(tasks)
    check_number("workers", workers, low=1, integer=True)
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise ValueError(f"task names must be unique, got {names}")
    import warnings

    from tqdm.auto import tqdm

    from .chute import NeverSteadyWarning, handle_signals, never_steady_reason

    for reason in dict.fromkeys(filter(None, (never_steady_reason(t.params) for t in tasks))):
        warnings.warn(reason, NeverSteadyWarning, stacklevel=2)

    outcomes: dict[str, SweepOutcome] = {}
    with contextlib.ExitStack() as stack:
        client = None
        if scheduler is not None:  # first: an unreachable scheduler fails before anything is made
            client, made = _connect(scheduler)
            if made:
                stack.callback(client.close)
        for directory in sorted({task.directory for task in tasks}):
            stack.enter_context(exclusive_directory(directory, "sweep directory"))
        stack.enter_context(handle_signals(_interrupt))
        bar = stack.enter_context(tqdm(total=len(tasks), unit="run", desc="sweep", disable=not progress))
        if client is not None:
            from distributed import as_completed

            futures = client.map(runner, tasks, pure=False, key=[f"chute-{n}" for n in names])
            try:
                for future in as_completed(futures):
                    outcome = future.result()
                    outcomes[outcome.name] = outcome
                    bar.update()
            except KeyboardInterrupt:
                client.cancel(futures)
                raise
        elif workers == 1:
            for task in tasks:
                outcomes[task.name] = runner(task)
                bar.update()
        else:
            outcomes.update((o.name, o) for o in _run_processes(tasks, workers, bar, runner))
    return [outcomes[name] for name in names]
