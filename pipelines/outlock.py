"""One ``acapkit preprocess`` run per output folder at a time.

The run holds an OS lock (``flock``) on ``OUT/.lock`` while it works: the kernel releases
it when the process ends, however it ends, so a crash never leaves the folder locked. The
file stays (removing it would let a third run lock a new file while the second still
holds the old one); it holds the pid of the last run that took it, for the message.
"""

import contextlib
import logging
import os

from acapkit.errors import InputError

try:
    import fcntl
except ImportError:  # not on POSIX: runs are not guarded
    fcntl = None

LOCK_FILE = ".lock"

log = logging.getLogger(__name__)


@contextlib.contextmanager
def output_lock(out_dir):
    """Hold ``out_dir``'s lock for the ``with`` block.

    Raises
    ------
    InputError
      Named by the folder: another process holds the lock.
    """
    path = os.path.join(os.fspath(out_dir), LOCK_FILE)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if fcntl is not None:
            _acquire(fd, out_dir)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        os.close(fd)  # closing the last descriptor releases the lock


def _acquire(fd, out_dir):
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
        who = f" (pid {holder})" if holder.isdigit() else ""
        raise InputError(out_dir, f"another acapkit preprocess{who} is writing this folder: "
                                  "wait for it to finish or choose another --out") from None  # fmt: skip
    except OSError as exc:  # a file system without locks (some network mounts): go on unguarded
        log.warning("%s: cannot lock the output folder (%s); runs into it are not guarded", out_dir, exc.strerror)
