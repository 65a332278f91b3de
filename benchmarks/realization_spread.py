"""Base realizations of the reference runs: their spread, and the calibrated non-local model against each.

A reference run's seed draws its rough base and its insertion, so the same run with another
seed is another realization of the same flow (``chute dem --reference --reference-seed S``);
the shipped runs with N < 1000 are themselves ensembles of three realizations, whose own
profiles stay in the work directory of ``chute dem --reference`` as ``<run>_seed<S>.h5``.
For every shipped run that is also in one or more of the directories given (as ``<run>.h5``
or as realizations ``<run>_seed<S>.h5``), this prints each realization's flow rate
q = ∫ρu dz, surface velocity u_s and the relative L2 difference of its velocity profile from
the shipped one, then the calibrated non-local model's errors (``chute compare``'s
"non-local (calibrated)": the stored fit of the shipped dataset) against each, and, for a
shipped run of one realization, against the ensemble average of it and the others (velocity
averaged on the shipped grid, q and u_s averaged), with the definitions of ``chute compare``.

    chute dem --reference --reference-runs reference_theta26_n1030 --reference-seed 2014 \
        --reference-dir S2014 --output S2014-work
    python benchmarks/realization_spread.py S2014
    python benchmarks/realization_spread.py chute-reference-work   # an ensemble's realizations
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def ensemble_average(observations):
    """The FlowObservation of the mean of several realizations: u averaged on the first one's
    grid (up to the lowest surface among them), q, u_s and z_s averaged."""
    from solver.fluidity_calibration import FlowObservation

    first = observations[0]
    top = min(float(o.z[-1]) for o in observations)
    z = first.z[first.z <= top]
    u = np.mean([np.interp(z, o.z, o.u) for o in observations], axis=0)
    return FlowObservation(f"mean of {len(observations)}", first.theta_deg, first.mass, z, u,
                           float(np.mean([o.surface_height for o in observations])),
                           float(np.mean([o.flow_rate for o in observations])),
                           float(np.mean([o.surface_velocity for o in observations])))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directories", nargs="+", metavar="DIR",
                        help="directories of reference runs made with other seeds")
    parser.add_argument("--width", type=float, default=1.0, help="coarse-graining width (default 1)")
    args = parser.parse_args(argv)

    from dem_reference.reference import reference_files
    from rheology.profiles import Profiles
    from solver.commands import stopping_observations, stored_nonlocal_fits
    from solver.compare import MODELS, compare
    from solver.fluidity_calibration import FlowObservation, RunFit, profile_error

    shipped = {path.name: path for path in reference_files()}

    def realizations(directory, name):
        stem = Path(name).stem
        found = [directory / name] if (directory / name).is_file() else []
        return found + sorted(directory.glob(f"{stem}_seed*.h5"))

    others = {name: [p for d in args.directories for p in realizations(Path(d), name)] for name in shipped}
    others = {name: paths for name, paths in others.items() if paths}
    if not others:
        parser.error("none of the shipped runs is in " + ", ".join(args.directories))
    comparison = compare([str(p) for p in shipped.values()], width=args.width, coefficients="calibrated",
                         models=MODELS[:1], stopping=stopping_observations(), stored_fits=stored_nonlocal_fits())
    model_flows = {item.dem.label: item.models[0].profile for item in comparison.inclinations}

    def observation(path):
        profiles = Profiles.read(path)
        seeds = np.atleast_1d(profiles.provenance.get("seeds", profiles.provenance.get("seed", "?")))
        label = "seed " + "+".join(str(s) for s in seeds) if seeds.size < 3 else f"{seeds.size} seeds"
        return (FlowObservation.from_profiles(profiles, args.width, label),
                int(profiles.provenance.get("n_accumulations", 1)) > 1)

    print(f"{'run':28s} {'realization':16s} {'q':>8s} {'u_s':>7s} {'profile vs shipped':>18s}   "
          "non-local (calibrated): q, u_s, profile")
    for name, paths in sorted(others.items()):
        reference, is_ensemble = observation(shipped[name])
        observations = [reference] + [observation(p)[0] for p in paths]
        flow = model_flows.get(name)
        for obs in observations + ([] if is_ensemble else [ensemble_average(observations)]):
            spread = profile_error(obs.z, obs.u, reference.z, reference.u) if obs is not reference else 0.0
            line = f"{name:28s} {obs.label:16s} {obs.flow_rate:8.4g} {obs.surface_velocity:7.4g} {100 * spread:17.1f}%"
            if flow is not None:
                fit = RunFit.of(flow, obs)
                line += (f"   {100 * fit.flow_rate_error:+6.1f}% {100 * fit.surface_velocity_error:+6.1f}% "
                         f"{100 * fit.profile_error:5.1f}%")
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
