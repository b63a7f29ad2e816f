"""Running :class:`~ghum_dr.synth.worker.SampleWorker` in this process or in a process pool.

Both iterators yield ``(index, files)`` pairs (files: relative path -> bytes) as samples
finish, in any order; the driver writes them. Processes are started with ``spawn`` (Dr.Jit
and Mitsuba hold threads and JIT state that do not survive ``fork``), each builds its worker
once, and a pool of K processes on C cores gives each worker ``max(1, C // K)`` Dr.Jit
threads so the pool does not oversubscribe the machine.
"""
from __future__ import annotations

import multiprocessing
import os

_WORKER = None  # the SampleWorker of a pool process


def threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, int(workers)))


def run_in_process(indices, config, seed):
    """Render ``indices`` here, one after the other."""
    from ghum_dr.synth.worker import SampleWorker

    worker = SampleWorker(config, seed)
    for index in indices:
        yield index, worker.files(index)


def _init(config_dict, seed, threads):
    global _WORKER
    from ghum_dr.synth.config import SynthConfig
    from ghum_dr.synth.worker import SampleWorker

    _WORKER = SampleWorker(SynthConfig.from_dict(config_dict), seed, threads=threads)


def _render(index):
    return index, _WORKER.files(index)


def run_processes(indices, config, seed, workers: int):
    """Render ``indices`` in a pool of ``workers`` spawned processes."""
    context = multiprocessing.get_context("spawn")
    with context.Pool(int(workers), initializer=_init,
                      initargs=(config.to_dict(), int(seed), threads_per_worker(workers))) as pool:
        yield from pool.imap_unordered(_render, list(indices), chunksize=1)
