"""Folds of a deformed template: the fused fold test, steps that fold nothing new, untangling.

A face is folded when it is inverted against its neighbourhood or a corner's one-ring
deformation gradient has ``det <= 0`` (a reflected ACAP feature). The functions take a
template level (:class:`acapkit.registration.levels._Level`) and its deformed vertices.
"""

import numpy as np

from acapkit.geometry import topology
from acapkit.geometry.acap.channels import _cofactors, _det

#: Fractions of a fold-free step tried where holding vertices does not stop it folding.
STUCK_STEPS = (0.5, 0.25, 0.125)


def _fold_free_step(level, x, proposal, folded=None, rings=2, max_tries=6, return_folded=False):
    """Move ``x`` to ``proposal`` except where that would fold a face that ``x`` does not.

    Vertices of the faces the step would fold (inverted, or with a corner whose
    deformation gradient has ``det <= 0``) and ``rings`` rings around them keep their
    positions this iteration, the held region growing until nothing new folds; the next
    iteration tries them again. Faces already folded at ``x`` do not count, and ``x``
    itself is the last candidate, so the result never folds more than ``x``. (Halving
    the held vertices' steps instead of holding them was less accurate on the CAD slabs:
    Chamfer 1.1e-4 against 8e-5 of the diagonal.) Where holding does not help within
    ``max_tries``, the whole step shortened (:data:`STUCK_STEPS`) is tried before ``x``:
    the disc's fit from its radial start had 8 of its 30 steps stuck (nothing moved).

    Parameters
    ----------
    folded : (m,) bool, optional   :func:`_folded_faces` at ``x`` if known (the previous
                                   step's ``return_folded``), saving one test per step

    Returns
    -------
    (n, 3) float   the accepted positions
    (m,) bool      their folded faces, with ``return_folded``
    """
    before = _folded_faces(level, x) if folded is None else folded
    held = np.zeros(len(x), dtype=bool)
    y, at_y = proposal, _folded_faces(level, proposal)
    for attempt in range(max_tries + 1):
        if held.all():
            break  # every vertex held: nothing would move
        new = at_y & ~before
        if not new.any():
            return (y, at_y) if return_folded else y
        if attempt == max_tries:
            break
        was = held.copy()
        held[level.faces[new].ravel()] = True
        for _ in range(rings):
            held |= (level.neighbors @ held.astype(np.float64)) > 0
        y = np.where(held[:, None], x, proposal)
        at_y = _folded_faces(level, y, _faces_near(level, held & ~was), at_y)  # only where y changed
    for t in STUCK_STEPS:  # the whole step shortened (from a fold-free x, a short enough one is)
        y = x + t * (proposal - x)
        at_y = _folded_faces(level, y)
        if not (at_y & ~before).any():
            return (y, at_y) if return_folded else y
    return (x, before) if return_folded else x


def _folded_faces(level, x, faces=None, out=None):
    """``(m,) bool``: faces of a level inverted (:func:`count_inverted`'s test) or with a
    corner whose one-ring deformation gradient has ``det <= 0`` (a reflected ACAP feature).

    The same test as ``acap.ACAPReference.deformation_gradients`` followed by
    :func:`_inverted_faces`, fused: the deformed face normals are computed once (for the
    normal rows and the orientation test), the corners' gradients summed by one sparse
    product (the sign test needs no mean) and the determinants and cofactors written out,
    about 2x faster than the general functions; this test is most of an untangle step's
    and a fold-free step's cost.

    Parameters
    ----------
    faces : (k,) int, optional   test only these faces (sorted, unique) and write their
                                 flags into ``out`` ``(m,) bool``, which is returned. A
                                 face's flag depends on its corners and their one-rings
                                 only, so after a few vertices moved (:func:`_faces_near`)
                                 this gives the whole test's flags, bit for bit (the same
                                 sums in the same order), at a fraction of its cost
    """
    if faces is None:
        return _fold_test(level, x, level.fold_pieces)
    if len(faces):
        out[faces] = _fold_test(level, x, _FoldPieces(level, faces))
    return out


class _FoldPieces:
    """What :func:`_fold_test` needs of some faces: their corners, the rows of the sparse
    maps at those corners, and the faces and edges those rows read (None: all)."""

    def __init__(self, level, faces=None):
        ref = level.acap
        self.faces, self.corner_ends = faces, level.corners
        self.corners = self.around_faces = self.around_edges = None
        self.face_incidence, self.edge_incidence = ref.face_incidence, ref.edge_incidence
        self.encode, self.corner_sum = ref.encode_operator, level.corner_sum
        self.normal_rows, self.moment_inv = ref.normal_rows, level.moment_inv_entries
        self.length_scale = level.length_scale
        if faces is None:
            return
        self.corner_ends = [k[faces] for k in level.corners]
        c = self.corners = _members(self.corner_ends, len(level.vertices))
        self.face_incidence, self.edge_incidence = ref.face_incidence[c], ref.edge_incidence[c]
        self.encode = ref.encode_operator[(9 * c[:, None] + np.arange(9)).ravel()]
        self.corner_sum = level.corner_sum[faces]
        self.normal_rows, self.moment_inv = ref.normal_rows[c], level.moment_inv_entries[:, c]
        self.length_scale = level.length_scale[c]
        self.around_faces = _members([self.face_incidence.indices], len(level.faces))
        self.around_edges = _members([self.edge_incidence.indices], len(level.edge_ends[0]))


def _members(indices, size):
    """The sorted distinct values ``(k,)`` of some index arrays below ``size``."""
    mask = np.zeros(size, dtype=bool)
    for i in indices:
        mask[i] = True
    return np.flatnonzero(mask)


def _scatter(values, index, size):
    """``values`` at rows ``index`` of zeros of ``size`` rows (``values`` where index is None)."""
    if index is None:
        return values
    out = np.zeros((size,) + values.shape[1:], dtype=values.dtype)
    out[index] = values
    return out


def _unit_rows(rows):
    """Rows ``(k, 3)`` over their lengths (zero rows stay zero)."""
    return rows / np.maximum(np.sqrt(np.einsum("ij,ij->i", rows, rows)), 1e-300)[:, None]


def _fold_test(level, x, pieces):
    """:func:`_folded_faces` of ``pieces.faces`` (all where None), ``(k,) bool``."""
    n, m = len(x), len(level.faces)
    c0, c1, c2 = pieces.corner_ends
    p0 = x[c0]
    fn = topology.cross(x[c1] - p0, x[c2] - p0)  # deformed face normals, unnormalised
    if pieces.faces is None:
        unit = _unit_rows(fn)
    else:  # the unit normals of the faces around the corners (their normal rows)
        f = level.faces[pieces.around_faces]
        around = topology.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
        unit = _scatter(_unit_rows(around), pieces.around_faces, m)
    normals = _unit_rows(pieces.face_incidence @ unit)  # unit face normals summed, as the ACAP reference
    ends = level.edge_ends
    if pieces.around_edges is not None:
        ends = [k[pieces.around_edges] for k in ends]
    e = x[ends[0]] - x[ends[1]]
    lengths = _scatter(np.sqrt(np.einsum("ij,ij->i", e, e)), pieces.around_edges, len(level.edge_ends[0]))
    normals *= ((pieces.edge_incidence @ lengths) * pieces.length_scale)[:, None]
    k = len(normals)
    cross = (pieces.encode @ x.reshape(-1)).reshape(k, 3, 3)
    cross += normals[:, :, None] * pieces.normal_rows[:, None, :]
    C, M = cross.reshape(k, 9).T, pieces.moment_inv
    T = np.empty((9, k))  # the gradients' entries, row-major, written out (2x a stacked matmul)
    for i in range(3):
        for j in range(3):
            T[3 * i + j] = C[3 * i] * M[j] + C[3 * i + 1] * M[3 + j] + C[3 * i + 2] * M[6 + j]
    reflected = _scatter(_det(T) <= 0, pieces.corners, n)
    cof = _cofactors((pieces.corner_sum @ _scatter(T.T, pieces.corners, n)).T)  # cofactors of the corner sums
    r = level.face_normals if pieces.faces is None else level.face_normals[pieces.faces]
    predicted = [cof[3 * i] * r[:, 0] + cof[3 * i + 1] * r[:, 1] + cof[3 * i + 2] * r[:, 2] for i in range(3)]
    folded = predicted[0] * fn[:, 0] + predicted[1] * fn[:, 1] + predicted[2] * fn[:, 2] <= 0
    return folded | reflected[c0] | reflected[c1] | reflected[c2]


def _faces_near(level, moved):
    """Sorted faces ``(k,)`` whose fold test (:func:`_folded_faces`) can change when the
    vertices ``moved`` ``(n,) bool`` move: those with a corner in or next to them."""
    near = moved | ((level.neighbors @ moved.astype(np.float64)) > 0)
    return np.flatnonzero((level.corner_sum @ near.astype(np.float64)) > 0)


def _untangle(x, level, project, max_steps=30, rings=3):
    """Relax fold-overs: Laplacian-smooth the vertices around folded faces
    (:func:`_folded_faces`, and ``rings`` rings beyond), re-project them onto the target,
    until none is left.

    Returns the relaxed vertices and the number of steps taken (0: nothing to do).
    """
    faces = level.faces
    bad = _folded_faces(level, x)
    for step in range(max_steps):
        if not bad.any():
            return x, step
        region = np.zeros(len(x), dtype=bool)
        region[faces[bad].ravel()] = True
        for _ in range(rings):
            region |= (level.neighbors @ region.astype(np.float64)) > 0
        idx = np.flatnonzero(region)
        smooth = (level.neighbors[idx] @ x) / level.degree[idx, None]
        x = x.copy()
        x[idx] = project(smooth)
        if step + 1 < max_steps:
            near = _faces_near(level, region)
            bad = _folded_faces(level, x) if 2 * len(near) > len(faces) else _folded_faces(level, x, near, bad)
    return x, max_steps
