"""How rcmkit ends on SIGINT and SIGTERM: within a second, 130 / 143, nothing left behind.

SIGTERM is turned into :class:`Terminated`, a ``KeyboardInterrupt``, in the main thread, so
it unwinds exactly as Ctrl-C does: every ``with`` block of an atomic write removes its
temporary file, compilers' process groups are killed, joblib stops its workers.
:func:`fast_exit` then leaves without the interpreter's slow teardown.
"""

from __future__ import annotations

import sys


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C so every cleanup path runs (exit 143)."""


def on_sigterm(signum: int, frame: object) -> None:
    """The SIGTERM handler: raise :class:`Terminated` (once)."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: a second TERM must not cut cleanup
    raise Terminated()


def install_sigterm() -> None:
    """Make SIGTERM end a command as SIGINT does (temporaries removed, children stopped)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_sigterm)


def fast_exit(code: int) -> None:
    """Flush and leave at once (an interrupted command must end within a second).

    The interpreter's teardown of the numerical libraries takes ~1 s on a busy machine.
    Temporary files are gone already (removed by the blocks the interrupt unwound), local
    worker processes exit when they see their parent gone (:mod:`toolkit.experiments.sweep`).
    """
    import logging
    import os

    logging.shutdown()
    if "multiprocessing.util" in sys.modules:  # release the pools' semaphores (no leak report)
        try:
            sys.modules["multiprocessing.util"]._exit_function()
        except Exception:  # noqa: BLE001, S110 - best effort: the resource tracker cleans up
            pass
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
