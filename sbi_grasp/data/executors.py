"""Where dataset shards are simulated: this process, local processes, or a Ray cluster.

Every executor has ``run_shards(config, proposal, shards, root)``, an iterator that yields each
shard index once its file is written (in completion order), and may have ``start()``, which
:func:`~sbi_grasp.data.generate.simulate` calls before it writes anything (the Ray executor
connects to its cluster there). Workers keep one
:class:`~sbi_grasp.data.generate.SceneSimulator` (and its pybullet world) alive between scenes.
Shards are written by the workers themselves under ``root``, which must therefore be a folder
every worker can reach (a shared file system on a cluster).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path

__all__ = ["SerialExecutor", "ProcessExecutor", "RayExecutor", "executor_from_options"]

_worker_simulator = None


def _init_worker(config, proposal) -> None:
    global _worker_simulator
    import torch

    torch.set_num_threads(1)
    from sbi_grasp.data.generate import SceneSimulator

    _worker_simulator = SceneSimulator(config, proposal)


def _run_shard(k: int, root: str) -> int:
    _worker_simulator.simulate_shard(k, root)
    return k


class SerialExecutor:
    """Simulate every shard in this process, one after the other."""

    def run_shards(self, config, proposal, shards: Sequence[int], root: Path) -> Iterator[int]:
        if not shards:
            return
        from sbi_grasp.data.generate import SceneSimulator

        sim = SceneSimulator(config, proposal)
        try:
            for k in shards:
                sim.simulate_shard(k, root)
                yield k
        finally:
            sim.close()


class ProcessExecutor:
    """Simulate shards in ``workers`` local processes (spawned, one pybullet world each)."""

    def __init__(self, workers: int | None = None) -> None:
        workers = workers or os.cpu_count() or 1
        if workers < 1:
            raise ValueError(f"workers must be ≥ 1, got {workers}")
        self.workers = workers

    def run_shards(self, config, proposal, shards: Sequence[int], root: Path) -> Iterator[int]:
        if not shards:
            return
        workers = min(self.workers, len(shards))
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                 initializer=_init_worker, initargs=(config, proposal)) as pool:
            pending = {pool.submit(_run_shard, k, str(root)) for k in shards}
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    yield fut.result()


class RayExecutor:
    """Simulate shards on a Ray cluster: one long-lived actor (and world) per worker.

    Args:
        address: Ray address (``"auto"`` to join a running cluster, ``"local"`` to start one).
        workers: number of actors (default: the cluster's CPU count).
    """

    def __init__(self, address: str = "auto", workers: int | None = None) -> None:
        try:
            import ray
        except ImportError as err:
            raise ImportError("the Ray executor needs Ray: pip install 'sbi-grasp[ray]'") from err
        self.ray = ray
        self.address = address
        self.workers = workers

    def start(self) -> None:
        """Join (or, for ``"local"``, start) the cluster; ``ConnectionError`` when none answers."""
        ray = self.ray
        if ray.is_initialized():
            return
        if self.address == "local":
            ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
            return
        _probe(self.address)
        try:
            ray.init(address=self.address, log_to_driver=False)
        except ConnectionError as err:
            raise ConnectionError(f"no Ray cluster answers at address {self.address!r} "
                                  f"({' '.join(str(err).split())}); start one with `ray start "
                                  "--head`, or pass 'local' to start one in this process") from err

    def run_shards(self, config, proposal, shards: Sequence[int], root: Path) -> Iterator[int]:
        if not shards:
            return
        ray = self.ray
        self.start()
        workers = self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        workers = min(workers, len(shards))

        @ray.remote(num_cpus=1)
        class Worker:
            def __init__(self, config, proposal):
                _init_worker(config, proposal)

            def run(self, k: int, root: str) -> int:
                return _run_shard(k, root)

        actors = [Worker.remote(config, proposal) for _ in range(workers)]
        queue = list(shards)
        running = {}
        for actor in actors:
            if queue:
                running[actor.run.remote(queue.pop(0), str(root))] = actor
        while running:
            done, _ = ray.wait(list(running), num_returns=1)
            ref = done[0]
            actor = running.pop(ref)
            yield ray.get(ref)
            if queue:
                running[actor.run.remote(queue.pop(0), str(root))] = actor
        for actor in actors:
            ray.kill(actor)


def _probe(address: str, timeout: float = 5.0) -> None:
    """``ConnectionError`` unless ``host:port`` (or ``ray://host:port``) accepts a connection
    (Ray itself retries an unreachable address for minutes)."""
    import socket

    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" or a name Ray resolves itself
    try:
        socket.create_connection((host or "localhost", int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConnectionError(f"no Ray cluster answers at address {address!r} ({err}); start "
                              "one with `ray start --head`, or pass 'local' to start one in "
                              "this process") from err


def executor_from_options(workers: int = 1, ray_address: str | None = None):
    """The executor a command line asks for: Ray when given an address, else local processes."""
    if ray_address:
        return RayExecutor(ray_address, workers=workers if workers > 1 else None)
    if workers <= 1:
        return SerialExecutor()
    return ProcessExecutor(workers)
