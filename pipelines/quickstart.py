"""The quick-start job, end to end on a small built-in default.

geometry core on a demo part -> a SynChair subset -> preprocess into shards -> one
shape decoded back from its shards, with pictures. ``dsgnet.demo`` continues it with
training and generated shapes (torch lives above this layer).
"""

import logging
import os

from acapkit import render, shards
from acapkit.datasets import synchair
from acapkit.demo import run_demo
from acapkit.geometry.template import get_template
from acapkit.shards import export as shard_export
from pipelines.preprocess import preprocess
from pipelines.stages import Params

#: The SynChair subset: three structures (back types, leg styles, arms) in two geometries
#: each, so that mixing one shape's structure with another's geometry shows both.
STRUCTURES = (0, 21, 45)
VARIATIONS = 2

logger = logging.getLogger(__name__)


def run_quickstart(out_dir, workers=2, log=None):
    """Run the chain into ``out_dir`` and return what it made (a dict of paths and figures).

    ``log``: one line of text per stage (None: this module's logger, at INFO).
    """
    log = logger.info if log is None else log
    os.makedirs(out_dir, exist_ok=True)
    part = run_demo(os.path.join(out_dir, "part"))
    log(f"geometry core: demo part encoded and decoded, max error {part['decode_error_over_diagonal']['max']:.1e}"
        " of its diagonal")  # fmt: skip

    data = os.path.join(out_dir, "synchair")
    made = synchair.generate(data, structures=list(STRUCTURES), variations=VARIATIONS, workers=workers)
    log(f"SynChair: {made['shapes']} shapes ({len(STRUCTURES)} structures) -> {data}")

    shard_dir = os.path.join(out_dir, "shards")
    summary = preprocess(data, shard_dir, Params(), workers=workers)
    log(f"preprocess: {summary['shapes_written']} shapes, {summary['parts_written']} parts -> {shard_dir} "
        f"({summary['wall_seconds']:.0f} s)")  # fmt: skip

    ds = shards.open_shards(shard_dir)
    shape_id = sorted(ds.ids)[-1]
    exported = shard_export.export_shape(ds, shape_id, os.path.join(out_dir, "decoded"))
    log(f"decoded {shape_id} from the shards -> {os.path.join(out_dir, 'decoded')}")
    picture = os.path.join(out_dir, "shapes.png")
    render_shapes(ds, picture)
    log(f"all {len(ds)} shapes decoded from their ACAP features -> {picture}")
    return {"part": part, "synchair": made, "preprocess": summary, "decoded": exported, "picture": picture}


def render_shapes(ds, path, ncols=3):
    """A captioned grid of every shape in a shard set, decoded, parts in label colours."""
    faces = get_template().faces
    cells = []
    for shape_id in sorted(ds.ids):
        rec = ds.get(shape_id)
        parts = shard_export.decode_shape(rec)
        cells.append(dict(meshes=[(v, faces) for v in parts],
                          colors=[render.label_color(k) for k in rec.semantic_ids], title=shape_id))  # fmt: skip
    render.render_grid(path, cells, ncols=ncols, cell_size=300)
