"""Worker processes of mcapprog: the one start-method policy (convert, sample, DataLoader workers)
and the one supervised pool (convert's episodes).

The pool knows nothing of what it runs: a module-level function and its arguments per item, so
this module imports neither convert nor a format (they import it).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from multiprocessing.context import BaseContext
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from concurrent.futures import Future


# Native thread pools that can leave a lock held in a forked child (seen: DataLoader-style
# deadlocks in a test process that had run torch).
_FORK_UNSAFE_MODULES = ("torch", "cv2")


def worker_context(preload: Sequence[str]) -> BaseContext:
    """fork when safe (workers inherit the imports and start in milliseconds); forkserver, with
    `preload` imported once in the server, when other threads run or torch / cv2 are loaded.
    The forkserver is a fresh process that never ran them, so forking from it is safe."""
    risky = threading.active_count() > 1 or any(m in sys.modules for m in _FORK_UNSAFE_MODULES)
    if not risky:
        return multiprocessing.get_context("fork")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(preload))
    return ctx


# --- the supervised pool ------------------------------------------------------------------------
# Each worker dies with the batch: PR_SET_PDEATHSIG (its parent, the CLI or the forkserver, dies)
# and a thread waiting on a pidfd of the CLI process (it dies, however). Either way, and on the
# SIGTERM the CLI sends when interrupted, the worker removes its temp files (mcaptools.atomic's
# live temps) before it exits. Workers ignore SIGINT: a Ctrl-C reaches the CLI, which stops them all.

_SLOTS: Any = None  # shared array: pid of the worker running item slot i
_STOPPED_EXIT = 143
_STOP_GRACE_S = 3.0  # how long an interrupted batch waits for SIGTERMed workers before SIGKILL


def _stop_worker(*_: object) -> None:
    from mcaptools.atomic import remove_live_temps

    remove_live_temps()
    os._exit(_STOPPED_EXIT)


def _worker_init(parent_pid: int, slots: Any) -> None:
    import ctypes
    import select
    import signal

    global _SLOTS
    _SLOTS = slots
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop_worker)
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    try:
        pidfd = os.pidfd_open(parent_pid)
    except ProcessLookupError:
        _stop_worker()
    except (OSError, AttributeError):
        return

    def watch() -> None:
        select.select([pidfd], [], [])  # readable once the CLI process has exited
        _stop_worker()

    threading.Thread(target=watch, name="mcapprog-parent-watch", daemon=True).start()


def _run_slot[R](slot: int, fn: Callable[..., R], args: tuple[Any, ...]) -> R:
    _SLOTS[slot] = os.getpid()
    return fn(*args)


def _signal_name(code: int | None) -> str:
    import signal

    if code is None:
        return "died"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"was killed by {signal.Signals(-code).name}"
        return f"was killed by signal {-code}"
    return f"exited with status {code}"


def run_pool[R](
    fn: Callable[..., R],
    items: Sequence[tuple[Any, ...]],
    workers: int,
    *,
    preload: Sequence[str],
    on_done: Callable[[int, R], bool],
    on_lost: Callable[[int, str], None],
    cleanup: Callable[[], None] = lambda: None,
) -> None:
    """`fn(*items[i])` for every i in a process pool of `workers`, one item per worker at a time,
    in order; `fn` is a module-level function (workers get it by name), `preload` the modules a
    forkserver imports for it (worker_context).

    `on_done(i, result)` in this process as each item finishes; True stops submitting (those
    running finish). A worker that dies (killed, out of memory) breaks the pool: `on_lost(i, how)`
    for the item it was running (how: "worker process 123 was killed by SIGKILL"), and those
    stopped with it are left as not run. On KeyboardInterrupt every worker is stopped (SIGTERM,
    then SIGKILL after a grace period) and the interrupt raised again. `cleanup()` runs last, in any
    case, once every worker is gone (e.g. removing what a killed worker left)."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = worker_context(preload)
    slots = ctx.Array("i", len(items), lock=False)
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(items)), mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(), slots)
    )
    procs: dict[int, Any] = {}  # pid → Process, kept to read exit codes after a worker died
    try:
        running: dict[Future[R], int] = {}
        todo = list(range(len(items)))
        stop = False
        while (todo and not stop) or running:
            while todo and not stop and len(running) < workers:
                i = todo.pop(0)
                running[pool.submit(_run_slot, i, fn, items[i])] = i
            procs.update(getattr(pool, "_processes", None) or {})
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                i = running.pop(fut)
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    _report_lost([i, *running.values()], slots, procs, pool, on_lost)
                    return
                if on_done(i, result):
                    stop = True
    except KeyboardInterrupt:
        _stop_all(list(procs.values()) + list((getattr(pool, "_processes", None) or {}).values()))
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        cleanup()


def _stop_all(live: Sequence[Any]) -> None:
    """SIGTERM every worker (each removes its temp files and exits); SIGKILL those still alive
    after the grace period."""
    for p in live:
        with contextlib.suppress(Exception):
            p.terminate()
    # A worker stuck in C code that retries on EINTR (e.g. a library opening a FIFO or a hung
    # network file) never runs its handler; without this the pool's shutdown would wait on it.
    deadline = time.monotonic() + _STOP_GRACE_S
    for p in live:
        with contextlib.suppress(Exception):
            p.join(timeout=max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()  # its temp file goes with the caller's cleanup


def _report_lost(
    in_flight: list[int], slots: Any, procs: dict[int, Any], pool: Any, on_lost: Callable[[int, str], None]
) -> None:
    """A worker died: the pool is broken. The item it was running is reported lost (the worker
    that did not exit as a stopped one did); those stopped with it are left as not run."""
    pool.shutdown(wait=True, cancel_futures=True)
    codes = {}
    for pid, p in procs.items():
        with contextlib.suppress(Exception):
            p.join(timeout=5)
            codes[pid] = p.exitcode
    started = [i for i in in_flight if slots[i]]
    lost = [i for i in started if codes.get(slots[i]) not in (_STOPPED_EXIT, -15, 0)] or started or in_flight
    for i in lost:
        pid = slots[i]
        on_lost(i, f"worker process {pid} {_signal_name(codes.get(pid))}")
