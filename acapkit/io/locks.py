"""One writer per folder at a time: an OS lock on ``FOLDER/.lock``.

A process holds an OS lock (``flock``) on ``FOLDER/.lock`` while it works: the kernel
releases it when the process ends, however it ends, so a crash never leaves the folder
locked. The file stays (removing it would let a third process lock a new file while the
second still holds the old one); it holds the pid of the last process that took it, for
the message. ``acapkit preprocess`` and ``dsgnet train`` hold their output folder's.
"""

import contextlib
import logging
import os

from acapkit.errors import InputError

try:
    import fcntl
except ImportError:  # not on POSIX: folders are not guarded
    fcntl = None

LOCK_FILE = ".lock"

log = logging.getLogger(__name__)


class FolderLocked(InputError):
    """Another process holds the folder's lock (an :class:`~acapkit.errors.InputError` named by the folder)."""


@contextlib.contextmanager
def output_lock(out_dir, holder="acapkit preprocess"):
    """Hold ``out_dir``'s lock for the ``with`` block.

    Parameters
    ----------
    out_dir : str or path     an existing folder
    holder : str              what holds it, for the message another process gets ("dsgnet train")

    Raises
    ------
    FolderLocked
      Named by the folder: another process holds the lock.
    """
    path = os.path.join(os.fspath(out_dir), LOCK_FILE)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if fcntl is not None:
            _acquire(fd, out_dir, holder)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        os.close(fd)  # closing the last descriptor releases the lock


def _acquire(fd, out_dir, holder):
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip()
        who = f" (pid {pid})" if pid.isdigit() else ""
        raise FolderLocked(out_dir, f"another {holder}{who} is writing this folder: "
                                    "wait for it to finish or choose another --out") from None  # fmt: skip
    except OSError as exc:  # a file system without locks (some network mounts): go on unguarded
        log.warning("%s: cannot lock the output folder (%s); runs into it are not guarded", out_dir, exc.strerror)
