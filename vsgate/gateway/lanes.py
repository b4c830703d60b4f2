"""A bounded job queue served by worker threads.

Zenoh delivers queries on its own network threads; a callback must return at
once. The gateway's callbacks call :meth:`WorkerPool.submit`, which never
blocks: it either queues the job or returns ``False`` when the queue is full,
so the caller can answer ``busy`` immediately.
"""
from __future__ import annotations

import logging
import queue
import threading
from typing import Callable

log = logging.getLogger(__name__)

Job = Callable[[], None]


class WorkerPool:
    """``workers`` daemon threads draining a queue of at most ``capacity`` pending jobs.

    A job is a no-argument callable; it must handle its own errors (an escaping
    exception is logged, the worker survives). :meth:`close` lets queued jobs
    run, then joins the threads; jobs submitted after close are refused.
    """

    def __init__(self, name: str, workers: int, capacity: int):
        if workers < 1 or capacity < 1:
            raise ValueError("workers and capacity must be >= 1")
        self.name = name
        self.capacity = capacity
        self._queue: queue.Queue[Job | None] = queue.Queue(maxsize=capacity)
        self._closed = False
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(workers)]
        for t in self._threads:
            t.start()

    def submit(self, job: Job) -> bool:
        """Queue ``job``; ``False`` (without blocking) if the queue is full or the pool is closed."""
        with self._lock:
            if self._closed:
                return False
            try:
                self._queue.put_nowait(job)
            except queue.Full:
                return False
            return True

    @property
    def pending(self) -> int:
        return self._queue.qsize()

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            try:
                job()
            except Exception:  # noqa: BLE001 - a job's bug must not kill the worker
                log.exception("%s: job failed", self.name)

    def close(self, timeout: float | None = 10.0) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for _ in self._threads:
            self._queue.put(None)  # blocks only until workers drain; after close nothing else is queued
        for t in self._threads:
            t.join(timeout)
