"""Is this shared machine quiet enough for a two-thread timing? Run it just before a benchmark.

Per round: a dependent floating-point chain (no memory traffic) of ``--work`` iterations on
one thread, then the same chain on each of two threads at once (one ``prange`` of two). On a
quiet 2-core host both take the same time and the ratio is ≈ 1.00; when the host gives one of
the cores to someone else, the two-thread time (and the ratio) rises, and a two-thread DEM
step, which waits for the slower core every step, slows down with it while a one-thread
code is barely touched. docs/performance.md ("DEM", session 6) gives the ratios of this
check beside the benchmark runs they preceded.

    python benchmarks/host_check.py               # 8 rounds, ≈ 2 s
    python benchmarks/host_check.py --rounds 30

Prints per round: one-thread time [s], two-thread time [s], their ratio; then the median
ratio and the number of rounds whose ratio lies outside 0.9–1.1.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from numba import njit, prange


@njit(cache=True)
def _chain(n):
    s = 1.0
    for _ in range(n):
        s = s * 0.999999 + 1e-7
    return s


@njit(cache=True, parallel=True)
def _chain_on_two_threads(n):
    out = np.empty(2)
    for k in prange(2):
        out[k] = _chain(n)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--work", type=int, default=5 * 10**7, help="chain iterations per thread")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.work < 1:
        parser.error("--rounds and --work must be positive")
    _chain(10)
    _chain_on_two_threads(10)
    ratios = []
    print("one thread [s]  two threads [s]  ratio")
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        _chain(args.work)
        one = time.perf_counter() - t0
        t0 = time.perf_counter()
        _chain_on_two_threads(args.work)
        two = time.perf_counter() - t0
        ratios.append(two / one)
        print(f"{one:14.3f}  {two:15.3f}  {two / one:5.2f}")
    ratios = np.array(ratios)
    outside = int(np.sum((ratios < 0.9) | (ratios > 1.1)))
    print(f"median ratio {np.median(ratios):.2f}; {outside} of {ratios.size} rounds outside 0.9-1.1")


if __name__ == "__main__":
    main()
