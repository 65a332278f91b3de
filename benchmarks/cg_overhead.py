"""Coarse-graining overhead relative to the DEM, measured side by side in one run.

A chute (default: 20 × 10 box, N = 2000, θ = 24°, paper contact law) is inserted and run for
``--warmup`` time units so that the particles have landed and flow densely; then, for
``--snapshots`` snapshots, it alternates ``DEMSystem.run(25)`` (the paper's sampling, t_c/2)
with ``DEMSystem.snapshot()`` and ``CoarseGraining.accumulate`` for widths (0.05, 1.0), timing
each part. ``profiles()`` (once per run) is timed too.

    python benchmarks/cg_overhead.py                     # defaults
    python benchmarks/cg_overhead.py --n-flow 6000 --threads 2
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from tqdm import tqdm

from dem_reference import DEMSystem, insert_flow_particles, make_rough_base
from dem_reference.coarse_graining import CoarseGraining


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-flow", type=int, default=2000)
    parser.add_argument("--box", type=float, nargs=2, default=(20.0, 10.0))
    parser.add_argument("--theta-deg", type=float, default=24.0)
    parser.add_argument("--warmup", type=float, default=6.0, help="time units before timing")
    parser.add_argument("--snapshots", type=int, default=200)
    parser.add_argument("--steps-per-snapshot", type=int, default=25)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    box = tuple(args.box)
    theta = math.radians(args.theta_deg)
    base = make_rough_base(box, rng)
    flow = insert_flow_particles(args.n_flow, box, base, rng, volume_fraction=0.3)
    system = DEMSystem(flow, base, box, (math.sin(theta), 0.0, -math.cos(theta)),
                       n_threads=args.threads)
    warmup_steps = int(round(args.warmup / system.time_step))
    chunk = 1000
    for _ in tqdm(range(0, warmup_steps, chunk), desc="warm-up", unit="kstep"):
        system.run(chunk)
    height = float(system.positions[:, 2].max()) + 3.0
    cg = CoarseGraining(box=box, z_min=-2.0, z_max=round(height / 0.05) * 0.05, dz=0.05,
                        widths=(0.05, 1.0), theta=theta, n_threads=args.threads)
    system.run(args.steps_per_snapshot)
    cg.accumulate(system.snapshot())  # JIT warm-up, not timed
    cg.profiles()
    cg.reset()

    dem, snap, acc = [], [], []
    n_contacts = 0
    for _ in tqdm(range(args.snapshots), desc="timed", unit="snapshot"):
        t0 = time.perf_counter()
        system.run(args.steps_per_snapshot)
        t1 = time.perf_counter()
        snapshot = system.snapshot()
        t2 = time.perf_counter()
        cg.accumulate(snapshot)
        t3 = time.perf_counter()
        dem.append(t1 - t0)
        snap.append(t2 - t1)
        acc.append(t3 - t2)
        n_contacts += len(snapshot.contacts)
    t0 = time.perf_counter()
    cg.profiles()
    t_profiles = time.perf_counter() - t0

    n = args.snapshots
    dem, snap, acc = (np.array(v) * 1e3 for v in (dem, snap, acc))  # ms
    print(f"N = {args.n_flow}, box = {box}, theta = {args.theta_deg} deg, threads = "
          f"{args.threads}, {n} snapshots every {args.steps_per_snapshot} steps, "
          f"mean contacts/snapshot = {n_contacts / n:.0f}, grid points = {cg.z.size}")
    print("per snapshot interval [ms]   median     mean")
    for label, v in (("DEM run(25)", dem), ("snapshot()", snap),
                     ("CG accumulate (w=0.05, 1)", acc)):
        print(f"  {label:26s} {np.median(v):8.3f} {v.mean():8.3f}")
    print(f"CG profiles() once: {t_profiles * 1e3:.1f} ms")
    print(f"overhead accumulate / DEM:            median {np.median(acc) / np.median(dem):.1%}, "
          f"total {acc.sum() / dem.sum():.1%}")
    print(f"overhead (snapshot + accumulate)/DEM: median "
          f"{(np.median(snap) + np.median(acc)) / np.median(dem):.1%}, "
          f"total {(snap.sum() + acc.sum()) / dem.sum():.1%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
