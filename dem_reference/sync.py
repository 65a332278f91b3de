"""Spin barriers for threads that stay inside one numba parallel region (numba kernels).

Why: on these machines a numba parallel region (``prange``) costs ≈ 2 µs to start and join
(``benchmarks/two_thread_ceiling.py``) — two per step of a small chute is a sixth of its
step time. Threads that stay in one region and meet at a spin barrier instead pay
≈ 0.4–0.8 µs per synchronisation, waiting for the slower thread included (same script).
numba has no CPU atomics, so the three used here are LLVM instructions emitted by intrinsics on an ``int64`` array element: ``atomicrmw add``
(sequentially consistent: it publishes every earlier store of the arriving thread),
``load atomic`` with acquire ordering (what a waiting thread sees, it sees with everything
written before the release), and ``cmpxchg``.

A spin barrier deadlocks if the threads that must meet do not run at the same time (one
numba thread, nested parallelism, ...). :func:`handshake` is therefore the first thing a
region does: it waits a bounded number of spins for all threads, and if they do not all
arrive, it cancels the meeting atomically so that every thread — including late arrivals —
returns ``False`` before touching any shared state. Barriers after a successful handshake
wait without bound: the threads have been shown to run concurrently.

Layout of the ``sync`` array (int64, zero before a region; indices one cache line apart so
the two counters do not share a line): ``sync[ARRIVALS]`` counts the threads at the current
barrier, ``sync[GENERATION]`` counts completed barriers, ``sync[HANDSHAKE]`` the handshake,
``sync[ARRIVED_TOTAL]`` the arrivals at split barriers (:func:`arrive`, :func:`wait_for_arrivals`).
"""

from __future__ import annotations

import platform

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["ARRIVALS", "GENERATION", "HANDSHAKE", "ARRIVED_TOTAL", "SYNC_SIZE", "atomic_add", "atomic_load",
           "atomic_compare_exchange", "spin_pause", "yield_core", "barrier", "handshake", "arrive", "wait_for_arrivals"]

ARRIVALS, GENERATION, HANDSHAKE, ARRIVED_TOTAL = 0, 8, 16, 24
SYNC_SIZE = 32
# A cancelled handshake drives the arrival count this far below zero: any later arrival
# still sees a negative count.
_CANCELLED = -(1 << 40)


def _element_pointer(context, builder, array_type, array, index):
    data = context.make_array(array_type)(context, builder, array)
    return cgutils.get_item_pointer(context, builder, array_type, data, [index])


@intrinsic
def atomic_add(typingctx, array, index, value):
    """``old = array[index]; array[index] += value`` atomically (seq_cst); returns ``old``."""
    if not (isinstance(array, types.Array) and array.dtype == types.int64 and array.ndim == 1):
        return None

    def codegen(context, builder, signature, args):
        pointer = _element_pointer(context, builder, signature.args[0], args[0], args[1])
        increment = context.cast(builder, args[2], signature.args[2], types.int64)
        return builder.atomic_rmw("add", pointer, increment, "seq_cst")

    return types.int64(array, index, value), codegen


@intrinsic
def atomic_load(typingctx, array, index):
    """``array[index]`` read atomically with acquire ordering."""
    if not (isinstance(array, types.Array) and array.dtype == types.int64 and array.ndim == 1):
        return None

    def codegen(context, builder, signature, args):
        pointer = _element_pointer(context, builder, signature.args[0], args[0], args[1])
        return builder.load_atomic(pointer, "acquire", 8)

    return types.int64(array, index), codegen


@intrinsic
def atomic_compare_exchange(typingctx, array, index, expected, desired):
    """If ``array[index] == expected`` set it to ``desired`` (seq_cst); True if it did."""
    if not (isinstance(array, types.Array) and array.dtype == types.int64 and array.ndim == 1):
        return None

    def codegen(context, builder, signature, args):
        pointer = _element_pointer(context, builder, signature.args[0], args[0], args[1])
        old = context.cast(builder, args[2], signature.args[2], types.int64)
        new = context.cast(builder, args[3], signature.args[3], types.int64)
        result = builder.cmpxchg(pointer, old, new, "seq_cst", "seq_cst")
        return builder.extract_value(result, 1)

    return types.boolean(array, index, expected, desired), codegen


_X86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")
_POSIX = platform.system() in ("Linux", "Darwin", "FreeBSD")
#: Pauses a waiting thread spins before it starts yielding its core (≈ 10–50 µs: far longer
#: than the waits of a balanced step, far shorter than a scheduler time slice).
SPINS_BEFORE_YIELD = 1000


@intrinsic
def spin_pause(typingctx):
    """The x86 ``pause`` instruction in a spin loop (nothing elsewhere): a waiting thread
    then leaves the core's resources — and a virtual machine's host — to the threads it
    waits for, as OpenMP runtimes do."""

    def codegen(context, builder, signature, args):
        if _X86:
            function = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), []),
                                                      "llvm.x86.sse2.pause")
            builder.call(function, [])
        return context.get_dummy_value()

    return types.void(), codegen


@intrinsic
def yield_core(typingctx):
    """``sched_yield()`` (POSIX; nothing elsewhere): with more runnable threads than cores,
    a waiting thread gives its core to the thread it waits for instead of spinning through
    its time slice (``benchmarks/two_thread_ceiling.py --oversubscribed``)."""

    def codegen(context, builder, signature, args):
        if _POSIX:
            function = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(32), []),
                                                      "sched_yield")
            builder.call(function, [])
        return context.get_dummy_value()

    return types.void(), codegen


@njit(cache=True)
def _wait(spins):
    """One turn of a wait loop: pause, and yield the core once the wait is long."""
    spin_pause()
    if spins > SPINS_BEFORE_YIELD:
        yield_core()
    return spins + 1


@njit(cache=True)
def handshake(sync, n_threads, max_spins):
    """All ``n_threads`` threads meet here or none proceeds.

    Waits at most ``max_spins`` spins for the others; on time-out the meeting is cancelled
    (atomically: either every thread sees all arrivals, or every thread sees the
    cancellation). Returns True if all met.
    """
    if atomic_add(sync, HANDSHAKE, 1) < 0:
        return False  # cancelled before this thread arrived
    spins = np.int64(0)
    while True:
        arrived = atomic_load(sync, HANDSHAKE)
        if arrived >= n_threads:
            return True
        if arrived < 0:
            return False  # cancelled by another thread
        spins = _wait(spins)
        if spins > max_spins and atomic_compare_exchange(sync, HANDSHAKE, arrived, _CANCELLED):
            return False  # (if the exchange failed, someone arrived meanwhile: look again)


@njit(cache=True)
def arrive(sync):
    """The first half of a split barrier: count this thread in (``sync[ARRIVED_TOTAL]``,
    sequentially consistent: everything it wrote before is published) and go on."""
    atomic_add(sync, ARRIVED_TOTAL, 1)


@njit(cache=True)
def wait_for_arrivals(sync, total):
    """The second half: wait until ``total`` arrivals have been counted since the region
    started (``total`` = n_threads × the number of split barriers so far)."""
    spins = np.int64(0)
    while atomic_load(sync, ARRIVED_TOTAL) < total:
        spins = _wait(spins)


@njit(cache=True)
def barrier(sync, n_threads, generation):
    """Wait until all ``n_threads`` threads have called this for ``generation``; returns the
    next generation (each thread keeps its own copy, starting from 0)."""
    if atomic_add(sync, ARRIVALS, 1) == n_threads - 1:
        atomic_add(sync, ARRIVALS, -n_threads)  # last to arrive: reset, then release the others
        atomic_add(sync, GENERATION, 1)
    else:
        spins = np.int64(0)
        while atomic_load(sync, GENERATION) == generation:
            spins = _wait(spins)
    return generation + 1
