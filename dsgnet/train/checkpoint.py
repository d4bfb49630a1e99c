"""Checkpoint files that say when they are damaged.

``torch.save`` writes a zip archive whose reader does not check the stored CRCs: a
checkpoint with changed bytes loads, and the network runs with the changed weights. Here
the state is serialised first and that payload stored with its sha256 inside one outer
``torch.save`` object; :func:`load` recomputes the hash before unpickling the payload.
The file is written atomically (a temporary name, then rename), so a checkpoint is
whole or absent; a copy cut short, a flipped byte, or another file under the name gives
an :class:`acapkit.errors.InputError` naming the file. ``torch.load(path)`` still opens
the outer object (``{"format", "sha256", "payload"}``, the payload a uint8 tensor). Checkpoints written before this
format (a bare state dict) are read as they are, unverified.
"""

import hashlib
import io
import os

import torch

from acapkit.errors import InputError
from acapkit.io.atomic import write_atomic

FORMAT = "dsgnet-checkpoint-1"
#: What a checkpoint needs for inference, and for resuming training.
KEYS = ("model", "config", "labels")
RESUME_KEYS = KEYS + ("optimizer", "scheduler", "step")
#: Also written for resuming, read where present: a checkpoint from before them resumes
#: with the calibrated code statistics and a fresh random state (close, not exact).
RESUME_EXTRAS = ("running_statistics", "rng")


def save(path, state):
    """Write ``state`` (a dict of tensors and plain data) to ``path`` with its sha256.

    Raises
    ------
    OSError
      The file could not be written; a checkpoint already at ``path`` is kept as it was.
    """
    buffer = io.BytesIO()
    torch.save(state, buffer)
    payload = buffer.getvalue()
    outer = {"format": FORMAT, "sha256": hashlib.sha256(payload).hexdigest(),
             "payload": torch.frombuffer(bytearray(payload), dtype=torch.uint8)}  # raw bytes in the archive
    write_atomic(path, lambda fh: torch.save(outer, fh), mode="wb")


def load(path, device="cpu", keys=KEYS):
    """Read and verify a checkpoint.

    Parameters
    ----------
    path : str
    device : str or torch.device    where tensors are mapped
    keys : tuple of str              entries the state must hold

    Returns
    -------
    dict    the saved state

    Raises
    ------
    InputError
      Named by ``path``: missing, unreadable or truncated, its bytes differ from the
      stored sha256, or a state without ``keys``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "no such checkpoint")
    outer = _torch_load(path, path, "cpu")  # the payload's bytes are hashed on the CPU
    if isinstance(outer, dict) and outer.get("format") == FORMAT:
        payload = outer.get("payload")
        payload = payload.numpy().tobytes() if isinstance(payload, torch.Tensor) else None
        if payload is None or hashlib.sha256(payload).hexdigest() != outer.get("sha256"):
            raise InputError(path, "damaged checkpoint: its bytes differ from the sha256 stored with them; "
                                   "use an intact copy or train again")  # fmt: skip
        state = _torch_load(io.BytesIO(payload), path, device)
    else:
        state = outer  # written before checksums: read unverified
    missing = [k for k in keys if not isinstance(state, dict) or k not in state]
    if missing:
        raise InputError(path, f"not a dsgnet checkpoint (no {', '.join(missing)})")
    return state


def _torch_load(source, path, device):
    try:
        return torch.load(source, map_location=device, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a damaged or cut file
        first = str(exc).strip().split(". ")[0].splitlines()[0] if str(exc).strip() else ""
        size = os.path.getsize(path)
        raise InputError(path, f"unreadable checkpoint ({size} bytes; truncated or damaged? "
                               f"{type(exc).__name__}: {first[:120]})") from None  # fmt: skip
