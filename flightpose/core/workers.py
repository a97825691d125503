"""Ending a worker process (the detector beside the tracking loop, the refinement's start pool).

A worker is asked to end, given a while, then terminated, then killed: a process stopped by SIGSTOP or
wedged in native code ignores SIGTERM, and nothing in the service may wait for ever.
"""

from __future__ import annotations

import signal
from typing import Any


def as_worker() -> None:
    """In a worker process: leave SIGINT to the parent. A Ctrl-C in a terminal reaches the whole process
    group; the parent drains and then ends its workers (``end_process``), and a worker interrupted on its
    own would print a traceback into the service's JSON-lines stderr."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def end_process(proc, conn, goodbye: Any, asked_s: float = 2.0, polite: bool = True) -> None:
    """End ``proc`` (a ``multiprocessing`` process): ``goodbye`` sent on ``conn`` and ``asked_s`` seconds
    to finish, then SIGTERM, then SIGKILL, two seconds each; ``polite`` False: killed at once."""
    if polite and proc.is_alive():
        try:
            conn.send(goodbye)
        except (BrokenPipeError, OSError):
            pass
        proc.join(timeout=asked_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=2.0)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=2.0)
