"""What the DEM shows near the base and the free surface: I(z)/I_loc(tan θ) of the reference runs.

The boundary conditions of the non-local fluidity (``rheology.fluidity``) are chosen from this
table: the inertial number of each shipped reference run (coarse-grained at w = 1) at fixed
heights above the base and below the surface z_s, divided by the local model's uniform
I(tan θ) (the anisotropic model calibrated on the same runs), the friction −σ_xz/σ_zz there,
and the velocity at the base z = 0 as a slip length u(0)/γ̇(0) and as a fraction of u(z_s).

With ``--nonlocal`` each run's row is followed by the same ratios of the calibrated non-local
model's steady flow holding the run's mass (``chute compare``'s "non-local (calibrated)": the
stored fit for the shipped dataset, else fitted to the files first, minutes), its heights
measured from its own surface h, divided by the same I_loc.

    python benchmarks/fluidity_boundary_layers.py [FILES...] [--nonlocal]
"""

from __future__ import annotations

import argparse
import math
import os

import numpy as np

from rheology import AnisotropicRheology, Profiles, calibrate
from rheology.calibration import profile_points, surface_height

HEIGHTS_ABOVE_BASE = (0.5, 1.0, 2.0, 3.0, 5.0)
DEPTHS_BELOW_SURFACE = (3.0, 2.0, 1.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", help="profiles files (default: the shipped reference dataset)")
    parser.add_argument("--width", type=float, default=1.0)
    parser.add_argument("--nonlocal", action="store_true", dest="with_nonlocal",
                        help="also the calibrated non-local model's ratios, one row below each run's")
    args = parser.parse_args(argv)
    if args.files:
        files = args.files
    else:
        from dem_reference.reference import reference_files

        files = reference_files()
    profiles = [Profiles.read(f) for f in files]
    local = AnisotropicRheology(calibrate(profiles, width=args.width).anisotropic)
    models = _nonlocal_profiles(files, args.width, shipped=not args.files) if args.with_nonlocal else {}
    head = " ".join(f"z={z:g}" for z in HEIGHTS_ABOVE_BASE) + " | " + \
        " ".join(f"zs-{d:g}" for d in DEPTHS_BELOW_SURFACE)
    print(f"{'run':28s} {'z_s':>5s} {'I_loc':>6s}  I/I_loc at {head}   (mu = -sxz/szz: min-max)"
          "   u(0)/shear rate(0)   u(0)/u(z_s)")
    for path, p in zip(files, profiles):
        s = p.width(args.width)
        points = profile_points(s)
        z, I = points["z"], points["inertial_number"]
        z_s = surface_height(z, points["volume_fraction"])
        stress = np.asarray(s["stress"])
        mu = -stress[:, 0, 2] / stress[:, 2, 2]
        theta = float(p.provenance["theta_deg"])
        I_loc = float(local.inertial_number(math.tan(math.radians(theta))))
        inside = (z > 1.0) & (z < z_s - 1.0)
        u = np.asarray(s["velocity"])[:, 0]
        u_base = float(np.interp(0.0, z, u))
        slip_length = u_base / float(np.interp(0.0, z, points["shear_rate"]))
        print(f"{str(getattr(path, 'name', path)):28s} {z_s:5.1f} {I_loc:6.3f}  {_ratios(z, I, z_s, I_loc)}"
              f"   ({mu[inside].min():.3f}-{mu[inside].max():.3f})"
              f"   {slip_length:5.2f} d   {u_base / float(np.interp(z_s, z, u)):6.4f}")
        model = models.get(os.path.basename(str(path)))
        if model is not None:
            print(f"{'  non-local (calibrated)':28s} {model.height:5.1f} {'':6s}  "
                  + _ratios(model.z, model.inertial_number, model.height, I_loc))
    return 0


def _ratios(z, I, surface: float, I_loc: float) -> str:
    """I/I_loc at the heights above the base | below ``surface``, formatted."""
    above = [float(np.interp(h, z, I)) / I_loc for h in HEIGHTS_ABOVE_BASE]
    below = [float(np.interp(surface - d, z, I)) / I_loc for d in DEPTHS_BELOW_SURFACE]
    return " ".join(f"{r:5.2f}" for r in above) + " | " + " ".join(f"{r:5.2f}" for r in below)


def _nonlocal_profiles(files, width: float, shipped: bool) -> dict:
    """{file name: FlowProfile} of the calibrated non-local model, as in ``chute compare``
    (``shipped``: the shipped dataset, with its stopping heights and stored fit)."""
    from solver.commands import stopping_observations, stored_nonlocal_fits
    from solver.compare import MODELS, compare

    comparison = compare([str(f) for f in files], width=width, coefficients="calibrated", models=MODELS[:1],
                         stopping=stopping_observations() if shipped else (),
                         stored_fits=stored_nonlocal_fits() if shipped else {})
    return {item.dem.label: item.models[0].profile for item in comparison.inclinations
            if item.models[0].profile is not None}


if __name__ == "__main__":
    raise SystemExit(main())
