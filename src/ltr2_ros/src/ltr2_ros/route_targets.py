"""The route's teach nodes as registration targets, prepared ahead of need.

:class:`RouteTargets` decodes a node's compact scan and prepares it for the registration
method once (an LRU cache), optionally in a background thread or a separate prefetch process
(paper Sec. III-D: the target node switches as the robot advances, and the next node's target
should be ready before the switch). The prefetch process's functions (``_worker_init``,
``_worker_ready``, ``_worker_prepare``) stay at this module's top level: a spawned process
imports them by name.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, NamedTuple

import numpy as np

from ltr2_cmr.degeneracy import Degeneracy, DegeneracyConfig, analyse_scan
from ltr2_core.frames import LidarFrame
from ltr2_ros.repeat_config import RepeatError

__all__ = ["RouteTargets"]

_LOG = logging.getLogger(__name__)
_WORKER: dict[str, Any] = {}  # the prefetch process's own RouteTargets


def _worker_init(route_path: str, method: Any, node_frames: dict[int, LidarFrame] | None,
                 degeneracy: DegeneracyConfig | None) -> None:
    """Prefetch process: open the route and keep the method (one CPU thread and a lower priority:
    it runs beside the frames, which must not wait for it)."""
    import os

    import torch

    torch.set_num_threads(1)
    try:
        os.nice(5)
    except OSError:  # not permitted here: run at the normal priority
        pass
    _exit_with_parent(os.getppid())
    from ltr2_gtsam.route_db import Route

    _WORKER["targets"] = RouteTargets(Route.open(route_path, require_complete=True), method,
                                      node_frames=node_frames, degeneracy=degeneracy)


class _Prefetched(NamedTuple):
    """What the prefetch process sends back for one node."""

    target: Any
    degeneracy: Degeneracy | None
    prepare_ms: float


def _exit_with_parent(parent: int, period_s: float = 1.0) -> threading.Thread:
    """End this process once ``parent`` is gone. A repeat killed without its shutdown (SIGKILL,
    a crash) otherwise leaves the idle prefetch process behind, holding the route's memory
    (seen: one stayed 25 min after its run was killed with SIGTERM)."""
    import os

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        os._exit(0)

    th = threading.Thread(target=watch, name="ltr2-prefetch-parent-watch", daemon=True)
    th.start()
    return th


def _worker_ready() -> int:
    """The prefetch process's first job: it exists and has run its initializer."""
    import os

    return os.getpid()


def _worker_prepare(n: int) -> _Prefetched:
    targets: RouteTargets = _WORKER["targets"]
    tgt = targets._prepare(n)
    return _Prefetched(tgt, targets.degeneracy(n), targets.prepare_ms[-1])


class RouteTargets:
    """Teach nodes of a route and their prepared registration targets (LRU cache).

    ``target(n)`` decodes node n's compact scan and runs ``method.prepare_target`` (for the
    CMR: the LiDAR branch of the network), once per node while it stays in the cache.
    ``prefetch(n)`` prepares a node ahead of need: on a background thread when
    ``background`` (a switch frame then finds its target ready instead of paying ~30 ms for
    the LiDAR branch inside the frame's latency), else at once. ``worker="process"`` prepares in
    a separate process for a method that says its preparation holds the GIL
    (``prefetch_in_process``, the CMR): a thread then slows the frame's own registration; a
    target the process has not finished when it is needed is prepared at once instead of
    waited for. If the process cannot be used (a method or target that does not pickle, a
    crash) the thread takes over, with a warning. With a ``degeneracy`` config
    each prepared node also gets its scan's degeneracy (``degeneracy(n)``), kept for the whole
    route (a few numbers a node).
    """

    def __init__(self, route: Any, method: Any, cache_nodes: int = 12,
                 node_frames: dict[int, LidarFrame] | None = None, background: bool = False,
                 degeneracy: DegeneracyConfig | None = None, worker: str = "thread") -> None:
        self.route = route
        self.method = method
        self.T_route_l = np.asarray(route.poses)
        self.node_ids = np.asarray(route.node_ids)
        self.edges = np.einsum("nij,njk->nik", np.linalg.inv(self.T_route_l[:-1]), self.T_route_l[1:])
        self.cache_nodes = max(int(cache_nodes), 2)
        self._cache: OrderedDict[int, Any] = OrderedDict()
        self._pending: dict[int, Future] = {}
        self._lock = threading.Lock()  # guards _cache and _pending
        self._read_lock = threading.Lock()  # one route reader at a time
        self._node_frames = node_frames  #: override (radar-teach baselines): frames by node index
        self.prepare_ms: list[float] = []
        self.degeneracy_cfg = degeneracy if degeneracy is not None and degeneracy.enabled else None
        self._degeneracy: dict[int, Degeneracy] = {}
        self._executor: ThreadPoolExecutor | ProcessPoolExecutor | None = None
        self.worker = "inline"
        self._ready: Future | None = None  #: the prefetch process's start-up job
        if background:
            route_path = getattr(route, "path", None)
            if worker == "process" and getattr(method, "prefetch_in_process", False) and route_path is not None:
                self._executor = ProcessPoolExecutor(
                    1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                    initargs=(str(route_path), method, node_frames, self.degeneracy_cfg))
                self.worker = "process"
                # Start the process now, not at the first prefetch: a pool spawns on its first
                # job, and the spawn writes the method (the network) down a pipe that the child
                # reads only once it has imported torch. At the first target switch that held
                # one frame's command for 1.1-2.3 s (docs/measured.md, latency).
                try:
                    self._ready = self._executor.submit(_worker_ready)
                except (BrokenProcessPool, OSError, RuntimeError) as exc:  # the child died at its start
                    self._fall_back_to_thread(exc)
            else:
                self._executor = ThreadPoolExecutor(1, thread_name_prefix="ltr2-prefetch")
                self.worker = "thread"

    def __len__(self) -> int:
        return int(self.T_route_l.shape[0])

    def frame(self, n: int) -> LidarFrame:
        from ltr2_ros.teach import scan_to_frame

        if self._node_frames is not None:
            return self._node_frames[n]
        with self._read_lock:
            scan = self.route.scan(int(self.node_ids[n]))
        if scan is None:
            raise RepeatError(f"route node {n} has no stored scan")
        return scan_to_frame(scan, float(self.route.stamps[n]))

    def _prepare(self, n: int) -> Any:
        t0 = time.perf_counter()
        frame = self.frame(n)
        tgt = self.method.prepare_target(frame)
        if self.degeneracy_cfg is not None and n not in self._degeneracy:
            deg = analyse_scan(frame.points, self.degeneracy_cfg)
            with self._lock:
                self._degeneracy[n] = deg
        self.prepare_ms.append((time.perf_counter() - t0) * 1e3)
        return tgt

    def degeneracy(self, n: int) -> Degeneracy | None:
        """Node n's scan degeneracy (None when disabled or the node was never prepared)."""
        with self._lock:
            return self._degeneracy.get(int(n))

    def _store(self, n: int, tgt: Any) -> None:
        with self._lock:
            self._cache[n] = tgt
            self._cache.move_to_end(n)
            while len(self._cache) > self.cache_nodes:
                self._cache.popitem(last=False)

    def cached(self, n: int) -> bool:
        """Whether node n is prepared or being prepared."""
        with self._lock:
            return int(n) in self._cache or int(n) in self._pending

    def target(self, n: int) -> Any:
        """Node n's prepared target (waits for a prefetch in flight; prepares it otherwise)."""
        n = int(n)
        with self._lock:
            if n in self._cache:
                self._cache.move_to_end(n)
                return self._cache[n]
            fut = self._pending.pop(n, None)
        if fut is not None and (self.worker == "thread" or fut.done()):
            try:
                tgt = fut.result()
            except Exception as exc:  # noqa: BLE001 - the process failed: prepare here, use a thread from now on
                self._fall_back_to_thread(exc)
                tgt = self._prepare(n)
            if isinstance(tgt, _Prefetched):  # done, its callback not yet run: file it here
                self._file_degeneracy(n, tgt)
                tgt = tgt.target
        else:  # not prefetched, or the process is still on it: waiting could take a whole start-up
            tgt = self._prepare(n)
        self._store(n, tgt)
        return tgt

    def _fall_back_to_thread(self, exc: BaseException) -> None:
        if self.worker != "process":
            return
        _LOG.warning("node prefetch process failed (%s: %s); preparing on a thread from now on",
                     type(exc).__name__, exc)
        old, self._executor = self._executor, ThreadPoolExecutor(1, thread_name_prefix="ltr2-prefetch")
        self.worker = "thread"
        with self._lock:
            self._pending.clear()
        old.shutdown(wait=False, cancel_futures=True)

    def prefetch(self, n: int) -> bool:
        """Start preparing node n unless it is cached or pending; True when it started."""
        n = int(n)
        if not 0 <= n < len(self) or self.cached(n):
            return False
        if self._executor is None:
            self._store(n, self._prepare(n))
            return True

        if self.worker == "process":
            def collect(fut: Future) -> None:  # the executor's thread: file the process's result
                if fut.cancelled() or fut.exception() is not None:
                    return  # target() falls back when it meets the failed future
                out = fut.result()
                self._file_degeneracy(n, out)
                self._file_prefetched(n, fut, out.target)

            try:
                fut = self._executor.submit(_worker_prepare, n)
            except (BrokenProcessPool, RuntimeError) as exc:  # the process died, or its start-up failed
                self._fall_back_to_thread(exc)
                return self.prefetch(n)
            with self._lock:
                self._pending[n] = fut
            fut.add_done_callback(collect)
            return True

        def job() -> Any:
            tgt = self._prepare(n)
            self._file_prefetched(n, None, tgt)
            return tgt

        with self._lock:
            self._pending[n] = self._executor.submit(job)
        return True

    def _file_degeneracy(self, n: int, out: _Prefetched) -> None:
        with self._lock:
            if out.degeneracy is not None:
                self._degeneracy.setdefault(n, out.degeneracy)
            self.prepare_ms.append(out.prepare_ms)

    def _file_prefetched(self, n: int, fut: Future | None, tgt: Any) -> None:
        """Cache a prefetched target unless target() took node n meanwhile (it popped the pending
        entry; ``fut``: only if the pending entry is still this future)."""
        with self._lock:
            if n not in self._pending or (fut is not None and self._pending[n] is not fut):
                return
            del self._pending[n]
            self._cache[n] = tgt
            while len(self._cache) > self.cache_nodes:
                self._cache.popitem(last=False)

    def close(self) -> None:
        """Stop the prefetch thread (pending preparations finish first)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
