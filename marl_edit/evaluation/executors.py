"""Where a run's independent tasks (a stress test's chunks) execute besides this process: local
spawned processes (:func:`on_processes`) or Ray tasks (:func:`on_ray`) on a local or running
cluster (:class:`Cluster`); each yields the tasks' events as the tasks finish."""

from __future__ import annotations

from marl_edit.config import ConfigError


def ray_module(address: str | None):
    """``ray`` when the run shards over a cluster, else None; a missing extra is one line."""
    if address is None:
        return None
    if not str(address).strip():
        raise ConfigError("ray: give 'local' or a cluster address")
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "ray: the Ray extra is not installed; pip install 'marl-edit[ray]' (or drop --ray)"
        ) from None
    return ray


class Cluster:
    """Start a local Ray cluster of ``workers`` CPUs (``address == "local"``) or join the one
    at ``address`` on entry, unless Ray runs already (then it is left running on exit). A
    cluster that cannot be reached is one line."""

    def __init__(self, ray, address: str | None, workers: int):
        self.ray, self.address, self.workers, self.started = ray, address, workers, False

    def __enter__(self):
        ray = self.ray
        if ray is None or ray.is_initialized():
            return self
        kwargs = {"include_dashboard": False, "log_to_driver": False}
        try:
            if self.address == "local":
                ray.init(num_cpus=self.workers, **kwargs)
            else:
                _probe(self.address)
                ray.init(address=self.address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as e:  # no cluster there
            raise ConfigError(
                f"ray: cannot start or join a cluster at {self.address!r}: {e}"
            ) from None
        self.started = True
        return self

    def __exit__(self, *exc):
        if self.started:
            self.ray.shutdown()
        return False


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """Fail in seconds where nothing listens at a ``[ray://]HOST:PORT`` address (ray.init
    retries for a minute or more); other forms (``auto``) are Ray's to resolve."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise ConnectionError(f"nothing answers at {host}:{port} ({e})") from None


def on_ray(ray, fn, tasks: list[dict]):
    """The events of ``fn(task)`` (a list, run as a Ray task of one CPU per task), task by task
    as they finish."""
    remote = ray.remote(num_cpus=1)(fn)
    refs = [remote.remote(t) for t in tasks]
    try:
        while refs:
            ready, refs = ray.wait(refs, num_returns=1)
            yield from ray.get(ready[0])
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise


def _init_worker() -> None:
    """A worker process: Ctrl-C is the parent's to handle (it terminates the pool)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def on_processes(workers: int, fn, tasks: list[dict]):
    """The events of ``fn(task)`` (a list; ``fn`` a module-level function) from ``workers``
    spawned local processes, task by task as they finish."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # no forked torch / OpenMP state
    pool = ctx.Pool(min(workers, len(tasks)) or 1, initializer=_init_worker)
    try:
        for events in pool.imap_unordered(fn, tasks):
            yield from events
        pool.close()
    finally:
        pool.terminate()
        pool.join()
