"""Time each rheology function on 10^6 inertial numbers in one vectorised call.

Run: ``python benchmarks/rheology_vectorised.py [--n 1000000] [--repeat 3]``.
Prints the best wall time of ``--repeat`` calls per function (no assertions: this is not a test).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rheology import AnisotropicRheology, MuIRheology
from rheology.tensors import decompose


def best_time(function, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    print(f"n = {args.n} values per call, best of {args.repeat}; numpy {np.__version__}")
    print(f"{'model':<12}{'function':<28}{'time [s]':>10}{'ns/value':>10}")
    for model in (MuIRheology(), AnisotropicRheology()):
        I_max = min(model.max_inertial_number, 5.0)
        I = rng.uniform(0.0, 0.99 * I_max, args.n)
        mu = model.friction(I)
        cases = {
            "friction": lambda: model.friction(I),
            "friction_derivative": lambda: model.friction_derivative(I),
            "inertial_number": lambda: model.inertial_number(mu),
            "stress_ratio_xx": lambda: model.stress_ratio_xx(I),
            "stress_ratio_yy": lambda: model.stress_ratio_yy(I),
            "normal_stress_differences": lambda: model.normal_stress_differences(I),
            "stress": lambda: model.stress(I, 1.0),
        }
        if isinstance(model, AnisotropicRheology):
            cases.update(
                lag_angle=lambda: model.lag_angle(I),
                eigenvalue_ratio=lambda: model.eigenvalue_ratio(I),
                deviatoric_ratio=lambda: model.deviatoric_ratio(I),
                eigenvalues=lambda: model.eigenvalues(I, 1.0),
            )
        for name, function in cases.items():
            seconds = best_time(function, args.repeat)
            print(f"{model.name:<12}{name:<28}{seconds:>10.4f}{1e9 * seconds / args.n:>10.1f}")
    tensors = AnisotropicRheology().stress(rng.uniform(0, 1, args.n), 1.0)
    seconds = best_time(lambda: decompose(tensors), args.repeat)
    print(f"{'tensors':<12}{'decompose':<28}{seconds:>10.4f}{1e9 * seconds / args.n:>10.1f}")


if __name__ == "__main__":
    main()
