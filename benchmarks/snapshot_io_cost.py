"""Cost of streaming snapshots to HDF5 (dem_reference.SnapshotWriter) and reading them back.

N = 2000 particles and M = 6000 contacts (a developed 20 × 10 chute of the paper has ~3
contacts per particle), 200 snapshots, uncompressed and gzip. Run from any directory:

    python benchmarks/snapshot_io_cost.py [directory]

Prints write and read time per snapshot and the file size per snapshot.
"""

import os
import sys
import tempfile
import time

import numpy as np

from dem_reference import Contacts, Snapshot, SnapshotWriter, read_snapshots


def main(directory: str) -> None:
    rng = np.random.default_rng(0)
    n, m, count = 2000, 6000, 200
    contacts = Contacts(rng.integers(0, n, m), rng.integers(0, n, m), rng.random(m) < 0.1,
                        rng.random((m, 3)), rng.random((m, 3)), rng.random((m, 3)))
    snapshot = Snapshot(0.0, rng.random((n, 3)), rng.random((n, 3)), rng.random((n, 3)), contacts,
                        (20.0, 10.0))
    for compression in (None, "gzip"):
        path = os.path.join(directory, f"snapshots_{compression}.h5")
        start = time.perf_counter()
        with SnapshotWriter(path, compression=compression, overwrite=True) as writer:
            for _ in range(count):
                writer.accumulate(snapshot)
        write = (time.perf_counter() - start) / count
        start = time.perf_counter()
        assert sum(1 for _ in read_snapshots(path)) == count
        read = (time.perf_counter() - start) / count
        print(f"compression={compression}: write {write * 1e3:.1f} ms/snapshot, read {read * 1e3:.1f} "
              f"ms/snapshot, {os.path.getsize(path) / count / 1e6:.2f} MB/snapshot (N={n}, M={m})")


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(sys.argv[1])
    else:
        with tempfile.TemporaryDirectory() as tmp:
            main(tmp)
