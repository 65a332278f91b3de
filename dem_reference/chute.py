"""Chute flow runs (:func:`run_chute`): the run loop, its signals, and the public names of a run.

The pieces live by concern: parameters in :mod:`~dem_reference.chute_params`, the start in
:mod:`~dem_reference.insertion`, steady-state detection in :mod:`~dem_reference.steady_state`,
checkpoint and result files in :mod:`~dem_reference.checkpoint`; all their public names are
importable from here too. A run has two phases on a fixed grid of time steps:

1. **flow** — from insertion (or a given configuration) until the steady-state detector
   fires, the flow arrests, it is found accelerating, or ``max_time`` is reached;
2. **averaging** — only after a steady state was detected: every ``snapshot_interval`` a
   :class:`~dem_reference.snapshot.Snapshot` is handed to every accumulator, for
   ``averaging_time``; then the drift over the whole window is checked again.

Steady-state detector (sampled every ``sample_interval``, default 1 time unit): from the
samples of the kinetic energy per particle E(t) = ⟨m|v|²/2⟩ and the mean x-velocity u(t),
over the last ``steady_window`` W (default 100, starting after the free fall and after
``run_in_time``):

- relative drift D_q = s_q W / q̄ of a least-squares line q(t) ≈ q̄ + s_q (t − t̄), and
- half-window change H_q = (q̄_2nd half − q̄_1st half) / q̄,

for q = E and q = u, each with its standard error σ (from the fit residuals, inflated by
their autocorrelation). A value counts as *no drift* when it is below
max(``drift_tolerance``, ``drift_significance`` · σ) (defaults 0.05 and 2): below the
tolerance, or not statistically distinguishable from the slow fluctuations of a small
system. The flow is **steady** when all four are no drift and Ē exceeds the arrest
threshold. It is **arrested** when E < ``arrest_kinetic_energy`` (default 1e-6 m g d) at
any sample after the free-fall time of the highest particle onto the base;
**accelerating** when E exceeds ``kinetic_energy_ceiling`` or, at ``max_time``, D_E is a
significant rise; otherwise at ``max_time`` the run is **unsteady**. At the end of the
averaging window D_E and D_u are recomputed over the whole window: unless both are no
drift the window is **rejected** — the accumulators return to their state at its start,
the run goes back to the flow phase and the detector looks again at every sample; a
window that ends at or after ``max_time`` is not retried, and its status is accelerating
(significant rise of E) or unsteady, never steady. A small flow fluctuates slowly, so a
window after a steady detection can drift while the flow is stationary: another trajectory
of the same flow (another CPU, another seed) then gets profiles from a later window rather
than none. The rejected windows and their drifts are kept (``ChuteResult.drifts
["rejected_windows"]``) and named in the message. Accumulators are only fed in the
averaging window, which only starts after a steady detection, so data of a run that never
became steady are never labelled steady.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import signal
import sys
import threading
import time as _time
import warnings
from typing import Any, Sequence

import numpy as np

from rheology.atomic import exclusive_directory
from rheology.base import check_number

from .checkpoint import (
    CHECKPOINT_NAME,
    RESULT_NAME,
    ChuteResult,
    DamagedFileError,
    read_checkpoint,
    read_result,
    write_checkpoint,
    write_result,
)
from .chute_params import ChuteParams
from .insertion import InitialConfiguration, insert_flow_particles, make_initial_configuration
from .space import wrap
from .steady_state import ChuteStatus, NeverSteadyWarning, SteadyStateDetector, never_steady_reason

__all__ = [
    "ChuteParams",
    "ChuteStatus",
    "ChuteResult",
    "RunInterrupted",
    "DamagedFileError",
    "NeverSteadyWarning",
    "InitialConfiguration",
    "SteadyStateDetector",
    "make_initial_configuration",
    "insert_flow_particles",
    "announce_compilation",
    "never_steady_reason",
    "run_chute",
    "write_checkpoint",
    "read_checkpoint",
    "write_result",
    "read_result",
    "CHECKPOINT_NAME",
    "RESULT_NAME",
]


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT (Ctrl-C) or SIGTERM, after writing its checkpoint (if it has an
    output directory). ``signum`` is the signal; the ``chute`` command exits with 128 + signum
    (130 for SIGINT, 143 for SIGTERM)."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(int(signum))
        self.signum = int(signum)

    def __str__(self) -> str:
        return f"interrupted by {signal.Signals(self.signum).name}"


def run_chute(
    params: ChuteParams = ChuteParams(),
    accumulators: Sequence[Any] = (),
    *,
    output=None,
    checkpoint_every: float | None = 100.0,
    resume: bool = False,
    progress: bool = True,
    initial=None,
) -> ChuteResult:
    """Run a chute from insertion (or ``initial``) to steady state and through an averaging window.

    Parameters
    ----------
    params : ChuteParams
    accumulators : sequence of SnapshotAccumulator
        Each gets every snapshot of the averaging window (``accumulate``), and its
        ``get_state``/``set_state`` go into checkpoints.
    output : str or Path, optional
        Directory for ``checkpoint.h5`` and ``result.h5`` (created if missing). Without it
        nothing is written and there is no checkpointing.
    checkpoint_every : float or None
        Simulated time between checkpoints (rounded to whole detector samples); ``None``
        checkpoints only on a signal and at the end.
    resume : bool
        Continue from ``output/checkpoint.h5`` if it exists (a finished run is returned as
        stored, with the accumulators restored); start fresh otherwise. Without ``resume``
        an existing checkpoint is an error rather than being overwritten.
    progress : bool
        Show a tqdm bar over simulated time (time, steps/s, ETA), and say so when numba
        compiles.
    initial : InitialConfiguration, dict, str or Path, optional
        Starting configuration (arrays, or a LAMMPS data file); default: seeded rough base
        and random insertion (:func:`make_initial_configuration`). Ignored on resume.

    Returns
    -------
    ChuteResult

    Raises
    ------
    RunInterrupted
        (a ``KeyboardInterrupt``) On SIGINT (Ctrl-C) or SIGTERM, after writing a checkpoint
        (if ``output`` is given); a second signal stops at once.
    OutputInUseError
        If another process is running in ``output`` (an advisory lock on ``output/.lock``).
    DamagedFileError
        On ``resume``, if the checkpoint cannot be read.
    SimulationBlowUpError
        From the engine, or if a flowing particle falls through the base.

    Warns
    -----
    NeverSteadyWarning
        If ``max_time`` ends the run before the detector's first window (:func:`never_steady_reason`).
    """
    accumulators = _checked_arguments(params, accumulators, output, checkpoint_every, resume)
    schedule = _Schedule.of(params, checkpoint_every)
    with contextlib.ExitStack() as stack:
        out_dir = None if output is None else stack.enter_context(exclusive_directory(output))
        stack.enter_context(announce_compilation(progress))
        stored = _stored_checkpoint(out_dir, resume, params, accumulators)
        if stored is not None and stored["phase"] == "done":
            return read_result(out_dir / RESULT_NAME)
        run = _Run.resumed(params, accumulators, stored) if stored else _Run.started(params, accumulators, initial)
        bar = stack.enter_context(_progress_bar(run, schedule, progress))
        interrupt = stack.enter_context(_DeferredInterrupt())

        def save(phase: str) -> None:
            if out_dir is not None:
                with interrupt.writing():
                    write_checkpoint(out_dir / CHECKPOINT_NAME, run.checkpoint(phase))

        while run.status is None:
            run.advance(schedule)  # the engine to the next event; a snapshot if one is due
            if run.at_sample(schedule):
                run.classify(schedule)  # record a sample; steady, arrested, accelerating ...
                _show(bar, run, schedule)
                if run.status is None and schedule.checkpoint_due(run.step):
                    save(run.phase)
            if interrupt.urgent:
                raise RunInterrupted(interrupt.signum)
            if interrupt.requested:
                save(run.phase)
                raise RunInterrupted(interrupt.signum)
        result = run.result()
        if out_dir is not None:
            with interrupt.writing():
                write_result(out_dir / RESULT_NAME, result)
                write_checkpoint(out_dir / CHECKPOINT_NAME, run.checkpoint("done"))
        return result


# ---------------------------------------------------------------------------------------
# The steps of a run.
# ---------------------------------------------------------------------------------------


def _checked_arguments(params, accumulators, output, checkpoint_every, resume) -> list:
    if not isinstance(params, ChuteParams):
        raise ValueError(f"params must be a ChuteParams, got {type(params).__name__}")
    accumulators = list(accumulators)
    for k, acc in enumerate(accumulators):
        for method in ("accumulate", "get_state", "set_state"):
            if not callable(getattr(acc, method, None)):
                raise ValueError(f"accumulator {k} ({type(acc).__name__}) has no {method}() method")
    if checkpoint_every is not None:
        check_number("checkpoint_every", checkpoint_every, low=0.0, low_open=True)
    if resume and output is None:
        raise ValueError("resume=True needs an output directory holding the checkpoint")
    return accumulators


def _stored_checkpoint(out_dir, resume: bool, params: ChuteParams, accumulators) -> dict | None:
    """The checkpoint to resume from (its accumulator states restored), or None for a fresh run."""
    if out_dir is None:
        return None
    path = out_dir / CHECKPOINT_NAME
    if not path.exists():
        return None
    if not resume:
        raise ValueError(f"{path} already exists: pass resume=True (--resume) to continue it, "
                         f"or choose another output directory")
    stored = read_checkpoint(path)
    mismatched = [f.name for f in dataclasses.fields(ChuteParams)
                  if f.name != "n_threads" and getattr(stored["params"], f.name) != getattr(params, f.name)]
    if mismatched:
        raise ValueError(f"{path} was written with different parameters ({', '.join(mismatched)}); "
                         f"resume with the same parameters or use another output directory")
    types = [type(a).__name__ for a in accumulators]
    if stored["accumulator_types"] != types:
        raise ValueError(f"{path} holds accumulators {stored['accumulator_types']}, this run has {types}")
    for acc, state in zip(accumulators, stored["accumulators"]):
        acc.set_state(state)
    return stored


@dataclasses.dataclass(frozen=True)
class _Schedule:
    """The fixed grid of event steps: every duration is a whole number of samples (or
    snapshots), so a resumed run meets exactly the same event steps as an unbroken one."""

    dt: float
    sample: int
    snapshot: int
    max_steps: int
    averaging: int
    checkpoint: int | None

    @classmethod
    def of(cls, params: ChuteParams, checkpoint_every: float | None) -> "_Schedule":
        sample = params.steps(params.sample_interval)
        snapshot = params.steps(params.resolved_snapshot_interval)
        return cls(
            dt=params.resolved_time_step, sample=sample, snapshot=snapshot,
            max_steps=max(1, round(params.max_time / params.sample_interval)) * sample,
            averaging=max(1, round(params.averaging_time / params.resolved_snapshot_interval)) * snapshot,
            checkpoint=None if checkpoint_every is None
            else max(1, round(checkpoint_every / params.sample_interval)) * sample,
        )

    def checkpoint_due(self, step: int) -> bool:
        return self.checkpoint is not None and step % self.checkpoint == 0


def _next_multiple(step: int, every: int) -> int:
    return (step // every + 1) * every


class _Run:
    """What a run is between two events: the engine, the detector, the phase and counters —
    exactly what its checkpoint holds."""

    def __init__(self, params, accumulators, system, detector, rng, base_positions, initial_flow_positions,
                 phase="flow", steady_step=None, n_snapshots=0, wall_before=0.0, steps_before=0,
                 window_start=None, rejected_windows=()):
        self.params, self.accumulators, self.system, self.detector, self.rng = (
            params, accumulators, system, detector, rng)
        self.base_positions, self.initial_flow_positions = base_positions, initial_flow_positions
        self.phase, self.steady_step, self.n_snapshots = phase, steady_step, n_snapshots
        self.wall_before, self.steps_before = wall_before, steps_before
        self.status: ChuteStatus | None = None
        self.message = ""
        self.drifts: dict[str, Any] = {}
        # The accumulators' states when the current averaging window began (None in the flow
        # phase, where the accumulators' states are those states).
        self.window_start = window_start
        self.rejected_windows: list[dict[str, Any]] = list(rejected_windows)
        self.views_ok = bool(accumulators) and all(getattr(a, "accepts_snapshot_views", False)
                                                   for a in accumulators)
        self.base_floor = float(base_positions[:, 2].min()) - params.contact.diameter
        self._wall_start = _time.perf_counter()
        self._step_start = system.step_count

    # -- start or resume ------------------------------------------------------------------
    @classmethod
    def started(cls, params: ChuteParams, accumulators, initial) -> "_Run":
        """A fresh run: the seeded start (or ``initial``), the detector's first sample."""
        rng = np.random.default_rng(params.seed)
        if initial is None:
            config = make_initial_configuration(params, rng)
        else:
            config = InitialConfiguration.coerce(initial, params.contact)
        _check_initial(params, config)
        base_positions = wrap(config.base_positions, params.box)
        initial_flow_positions = wrap(config.flow_positions, params.box)
        system = _engine(params, initial_flow_positions, base_positions, velocities=config.flow_velocities,
                         angular_velocities=config.flow_angular_velocities)
        drop = max(0.0, float(config.flow_positions[:, 2].max() - base_positions[:, 2].max()))
        fall_time = math.sqrt(2.0 * drop / math.cos(params.theta)) + params.sample_interval
        reason = never_steady_reason(params, fall_time)
        if reason is not None:
            warnings.warn(reason, NeverSteadyWarning, stacklevel=3)
        detector = SteadyStateDetector(params, arrest_check_time=fall_time)
        run = cls(params, accumulators, system, detector, rng, base_positions, initial_flow_positions)
        run.record()
        return run

    @classmethod
    def resumed(cls, params: ChuteParams, accumulators, stored: dict) -> "_Run":
        """The run of a checkpoint: the engine rebuilt on its start, then its state restored."""
        rng = np.random.default_rng(params.seed)
        rng.bit_generator.state = stored["rng_state"]
        base_positions = np.asarray(stored["setup"]["base_positions"])
        initial_flow_positions = np.asarray(stored["setup"]["initial_flow_positions"])
        system = _engine(params, initial_flow_positions, base_positions)
        system.set_state(stored["engine"])
        detector = SteadyStateDetector(params)
        detector.set_state(stored["detector"])
        run_state = stored["run"]
        window_start = stored.get("window_start_accumulators")
        if stored["phase"] == "averaging" and window_start is None:
            window_start = _NO_WINDOW_START  # a checkpoint of a version that kept no window start
        rejected = np.asarray(run_state.get("rejected_windows", np.empty((0, 6))), dtype=np.float64)
        return cls(params, accumulators, system, detector, rng, base_positions, initial_flow_positions,
                   phase=stored["phase"],
                   steady_step=None if run_state["steady_step"] < 0 else int(run_state["steady_step"]),
                   n_snapshots=int(run_state["n_snapshots"]), wall_before=float(run_state["wall_time"]),
                   steps_before=int(run_state["steps_done"]), window_start=window_start,
                   rejected_windows=[_rejected_window_from_row(row) for row in rejected.reshape(-1, 6)])

    # -- the loop ---------------------------------------------------------------------------
    @property
    def step(self) -> int:
        return self.system.step_count

    def end_step(self, schedule: _Schedule) -> int | None:
        """Last step of the averaging window (None before a steady detection)."""
        return None if self.steady_step is None else self.steady_step + schedule.averaging

    def advance(self, schedule: _Schedule) -> None:
        """Run the engine to the next sample, snapshot or window end; hand out a due snapshot."""
        system, views_ok = self.system, self.views_ok
        step = system.step_count
        targets = [_next_multiple(step, schedule.sample)]
        if self.phase == "averaging":
            # Snapshots at t_start + k·interval, k = 1..K; the last one at t_end.
            targets += [self.steady_step + _next_multiple(step - self.steady_step, schedule.snapshot),
                        self.end_step(schedule)]
        system.run(min(targets) - step)
        step = system.step_count
        in_window = self.phase == "averaging" and self.steady_step < step <= self.end_step(schedule)
        if in_window and (step - self.steady_step) % schedule.snapshot == 0:
            # accumulators that consume a snapshot at once may get views (no copies)
            snap = system.snapshot_view() if views_ok else system.snapshot()
            for acc in self.accumulators:
                acc.accumulate(snap)
            self.n_snapshots += 1

    def at_sample(self, schedule: _Schedule) -> bool:
        return self.step % schedule.sample == 0 or (self.phase == "averaging"
                                                    and self.step == self.end_step(schedule))

    def record(self) -> None:
        """One detector sample: E per particle, ⟨v_x⟩, ⟨z⟩ and contacts per particle."""
        system, n, mass = self.system, self.params.n_flow, self.params.contact.mass
        v, x = system.velocities, system.positions
        n_flow_flow, n_flow_base = system.contact_count()
        self.detector.record(system.time, 0.5 * mass * float(np.einsum("ij,ij->", v, v)) / n,
                             float(v[:, 0].mean()), float(x[:, 2].mean()), (2.0 * n_flow_flow + n_flow_base) / n)

    def classify(self, schedule: _Schedule) -> None:
        """Record a sample, check the base, and apply the detector's rules for this phase."""
        from .system import SimulationBlowUpError

        self.record()
        t = self.system.time
        zmin = float(self.system.positions[:, 2].min())
        if zmin < self.base_floor:
            raise SimulationBlowUpError(
                f"a flowing particle fell through the base (z = {zmin:.3g} below the lowest base "
                f"particle at t = {t:g}): the base is too sparse; increase base thickness"
            )
        detector = self.detector
        limit = detector.check_limits()
        if limit is not None:
            self.status, self.message = limit
            self.drifts = detector.drifts(max(0.0, t - self.params.steady_window))
        elif self.phase == "flow":
            steady, _ = detector.is_steady()
            if steady:
                self.phase, self.steady_step = "averaging", self.step
                self.window_start = [copy.deepcopy(acc.get_state()) for acc in self.accumulators]
            elif self.step >= schedule.max_steps:
                self.status, self.message, self.drifts = detector.classify_unfinished()
        elif self.step == self.end_step(schedule):
            status, message, drifts = detector.classify_window(self.steady_step * schedule.dt, t)
            if (status is not ChuteStatus.STEADY and self.step < schedule.max_steps
                    and self.window_start is not _NO_WINDOW_START):
                self.reject_window(drifts)
            else:
                self.status, self.message, self.drifts = status, message, drifts
        if self.status is not None and self.rejected_windows:
            self.drifts = {**self.drifts, "rejected_windows": self.rejected_windows}
            windows = ", ".join(f"[{w['window'][0]:.0f}, {w['window'][1]:.0f}] (E {w['kinetic_energy_drift']:.3g} "
                                f"± {w['kinetic_energy_drift_error']:.2g}, u {w['mean_velocity_x_drift']:.3g} "
                                f"± {w['mean_velocity_x_drift_error']:.2g})" for w in self.rejected_windows)
            n = len(self.rejected_windows)
            self.message += f"; {n} earlier averaging window{'s' if n > 1 else ''} rejected: {windows}"

    def reject_window(self, drifts: dict[str, Any]) -> None:
        """Discard the averaging window that ends now: its drifts are kept, the accumulators
        return to their states at its start, and the detector looks again."""
        self.rejected_windows.append({key: (list(value) if key == "window" else value)
                                      for key, value in drifts.items() if key in _REJECTED_KEYS})
        for acc, state in zip(self.accumulators, self.window_start):
            acc.set_state(copy.deepcopy(state))
        self.phase, self.steady_step, self.n_snapshots, self.window_start = "flow", None, 0, None

    # -- what is kept -------------------------------------------------------------------------
    @property
    def wall_time(self) -> float:
        return self.wall_before + (_time.perf_counter() - self._wall_start)

    @property
    def steps_done(self) -> int:
        return self.steps_before + (self.system.step_count - self._step_start)

    def checkpoint(self, phase: str) -> dict:
        return {
            "params": self.params,
            "phase": phase,
            "rng_state": self.rng.bit_generator.state,
            "accumulator_types": [type(a).__name__ for a in self.accumulators],
            "engine": self.system.get_state(),
            "setup": {"base_positions": self.base_positions, "initial_flow_positions": self.initial_flow_positions},
            "detector": self.detector.get_state(),
            "run": {
                "steady_step": -1 if self.steady_step is None else self.steady_step,
                "n_snapshots": self.n_snapshots,
                "wall_time": self.wall_time,
                "steps_done": self.steps_done,
                "rejected_windows": np.array([_rejected_window_row(w) for w in self.rejected_windows],
                                             dtype=np.float64).reshape(-1, 6),
            },
            "accumulators": [acc.get_state() for acc in self.accumulators],
            "window_start_accumulators": (self.window_start if isinstance(self.window_start, list)
                                          and self.phase == "averaging" else None),
        }

    def result(self) -> ChuteResult:
        dt, system, detector = self.params.resolved_time_step, self.system, self.detector
        wall_time = self.wall_time
        return ChuteResult(
            status=self.status,
            message=self.message,
            steady_time=None if self.steady_step is None else self.steady_step * dt,
            averaging_window=None if self.steady_step is None else (self.steady_step * dt, system.time),
            n_snapshots=self.n_snapshots,
            time=detector.series("time"),
            kinetic_energy=detector.series("kinetic_energy"),
            mean_velocity_x=detector.series("mean_velocity_x"),
            mean_height=detector.series("mean_height"),
            contacts_per_particle=detector.series("contacts_per_particle"),
            final_positions=np.array(system.positions),
            final_velocities=np.array(system.velocities),
            final_angular_velocities=np.array(system.angular_velocities),
            base_positions=np.array(self.base_positions),
            final_state=system.get_state(),
            drifts=self.drifts,
            wall_time=wall_time,
            steps_per_second=self.steps_done / wall_time if wall_time > 0 else 0.0,
            params=self.params,
        )


#: What a rejected window keeps of its drifts (``window`` is the pair of its end times).
_REJECTED_KEYS = ("window", "kinetic_energy_drift", "kinetic_energy_drift_error",
                  "mean_velocity_x_drift", "mean_velocity_x_drift_error")
#: Marks an averaging window resumed without its start states: it cannot be retried.
_NO_WINDOW_START = object()


def _rejected_window_row(window: dict[str, Any]) -> list[float]:
    """The checkpoint row of a rejected window: t_start, its four drifts, t_end."""
    return [window["window"][0], *(window[key] for key in _REJECTED_KEYS[1:]), window["window"][1]]


def _rejected_window_from_row(row: np.ndarray) -> dict[str, Any]:
    """A rejected window from its checkpoint row (t_start, four drifts, t_end)."""
    return {"window": [float(row[0]), float(row[5])],
            **{key: float(value) for key, value in zip(_REJECTED_KEYS[1:], row[1:5])}}


def _engine(params: ChuteParams, flow_positions, base_positions, **initial):
    from .system import DEMSystem  # the engine (numba) is heavy to import

    return DEMSystem(flow_positions, base_positions, box=params.box, gravity=params.gravity,
                     params=params.contact, time_step=params.resolved_time_step, skin=params.skin,
                     n_threads=params.n_threads, **initial)


def _check_initial(params: ChuteParams, initial: InitialConfiguration) -> None:
    if len(initial.flow_positions) != params.n_flow:
        raise ValueError(
            f"initial configuration has {len(initial.flow_positions)} flowing particles but "
            f"params.n_flow = {params.n_flow}"
        )
    if initial.flow_positions[:, 2].min() < initial.base_positions[:, 2].min():
        raise ValueError("initial configuration has flowing particles below the base")


# ---------------------------------------------------------------------------------------
# Progress, compilation notice, signals.
# ---------------------------------------------------------------------------------------


@contextlib.contextmanager
def _progress_bar(run: _Run, schedule: _Schedule, enabled: bool):
    """A tqdm bar over whole steps (shown as time: unit_scale = Δt), so it never passes its
    total: ``max_time`` in the flow phase, the window's end once averaging."""
    if not enabled:
        yield None
        return
    from tqdm.auto import tqdm

    end = run.end_step(schedule)
    bar = tqdm(total=schedule.max_steps if end is None else end, initial=run.step, unit_scale=schedule.dt,
               unit="t", desc=f"chute {run.params.theta_deg:g}°",
               bar_format="{l_bar}{bar}| t={n:.0f}/{total:.0f} [{elapsed}<{remaining}{postfix}]")
    try:
        yield bar
    finally:
        bar.close()


def _show(bar, run: _Run, schedule: _Schedule) -> None:
    if bar is None:
        return
    bar.total = run.end_step(schedule) if run.phase == "averaging" else schedule.max_steps
    wall = _time.perf_counter() - run._wall_start
    rate = (run.step - run._step_start) / wall if wall > 0 else 0.0
    energy = run.detector.series("kinetic_energy")[-1]
    bar.set_postfix_str(f"{run.phase}, {rate:.3g} steps/s, E/N={energy:.3g}", refresh=False)
    bar.update(run.step - bar.n)


class _DeferredInterrupt:
    """SIGINT and SIGTERM become a request checked between engine chunks (then a checkpoint
    is written); a second signal stops the run at the next check without one, or right
    after a checkpoint being written. Neither raises inside the engine's or h5py's code: an
    exception from a signal handler there leaves the engine's state half updated (a later
    kernel call can crash) or surfaces as an "Exception ignored" traceback."""

    def __init__(self):
        self.signum: int | None = None
        self._handling = None
        self._writing = False
        self._urgent = False

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def urgent(self) -> bool:
        """A second signal came: stop without a checkpoint."""
        return self._urgent

    def _handler(self, signum, frame):
        if self.signum is None:
            self.signum = signum
        else:
            self._urgent = True

    @contextlib.contextmanager
    def writing(self):
        self._writing = True
        try:
            yield
        finally:
            self._writing = False
        if self._urgent:
            raise RunInterrupted(self.signum)

    def __enter__(self):
        self._handling = handle_signals(self._handler)
        self._handling.__enter__()
        return self

    def __exit__(self, *exc):
        return self._handling.__exit__(*exc)


@contextlib.contextmanager
def handle_signals(handler):
    """``handler`` for SIGINT and SIGTERM within the block, the previous handlers after it
    (in the main thread only: Python sets signal handlers there alone)."""
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {signum: signal.signal(signum, handler) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, signal.SIG_DFL if old is None else old)


_announcing: list[bool] = []


@contextlib.contextmanager
def announce_compilation(enabled: bool = True):
    """Within the block, say so once on stderr when numba starts compiling: on a first run,
    or after the code or numba changed (kernels loaded from numba's cache raise no compile
    event). Nested blocks announce once."""
    if not enabled or _announcing:
        yield
        return
    from numba.core import event
    from tqdm.auto import tqdm

    class Announce(event.Listener):
        said = False

        def on_start(self, _event):
            if not self.said:
                self.said = True
                tqdm.write("compiling the numba kernels (first run only: they are cached afterwards) ...",
                           file=sys.stderr)

        def on_end(self, _event):
            pass

    _announcing.append(True)
    try:
        with event.install_listener("numba:compile", Announce()):
            yield
    finally:
        _announcing.pop()
