"""A second Python process for work that can run beside the main one (both cores).

GTSAM's solves hold Python's GIL (two threads take twice as long as one), so parallel work has
to be a process. The child is a plain ``python -c`` that imports a module and runs its
``main(fd)`` on a socket handed down as a file descriptor (not ``multiprocessing``'s spawn, which
re-imports the parent's ``__main__``: the node's executable, pytest). Messages are pickles over
that socket; EOF on it ends the child, so it exits with its parent.
"""
from __future__ import annotations

import os
import subprocess
import sys
from multiprocessing.connection import Connection, Pipe
from typing import Dict, Tuple

# Ctrl-C in a terminal reaches the whole process group: the child ignores it and ends at EOF, when
# its parent has gone (no second traceback)
_PROGRAM = ("import signal, sys, importlib; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "importlib.import_module(sys.argv[1]).main(int(sys.argv[2]))")


#: The children started by :func:`spawn` and not stopped yet, by pid (for :func:`kill_all`).
_running: Dict[int, subprocess.Popen] = {}


class ChildFailed(RuntimeError):
    """The child cannot start, is gone, or did not answer."""


def spawn(module: str) -> Tuple[Connection, subprocess.Popen]:
    """Start ``module.main(fd)`` in a child process: the parent's end of the socket, and the child."""
    mine, theirs = Pipe(duplex=True)
    package_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH", "")) if p)
    try:
        process = subprocess.Popen([sys.executable, "-c", _PROGRAM, module, str(theirs.fileno())],
                                   pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL)
    except OSError as err:
        mine.close()
        raise ChildFailed(f"cannot start {module}: {err}") from err
    finally:
        theirs.close()
    _running[process.pid] = process
    return mine, process


def stop(conn: Connection, process: subprocess.Popen, kill: bool = False) -> None:
    """Close the socket (the child sees EOF and exits); kill it when asked or when it does not."""
    conn.close()
    if kill:
        process.kill()
    try:
        process.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    if _running.get(process.pid) is process:
        del _running[process.pid]


def kill_all() -> int:
    """SIGKILL every child still running, without waiting (any thread; the node's shutdown: a child
    busy in a batch or a restart would only see EOF when it is done, up to a minute). Their handles
    stay valid: a later :func:`stop` reaps them at once. How many were killed."""
    killed = 0
    for process in list(_running.values()):  # a copy: the worker thread may spawn or stop meanwhile
        if process.poll() is None:
            try:
                process.kill()
                killed += 1
            except OSError:  # gone meanwhile
                pass
    return killed


def send(conn: Connection, message: tuple) -> None:
    try:
        conn.send(message)
    except (OSError, ValueError) as err:
        raise ChildFailed(f"the child process is gone: {err!r}") from err


def receive(conn: Connection, timeout: float) -> tuple:
    """The child's next message; ChildFailed after ``timeout`` seconds or when it is gone."""
    try:
        if not conn.poll(timeout):
            raise ChildFailed(f"no answer from the child process in {timeout:g} s")
        return conn.recv()
    except (EOFError, OSError) as err:
        raise ChildFailed(f"the child process is gone: {err!r}") from err
