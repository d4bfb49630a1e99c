"""SynChair shapes -> HDF5 shards -> ACAP features in a torch DataLoader.

Generates a small SynChair subset (default: structures 0 and 21, two geometries each),
preprocesses it into shards (boxes, registration, ACAP features, relations), then reads
every part's features through a ``torch.utils.data.DataLoader`` with worker processes,
as a training loop would, and writes ``OUT/synchair_to_dataloader.png``: each shape
decoded back from the features the loader delivered.

    python examples/synchair_to_dataloader.py [--structures 0,21] [--variations 2] [--out examples-out]

About 15 seconds on 2 cores.
"""

import argparse
import os
import time

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

import acapkit
from acapkit import render
from acapkit.datasets import synchair
from pipelines.preprocess import preprocess


class PartFeatures(Dataset):
    """Every part of a shard set: ``features`` Tensor of shape (5402, 9), ``center`` (3,), its shape's index.

    Opens the shards lazily in each worker (a ShardSet is safe to share with workers).
    """

    def __init__(self, folder):
        self.shards = acapkit.open_shards(folder)
        self.index = [(i, k) for i, sid in enumerate(self.shards.ids) for k in range(self.shards.get(sid).n_parts)]

    def __len__(self):
        return len(self.index)

    def __getitem__(self, j):
        i, k = self.index[j]
        rec = self.shards.get(self.shards.ids[i], vertices=False)
        return {"features": torch.from_numpy(rec.features[k]), "center": torch.from_numpy(rec.centers[k]),
                "shape": i, "semantic_id": int(rec.semantic_ids[k])}  # fmt: skip


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--structures", default="0,21", help="SynChair structures (ids, ranges)")
    parser.add_argument("--variations", type=int, default=2, help="geometries per structure")
    parser.add_argument("--workers", type=int, default=2, help="processes for preprocessing and the loader")
    parser.add_argument("--out", default="examples-out", help="folder for the shapes, shards and picture")
    args = parser.parse_args(argv)
    shapes, shards = os.path.join(args.out, "synchair"), os.path.join(args.out, "shards")

    made = synchair.generate(shapes, synchair.parse_structures(args.structures), args.variations, workers=1)
    summary = preprocess(shapes, shards, workers=args.workers, log=lambda line: None)
    print(f"{made['shapes']} SynChair shapes -> {summary['shapes_written']} shapes, {summary['parts_written']} parts "
          f"in {shards}")

    dataset = PartFeatures(shards)
    loader = DataLoader(dataset, batch_size=8, shuffle=True, num_workers=args.workers,
                        generator=torch.Generator().manual_seed(0))  # fmt: skip
    started = time.perf_counter()
    parts = {}
    for batch in loader:  # what a training step would receive
        for f, c, s, label in zip(batch["features"], batch["center"], batch["shape"], batch["semantic_id"]):
            parts.setdefault(int(s), []).append((f.numpy(), c.numpy(), int(label)))
    n = sum(len(p) for p in parts.values())
    print(f"DataLoader: {n} parts, features {tuple(batch['features'].shape[1:])} {batch['features'].dtype}, "
          f"{len(loader)} batches in {time.perf_counter() - started:.2f} s")

    faces = acapkit.template().faces
    cells = []
    for i in sorted(parts):
        features = np.stack([f for f, _, _ in parts[i]])
        vertices = acapkit.decode(features, center=np.stack([c for _, c, _ in parts[i]]))
        cells.append({"meshes": [(v, faces) for v in vertices],
                      "colors": [render.label_color(label) for _, _, label in parts[i]],
                      "title": f"{dataset.shards.ids[i]}: {len(vertices)} parts"})  # fmt: skip
    picture = os.path.join(args.out, "synchair_to_dataloader.png")
    render.render_grid(picture, cells, ncols=min(4, len(cells)), cell_size=260)
    print(f"wrote {picture}")
    return n


if __name__ == "__main__":
    main()
