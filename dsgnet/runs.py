"""A trained run, loaded: the model, its vocabulary and the shard set it trained on.

:func:`load_run` reads a run folder written by :class:`dsgnet.train.trainer.Run`
(``config.json`` and ``checkpoint.pt``), rebuilds the network with the checkpoint's
config and weights (the feature normalisation is in the state dict), and opens the
shards named in ``config.json`` (or another copy of them, ``shards=``). Every problem a
user can cause (a missing folder, a run that has not written a checkpoint yet, a
truncated checkpoint, moved shards, another label set, an unknown shape id) raises
:class:`acapkit.errors.InputError` naming the input and the reason.
"""

import os
from dataclasses import dataclass

import numpy as np
import torch

from acapkit.errors import InputError
from acapkit.geometry.template import get_template
from acapkit.io.atomic import read_json
from acapkit.shards import open_shards
from dsgnet.data import Vocabulary, collate, shape_item
from dsgnet.model import Config, DSGNet
from dsgnet.train import checkpoint
from dsgnet.train.trainer import CHECKPOINT

CONFIG = "config.json"


@dataclass
class LoadedRun:
    """A run ready for inference.

    Attributes
    ----------
    path : str               the run folder
    model : DSGNet           in eval mode, on ``device``
    vocab : Vocabulary       the label head's classes and the model's child slots
    semantics : Semantics    the shards' label set (for label colours: semantic ids)
    shards : ShardSet
    step : int               optimiser steps the checkpoint has seen
    info : dict              config.json
    device : torch.device
    """

    path: str
    model: DSGNet
    vocab: Vocabulary
    semantics: object
    shards: object
    step: int
    info: dict
    device: torch.device

    @property
    def name(self):
        """A short name for tables: the folder's base name."""
        return os.path.basename(os.path.normpath(self.path))

    @property
    def switches(self):
        """The ablation switches as text, e.g. ``"edges, cycle"`` or ``"no cycle"``."""
        c = self.model.config
        off = [name for name, on in (("edges", c.edges), ("cycle", c.cycle)) if not on]
        return "full" if not off else ", ".join(f"no {name}" for name in off)

    def check_ids(self, shape_ids):
        """Raise InputError for the first id that is not in the shards."""
        for sid in shape_ids:
            if sid not in self.shards:
                examples = ", ".join(self.shards.ids[:3])
                raise InputError(f"shape {sid}", f"not in the run's shards {self.shards.folder} "
                                                 f"({len(self.shards)} shapes, e.g. {examples})")  # fmt: skip

    def items(self, shape_ids):
        """:class:`~dsgnet.data.ShapeItem` per id (features, no registered vertices)."""
        self.check_ids(shape_ids)
        return [shape_item(self.shards.get(sid, vertices=False), self.vocab) for sid in shape_ids]

    def encode(self, shape_ids, batch_size=16):
        """The codes' means of stored shapes.

        Returns
        -------
        z_s, z_g : (n, latent) float tensors on ``device``
        """
        (z_s, _), (z_g, _) = self.encode_posteriors(shape_ids, batch_size)
        return z_s, z_g

    @torch.no_grad()
    def encode_posteriors(self, shape_ids, batch_size=16):
        """The codes' posteriors of stored shapes: ``(mu_s, var_s), (mu_g, var_g)``, each
        ``(n, latent)`` float tensors on ``device`` (means and per-coordinate variances)."""
        self.check_ids(shape_ids)
        rows = []
        for lo in range(0, len(shape_ids), batch_size):
            batch = collate(self.items(shape_ids[lo : lo + batch_size]), None, device=self.device)
            (mu_s, logvar_s), (mu_g, logvar_g) = self.model.encode_posteriors(batch)
            rows.append((mu_s, logvar_s.exp(), mu_g, logvar_g.exp()))
        mu_s, var_s, mu_g, var_g = (torch.cat(column) for column in zip(*rows))
        return (mu_s, var_s), (mu_g, var_g)

    def decode(self, z_s, z_g, max_parts=64, max_depth=6):
        """Decoded shapes (see :meth:`DSGNet.decode_trees`) for codes ``(n, latent)``."""
        root = self.vocab.index[self.semantics.root] if self.semantics.root in self.vocab.index else 0
        return self.model.decode_trees(z_s.to(self.device), z_g.to(self.device), root_label=root, max_depth=max_depth,
                                       max_parts=max_parts)  # fmt: skip

    def semantic_id(self, class_index):
        """The semantics id of a class index (what label colours are keyed on)."""
        return int(self.semantics.ids[self.vocab.labels[class_index]])


def load_run(path, shards=None, device="cpu"):
    """Load a run folder for inference.

    Parameters
    ----------
    path : str                the run folder (``dsgnet train --out``)
    shards : str or None      the shard set; default the one ``config.json`` names
    device : str

    Returns
    -------
    LoadedRun

    Raises
    ------
    InputError
      No such folder, no or unreadable ``config.json`` / ``checkpoint.pt``, missing
      shards, shards with another template or label set, or with parents of more
      children than the model has child slots.

    The label set is the shards' (``ShardSet.label_set``, as :class:`~dsgnet.data.TreeDataset`
    reads it) and must give the checkpoint's labels; the child slots are the checkpoint
    config's ``max_children``.
    """
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise InputError(path, "no such run folder")
    config_path = os.path.join(path, CONFIG)
    if not os.path.isfile(config_path):
        raise InputError(path, f"not a run folder (no {CONFIG}; `dsgnet train SHARDS --out {path}` makes one)")
    info = read_json(config_path)
    ckpt = os.path.join(path, CHECKPOINT)
    if not os.path.isfile(ckpt):
        raise InputError(path, f"has no {CHECKPOINT} yet (training writes one every --checkpoint-every steps)")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("--device", "cuda is not available on this machine")
    state = _read_checkpoint(ckpt, dev)
    shard_path = shards or info.get("shards")
    if not shard_path or not os.path.isdir(shard_path):
        raise InputError(path, f"its shards {shard_path} are missing; pass --shards with a copy of them")
    ds = open_shards(shard_path, expect_template_sha256=get_template().sha256)
    config = Config.from_json(state["config"])
    semantics = ds.label_set
    vocab = Vocabulary.from_semantics(semantics, config.max_children)
    if state["labels"] != vocab.labels:
        raise InputError(ckpt, f"was trained on another label set than the shards {shard_path}")
    if ds.max_children > config.max_children:
        raise InputError(ckpt, f"has {config.max_children} child slots, but the shards {shard_path} allow "
                               f"{ds.max_children} children a parent")  # fmt: skip
    model = DSGNet(len(vocab), vocab.allowed, config, leaf_kind=vocab.leaf_kind).to(dev)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise InputError(ckpt, f"does not fit the network its config describes ({first})") from None
    model.eval()
    return LoadedRun(path, model, vocab, semantics, ds, int(state.get("step", 0)), info, dev)


def _read_checkpoint(ckpt, device):
    return checkpoint.load(ckpt, device)  # verified: a damaged or cut file is an InputError naming it


def seeded_normal(n, latent, seed):
    """``(n, latent)`` float32 standard normal draws from ``seed`` (numpy: the same on every device)."""
    return torch.as_tensor(np.random.default_rng(seed).standard_normal((n, latent)), dtype=torch.float32)
