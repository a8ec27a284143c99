"""`kbs experiment --ray`: the experiment's groups of runs as Ray tasks, on a local Ray or a cluster.

A group (the runs one worker process trains at once, `rl.experiment._groups`) is one Ray task,
which trains its runs exactly as a `--workers` process does: it writes them under the runs
directory the driver names, and finds there what an earlier attempt finished (so a killed
experiment run again continues). On a cluster that directory must be one shared path, the same
on every node (NFS or the like), and kbs installed on every node.

Ray is imported only here, and only when `--ray` is asked for: kbs works without it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from kbs.errors import EXIT_UNAVAILABLE, KbsError

from .config import ConfigError

RAY_MISSING = "kbs experiment --ray needs Ray: pip install -e '.[ray]'"

#: Plenty for the results the tasks return (a few kB a run); Ray's default takes 30% of the memory.
LOCAL_OBJECT_STORE_BYTES = 256 * 2**20


class ClusterUnavailableError(KbsError):
    """No Ray cluster answers at the address given (exit code 8: something outside kbs is down)."""

    exit_code = EXIT_UNAVAILABLE


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """Where the experiment's tasks run: ``address`` None starts a local Ray for this experiment
    (stopped at its end); an address (``auto``, ``HOST:PORT``, ``ray://HOST:PORT``) joins a running
    cluster. ``max_tasks`` caps the tasks running at once (``--workers``; default: every CPU)."""

    address: str | None = None
    max_tasks: int | None = None


def import_ray(local: bool):
    """The ray module, or a ConfigError saying how to install it. ``local``: this process will start
    the Ray it uses, and that Ray listens on the loopback address only (set before ray is imported:
    Ray reads it at import; the variable's name is Ray's own for "no multi-node cluster")."""
    if local:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # Ray would otherwise report usage over the network
    try:
        import ray
    except ImportError as e:
        raise ConfigError(RAY_MISSING) from e
    return ray


class RayPool:
    """Runs functions of a group of run configs as Ray tasks, at most ``slots`` at once."""

    def __init__(self, ray, slots: int):
        self.ray = ray
        self.slots = slots

    def run(self, fn: Callable[[list], list[dict]], groups: list[list], on_done: Callable[[list[dict]], None]):
        """``fn(group)`` for every group as a Ray task; ``on_done`` is called with each group's results as
        it finishes; returns every group's results in the order of ``groups``."""
        ray = self.ray
        # one CPU a task, as one process a worker under --workers; the runs' paths made absolute, since
        # a task's working directory is not the driver's
        task = ray.remote(num_cpus=1, max_retries=0)(fn)
        todo = list(enumerate(groups))
        running: dict = {}
        results: dict[int, list[dict]] = {}
        try:
            while todo or running:
                while todo and len(running) < self.slots:
                    i, group = todo.pop(0)
                    running[task.remote([_absolute(c) for c in group])] = i
                ready, _ = ray.wait(list(running), num_returns=1)
                for ref in ready:
                    i = running.pop(ref)
                    results[i] = ray.get(ref)
                    on_done(results[i])
        finally:
            for ref in running:  # a failure (or Ctrl-C) stops the others; their runs resume next time
                ray.cancel(ref, force=True)
        return [results[i] for i in range(len(groups))]


def _absolute(cfg):
    return dataclasses.replace(cfg, runs_dir=str(Path(cfg.runs_dir).resolve()))


PROBE_TIMEOUT_S = 5.0


def _probe(address: str) -> None:
    """Refuse at once an address where nothing listens: ``ray.init`` retries a refused HOST:PORT for
    many minutes (Ctrl-C not heard meanwhile). ``auto`` (Ray finds its own cluster) is not probed;
    ``ray://HOST:PORT`` and ``HOST:PORT`` are, with one TCP connect of at most PROBE_TIMEOUT_S."""
    import socket

    target = address[len("ray://") :] if address.startswith("ray://") else address
    host, sep, port = target.rpartition(":")
    if address == "auto" or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=PROBE_TIMEOUT_S).close()
    except OSError as e:
        raise ClusterUnavailableError(
            f"--address {address}: no Ray cluster reached (nothing answers at {host}:{port}: {e.strerror or e}); "
            'start one with `ray start --head` (README: "On a Ray cluster")'
        ) from None


@contextlib.contextmanager
def session(options: RayOptions | None, workers: int) -> Iterator[RayPool | None]:
    """A RayPool for these options (None without them): a local Ray of ``workers`` CPUs started and,
    at the end, stopped; or the cluster at ``options.address`` joined (and left). A Ray this process
    already connected to (``ray.init`` by a caller) is used as it is and left running."""
    if options is None:
        yield None
        return
    ray = import_ray(local=options.address is None)
    started = False
    if not ray.is_initialized():
        if options.address is None:
            ray.init(
                num_cpus=workers,
                include_dashboard=False,  # no web server
                object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                configure_logging=False,
            )
        else:
            _probe(options.address)
            try:
                ray.init(address=options.address, include_dashboard=False, configure_logging=False)
            except ConnectionError as e:
                raise ClusterUnavailableError(
                    f"--address {options.address}: no Ray cluster reached ({e}); start one with "
                    '`ray start --head` (README: "On a Ray cluster")'
                ) from e
        started = True
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        cap = options.max_tasks if options.address is not None else workers
        yield RayPool(ray, max(1, min(cpus, cap or cpus)))
    finally:
        if started:
            ray.shutdown()
