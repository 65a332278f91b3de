"""The per-run tables of docs/validation.md, computed from the shipped reference profiles.

For each shipped run (w = 1 profiles; reduced kinetic stress, Eq 34, as in the calibration):
bulk medians of the objective stress variables beside the paper's anisotropic model at the
run's bulk I (Eqs 40–44), and the base and surface layers where the local models fail
(u at the base, I one diameter above the base and below the surface, bulk fraction of the
depth). Bulk points follow ``rheology.calibration.BulkSelection`` (Sec. V C).

    python benchmarks/validation_tables.py            # the shipped dataset
    python benchmarks/validation_tables.py FILES...   # other profile files
    python benchmarks/validation_tables.py --runs     # the table of runs (heights, detection, drifts)

With ``--compare DIR/comparison.json`` (of ``chute compare --output DIR``) it prints instead the
DEM-versus-continuum tables: flow rate, surface velocity and bulk I of the DEM and each model's
relative error, each model's velocity profile error, and the range of each model's errors
over the runs with h/h_stop ≥ 1.5 and ≥ 3 (h/h_stop of comparison.json, written by chute
compare with stopping heights). Runs are named by θ and
N = M l_x l_y with the reference runs' 10 d × 5 d base (the file holds M, not the box).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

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


def _run_name(run) -> str:
    n_flow = round(run["mass"] * 50.0)  # the reference runs' 10 d × 5 d base
    return f"{run['theta_deg']:g}°, N = {n_flow}"


def _ratio(run) -> str:
    ratio = run.get("relative_height")
    return "—" if ratio is None else f"{ratio:.2f}"


def _runs(path):
    import json

    with open(path) as handle:
        return json.load(handle)["inclinations"]


def comparison_tables(path) -> None:
    """Print the DEM-versus-continuum tables of a chute compare comparison.json."""
    runs = _runs(path)
    labels = [label for label in SHORT_NAMES if label in runs[0]["models"]]

    for key, title, digits in (("flow_rate", "q = ∫ρu dz", 4), ("surface_velocity", "u_s", 4),
                               ("bulk_inertial_number", "bulk I", 4)):
        print(f"| run | h/h_stop | {title}: DEM | " + " | ".join(SHORT_NAMES[label] for label in labels) + " |")
        print("|---|---|---|" + "---|" * len(labels))
        for run in runs:
            cells = [_percent(run["models"][label][f"relative_error_{key}"]) + "%" for label in labels]
            print(f"| {_run_name(run)} | {_ratio(run)} | {run['dem'][key]:.{digits}g} | " + " | ".join(cells) + " |")
        print()
    print("| run | h/h_stop | " + " | ".join(SHORT_NAMES[label] for label in labels) + " |")
    print("|---|---|" + "---|" * len(labels))
    for run in runs:
        cells = [_percent(run["models"][label]["profile_error"], False) + "%" for label in labels]
        print(f"| {_run_name(run)} | {_ratio(run)} | " + " | ".join(cells) + " |")
    if all(run.get("relative_height") is not None for run in runs):
        print()
        error_ranges(runs, labels, SHORT_NAMES)


def _percent(value: float, signed: bool = True) -> str:
    return (f"{100 * value:+.1f}" if signed else f"{100 * value:.1f}").replace("-", "−")


def error_ranges(runs, labels, names, thresholds=(1.5, 3.0)) -> None:
    """The range of each model's relative errors (q, u_s) and profile errors over the runs
    with h/h_stop at or above each threshold (a row per label, named ``names[label]``)."""
    header = []
    for threshold in thresholds:
        header += [f"q, h/h_stop ≥ {threshold:g}", f"u_s, h/h_stop ≥ {threshold:g}",
                   f"profile, h/h_stop ≥ {threshold:g}"]
    counts = ", ".join(f"{sum(run['relative_height'] >= t for run in runs)} runs at h/h_stop ≥ {t:g}"
                       for t in thresholds)
    print(f"Ranges ({counts}):")
    print()
    print("| model | " + " | ".join(header) + " |")
    print("|---|" + "---|" * len(header))
    for label in labels:
        cells = []
        for threshold in thresholds:
            chosen = [run["models"][label] for run in runs if run["relative_height"] >= threshold]
            for key in ("flow_rate", "surface_velocity"):
                values = [m[f"relative_error_{key}"] for m in chosen]
                cells.append(f"{_percent(min(values))} … {_percent(max(values))}%")
            values = [m["profile_error"] for m in chosen]
            cells.append(f"{_percent(min(values), False)}–{_percent(max(values), False)}%")
        print(f"| {names[label]} | " + " | ".join(cells) + " |")


def non_local_variants(paths, names) -> None:
    """The non-local variants of several comparisons side by side (their "non-local
    (calibrated)" under ``names``, the first's "non-local (paper)" and calibrated
    anisotropic model beside them): flow rate, surface velocity and profile errors by run,
    then their ranges."""
    documents = [_runs(path) for path in paths]
    first = documents[0]
    columns = [("non-local (paper)", first, "non-local (paper)")]
    columns += [(name, runs, "non-local (calibrated)") for name, runs in zip(names, documents)]
    columns.append(("aniso (cal.)", first, "anisotropic (calibrated)"))
    header = ["run", "h/h_stop"]
    for short in ("q", "u_s", "profile"):
        header += [f"{short}: {name}" for name, _, _ in columns]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for index, run in enumerate(first):
        cells = [_run_name(run), _ratio(run)]
        for key in ("flow_rate", "surface_velocity"):
            cells += [_percent(runs[index]["models"][label][f"relative_error_{key}"]) + "%"
                      for _, runs, label in columns]
        cells += [_percent(runs[index]["models"][label]["profile_error"], False) + "%"
                  for _, runs, label in columns]
        print("| " + " | ".join(cells) + " |")
    print()
    merged = [{"relative_height": run["relative_height"],
               "models": {name: runs[index]["models"][label] for name, runs, label in columns}}
              for index, run in enumerate(first)]
    error_ranges(merged, [name for name, _, _ in columns], {name: name for name, _, _ in columns})


def _drifts(message: str) -> str:
    """'E +0.043 ± 0.079, ū +0.0192 ± 0.044' from a run's status message."""
    import re

    found = re.search(r"E (\S+) ± (\S+), u (\S+) ± (\S+)\)", message)
    if not found:
        return message
    e, de, u, du = (float(v) for v in found.groups())
    return f"E {e:+.3g} ± {de:.2g}, ū {u:+.3g} ± {du:.2g}".replace("-", "−")


def dataset_table(files) -> None:
    """The table of runs of docs/validation.md's "Reference dataset": h = z_s (w = 1), θ_stop(h)
    of Eq 2, detection times and detector drifts (of each realization of an ensemble), and the
    stationarity of the window (second minus first half of ū, in standard errors)."""
    from dem_reference.reference import stopping_angle_deg

    print("| run | θ | N | h (z_s) | θ_stop(h), Eq 2 | steady detected at t | detector drifts over the "
          "averaging window | stationarity (2nd − 1st half of ū) |")
    print("|---|---|---|---|---|---|---|---|")
    for path in files:
        profiles = Profiles.read(path)
        prov = profiles.provenance
        selection = select_bulk(profile_points(profiles.width(WIDTH)), WIDTH, BulkSelection(),
                                float(prov.get("base_height", 0.0)))
        height = float(selection["surface_height"])
        seeds = np.atleast_1d(prov.get("seeds", prov["seed"]))
        times = np.atleast_1d(prov.get("realization_steady_times", prov["steady_time"]))
        messages = str(prov["status_message"]).split("; seed ") if seeds.size > 1 else [str(prov["status_message"])]
        drifts = [_drifts(m) for m in messages]
        if seeds.size > 1:
            drifts = [f"{seed}: {d}" for seed, d in zip(seeds, drifts)]
        stem = Path(str(path)).stem
        print(f"| `{stem}` | {float(prov['theta_deg']):g}° | {int(prov['n_flow'])} | {height:.1f} | "
              f"{stopping_angle_deg(height):.1f}° | {' / '.join(f'{t:.0f}' for t in times)} | "
              f"{'; '.join(drifts)} | {float(prov['stationarity_difference_sigma']):+.1f}σ |".replace("-", "−"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", help="profile files (default: the shipped dataset)")
    parser.add_argument("--compare", metavar="JSON", help="comparison.json of chute compare: print its tables")
    parser.add_argument("--variants", nargs="+", metavar="NAME=JSON",
                        help="comparison.json files of the same runs with different non-local fits: "
                             "print their non-local models side by side, under NAME")
    parser.add_argument("--runs", action="store_true",
                        help="print the table of runs of the dataset (heights, detection, drifts, stationarity)")
    args = parser.parse_args(argv)
    if args.compare:
        comparison_tables(args.compare)
        return 0
    if args.variants:
        pairs = [item.partition("=") for item in args.variants]
        if any(not name or not path for name, _, path in pairs):
            parser.error("--variants takes NAME=JSON items")
        non_local_variants([path for _, _, path in pairs], [name for name, _, _ in pairs])
        return 0
    files = args.files
    if not files:
        from dem_reference.reference import reference_files

        files = reference_files()
    if args.runs:
        dataset_table(files)
        return 0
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
