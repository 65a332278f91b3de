"""``chute dem``: run the built-in DEM chute (see ``solver/cli.py`` for the dispatcher).

Extension points (kept small on purpose):

- :func:`add_dem_arguments` adds the standard options to a parser; other issues add their
  own options in :func:`register` (e.g. ``--reference``, sweeps).
- :func:`build_accumulators` returns the accumulators a run feeds (coarse graining attaches
  its accumulator there).
- :func:`run_dem` runs one chute from parsed arguments with a given list of accumulators
  and writes the result files; the handler is ``run_dem(args, build_accumulators(...))``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rheology.atomic import atomic_write_text

__all__ = [
    "register",
    "add_dem_arguments",
    "params_from_args",
    "build_accumulators",
    "run_dem",
    "default_output",
    "SUMMARY_NAME",
]

SUMMARY_NAME = "summary.json"

_EPILOG = """\
files in --output: checkpoint.h5 (restart; continue with --resume), result.h5 (status,
time series, final state), summary.json, and profiles.h5 (coarse-grained depth profiles at
the --cg-widths, rheology.profiles schema) if the run reached a steady state — none
otherwise. --snapshots PATH also streams every snapshot of the averaging window to PATH
(dem_reference.snapshot_io). Exit code 0 if the run reached a steady state and
averaged it, 1 if it ended accelerating, arrested or unsteady, 130 if interrupted (a
checkpoint is written first).
"""


def add_dem_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of one DEM chute run to ``parser`` (defaults: paper Sec. II)."""
    parser.add_argument("--theta-deg", type=float, default=24.0, help="inclination θ in degrees (default 24)")
    parser.add_argument("--n-flow", type=int, default=None, help="number of flowing particles N (default 2000)")
    parser.add_argument("--box", type=float, nargs=2, metavar=("LX", "LY"), default=None,
                        help="periodic box l_x l_y in diameters (default 20 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of base and insertion (default 0)")
    parser.add_argument("--time-step", type=float, default=None, help="Δt (default t_c/50)")
    parser.add_argument("--max-time", type=float, default=2000.0,
                        help="longest time waited for a steady state (default 2000)")
    parser.add_argument("--averaging-time", type=float, default=500.0,
                        help="length of the averaging window after steady state (default 500)")
    parser.add_argument("--snapshot-interval", type=float, default=None,
                        help="time between snapshots in the averaging window (default t_c/2)")
    parser.add_argument("--output", type=Path, default=None,
                        help="output directory (default dem_theta<θ>_n<N>_seed<seed>)")
    parser.add_argument("--checkpoint-every", type=float, default=100.0,
                        help="simulated time between checkpoints (default 100)")
    parser.add_argument("--threads", type=int, default=None, help="numba threads (default: all)")
    parser.add_argument("--resume", action="store_true", help="continue from --output/checkpoint.h5")
    parser.add_argument("--initial", type=Path, default=None, metavar="DATA",
                        help="start from a LAMMPS data file (atom_style sphere; type 1 flow, 2 base)")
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
    from .sweep import add_sweep_arguments  # issue 6: --reference, sweeps over (θ, N)

    add_sweep_arguments(parser)
    parser.set_defaults(handler=_handle_dem)


def params_from_args(args: argparse.Namespace):
    """:class:`~dem_reference.chute.ChuteParams` from parsed arguments.

    With ``--initial`` the number of particles and the box come from the data file (an
    explicit ``--n-flow``/``--box`` must agree with it).
    """
    from .chute import ChuteParams
    from .lammps_io import read_data

    n_flow, box = args.n_flow, None if args.box is None else tuple(args.box)
    if args.initial is not None:
        data = read_data(args.initial)
        if n_flow is not None and n_flow != len(data.flow_positions):
            raise ValueError(f"--n-flow {n_flow} disagrees with {args.initial} ({len(data.flow_positions)} flowing)")
        if box is not None and tuple(box) != tuple(data.box):
            raise ValueError(f"--box {box} disagrees with the box {data.box} of {args.initial}")
        n_flow, box = len(data.flow_positions), data.box
    kwargs = dict(
        theta_deg=args.theta_deg, seed=args.seed, time_step=args.time_step, max_time=args.max_time,
        averaging_time=args.averaging_time, snapshot_interval=args.snapshot_interval, n_threads=args.threads,
    )
    if n_flow is not None:
        kwargs["n_flow"] = n_flow
    if box is not None:
        kwargs["box"] = box
    for name in ("sample_interval", "steady_window", "drift_tolerance"):
        value = getattr(args, name, None)
        if value is not None:
            kwargs[name] = value
    return ChuteParams(**kwargs)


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

    # as many coarse-graining threads as the DEM has (its ratio to the DEM stays that of one
    # thread each, docs/performance.md); results are deterministic for that thread count
    threads = params.n_threads if params.n_threads is not None else default_thread_count(params.n_flow)
    accumulators = [make_coarse_graining(params, widths=args.cg_widths, dz=args.dz, n_threads=threads)]
    if args.snapshots is not None:
        if args.snapshots.exists() and not args.resume:
            raise ValueError(f"--snapshots {args.snapshots} already exists: pass --resume to continue the run "
                             f"that wrote it, or remove it")
        if args.snapshots.is_dir():
            raise ValueError(f"--snapshots {args.snapshots} is a directory; give a file path")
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
    accumulators = list(accumulators)
    try:
        result = run_chute(
            params, accumulators, output=output, checkpoint_every=args.checkpoint_every,
            resume=args.resume, progress=not args.no_progress, initial=args.initial,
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
                           "initial_state": "random insertion at rest" if args.initial is None
                           else f"LAMMPS data file {args.initial}"})
        if getattr(args, "snapshots", None) is not None:
            provenance["snapshot_file"] = str(args.snapshots)
        profiles_path = write_run_profiles(coarse[0], result, Path(output) / PROFILES_NAME, provenance)
    _write_summary(Path(output) / SUMMARY_NAME, result, profiles_path)
    return result


def _handle_dem(args: argparse.Namespace) -> int:
    from .sweep import handle_sweep_arguments  # issue 6: --reference and sweeps

    swept = handle_sweep_arguments(args)
    if swept is not None:
        return swept
    params = params_from_args(args)
    output = args.output if args.output is not None else default_output(params)
    args.output = output
    try:
        result = run_dem(args, build_accumulators(args, params))
    except KeyboardInterrupt:
        checkpoint = Path(output) / "checkpoint.h5"
        where = f"last checkpoint: {checkpoint}" if checkpoint.exists() else "no checkpoint was written"
        print(f"chute dem: interrupted; {where}; continue with the same command and --resume", file=sys.stderr)
        return 130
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
