"""Where the per-shape work runs: this machine's processes or a Dask cluster.

Both executors call ``fn(item)`` for every item and hand each result to ``on_result`` as
it arrives (in completion order); an exception inside ``fn`` becomes a result made by
``on_error(item, exc)``, so one bad shape never stops the batch. An exception that
``on_result`` or ``on_error`` raises does stop it (a full disk stops every shape): work
not yet started is cancelled and the exception propagates.
"""

import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

EXECUTORS = ("local", "dask")


def default_workers():
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def run_local(fn, items, on_result, on_error, workers=None):
    """Run on a local process pool (``workers=1``: in this process, no pool)."""
    workers = workers or default_workers()
    if workers == 1 or len(items) <= 1:
        for item in items:
            on_result(_call(fn, item, on_error))
        return
    with ProcessPoolExecutor(max_workers=min(workers, len(items)), initializer=die_with_parent,
                             initargs=(os.getpid(),)) as pool:  # fmt: skip
        futures = {pool.submit(fn, item): item for item in items}
        try:
            for future in as_completed(futures):
                try:
                    result = future.result()
                except Exception as exc:  # the worker died or fn raised: one result per item regardless
                    result = on_error(futures[future], exc)
                on_result(result)
        except BaseException:
            pool.shutdown(cancel_futures=True)  # the running items finish; the queued ones never start
            raise


def die_with_parent(parent_pid, poll=0.5):
    """In a worker process: end it when ``parent_pid`` ends, even by ``kill -9``.

    On Linux the kernel sends SIGKILL at once (``prctl(PR_SET_PDEATHSIG)``); everywhere a
    daemon thread also checks every ``poll`` seconds that the parent is still the parent,
    so no orphan goes on working on a folder that may be gone.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):  # no libc prctl: the thread below still watches
            pass
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(poll)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


def run_dask(fn, items, on_result, on_error, scheduler):
    """Run on a Dask distributed cluster at ``scheduler`` (an address, or a Client)."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise RuntimeError("the dask executor needs 'distributed': pip install 'acapkit[dask]'") from None
    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(fn, items, pure=False)
        index = {future.key: item for future, item in zip(futures, items)}
        try:
            for future in dask_completed(futures):
                try:
                    result = future.result()
                except Exception as exc:
                    result = on_error(index[future.key], exc)
                on_result(result)
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        if client is not scheduler:
            client.close()


def _call(fn, item, on_error):
    try:
        return fn(item)
    except Exception as exc:
        return on_error(item, exc)
