"""Run a camera or rig call under a timeout.

Tethered cameras are known to freeze mid-capture after hours of interval
shooting; a frozen call must not freeze the schedule. `call_with_timeout`
runs the call in a daemon thread and gives up on it after ``timeout_s``: the
thread is abandoned (Python cannot kill it), the caller reconnects the device
and takes the next slot. Backends that run subprocesses also pass the timeout
to the subprocess so that the child is killed, not just forgotten.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


class CallTimeout(TimeoutError):
    """A watched call did not return in time and was abandoned."""


def call_with_timeout(fn: Callable[[], T], timeout_s: float, what: str) -> T:
    """Return ``fn()``, or raise `CallTimeout` after ``timeout_s`` seconds.

    Exceptions raised by ``fn`` are re-raised in the caller's thread.
    """
    result: dict[str, object] = {}
    done = threading.Event()

    def target() -> None:
        try:
            result["value"] = fn()
        except BaseException as err:  # re-raised in the caller
            result["error"] = err
        finally:
            done.set()

    worker = threading.Thread(target=target, name=f"watchdog:{what}", daemon=True)
    worker.start()
    if not done.wait(timeout_s):
        raise CallTimeout(f"{what} did not return within {timeout_s:g} s; abandoned")
    if "error" in result:
        raise result["error"]  # type: ignore[misc]
    return result["value"]  # type: ignore[return-value]
