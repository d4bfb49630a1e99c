"""How well a registered template fits its part: distances, folds, the ACAP round trip."""

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from acapkit.geometry import acap
from acapkit.geometry import boxes as obb
from acapkit.geometry.proximity import points_to_mesh_distance
from acapkit.geometry.sampling import sample_surface
from acapkit.geometry.template import get_template
from acapkit.registration.mesh import _face_normals, outward_normals

#: A registration fits its part when no point of either surface lies farther than this
#: from the other, over the part's diagonal (issue 31's target); beyond it the deformed box
#: spans an opening or a hole of the part, or misses a piece of it.
FIT_HAUSDORFF = 5e-2


def quality_report(registered, target_vertices, target_faces, samples=10000, seed=0, box=None):
    """How well a registered template fits a part.

    Parameters
    ----------
    registered : (5402, 3) float    the deformed template
    target_vertices : (n, 3) float
    target_faces : (m, 3) int
    samples : int                   surface samples on each side (>= 10k for the report)
    box : Box, optional             the OBB the template started from (for ``min_det``)

    Returns
    -------
    dict
      ``chamfer_mean`` / ``chamfer_mean_sq``: the symmetric Chamfer distance (mean of the
      two directions' mean distance / mean squared distance, exact point-to-surface),
      ``hausdorff``: the larger of the two directions' maxima, all over the part's
      bounding-box diagonal (squared: over the diagonal squared); ``inverted_triangles``:
      faces whose normal points against the normal the local deformation predicts
      (``cof(T) n`` with ``T`` the mean vertex deformation gradient); ``min_det``: the
      smallest per-vertex deformation-gradient determinant relative to the template
      placed in ``box`` (1 = volume kept, <= 0 = inverted); ``folded``: any inverted
      triangle or ``min_det <= 0`` (a vertex whose ACAP feature is a reflection);
      ``acap_roundtrip_mean`` / ``acap_roundtrip_max``: vertex distances between the
      registered template and the decode of its ACAP features as the preprocess writes
      them (:func:`acap_round_trip`), ``acap_fits_roundtrip_max`` the same with the
      authors' fits alone (about an edge length at a sharp crease); ``diagonal``;
      ``inside_samples``: the part's samples left out as inside its material.

      Where the part is several pieces (a union given as a soup: a T of two boxes), its
      surface is the union's boundary: its samples whose outward side lies inside the
      material (:func:`_inside_material`: the stem's top face inside the bar) are left
      out of the part's side. A part of one piece keeps every sample. The template's side
      measures against all the part's faces.

      ``fits``: ``hausdorff`` at most :data:`FIT_HAUSDORFF`; ``fit_problem``: None where it
      fits, else why not, with the part's openings and holes (:func:`fit_problem`).
    """
    t = get_template()
    diag = float(np.linalg.norm(np.ptp(target_vertices, axis=0)))
    a = sample_surface(registered, t.faces, samples, seed)
    b, b_faces = sample_surface(target_vertices, target_faces, samples, seed + 1, return_faces=True)
    target_faces = np.asarray(target_faces)
    inside = np.zeros(len(b), dtype=bool)
    if _pieces(target_faces, len(target_vertices)) > 1:
        box = obb.fit_obb(target_vertices) if box is None else box
        face_normals = outward_normals(target_vertices - box.center, target_faces, (box.rotation, box.size))
        inside = _inside_material(b, face_normals[b_faces], target_vertices, target_faces, face_normals, 1e-4 * diag)
        b = b[~inside]
    d_ab = points_to_mesh_distance(a, target_vertices, target_faces) / diag
    d_ba = points_to_mesh_distance(b, registered, t.faces) / diag
    T = t.acap.deformation_gradients(registered)
    inverted = count_inverted(registered, T)
    det = np.linalg.det(T)
    if box is not None:
        det = det / np.linalg.det(box.rotation * (box.size * 2.0))
    to_part = np.linalg.norm(np.ptp(registered, axis=0)) / diag  # round trips over the part's diagonal
    round_trip = acap_round_trip(registered) * to_part
    fits_round_trip = acap_round_trip(registered, encoding="reference") * to_part
    hausdorff = float(max(d_ab.max(), d_ba.max()))
    return {
        "chamfer_mean": float(0.5 * (d_ab.mean() + d_ba.mean())),
        "chamfer_mean_sq": float(0.5 * ((d_ab**2).mean() + (d_ba**2).mean())),
        "hausdorff": hausdorff,
        "inverted_triangles": int(inverted),
        "min_det": float(det.min()),
        "folded": bool(inverted > 0 or det.min() <= 0),
        "acap_roundtrip_mean": float(round_trip.mean()),
        "acap_roundtrip_max": float(round_trip.max()),
        "acap_fits_roundtrip_max": float(fits_round_trip.max()),
        "diagonal": diag,
        "samples": int(samples),
        "inside_samples": int(inside.sum()),
        "fits": hausdorff <= FIT_HAUSDORFF,
        "fit_problem": fit_problem(hausdorff, float(d_ab.max()), target_faces, len(target_vertices)),
    }


def fit_problem(hausdorff, template_to_part, faces, count):
    """Why one deformed box does not fit a part, a sentence, or None where it does.

    Parameters
    ----------
    hausdorff : float          the report's Hausdorff distance over the diagonal
    template_to_part : float   the template's side of it (the farthest template point from the part)
    faces : (m, 3) int         the part's faces over ``count`` vertices

    Returns
    -------
    str or None
      Which side is far (the template spanning what the part leaves open, or part of the
      part left bare) and the part's openings (boundary loops) and holes (the genus of its
      closed pieces), the causes a closed box cannot follow.
    """
    if hausdorff <= FIT_HAUSDORFF:
        return None
    side = "the template spans an opening, a hole or a notch" if template_to_part >= hausdorff else (
        "part of the part is left bare")  # fmt: skip
    loops, genus = _openings_and_holes(faces, count)
    return (f"Hausdorff {hausdorff:.3f} of the diagonal (over {FIT_HAUSDORFF:g}): {side}; the part has "
            f"{loops} opening(s) (boundary loops) and closed pieces of genus {genus}")  # fmt: skip


def _openings_and_holes(faces, count):
    """``(loops, genus)``: the boundary loops of a mesh's faces (each face once, either
    winding) and the summed genus of its closed pieces (those whose every edge has two
    faces: ``(2 - V + E - F) / 2`` each)."""
    faces = np.unique(np.sort(np.asarray(faces, dtype=np.int64), axis=1), axis=0)
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edges, edge_of, use = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    edge_of = edge_of.ravel()
    boundary = edges[use == 1]
    loops = 0
    if len(boundary):
        ends, index = np.unique(boundary, return_inverse=True)
        index = index.reshape(-1, 2)
        graph = sp.coo_matrix((np.ones(len(boundary)), (index[:, 0], index[:, 1])), shape=(len(ends),) * 2)
        loops = connected_components(graph, directed=False)[0]
    rows = np.repeat(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(faces.size), (rows, faces.ravel())), shape=(len(faces), count))
    pieces, piece = connected_components(incidence @ incidence.T, directed=False)
    closed = np.ones(pieces, dtype=bool)
    closed[np.tile(piece, 3)[use[edge_of] != 2]] = False  # an edge of one face, or of three or more
    genus = 0
    for k in np.flatnonzero(closed):
        mine = piece == k
        f = int(mine.sum())
        genus += max(0, (2 - len(np.unique(faces[mine])) + f * 3 // 2 - f) // 2)
    return int(loops), int(genus)


def _pieces(faces, count):
    """How many pieces (connected through shared vertices) ``faces`` over ``count`` vertices form."""
    faces = np.asarray(faces, dtype=np.int64)
    rows = np.repeat(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(faces.size), (rows, faces.ravel())), shape=(len(faces), count))
    return connected_components(incidence @ incidence.T, directed=False)[0]


def _inside_material(points, normals, vertices, faces, face_normals, offset):
    """``(k,) bool``: points on a part whose outward side lies inside its material: the
    generalised winding number (libigl's fast winding number, over the faces wound along
    ``face_normals``, the outward ones) above 1/2 at ``offset`` along their ``normals``.
    On the boundary of the union of closed pieces that side is outside (about 0); on a
    face inside the union (a piece's face within another piece) it is inside (about 1);
    beside an open sheet it is about -1/2."""
    import igl

    flip = np.einsum("ij,ij->i", _face_normals(vertices, faces), face_normals) < 0
    oriented = np.where(flip[:, None], faces[:, ::-1], faces).astype(np.int64)
    probes = np.asarray(points, dtype=np.float64) + offset * normals
    return igl.fast_winding_number(np.ascontiguousarray(vertices, dtype=np.float64), oriented, probes) > 0.5


def acap_round_trip(registered, encoding="bounded"):
    """Per-vertex distance ``(5402,)`` between a registered template and the decode of its
    ACAP features (encode, then decode about the same centre), over the registered
    template's bounding-box diagonal.

    ``encoding`` (:data:`acapkit.geometry.acap.ENCODINGS`): ``"bounded"`` (default; what
    ``acapkit preprocess`` writes) is within :data:`acapkit.geometry.acap.ROUND_TRIP_TOLERANCE`
    unless its correction would reflect a gradient. ``"reference"``, the authors'
    one-ring fits, measures how much of the shape they carry back: exact (1e-10) for
    similarity transforms, about 1e-4 on smooth parts, about an edge length at a sharp
    crease, and large where a fold gives a vertex a reflected feature. ``"exact"``:
    1e-13 unless its system cannot be solved.
    """
    t = get_template()
    x = np.asarray(registered, dtype=np.float64)
    return acap.round_trip(acap.encode(x, t, encoding=encoding), x, reference=t)


def count_inverted(registered, gradients=None):
    """Faces of a registered template folded over against their neighbourhood, an int.

    A face is inverted when its normal and the template face's normal carried by the
    mean deformation gradient of its corners (``cof(T) n``) point apart.
    """
    return int(_inverted_faces(registered, gradients).sum())


def _inverted_faces(registered, gradients=None):
    """``(10800,) bool``: the faces :func:`count_inverted` counts."""
    t = get_template()
    T = t.acap.deformation_gradients(registered) if gradients is None else gradients
    cof = acap.cofactors(T[t.faces].mean(axis=1))
    predicted = np.einsum("fij,fj->fi", cof, _face_normals(t.vertices, t.faces))
    return np.einsum("fi,fi->f", predicted, _face_normals(registered, t.faces)) <= 0
