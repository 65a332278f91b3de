"""Speed of the 1D finite-element chute solver (issue 5).

Steady solve: θ = 24°, h = 20, 200 P2 elements (401 DOFs), Newton from the Newtonian guess.
Start-up: from rest to steady state (|dQ/dt| ≤ 1e-6 Q per unit time), same mesh, backward
Euler with Δt = 5. Arrest: the 24° steady flow put at 15° (below the arrest angle), 100 steps
of Δt = 1 (the spreading rigid plug makes Newton work hardest here), with the default
primal–dual Newton method and with the primal one. Prints the median wall time of several
runs and the total number of Newton iterations (= Jacobian assemblies).

    python benchmarks/solver_speed.py [--repeats 9]
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

from rheology import AnisotropicRheology, MuIRheology
from solver import ChuteProblem, solve_steady, solve_transient


def median_time(function, repeats: int) -> tuple[float, object]:
    function()  # warm-up (imports, caches)
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--elements", type=int, default=200)
    args = parser.parse_args(argv)
    print(f"{'rheology':>12} {'case':>24} {'newton':>12} {'median [s]':>11}  detail")
    for rheology in (MuIRheology(), AnisotropicRheology()):
        problem = ChuteProblem(24.0, 20.0, rheology, element_order=2, n_elements=args.elements)
        seconds, profile = median_time(lambda: solve_steady(problem), args.repeats)
        print(f"{rheology.name:>12} {f'steady, {args.elements} P2':>24} {'primal-dual':>12} "
              f"{seconds:11.4f}  Q = {profile.flow_rate:.4f}")
        seconds, result = median_time(
            lambda: solve_transient(problem, t_end=5000.0, dt=5.0, stop_when_steady=True),
            max(3, args.repeats // 3),
        )
        print(f"{rheology.name:>12} {'start-up, dt = 5':>24} {'primal-dual':>12} {seconds:11.4f}  "
              f"{result.status}, t = {result.times[-1]:g}, {len(result.times) - 1} steps, "
              f"{result.newton_iterations.sum()} Newton iterations")
        for method in ("primal-dual", "primal"):
            stopping = replace(problem, theta_deg=15.0, newton_method=method)
            seconds, result = median_time(
                lambda: solve_transient(stopping, t_end=100.0, dt=1.0, initial=profile), 3)
            print(f"{rheology.name:>12} {'24 -> 15 deg, dt = 1':>24} {method:>12} {seconds:11.4f}  "
                  f"{result.status}, {len(result.times) - 1} steps, "
                  f"{result.newton_iterations.sum()} Newton iterations, max per step "
                  f"{result.newton_iterations.max()}")


if __name__ == "__main__":
    main()
