"""The distributed engine: the same :class:`~fitting.pseudolabel.engine_local.LabelJob` in Ray
actors (each holding its own models), results streamed back to the parent in submission order.

Ray is an optional dependency (``pip install "demr[distributed]"``). The actors need the
``demr`` packages importable on every node (install the project there, or run from a shared
checkout).
"""

from __future__ import annotations

import collections
import logging
import re
import socket
from collections.abc import Iterable, Iterator

from fitting.pseudolabel.config import PseudoLabelConfig
from fitting.pseudolabel.engine_local import InitFn, LabelJob
from fitting.readers import Instance

__all__ = ["RayEngine", "RayUnavailableError"]

log = logging.getLogger(__name__)


class RayUnavailableError(RuntimeError):
    """Ray was requested but is not installed or the cluster cannot be reached."""


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailableError(
            "--engine ray needs Ray, which is not installed: pip install 'demr[distributed]' "
            f"(or 'ray[default]>=2.9'); ({exc})"
        ) from None
    return ray


_HOST_PORT = re.compile(r"^(?:ray://)?\[?([^\]/]+?)\]?:(\d+)$")


def check_reachable(address: str | None, timeout: float = 5.0) -> None:
    """Fail fast for a ``host:port`` (or ``ray://host:port``) address nobody listens on.

    ``ray.init`` itself waits a long time for an unreachable cluster; ``None``, ``"auto"`` and
    ``"local"`` are left to Ray.

    Raises:
        RayUnavailableError: the TCP connection is refused or times out.
    """
    m = _HOST_PORT.match(address or "")
    if m is None:
        return
    host, port = m.group(1), int(m.group(2))
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        raise RayUnavailableError(f"cannot reach a Ray cluster at {address}: {exc}") from None


class _Actor:
    def __init__(self, cfg: PseudoLabelConfig, classes: set[str], init_fn: InitFn | None) -> None:
        import torch

        torch.set_num_threads(1)
        self.job = LabelJob(cfg, classes, init_fn)

    def label(self, batch: list[Instance]) -> list[dict]:
        return self.job.label_batch(batch)


class RayEngine:
    """Runs batches on ``workers`` Ray actors.

    Args:
        cfg: run options.
        classes: body classes needed.
        init_fn: optional initializer (must be picklable; runs in the actors).
        workers: actors (0: one per CPU of the cluster).
        address: cluster address (``"auto"``, ``"ray://host:10001"``, ``"local"``...); None
            connects to ``RAY_ADDRESS`` if set, else starts a local instance.

    Raises:
        RayUnavailableError: Ray not installed or the cluster unreachable.
    """

    def __init__(
        self,
        cfg: PseudoLabelConfig,
        classes: set[str],
        init_fn: InitFn | None = None,
        workers: int = 0,
        address: str | None = None,
    ) -> None:
        ray = _import_ray()
        self.ray = ray
        self._started = False
        if not ray.is_initialized():
            check_reachable(address)
            try:
                ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise RayUnavailableError(
                    f"cannot reach a Ray cluster at {address or 'RAY_ADDRESS/local'}: {exc}"
                ) from exc
            self._started = True
        n = (
            int(workers)
            if workers and workers > 0
            else max(1, int(ray.cluster_resources().get("CPU", 1)))
        )
        actor_cls = ray.remote(num_cpus=1)(_Actor)
        self.actors = [actor_cls.remote(cfg, set(classes), init_fn) for _ in range(n)]
        self.workers = n
        log.info("ray engine: %d actors", n)

    def map(self, batches: Iterable[list[Instance]]) -> Iterator[list[dict]]:
        """Rows of each batch in the order of ``batches`` (2 batches per actor in flight)."""
        pending: collections.deque = collections.deque()
        for k, b in enumerate(batches):
            pending.append(self.actors[k % self.workers].label.remote(b))
            if len(pending) >= 2 * self.workers:
                yield self.ray.get(pending.popleft())
        while pending:
            yield self.ray.get(pending.popleft())

    def close(self) -> None:
        for a in getattr(self, "actors", []):
            self.ray.kill(a)
        self.actors = []
        if self._started:
            self.ray.shutdown()
            self._started = False
