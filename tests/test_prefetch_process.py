"""Node prefetch in a separate process (RouteTargets worker="process"): the same targets as
prepared in place, computed in another process, and a fallback to a thread when the process
cannot deliver."""

from __future__ import annotations

import os
import pickle
import time
from types import SimpleNamespace

import pytest
from test_repeat_pipeline import _route_poses, _write_route

from ltr2_gtsam.route_db import Route
from ltr2_ros.route_targets import RouteTargets


class ProcessMethod:
    """Picklable; prepare_target records the process it ran in (and is slow only in the worker)."""

    name = "process-method"
    prefetch_in_process = True

    def __init__(self, delay_s: float = 0.0, unpicklable: bool = False) -> None:
        self.delay_s = delay_s
        self.unpicklable = unpicklable

    def prepare_target(self, frame):
        if os.getpid() != self.parent_pid:
            time.sleep(self.delay_s)
        tgt = SimpleNamespace(node=int(round(frame.stamp)), ok=True, pid=os.getpid(), n_points=len(frame.points))
        if self.unpicklable and os.getpid() != self.parent_pid:
            tgt.hook = lambda: None  # lambdas do not pickle: the result cannot come back
        return tgt


def _targets(tmp_path, method):
    _write_route(tmp_path / "route.db", _route_poses())
    method.parent_pid = os.getpid()
    return RouteTargets(Route.open(tmp_path / "route.db", require_complete=True), method, cache_nodes=4,
                        background=True, worker="process")


def _wait_cached(targets, n, timeout_s=60.0):
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        with targets._lock:
            if n in targets._cache:
                return True
        time.sleep(0.02)
    return False


@pytest.mark.integration
def test_process_prefetch_prepares_the_same_target_in_another_process(tmp_path):
    targets = _targets(tmp_path, ProcessMethod())
    try:
        assert targets.worker == "process"
        assert targets.prefetch(2)
        assert _wait_cached(targets, 2), "the process never delivered"
        tgt = targets.target(2)
        here = targets._prepare(2)
        assert tgt.pid != os.getpid() and here.pid == os.getpid()
        assert (tgt.node, tgt.n_points) == (here.node, here.n_points) == (2, 3)
    finally:
        targets.close()


@pytest.mark.integration
def test_the_prefetch_process_starts_with_the_targets_not_at_the_first_switch(tmp_path):
    """A pool spawns on its first job; spawning sends the method down a pipe the child reads
    only after its imports, which held the first switch frame for over a second. The targets
    start it at once."""
    targets = _targets(tmp_path, ProcessMethod())
    try:
        assert targets._executor._processes, "no prefetch process right after construction"
        assert targets._ready.result(timeout=60) != os.getpid()
    finally:
        targets.close()


@pytest.mark.integration
def test_a_prefetch_process_that_dies_hands_over_to_a_thread(tmp_path, caplog):
    targets = _targets(tmp_path, ProcessMethod())
    try:
        targets._ready.result(timeout=60)
        for proc in list(targets._executor._processes.values()):
            proc.kill()  # the worker is gone: the pool breaks
            proc.join(timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not targets._executor._broken:
            time.sleep(0.02)
        with caplog.at_level("WARNING"):
            assert targets.prefetch(2)
        assert targets.worker == "thread" and "prefetch process failed" in caplog.text
        assert _wait_cached(targets, 2) and targets.target(2).pid == os.getpid()
    finally:
        targets.close()


@pytest.mark.integration
def test_a_target_the_process_has_not_finished_is_prepared_at_once(tmp_path):
    targets = _targets(tmp_path, ProcessMethod(delay_s=3.0))
    try:
        assert targets.prefetch(1)
        t0 = time.time()
        tgt = targets.target(1)  # the process is still starting (or sleeping): do not wait for it
        assert tgt.pid == os.getpid() and tgt.node == 1
        assert time.time() - t0 < 2.0
    finally:
        targets.close()


@pytest.mark.integration
def test_a_result_that_cannot_come_back_falls_back_to_a_thread(tmp_path, caplog):
    targets = _targets(tmp_path, ProcessMethod(unpicklable=True))
    try:
        assert targets.prefetch(1)
        fut = targets._pending[1]
        with pytest.raises((pickle.PicklingError, AttributeError, TypeError)):  # "can't pickle local object"
            fut.result(timeout=60)
        with caplog.at_level("WARNING"):
            tgt = targets.target(1)
        assert tgt.node == 1 and targets.worker == "thread"
        assert "prefetch process failed" in caplog.text
        assert targets.prefetch(2) and targets.target(2).node == 2  # the thread serves from now on
    finally:
        targets.close()


def test_methods_without_the_flag_stay_on_a_thread(tmp_path):
    method = ProcessMethod()
    method.prefetch_in_process = False
    targets = _targets(tmp_path, method)
    try:
        assert targets.worker == "thread"
    finally:
        targets.close()


@pytest.mark.integration
def test_a_finished_prefetch_taken_before_its_callback_gives_the_target_not_the_message(tmp_path):
    """target() may meet a done future whose callback has not filed it yet: it unpacks it."""
    from concurrent.futures import Future

    from ltr2_ros.route_targets import _Prefetched

    targets = _targets(tmp_path, ProcessMethod())
    try:
        fut: Future = Future()
        fut.set_result(_Prefetched(SimpleNamespace(node=3, ok=True), None, 12.5))
        with targets._lock:
            targets._pending[3] = fut
        tgt = targets.target(3)
        assert tgt.node == 3 and targets.target(3) is tgt  # cached as the target itself
        assert 12.5 in targets.prepare_ms
    finally:
        targets.close()


_ORPHAN_SCRIPT = """
import multiprocessing as mp, os, sys, time
from ltr2_ros.route_targets import _exit_with_parent

def worker(q):
    _exit_with_parent(os.getppid(), period_s=0.05)  # what the prefetch process's initializer does
    q.put(os.getpid())
    time.sleep(60)  # an idle prefetch process waiting for work

if __name__ == "__main__":
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ctx.Process(target=worker, args=(q,)).start()
    print(q.get(timeout=60), flush=True)
    os._exit(0)  # the repeat dies without its shutdown (as under SIGKILL)
"""


@pytest.mark.integration
def test_the_prefetch_process_ends_when_the_repeat_dies_without_closing_it(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "orphan.py"
    script.write_text(_ORPHAN_SCRIPT)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=True)
    pid = int(out.stdout.split()[-1])
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return  # gone
        with open(f"/proc/{pid}/stat") as fh:  # reaped by init? a zombie counts as gone
            if fh.read().split(")")[-1].split()[0] == "Z":
                return
        time.sleep(0.05)
    os.kill(pid, 9)
    pytest.fail("the orphaned prefetch process was still running 10 s after its parent died")
