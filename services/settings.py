"""What ``pathmod serve repair`` can set: ``RepairServiceSettings``, frozen like every other
settings class of pathmod, and light to import (the CLI reads its defaults to build ``--help``
without loading MuJoCo)."""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass, field

from .net.keys import DEFAULT_PREFIX, check_id
from .net.protocol import DEFAULT_LIMITS, Limits


@dataclass(frozen=True)
class RepairServiceSettings:
    """Everything ``pathmod serve repair`` can set; defaults in brackets in ``--help``.

    workers: worker processes (None: one per core). queue_limit: admitted requests waiting for a
    worker beyond which new ones get ``busy``. default/max_time_budget: seconds of repair per
    request when the request gives none / the most a request may ask for. timeout_grace: extra
    seconds past the budget before the worker is killed (the budget is also passed to the
    modifier, which stops itself at it; the grace covers its final evaluation). cache_size:
    answers kept for request-id deduplication
    (at most cache_size of them and cache_bytes in all). auto_*: repair of recorded paths; auto_shard
    (k, n) takes only paths whose id hashes to k modulo n, so n services split the stream.
    drain_timeout: seconds in-flight work may take to finish on shutdown. worker_threads: MuJoCo
    batch threads per worker (None: the cores divided among the workers, at least 1).
    worker_memory_mb: megabytes a worker's address space may grow past its size at start
    (RLIMIT_AS); a request that needs more fails alone with ``resource`` (0: no limit).
    identity_queue / identity_budget: per identity (the client's name in its request key: the
    operator in secure mode, a session in open mode), requests that may wait and seconds of repair
    budget that may be queued or running at once; beyond either the reply is ``over_quota``
    (16 maximum-budget requests from one client held a one-worker service for ~32 minutes,
    issue 23). identity_budget must be at least max_time_budget. spare_workers / preempt_after:
    spare worker processes that serve an identity with nothing running while every worker is busy,
    the longest-running request (another identity's, running at least preempt_after seconds)
    paused meanwhile, at most its own budget in all and without its paused seconds charged
    (services/preempt.py; 0 spares: no pausing).
    """

    prefix: str = DEFAULT_PREFIX
    service_id: str | None = None
    workers: int | None = None
    queue_limit: int = 16
    scene_dir: str | None = None
    plugins: tuple[str, ...] = ()
    default_time_budget: float = 10.0
    max_time_budget: float = 120.0
    timeout_grace: float = 0.5
    limits: Limits = DEFAULT_LIMITS
    cache_size: int = 1024
    cache_bytes: int = 256 * 1024 * 1024
    auto_repair: bool = True
    auto_shard: tuple[int, int] = (0, 1)
    auto_methods: tuple[str, ...] | None = None
    auto_seed: int = 0
    auto_time_budget: float | None = None
    auto_query: str = "path"
    drain_timeout: float = 10.0
    worker_threads: int | None = None
    worker_memory_mb: float = 2048.0
    identity_queue: int = 4
    identity_budget: float = 240.0
    spare_workers: int = 1
    preempt_after: float = 0.0
    zenoh: object = None  # a zenoh.Config for main(); None: zenoh's defaults
    log: object = field(default=None, repr=False)  # callable(str) for one-line events; None: stderr

    def __post_init__(self):
        # the defaults that depend on the machine, filled in once (frozen: set through object's)
        set_ = object.__setattr__
        set_(self, "service_id", check_id(self.service_id or f"repair-{uuid.uuid4().hex[:8]}", "service id"))
        set_(self, "workers", int(self.workers or os.cpu_count() or 1))
        set_(self, "worker_threads", int(self.worker_threads or max(1, (os.cpu_count() or 1) // self.workers)))
        if self.workers < 1 or self.queue_limit < 1:
            raise ValueError("workers and queue_limit must be >= 1")
        k, n = self.auto_shard
        if not (n >= 1 and 0 <= k < n):
            raise ValueError(f"auto_shard must be (k, n) with 0 <= k < n, got {self.auto_shard}")
        if not (0 < self.default_time_budget <= self.max_time_budget):
            raise ValueError("need 0 < default_time_budget <= max_time_budget")
        if self.identity_queue < 1 or not self.identity_budget >= self.max_time_budget:
            raise ValueError(f"need identity_queue >= 1 and identity_budget >= max_time_budget "
                             f"({self.max_time_budget:g} s), got {self.identity_queue} and {self.identity_budget:g}")
        if self.spare_workers < 0 or not self.preempt_after >= 0:
            raise ValueError(f"need spare_workers >= 0 and preempt_after >= 0, got {self.spare_workers} and "
                             f"{self.preempt_after:g}")
        if self.auto_query not in ("scene", "path"):
            raise ValueError("auto_query must be 'scene' or 'path'")


#: the name before the *Settings naming was made one (kept for one release)
RepairServiceConfig = RepairServiceSettings
