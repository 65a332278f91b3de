"""The per-run tables of docs/validation.md, computed from the shipped reference profiles.

For each shipped run (w = 1 profiles; reduced kinetic stress, Eq 34, as in the calibration):
bulk medians of the objective stress variables beside the paper's anisotropic model at the
run's bulk I (Eqs 40–44), and the base and surface layers where the local models fail
(u at the base, I one diameter above the base and below the surface, bulk fraction of the
depth). Bulk points follow ``rheology.calibration.BulkSelection`` (Sec. V C).

    python benchmarks/validation_tables.py            # the shipped dataset
    python benchmarks/validation_tables.py FILES...   # other profile files

With ``--compare DIR/comparison.json`` (of ``chute compare --output DIR``) it prints instead the
DEM-versus-continuum tables: flow rate, surface velocity and bulk I of the DEM and each model's
relative error, and each model's velocity profile error. Runs are named by θ and
N = M l_x l_y with the reference runs' 10 d × 5 d base (the file holds M, not the box).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from rheology import AnisotropicRheology
from rheology.calibration import BulkSelection, profile_points, select_bulk
from rheology.profiles import Profiles

WIDTH = 1.0


def run_tables(path) -> tuple[dict, dict]:
    """(bulk medians, boundary-layer values) of one profile file at w = 1."""
    profiles = Profiles.read(path)
    theta_deg = float(profiles.provenance["theta_deg"])
    profile_set = profiles.width(WIDTH)
    points = profile_points(profile_set)
    selection = select_bulk(points, WIDTH, BulkSelection(),
                            float(profiles.provenance.get("base_height", 0.0)))
    bulk = selection["bulk"]
    bulk_I = float(selection["bulk_inertial_number"])
    paper = AnisotropicRheology()

    def median(name):
        return float(np.median(points[name][bulk]))

    medians = {
        "theta_deg": theta_deg, "n_flow": int(profiles.provenance["n_flow"]), "bulk_I": bulk_I,
        "mu": median("friction"), "tan_theta": math.tan(math.radians(theta_deg)),
        "sigma_zz_over_p": median("pressure_ratio"),
        "lag_deg": median("lag_angle_deg"), "lag_deg_paper": math.degrees(float(paper.lag_angle(bulk_I))),
        "lambda12": median("eigenvalue_ratio"), "lambda12_paper": float(paper.eigenvalue_ratio(bulk_I)),
        "sd": median("deviatoric_ratio"), "sd_paper": float(paper.deviatoric_ratio(bulk_I)),
        "K": median("K"), "K_paper": float(paper.stress_ratio_xx(bulk_I)),
        "K_y": median("K_y"), "K_y_paper": float(paper.stress_ratio_yy(bulk_I)),
        "nu": median("volume_fraction"),
    }
    z = points["z"]
    z_surface = float(selection["surface_height"])
    velocity = np.asarray(profile_set["velocity"])[:, 0]
    inertial = points["inertial_number"]
    z_bulk = z[bulk]
    boundary = {
        "u_base": float(np.interp(0.0, z, velocity)),
        "I_base": float(np.interp(1.0, z, inertial)),
        "bulk_I": bulk_I,
        "I_surface": float(np.interp(z_surface - 1.0, z, inertial)),
        "z_surface": z_surface,
        "bulk_range": (float(z_bulk.min()), float(z_bulk.max())),
        "bulk_fraction": float((z_bulk.max() - z_bulk.min()) / z_surface),
    }
    return medians, boundary


#: Column titles of the comparison tables, per chute compare variant label.
SHORT_NAMES = {"non-local (calibrated)": "non-local (cal.)", "anisotropic (calibrated)": "aniso (cal.)",
               "mu(I) (calibrated)": "μ(I) (cal.)", "non-local (paper)": "non-local (paper)",
               "anisotropic (paper)": "aniso (paper)", "mu(I) (paper)": "μ(I) (paper)"}


def comparison_tables(path) -> None:
    """Print the DEM-versus-continuum tables of a chute compare comparison.json."""
    import json

    with open(path) as handle:
        document = json.load(handle)
    runs = document["inclinations"]
    labels = [label for label in SHORT_NAMES if label in runs[0]["models"]]

    def run_name(run):
        n_flow = round(run["mass"] * 50.0)  # the reference runs' 10 d × 5 d base
        return f"{run['theta_deg']:g}°, N = {n_flow}"

    for key, title, digits in (("flow_rate", "q = ∫ρu dz", 4), ("surface_velocity", "u_s", 4),
                               ("bulk_inertial_number", "bulk I", 4)):
        print(f"| run | {title}: DEM | " + " | ".join(SHORT_NAMES[label] for label in labels) + " |")
        print("|---|---|" + "---|" * len(labels))
        for run in runs:
            cells = [f"{100 * run['models'][label][f'relative_error_{key}']:+.1f}%".replace("-", "−")
                     for label in labels]
            print(f"| {run_name(run)} | {run['dem'][key]:.{digits}g} | " + " | ".join(cells) + " |")
        print()
    print("| run | " + " | ".join(SHORT_NAMES[label] for label in labels) + " |")
    print("|---|" + "---|" * len(labels))
    for run in runs:
        cells = [f"{100 * run['models'][label]['profile_error']:.1f}%" for label in labels]
        print(f"| {run_name(run)} | " + " | ".join(cells) + " |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", help="profile files (default: the shipped dataset)")
    parser.add_argument("--compare", metavar="JSON", help="comparison.json of chute compare: print its tables")
    args = parser.parse_args(argv)
    if args.compare:
        comparison_tables(args.compare)
        return 0
    files = args.files
    if not files:
        from dem_reference.reference import reference_files

        files = reference_files()
    rows = [run_tables(f) for f in files]
    print("| run | bulk I | μ = −σxz/σzz (tan θ) | σzz/p | Δφ [deg] (paper) | Λ12 (paper) | "
          "s_D* (paper) | K (paper) | K_y (paper) | ν |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for m, _ in rows:
        print(f"| {m['theta_deg']:g}°, N = {m['n_flow']} | {m['bulk_I']:.3f} | {m['mu']:.4f} ({m['tan_theta']:.4f}) | "
              f"{m['sigma_zz_over_p']:.3f} | {m['lag_deg']:.2f} ({m['lag_deg_paper']:.2f}) | "
              f"{m['lambda12']:.3f} ({m['lambda12_paper']:.3f}) | {m['sd']:.3f} ({m['sd_paper']:.3f}) | "
              f"{m['K']:.3f} ({m['K_paper']:.3f}) | {m['K_y']:.3f} ({m['K_y_paper']:.3f}) | {m['nu']:.3f} |")
    print()
    print("| run | z_s | u(z = 0) | I(z = 1) | bulk I | I(z_s − 1) | bulk z range | bulk / depth |")
    print("|---|---|---|---|---|---|---|---|")
    for m, b in rows:
        lo, hi = b["bulk_range"]
        print(f"| {m['theta_deg']:g}°, N = {m['n_flow']} | {b['z_surface']:.1f} | {b['u_base']:.3f} | "
              f"{b['I_base']:.3f} | {b['bulk_I']:.3f} | {b['I_surface']:.3f} | {lo:.1f}–{hi:.1f} | "
              f"{b['bulk_fraction']:.0%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
