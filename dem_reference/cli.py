"""``chute dem``: one DEM chute run, a sweep, or the reference dataset (see ``solver/cli.py``
for the dispatcher).

This module drives :mod:`dem_reference.sweep` and :mod:`dem_reference.reference`; neither
imports it. Extension points (kept small on purpose):

- :func:`add_dem_arguments` adds the options of one run to a parser; :func:`register` adds
  those of sweeps and of the reference dataset (:func:`add_sweep_arguments`).
- :func:`build_accumulators` returns the accumulators a run feeds (coarse graining attaches
  its accumulator there).
- :func:`run_dem` runs one chute from parsed arguments with a given list of accumulators
  and writes the result files; the handler is ``run_dem(args, build_accumulators(...))``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
from pathlib import Path
from typing import Sequence

from rheology.atomic import (
    atomic_write_text,
    check_input_file,
    check_output_directory,
    check_output_file,
    exclusive_directory,
)
from rheology.base import check_number

__all__ = [
    "register",
    "add_dem_arguments",
    "add_sweep_arguments",
    "handle_sweep_arguments",
    "params_from_args",
    "build_accumulators",
    "run_dem",
    "default_output",
    "apply_preset",
    "initial_state",
    "check_paths",
    "STARTS",
    "PRESETS",
    "SUMMARY_NAME",
]

SUMMARY_NAME = "summary.json"

#: ``--preset``: values of ``chute dem`` options (argparse names), used where the option is
#: not given. ``quick`` is a first run: a small, thin chute (N = 300 in 6 × 6, h ≈ 8 d) at an
#: inclination where it flows steadily, started at the flow rule's velocity, with short
#: detector and averaging windows (docs/dem.md: measured to reach ``steady``, and how long).
PRESETS = {
    "quick": dict(theta_deg=27.0, n_flow=300, box=(6.0, 6.0), max_time=200.0, steady_window=20.0,
                  averaging_time=20.0, snapshot_interval=0.05, start="flow-rule"),
}
#: ``--start`` choices: the paper's start at rest, or a Bagnold profile at the flow rule's
#: mean velocity (shorter transient, :func:`~dem_reference.sweep.bagnold_initial_configuration`).
STARTS = ("rest", "flow-rule")
# options (argparse names) that set the ChuteParams field of the same name; --threads: n_threads
_PARAM_OPTIONS = ("theta_deg", "n_flow", "box", "seed", "time_step", "max_time", "averaging_time",
                  "snapshot_interval", "sample_interval", "steady_window", "drift_tolerance", "threads")

_EPILOG = """\
files in --output: checkpoint.h5 (restart; continue with --resume), result.h5 (status,
time series, final state), summary.json, and profiles.h5 (coarse-grained depth profiles at
the --cg-widths, rheology.profiles schema) if the run reached a steady state — none
otherwise. --snapshots PATH also streams every snapshot of the averaging window to PATH
(dem_reference.snapshot_io). Exit code 0 if the run reached a steady state and
averaged it, 1 if it ended accelerating, arrested or unsteady, 2 for bad options or
files or a run that blew up (the message names what diverged), 130 if interrupted by Ctrl-C and 143 by SIGTERM (a checkpoint is written first; a
second signal stops at once). Another run already using --output is refused (a lock
released when that process ends). --preset quick: theta 27, N 300 in a 6 x 6 box, --start
flow-rule, detector window 20, averaging 20, snapshots every 0.05, max time 200 (reaches a
steady state in about a minute, docs/dem.md); options given explicitly override a preset.
"""


def add_dem_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of one DEM chute run to ``parser`` (defaults: paper Sec. II)."""
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None,
                        help="a set of defaults: 'quick' is a small first run (see below)")
    parser.add_argument("--theta-deg", type=float, default=None, help="inclination θ in degrees (default 24)")
    parser.add_argument("--n-flow", type=int, default=None, help="number of flowing particles N (default 2000)")
    parser.add_argument("--box", type=float, nargs=2, metavar=("LX", "LY"), default=None,
                        help="periodic box l_x l_y in diameters (default 20 10)")
    parser.add_argument("--seed", type=int, default=None, help="seed of base and insertion (default 0)")
    parser.add_argument("--time-step", type=float, default=None, help="Δt (default t_c/50)")
    parser.add_argument("--max-time", type=float, default=None,
                        help="longest time waited for a steady state (default 2000)")
    parser.add_argument("--averaging-time", type=float, default=None,
                        help="length of the averaging window after steady state (default 500)")
    parser.add_argument("--snapshot-interval", type=float, default=None,
                        help="time between snapshots in the averaging window (default t_c/2)")
    parser.add_argument("--output", type=Path, default=None,
                        help="output directory (default dem_theta<θ>_n<N>_seed<seed>)")
    parser.add_argument("--checkpoint-every", type=float, default=100.0,
                        help="simulated time between checkpoints (default 100)")
    parser.add_argument("--threads", type=int, default=None,
                        help="numba threads of the DEM and its coarse graining (default: 1 below 1500 "
                             "flowing particles, numba's thread count above: NUMBA_NUM_THREADS or all cores)")
    parser.add_argument("--resume", action="store_true", help="continue from --output/checkpoint.h5")
    parser.add_argument("--initial", type=Path, default=None, metavar="DATA",
                        help="start from a LAMMPS data file (atom_style sphere; type 1 flow, 2 base)")
    parser.add_argument("--start", choices=STARTS, default=None,
                        help="velocities of the random insertion: rest (the paper's start, default) or "
                             "flow-rule (a mu(I) Bagnold profile at the flow rule's mean velocity: a "
                             "shorter transient, the same steady state)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    detector = parser.add_argument_group("steady-state detector (docs/dem.md; defaults of ChuteParams)")
    detector.add_argument("--sample-interval", type=float, default=None,
                          help="time between detector samples (default 1)")
    detector.add_argument("--steady-window", type=float, default=None,
                          help="detector window W (default 100)")
    detector.add_argument("--drift-tolerance", type=float, default=None,
                          help="accepted relative drift of E and u over W (default 0.05)")
    output = parser.add_argument_group("coarse graining and snapshots")
    output.add_argument("--cg-widths", type=float, nargs="+", default=[0.05, 1.0], metavar="W",
                        help="coarse-graining widths w of profiles.h5 (default 0.05 1.0)")
    output.add_argument("--dz", type=float, default=0.05,
                        help="grid spacing of the profiles (default 0.05)")
    output.add_argument("--snapshots", type=Path, default=None, metavar="PATH",
                        help="also stream every snapshot of the averaging window to this HDF5 file")


def register(subparsers) -> None:
    """Add ``chute dem`` to the ``chute`` parser."""
    parser = subparsers.add_parser(
        "dem",
        help="run the built-in DEM chute to steady state and average it",
        description="Run a DEM chute flow (paper Sec. II): rough base, random insertion, flow until the "
        "steady-state detector fires, then an averaging window. Units d = m = g = 1.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dem_arguments(parser)
    add_sweep_arguments(parser)
    parser.set_defaults(handler=_handle_dem)


def params_from_args(args: argparse.Namespace):
    """:class:`~dem_reference.chute.ChuteParams` from parsed arguments.

    With ``--initial`` the number of particles and the box come from the data file (an
    explicit ``--n-flow``/``--box`` must agree with it).
    """
    from .chute import ChuteParams
    from .lammps_io import read_data

    apply_preset(args)
    if getattr(args, "start", None) == "flow-rule" and args.initial is not None:
        raise ValueError("--start flow-rule sets the velocities of the random insertion; "
                         "it cannot be combined with --initial")
    kwargs = {}
    for option in _PARAM_OPTIONS:
        value = getattr(args, option, None)
        if value is not None:
            kwargs["n_threads" if option == "threads" else option] = tuple(value) if option == "box" else value
    if args.initial is not None:
        data = read_data(check_input_file(args.initial, "--initial"))
        n_flow, box = kwargs.get("n_flow"), kwargs.get("box")
        if args.n_flow is not None and n_flow != len(data.flow_positions):
            raise ValueError(f"--n-flow {n_flow} disagrees with {args.initial} ({len(data.flow_positions)} flowing)")
        if args.box is not None and tuple(box) != tuple(data.box):
            raise ValueError(f"--box {box} disagrees with the box {data.box} of {args.initial}")
        kwargs.update(n_flow=len(data.flow_positions), box=data.box)
    return ChuteParams(**kwargs)


def apply_preset(args: argparse.Namespace) -> None:
    """Fill the options not given (None) from ``--preset`` (:data:`PRESETS`), in place."""
    for option, value in PRESETS.get(getattr(args, "preset", None) or "", {}).items():
        if getattr(args, option, None) is None:
            setattr(args, option, value)


def initial_state(args: argparse.Namespace, params):
    """The ``initial`` of :func:`~dem_reference.chute.run_chute` for these options, and its
    description for the provenance: a LAMMPS file, or the seeded random insertion at rest or
    with the flow-rule start."""
    from .insertion import bagnold_initial_configuration, start_description

    if getattr(args, "start", None) == "flow-rule":
        from .reference import start_velocity_scale

        scale = start_velocity_scale(params)
        return bagnold_initial_configuration(params, scale=scale), start_description(scale)
    if args.initial is not None:
        return args.initial, f"LAMMPS data file {args.initial}"
    return None, start_description()


def default_output(params) -> Path:
    """Default output directory name of a run."""
    return Path(f"dem_theta{params.theta_deg:g}_n{params.n_flow}_seed{params.seed}")


def build_accumulators(args: argparse.Namespace, params) -> list:
    """Accumulators fed by a ``chute dem`` run, built before it (bad options fail at once).

    A :class:`~dem_reference.coarse_graining.CoarseGraining` for the chute box
    (``--cg-widths``, ``--dz``; :func:`~dem_reference.profiles_run.make_coarse_graining`),
    then, with ``--snapshots PATH``, a :class:`~dem_reference.snapshot_io.SnapshotWriter`.
    The order is part of the checkpoint: resume with the same options.
    """
    from .profiles_run import make_coarse_graining
    from .snapshot_io import SnapshotWriter
    from .system import default_thread_count

    # as many coarse-graining threads as the DEM has (docs/performance.md, "Coarse graining",
    # says how to measure that case); results are deterministic for that thread count
    threads = params.n_threads if params.n_threads is not None else default_thread_count(params.n_flow)
    accumulators = [make_coarse_graining(params, widths=args.cg_widths, dz=args.dz, n_threads=threads)]
    if args.snapshots is not None:
        # on --resume the checkpoint's set_state truncates the file to what it counted; a
        # resume without checkpoint (killed before the first one) starts the file over
        accumulators.append(SnapshotWriter(args.snapshots, overwrite=args.resume))
    return accumulators


def _write_summary(path: Path, result, profiles_path=None) -> None:
    summary = {
        "profiles": None if profiles_path is None else str(profiles_path),
        "status": result.status.value,
        "message": result.message,
        "steady_time": result.steady_time,
        "averaging_window": None if result.averaging_window is None else list(result.averaging_window),
        "n_snapshots": result.n_snapshots,
        "wall_time_s": result.wall_time,
        "steps_per_second": result.steps_per_second,
        "final_kinetic_energy_per_particle": float(result.kinetic_energy[-1]),
        "final_mean_velocity_x": float(result.mean_velocity_x[-1]),
        "params": result.params.to_dict(),
    }
    atomic_write_text(path, json.dumps(summary, indent=2))


def run_dem(args: argparse.Namespace, accumulators=()):
    """Run one chute from parsed ``chute dem`` arguments, feeding ``accumulators``.

    Writes ``checkpoint.h5``, ``result.h5`` and ``summary.json`` into the output directory,
    and ``profiles.h5`` from the first :class:`~dem_reference.coarse_graining.CoarseGraining`
    among ``accumulators`` if the run is steady
    (:func:`~dem_reference.profiles_run.write_run_profiles`; none otherwise, and
    ``summary.json`` says ``"profiles": null``). Snapshot writers are closed at the end.
    Returns the :class:`~dem_reference.chute.ChuteResult`.
    """
    from .chute import run_chute
    from .coarse_graining import CoarseGraining
    from .profiles_run import PROFILES_NAME, run_provenance, write_run_profiles

    params = params_from_args(args)
    output = args.output if args.output is not None else default_output(params)
    initial, description = initial_state(args, params)
    accumulators = list(accumulators)
    # the lock covers the files written after the run too (run_chute takes it again)
    with exclusive_directory(output, "--output"):
        try:
            result = run_chute(
                params, accumulators, output=output, checkpoint_every=args.checkpoint_every,
                resume=args.resume, progress=not args.no_progress, initial=initial,
            )
        finally:
            for acc in accumulators:
                if callable(getattr(acc, "close", None)):
                    acc.close()
        profiles_path = None
        coarse = [acc for acc in accumulators if isinstance(acc, CoarseGraining)]
        if coarse:
            provenance = run_provenance(result)
            provenance.update({"run_name": Path(output).name, "label": Path(output).name,
                               "initial_state": description})
            if getattr(args, "snapshots", None) is not None:
                provenance["snapshot_file"] = str(args.snapshots)
            profiles_path = write_run_profiles(coarse[0], result, Path(output) / PROFILES_NAME, provenance)
        _write_summary(Path(output) / SUMMARY_NAME, result, profiles_path)
    return result


def check_paths(args: argparse.Namespace, output) -> None:
    """Refuse unusable output paths of a ``chute dem`` run before anything is computed or
    written: ``--output`` (a file, under a file, not writable), ``--snapshots`` (a directory,
    an existing file without ``--resume``, an unusable directory). (``--initial`` is checked
    where it is read, :func:`params_from_args`.)"""
    check_output_directory(output, "--output")
    snapshots = getattr(args, "snapshots", None)
    if snapshots is not None:
        check_output_file(snapshots, "--snapshots")
        if snapshots.exists() and not args.resume:
            raise ValueError(f"--snapshots {snapshots} already exists: pass --resume to continue the run "
                             f"that wrote it, or remove it")


def _handle_dem(args: argparse.Namespace) -> int:
    from .system import SimulationBlowUpError

    try:
        return _run_dem_command(args)
    except SimulationBlowUpError as error:  # its message names what diverged
        print(f"chute dem: error: {error}", file=sys.stderr)
        return 2


def _run_dem_command(args: argparse.Namespace) -> int:
    swept = handle_sweep_arguments(args)
    if swept is not None:
        return swept
    params = params_from_args(args)
    output = args.output if args.output is not None else default_output(params)
    args.output = output
    check_paths(args, output)
    from .chute import announce_compilation

    try:
        with announce_compilation(not args.no_progress):
            result = run_dem(args, build_accumulators(args, params))
    except KeyboardInterrupt as interrupt:
        signum = getattr(interrupt, "signum", signal.SIGINT)
        checkpoint = Path(output) / "checkpoint.h5"
        where = f"last checkpoint: {checkpoint}" if checkpoint.exists() else "no checkpoint was written"
        print(f"chute dem: interrupted by {signal.Signals(signum).name}; {where}; continue with the same "
              f"command and --resume", file=sys.stderr)
        return 128 + signum
    print(f"status: {result.status.value} ({result.message})")
    if result.steady_time is not None:
        t0, t1 = result.averaging_window
        print(f"steady at t = {result.steady_time:.1f}; averaged over [{t0:.1f}, {t1:.1f}] "
              f"with {result.n_snapshots} snapshots")
    profiles = json.loads((Path(output) / SUMMARY_NAME).read_text()).get("profiles")
    if profiles is not None:
        print(f"profiles: {profiles}")
    else:
        print(f"no profiles file written: the run is {result.status.value}, not steady")
    if getattr(args, "snapshots", None) is not None:
        from .snapshot_io import count_snapshots

        print(f"snapshots: {count_snapshots(args.snapshots) if args.snapshots.exists() else 0} in {args.snapshots}")
    print(f"wall time {result.wall_time:.1f} s, {result.steps_per_second:.3g} steps/s; results in {output}")
    return 0 if result.is_steady else 1


# ---------------------------------------------------------------------------------------
# Sweeps and the reference dataset
# ---------------------------------------------------------------------------------------


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--reference`` and the sweep options to the ``chute dem`` parser."""
    group = parser.add_argument_group(
        "reference dataset and sweeps",
        "--sweep-theta-deg/--sweep-n-flow run the product θ × N\n(other options as above) on "
        "--workers local processes\nor a Dask cluster (--scheduler); profiles in --output.")
    group.add_argument("--reference", action="store_true",
                       help="regenerate the shipped reference dataset (dem_reference.reference) into "
                            "--reference-dir; checkpoints go to --output (default ./chute-reference-work), "
                            "rerun the same command to resume")
    group.add_argument("--reference-dir", type=Path, default=Path("chute-reference"),
                       help="where --reference writes the profiles (default ./chute-reference; to update "
                            "the files shipped in the package, pass dem_reference/data/reference)")
    group.add_argument("--reference-runs", nargs="+", default=None, metavar="NAME",
                       help="with --reference: regenerate only these runs (file stems, "
                            "e.g. reference_theta22_n2000; stopping_heights for the brackets of "
                            "h_stop)")
    group.add_argument("--reference-seed", type=int, default=None, metavar="SEED",
                       help="with --reference: seed the first realization of every profile run with SEED "
                            "instead of the dataset's (an ensemble run of k realizations: SEED ... SEED+k-1; "
                            "other trajectories of the same flows, for a statistical regeneration check: "
                            "dem_reference.reference.compare_datasets); the stopping heights keep their seeds")
    group.add_argument("--sweep-theta-deg", type=float, nargs="+", default=None, metavar="THETA",
                       help="inclinations of a sweep (degrees)")
    group.add_argument("--sweep-n-flow", type=int, nargs="+", default=None, metavar="N",
                       help="particle numbers of a sweep (default: --n-flow)")
    group.add_argument("--workers", type=int, default=None,
                       help="local worker processes of a sweep, >= 1 (default: number of cores)")
    group.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run the sweep on a Dask distributed scheduler (tcp://host:8786)")


def handle_sweep_arguments(args: argparse.Namespace) -> int | None:
    """Run ``--reference`` or a sweep if requested; None if neither (a single run follows)."""
    if args.workers is None:
        workers = os.cpu_count() or 1
    else:
        workers = check_number("--workers", args.workers, low=1, integer=True)
    if getattr(args, "reference", False):
        from .reference import STOPPING_RUN_NAME, run_reference, run_stopping_heights, select_runs

        work = args.output if args.output is not None else Path("chute-reference-work")
        names = args.reference_runs
        runs = None if names is None else [name for name in names if name != STOPPING_RUN_NAME]
        with_stopping = names is None or STOPPING_RUN_NAME in names
        if runs:
            select_runs(runs)  # bad names are refused before anything is made
        if args.reference_seed is not None:
            check_number("--reference-seed", args.reference_seed, low=0, integer=True)
        check_output_directory(args.reference_dir, "--reference-dir")
        check_output_directory(work, "--output")

        def reference():
            with exclusive_directory(work, "--output"):  # held across both parts of the run
                return _reference_parts()

        def _reference_parts():
            if with_stopping:
                for height in run_stopping_heights(
                        directory=args.reference_dir, work_directory=work, workers=workers,
                        scheduler=args.scheduler, progress=not args.no_progress):
                    print(f"h_stop({height.theta_deg:g} deg) = {height.height:.2f} ± {height.half_width:.2f} d"
                          + (" (arrested and flowing layers overlap)" if height.overlap else ""))
            if runs is None or runs:
                return run_reference(directory=args.reference_dir, work_directory=work, workers=workers,
                                     scheduler=args.scheduler, progress=not args.no_progress,
                                     only=runs or None, seed=args.reference_seed)
            return []

        return _report(work, reference)
    if getattr(args, "reference_runs", None) is not None:
        raise ValueError("--reference-runs needs --reference")
    if getattr(args, "reference_seed", None) is not None:
        raise ValueError("--reference-seed needs --reference")
    if getattr(args, "sweep_theta_deg", None) is None:
        if getattr(args, "sweep_n_flow", None) is not None:
            raise ValueError("--sweep-n-flow needs --sweep-theta-deg")
        return None
    from .reference import start_velocity_scale
    from .sweep import run_sweep, sweep_tasks

    base = params_from_args(args)
    n_flows = args.sweep_n_flow or [base.n_flow]
    directory = args.output if args.output is not None else Path("chute-sweep")
    check_output_directory(directory, "--output")
    tasks = sweep_tasks(args.sweep_theta_deg, n_flows, base, directory,
                        checkpoint_every=args.checkpoint_every,
                        threads_per_task=args.threads or 1)
    if args.start == "flow-rule":
        tasks = [dataclasses.replace(t, bagnold_velocity_scale=start_velocity_scale(t.params)) for t in tasks]
    return _report(directory, lambda: run_sweep(tasks, workers=workers, scheduler=args.scheduler,
                                                progress=not args.no_progress))


def _report(directory, run) -> int:
    """Run a sweep (``run()``), print one line per run; exit code 0 if every run is steady."""
    try:
        outcomes: Sequence = run()
    except KeyboardInterrupt as interrupt:
        signum = getattr(interrupt, "signum", signal.SIGINT)
        print(f"chute dem: interrupted by {signal.Signals(signum).name}; the runs' checkpoints are in "
              f"{directory}: rerun the same command to continue", file=sys.stderr)
        return 128 + signum
    for o in outcomes:
        where = o.profiles_path or "(no profiles: not steady)"
        print(f"{o.name}: {o.status} ({o.message}); wall {o.wall_time:.0f} s; {where}")
    return 0 if all(o.status == "steady" for o in outcomes) else 1
