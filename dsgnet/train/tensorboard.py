"""TensorBoard event files beside ``metrics.jsonl`` (the ``[tensorboard]`` extra).

``dsgnet train`` writes into ``RUN/tensorboard/``: a scalar per loss term and per held-out
figure (``loss/<term>``, ``eval/<figure>``, ``train/lr``, ``train/shapes_per_s``) at each
step, and at each evaluation a picture of the first held-out shape beside its
reconstruction from its codes' means (``eval/reconstruction``). ``tensorboard --logdir RUN``
shows them. Without the tensorboard package :func:`open_board` returns None and training
goes on with ``metrics.jsonl`` alone.
"""

import importlib.util
import io
import logging
import os

import numpy as np
import torch

log = logging.getLogger(__name__)

#: sub-folder of the run the event files go to
FOLDER = "tensorboard"
#: record keys that are not scalars to plot
_SKIP = {"step", "seconds"}


def available():
    """Whether the tensorboard package (the event-file writer) is installed."""
    return importlib.util.find_spec("tensorboard") is not None


class Board:
    """Writes one training run's records and pictures as TensorBoard events.

    Parameters
    ----------
    run : dsgnet.train.trainer.Run   the run (its model, data and held-out ids draw the picture)
    """

    def __init__(self, run):
        from torch.utils.tensorboard import SummaryWriter

        self.run = run
        self.writer = SummaryWriter(os.path.join(run.out, FOLDER), purge_step=run.step + 1 if run.step else None)

    def add(self, record):
        """Scalars of one ``metrics.jsonl`` record; the picture when it holds an evaluation."""
        step = record["step"]
        for key, value in record.items():
            if key in _SKIP or not isinstance(value, (int, float)):
                continue
            if key.startswith("eval_"):
                tag = f"eval/{key[5:]}"
            elif key in ("lr", "shapes_per_s"):
                tag = f"train/{key}"
            else:
                tag = f"loss/{key}"
            self.writer.add_scalar(tag, value, step)
        if "eval_vertex_rms" in record and self.run.eval_ids:
            self.writer.add_image("eval/reconstruction", reconstruction_picture(self.run), step, dataformats="HWC")
        self.writer.flush()

    def close(self):
        self.writer.close()


def open_board(run):
    """A :class:`Board` for ``run``, or None without the tensorboard package (logged once)."""
    if not available():
        log.info("tensorboard is not installed: no event files (pip install 'acapkit[tensorboard]')")
        return None
    return Board(run)


@torch.no_grad()
def reconstruction_picture(run, size=240):
    """``(H, W, 3) uint8``: the first held-out shape (input) and its reconstruction."""
    from acapkit.geometry import acap
    from acapkit.geometry.template import get_template
    from acapkit.render import label_color, render_grid
    from acapkit.shards.export import decode_shape
    from dsgnet.data import collate, shape_item

    faces = get_template().faces
    sid = run.eval_ids[0]
    rec = run.data.shards.get(sid, vertices=False)
    vocab = run.data.vocab
    was_training = run.model.training
    run.model.eval()
    try:
        batch = collate([shape_item(rec, vocab)], None, device=run.device)
        z_s, z_g = run.model.encode_means(batch)
        root = vocab.index.get(run.data.semantics.root, 0)
        shape = run.model.decode_trees(z_s, z_g, root_label=root, max_parts=32)[0]
    finally:
        run.model.train(was_training)
    stored = decode_shape(rec)
    decoded = acap.decode(shape["features"], center=shape["centers"]) if len(shape["centers"]) else []
    cells = [
        {"meshes": [(v, faces) for v in stored], "colors": [label_color(s) for s in rec.semantic_ids],
         "title": f"{sid} (input)"},
        {"meshes": [(v, faces) for v in decoded], "colors": [label_color(k) for k in range(len(decoded))],
         "title": f"step {run.step}: {len(decoded)} parts"},
    ]  # fmt: skip
    buffer = io.BytesIO()
    render_grid(buffer, cells, 2, size)
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))
