"""Ending a worker process (flightpose.core.workers.end_process): asked, then terminated, then killed."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time

from flightpose.core.workers import as_worker, end_process


def _echo_until_goodbye(conn) -> None:
    as_worker()
    conn.send("ready")
    while conn.recv() is not None:
        pass


def _start():
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_echo_until_goodbye, args=(child,), daemon=True)
    proc.start()
    child.close()
    assert parent.recv() == "ready"
    return proc, parent


def test_a_worker_asked_to_end_ends_by_itself():
    proc, conn = _start()
    conn.send("work")
    end_process(proc, conn, None, asked_s=30.0)
    assert not proc.is_alive() and proc.exitcode == 0  # it returned: not terminated, not killed


def test_a_worker_leaves_sigint_to_its_parent():
    """A Ctrl-C reaches the whole process group: the worker goes on (no traceback), the parent ends it."""
    proc, conn = _start()
    os.kill(proc.pid, signal.SIGINT)
    time.sleep(0.3)
    assert proc.is_alive()
    end_process(proc, conn, None, asked_s=30.0)
    assert proc.exitcode == 0


def test_a_stopped_worker_is_killed_without_waiting_for_ever():
    proc, conn = _start()
    os.kill(proc.pid, signal.SIGSTOP)  # it reads nothing and ignores SIGTERM
    started = time.monotonic()
    end_process(proc, conn, None, asked_s=0.2)
    assert not proc.is_alive() and proc.exitcode == -signal.SIGKILL
    assert time.monotonic() - started < 5.0
    proc2, conn2 = _start()
    end_process(proc2, conn2, None, polite=False)  # at once: killed
    assert not proc2.is_alive() and proc2.exitcode == -signal.SIGKILL
