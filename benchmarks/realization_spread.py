"""Base realizations of the reference runs: their spread, and the calibrated non-local model against each.

A reference run's seed draws its rough base and its insertion, so the same run with another
seed is another realization of the same flow (``chute dem --reference --reference-seed S``).
For every shipped run that is also in one or more directories of such realizations, this
prints each realization's flow rate q = ∫ρu dz, surface velocity u_s and the relative L2
difference of its velocity profile from the shipped one, then the calibrated non-local
model's errors (``chute compare``'s "non-local (calibrated)": the stored fit of the shipped
dataset) against each realization and against their ensemble average (velocity averaged on
the shipped grid, q and u_s averaged), with the definitions of ``chute compare``.

    chute dem --reference --reference-runs reference_theta26_n345 --reference-seed 2014 \\
        --reference-dir S2014 --output S2014-work
    chute dem --reference --reference-runs reference_theta26_n345 --reference-seed 2015 \\
        --reference-dir S2015 --output S2015-work
    python benchmarks/realization_spread.py S2014 S2015
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def relative_l2(z, u, z_ref, u_ref) -> float:
    """‖u − u_ref‖/‖u_ref‖ on the grid ``z_ref`` (u interpolated there, held beyond its end):
    one DEM realization against another."""
    on_grid = np.interp(z_ref, z, u, right=u[-1])
    return float(np.sqrt(np.mean((on_grid - u_ref) ** 2)) / np.sqrt(np.mean(u_ref ** 2)))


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
    from solver.fluidity_calibration import FlowObservation, RunFit

    shipped = {path.name: path for path in reference_files()}
    others = {name: [Path(d) / name for d in args.directories if (Path(d) / name).is_file()]
              for name in shipped}
    others = {name: paths for name, paths in others.items() if paths}
    if not others:
        parser.error("none of the shipped runs is in " + ", ".join(args.directories))
    comparison = compare([str(p) for p in shipped.values()], width=args.width, coefficients="calibrated",
                         models=MODELS[:1], stopping=stopping_observations(), stored_fits=stored_nonlocal_fits())
    model_flows = {item.dem.label: item.models[0].profile for item in comparison.inclinations}

    def observation(path):
        profiles = Profiles.read(path)
        return FlowObservation.from_profiles(profiles, args.width, f"seed {profiles.provenance.get('seed', '?')}")

    print(f"{'run':28s} {'realization':12s} {'q':>8s} {'u_s':>7s} {'profile vs shipped':>18s}   "
          "non-local (calibrated): q, u_s, profile")
    for name, paths in sorted(others.items()):
        observations = [observation(shipped[name])] + [observation(p) for p in paths]
        flow = model_flows.get(name)
        reference = observations[0]
        for obs in observations + [ensemble_average(observations)]:
            spread = relative_l2(obs.z, obs.u, reference.z, reference.u) if obs is not reference else 0.0
            line = f"{name:28s} {obs.label:12s} {obs.flow_rate:8.4g} {obs.surface_velocity:7.4g} {100 * spread:17.1f}%"
            if flow is not None:
                fit = RunFit.of(flow, obs)
                line += (f"   {100 * fit.flow_rate_error:+6.1f}% {100 * fit.surface_velocity_error:+6.1f}% "
                         f"{100 * fit.profile_error:5.1f}%")
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
