"""Open single sheets in a part (a U-shaped strip, a bent panel of one layer), and the
two-sided target the closed template can wrap around them.

A sheet has one surface and no material behind it: the template, a closed box, finds
nothing facing its far side, so it spans the sheet's opening as a slab (a U strip became a
block filling the U) instead of closing onto the sheet from both sides. As for a flat part
(``fit._two_sided_if_flat``), the sheet's samples are moved half a thickness to each side,
facing away from it, and its rim gets samples facing out along the sheet.
"""

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from acapkit.geometry import topology
from acapkit.registration.mesh import _face_normals

#: A piece of a part is a sheet where the generalised winding number just behind its faces
#: (against their outward normals), area-weighted median over its faces, is below this:
#: about 1 behind a closed surface or a panel of two layers, 1/2 behind a sheet in open
#: space (measured: 0.50-0.55 on one-layer PartNet panels and a U strip, 0.82 on open
#: handle tubes, 0.86-1.0 on every closed or two-layer part).
SHEET_WINDING = 0.65


def sheet_faces(vertices, faces, face_normals, probe=1e-3):
    """``(m,) bool``: the faces on pieces of the part that are open single sheets.

    Parameters
    ----------
    vertices : (n, 3) float       the part, normalised (unit diagonal)
    faces : (m, 3) int            cleaned (no repeated faces)
    face_normals : (m, 3) float   unit, turned outward (:func:`~acapkit.registration.mesh.outward_normals`)
    probe : float                 how far behind each face's centroid the winding number is read
    """
    import igl

    flip = np.einsum("ij,ij->i", _face_normals(vertices, faces), face_normals) < 0
    oriented = np.where(flip[:, None], faces[:, ::-1], faces).astype(np.int64)
    behind = vertices[faces].mean(axis=1) - probe * face_normals
    winding = igl.fast_winding_number(np.ascontiguousarray(vertices, dtype=np.float64), oriented, behind)
    area = topology.face_areas(vertices, faces)
    piece = _face_pieces(faces, len(vertices))
    sheet = np.zeros(len(faces), dtype=bool)
    for k in np.unique(piece):
        mine = np.flatnonzero(piece == k)
        order = mine[np.argsort(winding[mine])]
        cumulative = np.cumsum(area[order])
        median = winding[order[np.searchsorted(cumulative, 0.5 * cumulative[-1])]]
        sheet[mine] = median < SHEET_WINDING
    return sheet


def two_sided_sheets(samples, normals, sample_faces, vertices, faces, sheet, half, rim_fraction=0.07, seed=0):
    """The target with every sheet sample moved ``half`` to one side or the other (every
    other one each way, facing away from the sheet), and some of them, ``rim_fraction``
    of the sheet's, moved onto the sheets' rims (edges of one sheet face), spread across
    the thickness and facing out along the sheet.

    Parameters
    ----------
    samples, normals : (s, 3) float   the part's samples and their outward normals
    sample_faces : (s,) int           each sample's face
    vertices, faces                   the part (normalised, cleaned)
    sheet : (m,) bool                 :func:`sheet_faces`
    half : float                      half the thickness given to the sheets

    Returns
    -------
    samples, normals : (s, 3) float   as many as given
    """
    on = np.flatnonzero(sheet[sample_faces])
    if len(on) == 0:
        return samples, normals
    samples, normals = samples.copy(), normals.copy()
    rim, rim_normals = _rim_samples(vertices, faces, sheet, int(rim_fraction * len(on)), seed)
    rng = np.random.default_rng(seed)
    rim_at = on[rng.permutation(len(on))[: len(rim)]]
    side = np.where(np.arange(len(on)) % 2 == 0, 1.0, -1.0)[:, None]
    samples[on] += side * half * normals[on]
    normals[on] *= side
    if len(rim):
        across = rng.uniform(-half, half, len(rim))
        samples[rim_at] = rim[:, 0] + across[:, None] * rim[:, 1]
        normals[rim_at] = rim_normals
    return samples, normals


def _rim_samples(vertices, faces, sheet, count, seed):
    """``(c, 2, 3)`` points on the sheets' rims with their face's normal, and ``(c, 3)``
    the directions out of the sheet along it, perpendicular to the rim edge."""
    f = faces[sheet]
    half_edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    opposite = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    _, group, use = np.unique(np.sort(half_edges, axis=1), axis=0, return_inverse=True, return_counts=True)
    rim = np.flatnonzero(use[group.ravel()] == 1)
    if len(rim) == 0 or count <= 0:
        return np.zeros((0, 2, 3)), np.zeros((0, 3))
    a, b = vertices[half_edges[rim, 0]], vertices[half_edges[rim, 1]]
    normal = np.tile(_face_normals(vertices, f), (3, 1))[rim]
    out = np.cross(b - a, normal)
    out *= np.where(np.einsum("ij,ij->i", out, vertices[opposite[rim]] - a) > 0, -1.0, 1.0)[:, None]
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    length = np.linalg.norm(b - a, axis=1)
    rng = np.random.default_rng(seed + 1)
    pick = rng.choice(len(rim), size=count, p=length / length.sum())
    t = rng.uniform(0.0, 1.0, count)[:, None]
    points = a[pick] + t * (b[pick] - a[pick])
    return np.stack([points, normal[pick]], axis=1), out[pick]


def _face_pieces(faces, count):
    """``(m,) int``: each face's piece (faces connected through shared vertices)."""
    rows = np.repeat(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(faces.size), (rows, faces.ravel())), shape=(len(faces), count))
    return connected_components(incidence @ incidence.T, directed=False)[1]
