"""The SynChair preview picture: a grid of shapes, one row per structure, one column per geometry."""

import functools
import os

import numpy as np

from acapkit.datasets.synchair.geometry import ChairGeometry, geometry_parameters, preview_tessellation
from acapkit.datasets.synchair.structures import structure_leaves

#: Pixels at the top of each preview cell for its caption.
_CAPTION_BAND = 18


def render_preview(path, shapes, seed=0, max_columns=8, cell_size=200, workers=1):
    """A PNG grid of shapes: one row per structure, one column per geometry (the first
    ``max_columns`` geometry ids among ``shapes``), parts in their label colours, each
    cell captioned ``s{sid} g{gid}``. Parts are built on a coarse cube
    (:func:`preview_tessellation`), the same surfaces at a lower resolution. Rows are
    drawn by ``workers`` processes (headless, matplotlib's Agg) and stacked.

    Returns
    -------
    (rows, columns) : ints
    """
    from PIL import Image

    rows = sorted({s for s, _ in shapes})
    columns = tuple(sorted({g for _, g in shapes})[:max_columns])
    wanted = set(shapes)
    tasks = [(s, tuple(g for g in columns if (s, g) in wanted), columns, int(seed), int(cell_size)) for s in rows]
    workers = max(1, min(int(workers), len(tasks)))
    if workers == 1:
        strips = [_preview_row(task) for task in tasks]
    else:
        import multiprocessing

        context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else None)
        with context.Pool(workers) as pool:
            strips = pool.map(_preview_row, tasks)
    Image.fromarray(np.concatenate(strips, axis=0)).save(os.fspath(path))
    return len(rows), len(columns)


def _preview_row(task):
    """One row of the preview, ``(cell, columns * cell, 3) uint8``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from acapkit import render
    from acapkit.parts.semantics import load_semantics

    structure_id, present, columns, seed, cell = task
    semantics = load_semantics("SynChair")
    tessellation = preview_tessellation()
    leaves = structure_leaves(structure_id)
    colors = [render.label_color(semantics.semantic_id(full)) for full, _ in leaves]
    dpi = 100
    figure = Figure(figsize=(len(columns) * cell / dpi, cell / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    for k, g in enumerate(columns):
        if g not in present:
            continue
        ax = figure.add_axes([k / len(columns), 0.0, 1.0 / len(columns), 1.0 - _CAPTION_BAND / cell])
        geometry = _preview_geometry(g, seed)
        meshes = [(geometry.vertices(role, tessellation), tessellation.faces) for _, role in leaves]
        render.draw(ax, meshes, colors, title=f"s{structure_id} g{g}")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


@functools.lru_cache(maxsize=64)
def _preview_geometry(geometry_id, seed):
    return ChairGeometry(geometry_parameters(geometry_id, seed))
