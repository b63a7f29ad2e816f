"""Rendering shards of a dataset on a Ray cluster (``ghum-dr synth --ray [ADDRESS]``).

Each Ray actor holds one :class:`~ghum_dr.synth.worker.SampleWorker` (one CPU, one Dr.Jit
thread) and returns each sample's files as bytes to the driver, which writes them: the
cluster needs ``ghum_dr`` installed on every node, but no shared file system. Work is handed
out a few samples per actor at a time (``ray.wait``), so fast nodes take more samples and the
driver never holds more than a few samples in memory. Outputs equal those of a local run
byte for byte (a sample depends on (seed, index) only).

Address: None starts a local Ray with ``workers`` CPUs (or all cores); ``"auto"`` or
``"ray://host:port"`` / ``"host:port"`` joins an existing cluster (``ray.init(address=...)``).
"""
from __future__ import annotations

import os
from pathlib import Path

# Environment variables the actors need to find libLLVM, the kernel cache and the assets.
_FORWARDED = ("DRJIT_LIBLLVM_PATH", "DRJIT_CACHE_DIR", "GHUM_DR_ANNY_WHEEL", "GHUM_DR_MAKEHUMAN_DIR")
IN_FLIGHT_PER_ACTOR = 2


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs the 'ray' package: pip install 'ghum_dr[distributed]' (ray==2.60.0)") from None
    return ray


def _runtime_env() -> dict:
    env = {k: os.environ[k] for k in _FORWARDED if k in os.environ}
    # a source checkout that is not installed: put it on the actors' path too
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
    return {"env_vars": env}


def run_ray(indices, config, seed, address=None, workers=None):
    """Yield ``(index, files)`` for ``indices`` rendered by Ray actors.

    workers: number of actors (default: the cluster's CPUs). A local Ray started here is
    shut down at the end; a joined cluster is left running.
    """
    ray = _import_ray()
    indices = list(indices)
    started = not ray.is_initialized()
    if started:
        kwargs = {"runtime_env": _runtime_env(), "include_dashboard": False,
                  "log_to_driver": False, "configure_logging": False}
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=int(workers or os.cpu_count() or 1), **kwargs)
    try:
        count = int(workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
        count = max(1, min(count, len(indices) or 1))
        actor_class = ray.remote(num_cpus=1)(_Actor)
        actors = [actor_class.remote(config.to_dict(), int(seed)) for _ in range(count)]
        queue = list(reversed(indices))
        pending = {}
        for actor in actors:
            for _ in range(IN_FLIGHT_PER_ACTOR):
                if queue:
                    pending[actor.files.remote(queue.pop())] = actor
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            actor = pending.pop(done[0])
            if queue:
                pending[actor.files.remote(queue.pop())] = actor
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


class _Actor:
    """A SampleWorker inside a Ray actor (one Dr.Jit thread: Ray schedules one per CPU)."""

    def __init__(self, config_dict, seed):
        from ghum_dr.synth.config import SynthConfig
        from ghum_dr.synth.worker import SampleWorker

        self.worker = SampleWorker(SynthConfig.from_dict(config_dict), seed, threads=1)

    def files(self, index):
        return index, self.worker.files(index)
