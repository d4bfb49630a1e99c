"""Build the README's picture, ``docs/figures/pipeline.png``, from data the project generates.

Row 1: one part through the stages: its own mesh, its oriented box with the template placed
in it, the template registered onto it, and the shape decoded back from its ACAP features.
Row 2: a SynChair shape through the same stages, every part at once. Row 3 (with ``--run``):
a trained run's disentangled mix, the structure of shape A with the geometry of shape B,
beside the SynChair generator's own shape with that structure and geometry.

    python docs/figures/make_readme_figure.py                  # rows 1-2 (about a minute)
    dsgnet demo --out demo                                     # a small trained run (2-3 minutes)
    python docs/figures/make_readme_figure.py --run demo/run   # rows 1-3
"""

import argparse
import os

import numpy as np
from scipy.spatial import cKDTree

import acapkit
from acapkit import render
from acapkit.datasets import procedural, synchair
from acapkit.geometry.cube import box_mesh
from acapkit.parts.semantics import load_semantics

HERE = os.path.dirname(os.path.abspath(__file__))
CELL_PIXELS = 250
TITLE_SIZE = 11


def coarse_topology(segments=10):
    """A coarse box over a subset of the template's vertices, for light pictures of many parts.

    Returns
    -------
    ids : (6 s^2 + 2,) int    the template vertex under each coarse vertex
    faces : (12 s^2, 3) int
    """
    coarse, faces = box_mesh(segments)
    distance, ids = cKDTree(acapkit.template().vertices).query(coarse)
    assert distance.max() < 1e-9, "the segments must divide the template's 30"
    return ids, faces


def template_colors():
    """One colour per template vertex from its place on the box, ``(5402, 3) float``, so that
    the same vertex has the same colour in every stage."""
    unit = acapkit.template().vertices / 0.5  # [-1, 1]^3
    return 0.25 + 0.6 * (unit + 1.0) / 2.0


def part_stages(vertices, faces):
    """One part through the pipeline: box, registration, ACAP encode and decode.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    dict with ``box`` (Box), ``placed`` (5402, 3) the template in the box, ``registered``
    (5402, 3), ``features`` (5402, 9), ``decoded`` (5402, 3), ``error`` the decode's largest
    distance to the registered template over its diagonal
    """
    box = acapkit.fit_obb(vertices)
    registration = acapkit.register(vertices, faces)
    registered = registration.vertices
    features = acapkit.encode(registered)
    decoded = acapkit.decode(features, center=registered.mean(axis=0))
    diagonal = np.linalg.norm(np.ptp(registered, axis=0))
    error = np.linalg.norm(decoded - registered, axis=1).max() / diagonal
    return dict(box=box, placed=box.place_template(acapkit.template().vertices), registered=registered,
                features=features, decoded=decoded, error=float(error))  # fmt: skip


def part_row(name):
    """The cells of row 1 for a part of :data:`acapkit.datasets.procedural.PARTS`."""
    vertices, faces = procedural.PARTS[name]()
    stages = part_stages(vertices, faces)
    template_faces, colors = acapkit.template().faces, template_colors()
    rotation = np.linalg.norm(stages["features"][:, :3], axis=1)  # |log R| per vertex
    import matplotlib

    heat = matplotlib.colormaps["viridis"](rotation / max(rotation.max(), 1e-12))[:, :3]
    return [
        dict(meshes=[(vertices, faces)], colors=[render.label_color(0)], title=f"a part ({len(faces)} triangles)"),
        dict(meshes=[(stages["placed"], template_faces)], colors=[colors], boxes=[stages["box"].corners()],
             title="its box, the template in it"),
        dict(meshes=[(stages["registered"], template_faces)], colors=[colors], title="template registered"),
        dict(meshes=[(stages["decoded"], template_faces)], colors=[heat],
             title=f"decoded ACAP, |log R| (err {stages['error']:.0e})"),
    ]  # fmt: skip


def shape_row(structure, geometry):
    """The cells of row 2: SynChair shape (structure, geometry) built on its remesh tessellation
    (not the template's, so that registration has work to do), every part through the stages."""
    leaves = synchair.shape_meshes(structure, geometry, tessellation=synchair.remesh_tessellation())
    semantics = load_semantics("SynChair")
    colors = [render.label_color(semantics.semantic_id(label)) for label, _, _, _ in leaves]
    stages = [part_stages(vertices, faces) for _, _, vertices, faces in leaves]
    ids, faces = coarse_topology()
    placed = [(s["placed"][ids], faces) for s in stages]  # boxes drawn light, so that their outlines show
    registered = [(s["registered"][ids], faces) for s in stages]
    decoded = [(s["decoded"][ids], faces) for s in stages]
    worst = max(s["error"] for s in stages)
    name = synchair.shape_id(structure, geometry)
    return [
        dict(meshes=[(v, f) for _, _, v, f in leaves], colors=colors, title=f"SynChair {name}, {len(leaves)} parts"),
        dict(meshes=placed, colors=[0.55 * c + 0.45 for c in colors], boxes=[s["box"].corners() for s in stages],
             title="a box per part"),
        dict(meshes=registered, colors=colors, title="templates registered"),
        dict(meshes=decoded, colors=colors, title=f"decoded ACAP (err {worst:.0e})"),
    ]  # fmt: skip


def mix_row(run_dir):
    """The cells of row 3: shapes A and B, the mix (structure of A, geometry of B), the truth."""
    import dsgnet
    from dsgnet.apps import synchair_pair, synchair_truth
    from dsgnet.demo import mix_pair

    run = dsgnet.load_run(run_dir)
    a, b = mix_pair(run, sorted(run.shards.split("train")))
    ids, faces = coarse_topology()

    def cell(shape, title):
        return dict(meshes=[(v[ids], faces) for v in shape.vertices],
                    colors=[render.label_color(s) for s in shape.semantic_ids], title=title)  # fmt: skip

    cells = [
        cell(dsgnet.stored(run, a), f"A: {a}"),
        cell(dsgnet.stored(run, b), f"B: {b}"),
        cell(dsgnet.mix(run, structure=a, geometry=b), "DSG-Net: structure A, geometry B"),
    ]
    pair = synchair_pair(run, a, b)
    cells.append(cell(synchair_truth(run, *pair), "SynChair's own (A, B)") if pair else None)
    return cells


def draw_figure(path, rows, labels):
    """Draw rows of cells into one PNG, a label left of each row (``acapkit.render.draw`` per cell)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ncols, dpi, margin = max(len(r) for r in rows), 100, 0.35
    fig = Figure(figsize=(margin + ncols * CELL_PIXELS / dpi, len(rows) * CELL_PIXELS / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), ncols, squeeze=False)
    for axes_row, cells, label in zip(axes, rows, labels):
        for ax, cell in zip(axes_row, cells + [None] * (ncols - len(cells))):
            ax.axis("off")
            if cell is not None:
                render.draw(ax, cell["meshes"], cell.get("colors"), cell.get("boxes", ()))
                ax.set_title(cell["title"], fontsize=TITLE_SIZE)
        box = axes_row[0].get_position()
        fig.text(0.01, (box.y0 + box.y1) / 2, label, rotation=90, va="center", ha="left", fontsize=TITLE_SIZE + 1,
                 weight="bold")  # fmt: skip
    fig.subplots_adjust(left=margin * dpi / fig.bbox.width + 0.005, right=0.995, bottom=0.01, top=0.95, wspace=0.02,
                        hspace=0.15)  # fmt: skip
    # positions move with subplots_adjust: place the row labels again
    for text, axes_row in zip(fig.texts, axes):
        box = axes_row[0].get_position()
        text.set_y((box.y0 + box.y1) / 2)
    fig.savefig(path, dpi=dpi, facecolor="white")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", help="a trained run (RUN of `dsgnet train`, e.g. demo/run) for the mix row")
    parser.add_argument("--part", default="torus segment", choices=sorted(procedural.PARTS))
    parser.add_argument("--structure", type=int, default=21, help="SynChair structure of row 2")
    parser.add_argument("--geometry", type=int, default=1, help="SynChair geometry of row 2")
    parser.add_argument("--out", default=os.path.join(HERE, "pipeline.png"))
    args = parser.parse_args()

    rows = [part_row(args.part), shape_row(args.structure, args.geometry)]
    labels = ["one part", "one shape"]
    if args.run:
        rows.append(mix_row(args.run))
        labels.append("trained DSG-Net")
    draw_figure(args.out, rows, labels)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
