"""Files written atomically and JSON read with errors that name the file.

Writes go to a temporary name in the target's folder and are renamed into place, so a
crash or a full disk never leaves a half-written file where a complete one was.
"""

import json
import os

from acapkit.errors import InputError


def write_atomic(path, write, mode="w"):
    """Write a file through ``write(fh)`` atomically.

    Parameters
    ----------
    path : str or os.PathLike
    write : callable taking the open temporary file
    mode : "w" (text) or "wb" (bytes)
    """
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with open(tmp, mode) as fh:
            write(fh)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_json(path, source=None):
    """Parse a JSON file.

    Raises
    ------
    InputError
      Named ``source`` (default: the path): unreadable file, or malformed JSON with
      line and column.
    """
    path = os.fspath(path)
    source = path if source is None else source
    try:
        with open(path) as fh:
            return json.load(fh)
    except OSError as exc:
        raise InputError(source, f"cannot read file ({exc.strerror})") from None
    except RecursionError:
        raise InputError(source, "malformed JSON (nested too deeply for the JSON reader, over about 1000 "
                                 "levels)") from None  # fmt: skip
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        where = f"line {exc.lineno}, column {exc.colno}: {exc.msg}" if hasattr(exc, "lineno") else str(exc)
        raise InputError(source, f"malformed JSON ({where})") from None
