"""The executor contract (:mod:`cgen_tool.core.executor`) on a Ray cluster.

The same promises as the local pool, on as many machines as the cluster has:

- one Ray actor per worker, each built once with ``initializer(*initargs)``; the
  ``initargs`` (the model file's bytes, for instance) go into Ray's object store once and
  reach every actor from there, not once per task;
- a task whose actor dies (its process killed, its machine lost) runs again on a fresh
  actor, at most :data:`~cgen_tool.core.executor.MAX_CRASHES` times, then is a ``Failure``;
- ``cancel`` kills the actors within a fraction of a second and raises ``Cancelled``.

Nothing is assumed of the workers' file systems (``shares_files`` is False): callers send
inputs and get outputs back (see ``cgen_tool.app.batch``). Ray is an optional dependency
(``pip install cgen-tool[ray]``), imported only when a pool is made.
"""

from __future__ import annotations

import socket
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from cgen_tool.core.cancel import CancelToken
from cgen_tool.core.errors import CgenError, one_line
from cgen_tool.core.executor import POLL_S, Failure, Task, after_crash

CONNECT_TIMEOUT_S = 10.0
INSTALL_HINT = "Ray is not installed: pip install 'cgen-tool[ray]' (or pip install ray)"


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise CgenError(INSTALL_HINT) from None
    return ray


def connect(address: str | None, cpus: int | None = None) -> bool:
    """Connect this process to Ray: the cluster at ``address`` (``auto``: the one started on
    this machine with ``ray start``; ``HOST:PORT``: a head's GCS port), or, with None, a
    private runtime of ``cpus`` CPUs. Returns whether this call started the connection
    (and so should end it). An unreachable head is a one-line error within seconds."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    if address not in (None, "auto"):
        host, _, port = address.rpartition(":")
        try:
            with socket.create_connection((host or "127.0.0.1", int(port)), timeout=CONNECT_TIMEOUT_S):
                pass
        except (OSError, ValueError) as exc:
            raise CgenError(f"{address}: cannot reach a Ray head there ({getattr(exc, 'strerror', None) or exc}); "
                            "start one with `ray start --head --port PORT`") from None
    options: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        if address is None:   # "local": a new runtime, even where `ray start` left one (or its traces)
            ray.init(address="local", num_cpus=cpus, **options)
        else:
            ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise CgenError(f"{address or 'ray'}: cannot connect to Ray ({one_line(exc)})") from None
    return True


class _Worker:
    """One actor: the process-wide state of a local worker, built by the initializer."""

    def __init__(self, initializer: Callable[..., None] | None, initargs: tuple, threads: int) -> None:
        import torch

        torch.set_num_threads(threads)
        if initializer is not None:
            initializer(*initargs)

    def run(self, function: Callable[[Any], Any], task: Any) -> Any:
        return function(task)


class RayPool:
    """Tasks on Ray actors, ``workers`` of them (default: every CPU of the cluster), each
    running ``threads`` torch threads. ``address`` as for :func:`connect`."""

    shares_files = False

    def __init__(self, workers: int | None = None, initializer: Callable[..., None] | None = None,
                 initargs: tuple = (), threads: int = 1, address: str | None = None, cpus: int | None = None) -> None:
        self._started = connect(address, cpus)
        ray = import_ray()
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.threads = threads
        self._initializer, self._initargs = initializer, initargs

    def close(self) -> None:
        """End the Ray connection if this pool started it."""
        if self._started:
            import_ray().shutdown()
            self._started = False

    def map_unordered(self, function: Callable[[Task], Any], tasks: Sequence[Task],
                      cancel: CancelToken | None = None) -> Iterator[tuple[int, Any]]:
        ray = import_ray()
        from ray.exceptions import RayActorError, RaySystemError, RayTaskError

        actor_class = ray.remote(num_cpus=self.threads, max_restarts=0)(_Worker)
        shared = ray.put(self._initargs)       # once into the object store, for every actor
        function_ref = ray.put(function)
        queue: list[int] = list(range(len(tasks)))
        crashes: Counter[int] = Counter()
        idle = [actor_class.remote(self._initializer, shared, self.threads) for _ in range(min(self.workers, len(tasks)))]
        running: dict[Any, tuple[int, Any]] = {}
        try:
            while queue or running:
                while queue and idle:
                    index, actor = queue.pop(0), idle.pop()
                    running[actor.run.remote(function_ref, tasks[index])] = (index, actor)
                try:
                    finished, _ = ray.wait(list(running), num_returns=1, timeout=POLL_S)
                except (ConnectionError, RaySystemError) as exc:   # the cluster went away under us
                    raise CgenError(f"lost the connection to the Ray cluster ({one_line(exc)}); what finished is "
                                    "recorded: run the same command again to go on") from None
                if cancel is not None:
                    cancel.raise_if_cancelled()
                for ref in finished:
                    index, actor = running.pop(ref)
                    try:
                        outcome = ray.get(ref)
                    except RayActorError:     # the actor died (ActorDiedError) or its node went away
                        ray.kill(actor)
                        idle.append(actor_class.remote(self._initializer, shared, self.threads))
                        outcome = after_crash(index, crashes, queue)
                        if outcome is None:
                            continue
                    except RayTaskError as exc:
                        idle.append(actor)
                        cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
                        outcome = Failure.of(cause)
                    else:
                        idle.append(actor)
                    yield index, outcome
        finally:
            for actor in idle + [actor for _, actor in running.values()]:
                try:
                    ray.kill(actor)
                except Exception:   # a cluster already gone has nothing left to stop
                    pass
