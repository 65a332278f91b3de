"""Two versions of the reference dataset compared within their statistical errors.

Per run found in both directories, the mean down-slope velocity of the averaging window
(with the block-average error of each window) and, per coefficient, the calibrations of
both sets of files (standard errors of the fits): differences in units of their combined
error (``dem_reference.reference.compare_datasets``). Use it on a regeneration made on
another machine, or with another seed on this one:

    chute dem --reference --reference-runs reference_theta26 reference_theta28 \\
        --reference-seed 2014 --reference-dir other --output other-work
    python benchmarks/reference_regeneration.py other                 # against the shipped files
    python benchmarks/reference_regeneration.py DIR_A DIR_B

Exit status 1 if a difference exceeds ``--max-sigma`` (default 3).
"""

from __future__ import annotations

import argparse
import sys

from dem_reference.reference import compare_datasets, reference_directory


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directories", nargs="+", metavar="DIR",
                        help="one directory (compared with the shipped files) or two")
    parser.add_argument("--width", type=float, default=1.0, help="coarse-graining width of the calibrations")
    parser.add_argument("--max-sigma", type=float, default=3.0,
                        help="largest |difference|/error counted as agreement (default 3)")
    args = parser.parse_args(argv)
    if len(args.directories) > 2:
        parser.error("give one or two directories")
    a, b = ([reference_directory()] + args.directories)[-2:]
    try:
        check = compare_datasets(a, b, width=args.width)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    print(f"a = {a}\nb = {b}\n")
    print(check.format_table())
    worst = check.worst()
    print(f"\nlargest |b - a|/error: {worst:.2f} (runs: {len(check.runs)})")
    return 0 if worst <= args.max_sigma else 1


if __name__ == "__main__":
    sys.exit(main())
