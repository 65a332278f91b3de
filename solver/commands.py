"""Sub-commands of ``chute`` from the solver package (see ``solver/cli.py``).

``chute solve`` solves the steady chute flow with one or both rheologies and prints a table;
with ``--output`` it also writes the profiles as HDF5 (``rheology.profiles`` schema) and a
PNG figure. ``chute compare`` compares DEM profile files with the continuum models
(``solver.compare``).
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys

from rheology.atomic import check_input_file, check_output_directory
from rheology.calibration_plots import new_figure, save_figure, styled

__all__ = ["register", "run_solve", "run_compare", "run_calibrate", "stopping_observations", "profiles_figure",
           "RHEOLOGY_CHOICES"]

RHEOLOGY_CHOICES = ("anisotropic", "mu-i", "both")
#: Fractions of the height at which the table samples the profiles.
TABLE_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)


def register(subparsers) -> None:
    """Add this module's sub-commands to the ``chute`` parser."""
    _register_solve(subparsers)
    _register_compare(subparsers)
    _register_calibrate(subparsers)


def _register_solve(subparsers) -> None:
    parser = subparsers.add_parser(
        "solve",
        help="steady chute-flow profiles from the 1D finite-element solver",
        description=(
            "Steady uniform flow down an incline (1D finite elements, scikit-fem) with the "
            "anisotropic rheology (Eqs 40-42) and/or the mu(I) rheology (Eq 41). Prints a "
            "table, writes one HDF5 profiles file per model and a PNG figure to --output."
        ),
    )
    parser.add_argument("--theta-deg", type=float, default=24.0, help="inclination in degrees (default 24)")
    parser.add_argument("--height", type=float, default=20.0, help="flow height in d (default 20)")
    parser.add_argument("--rheology", choices=RHEOLOGY_CHOICES, default="both",
                        help="model(s) to solve (default both)")
    parser.add_argument("--elements", type=int, default=200, help="number of elements (default 200)")
    parser.add_argument("--order", type=int, choices=(1, 2), default=2, help="element order (default 2)")
    parser.add_argument("--volume-fraction", type=float, default=0.58,
                        help="constant volume fraction (default 0.58)")
    parser.add_argument("--grading", type=float, default=2.0,
                        help="mesh grading exponent >= 1 towards the surface (default 2; 1 is uniform)")
    parser.add_argument("--output", default=None, metavar="DIR",
                        help="directory for profile_<model>.h5 and profiles.png (created if "
                             "missing); nothing is written without it")
    parser.set_defaults(handler=run_solve)


def _rheologies(choice: str):
    from rheology import AnisotropicRheology, MuIRheology

    if choice == "both":
        return [AnisotropicRheology(), MuIRheology()]
    return [AnisotropicRheology()] if choice == "anisotropic" else [MuIRheology()]


def _format_table(profiles) -> str:
    import numpy as np

    lines = []
    for profile in profiles:
        summary = profile.summary()
        lines.append(
            f"{summary['rheology']}: {summary['status']}, theta = {summary['theta_deg']:g} deg, "
            f"h = {profile.height:g}, Q = {summary['flow_rate']:.6g}, "
            f"u_mean = {summary['depth_averaged_velocity']:.6g}, "
            f"u_surface = {summary['surface_velocity']:.6g}, "
            f"tau_base = {summary['basal_shear_stress']:.6g}, "
            f"sigma_zz_base = {summary['basal_sigma_zz']:.6g}"
        )
    header = f"{'model':>12} {'z':>8} {'u':>10} {'shear_rate':>11} {'I':>8} {'sigma_zz':>10} " \
             f"{'sigma_xz':>10} {'K':>7} {'K_y':>7}"
    lines.append(header)
    for profile in profiles:
        for fraction in TABLE_FRACTIONS:
            i = int(np.argmin(np.abs(profile.z - fraction * profile.height)))
            K = profile.K[i] if profile.K is not None else math.nan
            K_y = profile.K_y[i] if profile.K_y is not None else math.nan
            lines.append(
                f"{profile.rheology_name:>12} {profile.z[i]:8.3f} {profile.u[i]:10.5g} "
                f"{profile.shear_rate[i]:11.5g} {profile.inertial_number[i]:8.4f} "
                f"{profile.sigma_zz[i]:10.5g} {profile.sigma_xz[i]:10.5g} {K:7.4f} {K_y:7.4f}"
            )
    return "\n".join(lines)


@styled
def profiles_figure(profiles):
    """Figure: velocity, shear rate, inertial number and normal-stress ratios of ``profiles``
    (``FlowProfile``s at one θ and h) along z; a ``matplotlib.figure.Figure``."""
    import numpy as np
    from matplotlib.ticker import MaxNLocator

    figure, axes = new_figure((15, 5), nrows=1, ncols=4, sharey=True)
    styles = {"anisotropic": dict(color="C3", ls="-"), "mu-i": dict(color="C0", ls="--")}
    for profile in profiles:
        style = styles.get(profile.rheology_name, dict(ls=":"))
        label = profile.rheology_name + ("" if profile.status == "flowing"
                                         else f" ({profile.status})")
        axes[0].plot(profile.u, profile.z, label=label, **style)
        axes[1].plot(profile.shear_rate, profile.z, label=label, **style)
        axes[2].plot(profile.inertial_number, profile.z, label=label, **style)
        if profile.K is not None:
            axes[3].plot(profile.K, profile.z, label=f"K, {label}", **{**style, "color": "C1"})
            axes[3].plot(profile.K_y, profile.z, label=f"K_y, {label}",
                         **{**style, "color": "C4"})
    for ax, xlabel in zip(axes, ("velocity u", r"shear rate $\dot\gamma$", "inertial number I",
                                 "stress ratios K, K_y")):
        ax.set_xlabel(xlabel)
        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.legend(loc="best")
    # a uniform bulk I on a scale from 0 (the surface points' errors would set the scale)
    axes[2].set_xlim(0, 2 * max(float(np.median(p.inertial_number)) for p in profiles))
    axes[3].set_xlim(0.6, 1.4)
    axes[0].set_ylabel("height z [d]")
    first = profiles[0]
    figure.suptitle(f"Steady chute flow, θ = {first.theta_deg:g}°, h = {first.height:g}")
    return figure


def run_solve(args: argparse.Namespace) -> int:
    """Handler of ``chute solve``; returns 0, or 1 if a model has no steady flow."""
    from rheology.errors import NoSteadyFlowError

    from .density import ConstantVolumeFraction
    from .problem import ChuteProblem
    from .steady import solve_steady

    if args.output is not None:
        check_output_directory(args.output, "--output")
    density = ConstantVolumeFraction(args.volume_fraction)
    profiles, failures = [], []
    for rheology in _rheologies(args.rheology):
        problem = ChuteProblem(
            theta_deg=args.theta_deg, height=args.height, rheology=rheology, density=density,
            element_order=args.order, n_elements=args.elements, mesh_grading=args.grading,
        )
        try:
            profiles.append(solve_steady(problem))
        except NoSteadyFlowError as error:
            if args.rheology != "both":
                raise
            failures.append(error)
            print(f"{rheology.name}: {error}", file=sys.stderr)
    if not profiles:
        raise failures[0]
    print(_format_table(profiles))
    if args.output is not None:
        os.makedirs(args.output, exist_ok=True)
        for profile in profiles:
            path = os.path.join(args.output, f"profile_{profile.rheology_name}.h5")
            profile.write(path)
            print(f"wrote {path}")
        figure_path = save_figure(profiles_figure(profiles),
                                  os.path.join(args.output, "profiles.png"))
        print(f"wrote {figure_path}")
    return 1 if failures else 0


# --- chute compare ------------------------------------------------------------------------


def _register_compare(subparsers) -> None:
    """Add ``chute compare``: DEM profiles beside the continuum models."""
    from .compare import COEFFICIENT_CHOICES, MODELS

    parser = subparsers.add_parser(
        "compare",
        help="DEM profiles beside the continuum models (default: shipped dataset)",
        description=(
            "Solve the steady chute flow with each continuum model (non-local fluidity around "
            "the anisotropic model, anisotropic, mu(I)) at each DEM inclination with the DEM's "
            "mass per area, and write a Markdown report, JSON and figures beside the DEM "
            "profiles. The models' coefficients are calibrated on the files (Sec. V C, VI; "
            "with nu(I); the non-local A, l_b and friction law on the velocity profiles and the "
            "stopping heights) and/or the paper's (--coefficients): by default both for several runs, "
            "the paper's for a single run. Without files, uses the reference dataset and "
            "stopping heights shipped in dem_reference/data/reference."
        ),
    )
    parser.add_argument("profiles", nargs="*", help="DEM profile files (default: the shipped dataset)")
    parser.add_argument("--width", type=float, default=1.0, help="coarse-graining width w (default 1)")
    parser.add_argument("--output", default="chute-compare", metavar="DIR",
                        help="output directory (default ./chute-compare)")
    parser.add_argument("--coefficients", choices=COEFFICIENT_CHOICES, default="auto",
                        help="calibrated on the files, the paper's (no calibration), or both; "
                             "auto (default): both for several runs, the paper's for one")
    parser.add_argument("--elements", type=int, default=200, help="P2 elements per solve (default 200)")
    parser.add_argument("--stopping", default=None, metavar="FILE",
                        help="DEM stopping heights (the JSON of chute dem --reference, "
                             "stopping_heights.json; default: the shipped one without files)")
    parser.add_argument("--weakening", action=argparse.BooleanOptionalAction, default=None,
                        help="fit the calibrated non-local model's friction weakening too (its h_stop "
                             "is then a fold below h_start); default: when there are stopping heights, "
                             "whose dependence on the inclination F5 alone cannot follow")
    parser.add_argument("--cooperativity-decay", action=argparse.BooleanOptionalAction, default=None,
                        help="fit the calibrated non-local model's cooperativity decay too, beta_xi and "
                             "mu_xi (its cooperativity length is A d/sqrt(|mu - mu_s| + beta_xi (|mu - mu_s| "
                             "+ mu_xi) I/(1 + I/I_xi)) in a flow); "
                             "default: when there are stopping heights")
    _add_conduction_argument(parser)
    _add_summary_weight_arguments(parser)
    parser.add_argument("--models", nargs="+", choices=[m.name for m in MODELS], default=None, metavar="MODEL",
                        help="the continuum models to compare, of " + ", ".join(m.name for m in MODELS)
                             + " (default: all; without non-local nothing is fitted beyond the local models)")
    parser.set_defaults(handler=run_compare)


def _add_conduction_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--conduction", action="store_true",
                        help="also fit the conduction strength kappa of the non-local model: its reaction is "
                             "divided by 1 + kappa X^n where the fluidity is X times the homogeneous flow's, "
                             "so the layer below the free surface keeps the fluidity of the flow beneath")


def _add_summary_weight_arguments(parser) -> None:
    from .fluidity_calibration import FLOW_RATE_WEIGHT, SURFACE_VELOCITY_WEIGHT

    parser.add_argument("--surface-velocity-weight", type=float, default=SURFACE_VELOCITY_WEIGHT, metavar="W",
                        help="weight of each run's relative surface-velocity error in the non-local fit, "
                             "beside its velocity profile's relative L2 error (default %(default)g)")
    parser.add_argument("--flow-rate-weight", type=float, default=FLOW_RATE_WEIGHT, metavar="W",
                        help="weight of each run's relative flow-rate error in the non-local fit "
                             "(default %(default)g)")


def _summary_weights(args) -> dict[str, float]:
    """--surface-velocity-weight and --flow-rate-weight, checked, as the keywords of
    ``calibrate_nonlocal`` and ``compare``."""
    weights = {name: getattr(args, name) for name in ("surface_velocity_weight", "flow_rate_weight")}
    for name, value in weights.items():
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value:g}")
    return weights


def stopping_observations(path=None):
    """StoppingObservation list from a stopping-heights JSON file (default: the shipped one)."""
    from dem_reference.reference import reference_stopping_heights

    from .fluidity_calibration import StoppingObservation

    directory = None if path is None else os.path.dirname(os.path.abspath(path))
    if path is not None and not os.path.isfile(path):
        raise FileNotFoundError(f"stopping heights {path}: no such file")
    heights = reference_stopping_heights(directory, name=None if path is None else os.path.basename(path))
    return [StoppingObservation(h.theta_deg, h.height, h.half_width, h.mass_per_area) for h in heights]


#: The shipped fit of the non-local coefficients to the shipped dataset (the ``nonlocal``
#: section of ``chute calibrate``'s calibration.json; used when its key matches).
NONLOCAL_FIT_FILE = "nonlocal_calibration.json"


def stored_nonlocal_fits() -> dict:
    """``{key: fit}`` of the shipped non-local fit (empty if there is none)."""
    import json

    from dem_reference.reference import reference_directory

    path = reference_directory() / NONLOCAL_FIT_FILE
    if not path.is_file():
        return {}
    document = json.loads(path.read_text())
    return {document["key"]: document}


def run_compare(args: argparse.Namespace) -> int:
    """Handler of ``chute compare``."""
    from .compare import MODELS, compare, write_report
    from .fluidity_calibration import FLOW_RATE_WEIGHT, SURFACE_VELOCITY_WEIGHT

    files = [str(check_input_file(path, "profiles file")) for path in args.profiles]
    weights = _summary_weights(args)
    models = MODELS if args.models is None else tuple(m for m in MODELS if m.name in args.models)
    check_output_directory(args.output, "--output")
    stopping = [] if args.stopping is None else stopping_observations(check_input_file(args.stopping, "--stopping"))
    if not files:
        from dem_reference.reference import reference_files

        files = [str(f) for f in reference_files()]  # FileNotFoundError says how to regenerate
        if args.stopping is None:
            try:
                stopping = stopping_observations()
            except FileNotFoundError as missing:  # profiles without stopping heights still compare
                print(f"note: {missing}", file=sys.stderr)
        stored = stored_nonlocal_fits()
    else:
        stored = {}

    def before_nonlocal_fit():
        print("the non-local coefficients are fitted to these runs: one steady solve per run and "
              "trial, minutes for many runs", file=sys.stderr)

    comparison = compare(files, width=args.width, coefficients=args.coefficients,
                         n_elements=args.elements, stopping=stopping, stored_fits=stored,
                         before_nonlocal_fit=before_nonlocal_fit, weakening=args.weakening,
                         cooperativity_decay=args.cooperativity_decay, conduction=args.conduction,
                         models=models, **weights)
    if comparison.calibration is not None:
        print(comparison.calibration.format_table())
        print()
    print(comparison.format_table())
    options = [] if args.coefficients == "auto" else ["--coefficients", args.coefficients]
    if args.weakening is not None:
        options.append("--weakening" if args.weakening else "--no-weakening")
    if args.cooperativity_decay is not None:
        options.append("--cooperativity-decay" if args.cooperativity_decay else "--no-cooperativity-decay")
    if args.conduction:
        options.append("--conduction")
    defaults = {"surface_velocity_weight": SURFACE_VELOCITY_WEIGHT, "flow_rate_weight": FLOW_RATE_WEIGHT}
    for name, value in weights.items():
        if value != defaults[name]:
            options += [f"--{name.replace('_', '-')}", f"{value:g}"]
    if args.width != 1.0:
        options += ["--width", f"{args.width:g}"]
    if args.models is not None:
        options += ["--models", *(shlex.quote(m.name) for m in models)]
    written = write_report(comparison, args.output,
                           command=" ".join(["chute compare", *args.profiles, *options]))
    print(f"report: {written[0]} ({len(written) - 1} more files in {args.output})")
    return 0


# --- chute calibrate ------------------------------------------------------------------------


def _register_calibrate(subparsers) -> None:
    """Add ``chute calibrate``: the local models (Eqs 40-41, nu(I)) and the non-local fluidity."""
    parser = subparsers.add_parser(
        "calibrate",
        help="fit the mu(I), anisotropic and non-local rheologies and nu(I) to DEM profile files",
        description=(
            "Select the bulk of each steady profile (Sec. V C), fit Eqs 40a-d, Eq 41 and "
            "nu(I) = nu_0 - a I by nonlinear least squares, then the non-local fluidity's A and "
            "l_b around the calibrated anisotropic model (velocity profiles of every run and, "
            "with --stopping, the DEM stopping heights); print the coefficients with standard "
            "errors beside the paper's, and write calibration.json and figures like Figs 10-11 "
            "into --output."
        ),
    )
    parser.add_argument("profiles", nargs="+", help="profile files (HDF5, one per run)")
    parser.add_argument("--width", type=float, default=1.0,
                        help="coarse-graining width w to calibrate on (default 1.0)")
    parser.add_argument("--output", default="chute-calibrate",
                        help="output directory (default ./chute-calibrate)")
    parser.add_argument("--base-margin", type=float, default=1.0,
                        help="bulk starts 2w + this above the base (d, default 1)")
    parser.add_argument("--surface-margin", type=float, default=1.0,
                        help="bulk ends 2w + this below the surface (d, default 1)")
    parser.add_argument("--tolerance", type=float, default=0.10,
                        help="admissible relative deviation of I from its bulk value (0.10)")
    parser.add_argument("--allow-unsteady", action="store_true",
                        help="accept profiles without a 'steady' status")
    parser.add_argument("--stopping", default=None, metavar="FILE",
                        help="DEM stopping heights (stopping_heights.json of chute dem --reference) "
                             "fitted by the non-local model beside the profiles")
    parser.add_argument("--local-only", action="store_true",
                        help="fit the local models and nu(I) only (no non-local fit)")
    parser.add_argument("--stopping-weight", type=float, default=None, metavar="W",
                        help="weight of each stopping height in the non-local fit against one run's "
                             "velocity profile (default 1; 0: compared, not fitted)")
    parser.add_argument("--nonlocal-around", choices=("calibrated", "paper"), default="calibrated",
                        help="local branch of the non-local fit: the anisotropic model calibrated "
                             "here, its friction law refitted with A and l_b (default), or the paper's "
                             "as it is (how the defaults of rheology.NonlocalCoefficients were fitted)")
    parser.add_argument("--fixed-friction", action="store_true",
                        help="with --nonlocal-around calibrated: fit A and l_b only, around the friction "
                             "law calibrated on the bulk")
    parser.add_argument("--weakening", action=argparse.BooleanOptionalAction, default=None,
                        help="also fit the friction weakening (delta mu, I_w) of the non-local model, "
                             "which makes its h_stop a fold below h_start; default: when stopping "
                             "heights are fitted (--stopping, --stopping-weight > 0)")
    parser.add_argument("--cooperativity-decay", action=argparse.BooleanOptionalAction, default=None,
                        help="also fit the cooperativity decay beta_xi, mu_xi of the non-local model (its "
                             "cooperativity length is A d/sqrt(|mu - mu_s| + beta_xi (|mu - mu_s| + mu_xi) "
                             "I/(1 + I/I_xi)) in a flow); "
                             "default: when stopping heights are fitted (--stopping, --stopping-weight > 0)")
    _add_conduction_argument(parser)
    _add_summary_weight_arguments(parser)
    parser.add_argument("--nonlocal-start", default=None, metavar="FILE",
                        help="start the non-local fit from the fit in FILE (a calibration.json of chute "
                             "calibrate, or the shipped nonlocal_calibration.json): its non-local "
                             "coefficients and, when the friction law is fitted, its friction law "
                             "(default: A = 0.9, l_b = 1 d and the bulk friction law)")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")
    parser.set_defaults(handler=run_calibrate)


def run_calibrate(args: argparse.Namespace) -> int:
    """Handler of ``chute calibrate``."""
    import json

    from rheology import AnisotropicRheology
    from rheology.atomic import atomic_write_text
    from rheology.calibration import PAPER_ANISOTROPIC, BulkSelection, calibrate, load_profiles

    from .density import LinearVolumeFraction
    from .fluidity_calibration import (STOPPING_WEIGHT, FlowObservation, calibrate_nonlocal,
                                       cooperativity_decay_by_default, fit_key, fit_start, weakening_by_default)

    paths = [str(check_input_file(path, "profiles file")) for path in args.profiles]
    weights = _summary_weights(args)
    check_output_directory(args.output, "--output")
    around_paper = args.nonlocal_around == "paper"
    fit_friction = not (around_paper or args.fixed_friction)
    start = None
    if args.nonlocal_start is not None:
        start_path = check_input_file(args.nonlocal_start, "--nonlocal-start")
        try:
            with open(start_path, encoding="utf-8") as stream:
                start = json.load(stream)
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ValueError(f"--nonlocal-start {start_path}: not JSON ({error})") from None
        if args.local_only:
            raise ValueError("--nonlocal-start starts the non-local fit, which --local-only leaves out")
        # checked before the fits: a fit, around the model chute calibrate fits
        fit_start(start, AnisotropicRheology(), fit_friction)
    stopping = [] if args.stopping is None else stopping_observations(check_input_file(args.stopping, "--stopping"))
    selection = BulkSelection(base_margin=args.base_margin, surface_margin=args.surface_margin,
                              inertial_tolerance=args.tolerance)
    loaded = [load_profiles(path) for path in paths]  # read once, for both fits
    result = calibrate([p for p, _ in loaded], width=args.width, selection=selection,
                       require_steady=not args.allow_unsteady, labels=[label for _, label in loaded])
    print(result.format_table())
    payload = result.to_dict()
    if not args.local_only:
        closure = LinearVolumeFraction.from_fit(result.density)
        observations = [FlowObservation.from_profiles(p, args.width, label) for p, label in loaded]
        local = AnisotropicRheology(PAPER_ANISOTROPIC if around_paper else result.anisotropic)
        print("\nfitting the non-local fluidity (one steady solve per run and trial)...", flush=True)
        weight = STOPPING_WEIGHT if args.stopping_weight is None else args.stopping_weight
        weakening = weakening_by_default(stopping, weight) if args.weakening is None else args.weakening
        decay = (cooperativity_decay_by_default(stopping, weight) if args.cooperativity_decay is None
                 else args.cooperativity_decay)
        # what is fitted: the keywords of both calibrate_nonlocal and fit_key
        options = {"stopping_weight": weight, "fit_friction": fit_friction, "fit_weakening": weakening,
                   "fit_cooperativity_decay": decay, "fit_conduction": args.conduction, **weights}
        if start is not None:
            options["initial"], local = fit_start(start, local, fit_friction)
        fit = calibrate_nonlocal(observations, local, closure, stopping, **options)
        print(fit.format_table())
        payload["nonlocal"] = {"key": fit_key(observations, local, closure, stopping, **options), **fit.to_dict()}
        if start is not None:
            payload["nonlocal"]["initial"] = options["initial"].to_dict()
    os.makedirs(args.output, exist_ok=True)
    path = os.path.join(args.output, "calibration.json")
    atomic_write_text(path, json.dumps(payload, indent=2, default=float))
    written = [path]
    if not args.no_figures:
        from rheology.calibration_plots import write_calibration_figures

        written += write_calibration_figures(result, args.output)
    print("wrote " + ", ".join(written))
    return 0
