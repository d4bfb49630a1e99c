"""Headless pictures of meshes: shaded parts in label colours, boxes, captioned grids.

A small painter's-algorithm renderer over matplotlib's Agg backend: no GPU, no display,
no OpenGL. Triangles are projected orthographically, sorted back to front and filled
with Lambert shading; it is fast enough for a few hundred thousand triangles per image.
Scenes are y-up, as PartNet is.
"""

import numpy as np

#: Distinct colours for labels (index with ``label_id % len(PALETTE)``).
PALETTE = np.array(
    [
        [0.90, 0.42, 0.36], [0.36, 0.62, 0.86], [0.50, 0.77, 0.45], [0.95, 0.73, 0.30],
        [0.66, 0.51, 0.80], [0.38, 0.78, 0.78], [0.93, 0.55, 0.75], [0.62, 0.62, 0.62],
        [0.80, 0.63, 0.45], [0.55, 0.70, 0.30], [0.30, 0.45, 0.70], [0.85, 0.35, 0.55],
        [0.45, 0.55, 0.45], [0.95, 0.85, 0.45], [0.55, 0.40, 0.35], [0.40, 0.85, 0.60],
    ]
)  # fmt: skip

BOX_EDGES = np.array(
    [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def label_color(index):
    """RGB in [0, 1] for an integer label, ``(3,) float``."""
    return PALETTE[int(index) % len(PALETTE)]


def view_basis(azimuth=-50.0, elevation=20.0):
    """Camera axes for a view from ``azimuth`` (around +y) and ``elevation`` (degrees).

    Returns
    -------
    basis : (3, 3) float
      Rows ``right, up, toward_viewer``.
    """
    az, el = np.radians(azimuth), np.radians(elevation)
    toward = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    right = np.cross([0.0, 1.0, 0.0], toward)
    right /= np.linalg.norm(right)
    up = np.cross(toward, right)
    return np.stack([right, up, toward])


def draw(ax, meshes, colors=None, boxes=(), azimuth=-50.0, elevation=20.0, title=None):
    """Draw meshes into a matplotlib axes.

    Parameters
    ----------
    ax : matplotlib Axes
    meshes : list of (vertices (n, 3) float, faces (m, 3) int)
    colors : list of (3,) float or (n, 3) float per-vertex colours, optional
    boxes : list of (8, 3) float
      Box corners (order of :data:`acapkit.geometry.boxes.UNIT_CORNERS`) drawn as wireframes.
    """
    from matplotlib.collections import PolyCollection

    basis = view_basis(azimuth, elevation)
    light = np.array([-0.35, 0.55, 0.76])
    polys, shades, depths = [], [], []
    for k, (vertices, faces) in enumerate(meshes):
        v = np.asarray(vertices, dtype=np.float64) @ basis.T
        f = np.asarray(faces, dtype=np.int64)
        tri = v[f]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(normal, axis=1)
        keep = length > 0
        tri, normal, f = tri[keep], normal[keep] / length[keep, None], f[keep]
        color = label_color(k) if colors is None else np.asarray(colors[k], dtype=np.float64)
        face_color = color[f].mean(axis=1) if color.ndim == 2 else np.broadcast_to(color, (len(f), 3))
        lambert = np.abs(normal @ light)
        shade = face_color * (0.35 + 0.65 * lambert)[:, None]
        polys.append(tri[:, :, :2])
        shades.append(np.clip(shade, 0.0, 1.0))
        depths.append(tri[:, :, 2].mean(axis=1))
    if polys:
        polys, shades, depths = np.concatenate(polys), np.concatenate(shades), np.concatenate(depths)
        order = np.argsort(depths, kind="stable")  # far (small depth) first
        ax.add_collection(
            PolyCollection(
                polys[order], facecolors=shades[order], edgecolors=shades[order], linewidths=0.2
            )
        )
        lo, hi = polys.reshape(-1, 2).min(axis=0), polys.reshape(-1, 2).max(axis=0)
    else:
        lo, hi = np.zeros(2), np.ones(2)
    for corners in boxes:
        c = np.asarray(corners, dtype=np.float64) @ basis.T
        for a, b in BOX_EDGES:
            ax.plot(c[[a, b], 0], c[[a, b], 1], color="0.15", linewidth=0.7, linestyle="--")
        lo, hi = np.minimum(lo, c[:, :2].min(axis=0)), np.maximum(hi, c[:, :2].max(axis=0))
    middle, half = (lo + hi) / 2.0, max((hi - lo).max() / 2.0, 1e-9) * 1.08
    ax.set_xlim(middle[0] - half, middle[0] + half)
    ax.set_ylim(middle[1] - half, middle[1] + half)
    ax.set_aspect("equal")
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=9)


def render(path, meshes, colors=None, boxes=(), size=512, title=None, **view):
    """Render meshes to a PNG file of ``size x size`` pixels (see :func:`draw`)."""
    render_grid(path, [dict(meshes=meshes, colors=colors, boxes=boxes, title=title)], 1, size, **view)


def render_grid(path, cells, ncols, cell_size=256, **view):
    """Render a captioned grid of scenes to one PNG.

    Parameters
    ----------
    path : str
    cells : list of dict
      Each ``{"meshes": [...], "colors": [...] or None, "boxes": [...], "title": str}``;
      ``None`` leaves a cell empty.
    ncols : int
    cell_size : int   pixels per cell side
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    nrows = max(1, -(-len(cells) // ncols))
    dpi = 100
    # a bare Figure on the Agg canvas: no pyplot state, no display needed
    fig = Figure(figsize=(ncols * cell_size / dpi, nrows * cell_size / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, cell in zip(axes.ravel(), cells):
        if cell is not None:
            draw(
                ax,
                cell.get("meshes", []),
                cell.get("colors"),
                cell.get("boxes", ()),
                title=cell.get("title"),
                **view,
            )
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.94, wspace=0.02, hspace=0.08)
    fig.savefig(path, dpi=dpi, facecolor="white")
