"""Work on a daemon thread, its result handed back through a future."""

from __future__ import annotations

import concurrent.futures
import threading


def in_background(fn, *args, name: str) -> concurrent.futures.Future:
    """``fn(*args)`` on a daemon thread named ``name`` (it never holds up the process's exit); its future."""
    fut: concurrent.futures.Future = concurrent.futures.Future()

    def work() -> None:
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # handed to the caller through the future
            fut.set_exception(exc)

    threading.Thread(target=work, name=name, daemon=True).start()
    return fut
