"""The two verbs: ACAP features of a deformed mesh (:func:`encode`) and vertex positions from
them (:func:`decode`), with :func:`round_trip` to measure how far one undoes the other.

These are ``acapkit.encode`` and ``acapkit.decode`` themselves (docs/api.md).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry import rotations
from acapkit.geometry.acap.channels import N_CHANNELS, pack_features, polar
from acapkit.geometry.acap.logs import consistent_log, greedy_log
from acapkit.geometry.acap.reference import ROUND_TRIP_TOLERANCE, as_reference
from acapkit.io import meshes as meshio
from acapkit.typed import ArrayLike, FloatArray

#: :func:`encode`'s choices of gradients: the authors' fits, bounded, exact.
ENCODINGS = ("reference", "bounded", "exact")

#: What ``reference`` may be: None (the template box), a Template, an ACAPReference or (vertices, faces).
Reference = Any


def encode(
    vertices: ArrayLike,
    reference: Reference = None,
    faces: ArrayLike | None = None,
    consistency: Literal["global", "greedy", "none"] = "global",
    encoding: Literal["bounded", "reference", "exact"] = "bounded",
    tolerance: float = ROUND_TRIP_TOLERANCE,
) -> FloatArray:
    """ACAP features of a deformed mesh relative to a reference with the same triangles.

    Parameters
    ----------
    vertices : (n, 3) float
      The deformed mesh, in the reference's vertex order.
    reference : None, Template, ACAPReference or (vertices (n, 3), faces (m, 3)), optional
      The undeformed mesh; default the template box (n = 5402).
    faces : (m, 3) int, optional
      The deformed mesh's faces, if they may be numbered differently (a welded STL): its
      vertices are put back in the reference's order when its triangles are the
      reference's; otherwise an :class:`~acapkit.errors.InputError`.
    consistency : {"global", "greedy", "none"}
      How rotation logs are chosen: :func:`consistent_log` (default),
      :func:`greedy_log` rooted at the smallest rotation, or principal logs.
    encoding : {"bounded", "reference", "exact"}
      ``"bounded"`` (default, what ``acapkit preprocess`` writes): the authors' one-ring
      fits, corrected just far enough that :func:`decode` gives ``vertices`` back within
      ``tolerance`` (:meth:`ACAPReference.bounded_gradients`). ``"reference"``: the fits
      alone (the authors' released features), whose decode is off by up to about an edge
      length at sharp creases (1.2e-2 of the diagonal on an L-shaped part). ``"exact"``:
      corrected to decode back to ``vertices`` to 1e-12
      (:meth:`ACAPReference.closed_gradients`).
    tolerance : float
      For ``"bounded"``: the largest round trip over the bounding-box diagonal (a tenth
      of it on average; default :data:`ROUND_TRIP_TOLERANCE`).

    Returns
    -------
    features : (n, 9) float   ``[K01, K02, K12, S00, S01, S02, S11, S12, S22]`` per vertex
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, not {encoding!r}")
    ref = as_reference(reference)
    deformed = np.asarray(vertices, dtype=np.float64)
    if faces is not None:
        deformed = _in_reference_order(deformed, faces, ref.faces)
    if deformed.shape != ref.vertices.shape:
        raise InputError("deformed", f"has {deformed.shape[0]} vertices, the reference has {len(ref.vertices)}")
    if not np.isfinite(deformed).all():
        bad = int((~np.isfinite(deformed).all(axis=1)).sum())
        raise InputError("deformed", f"{bad} vertices have NaN or infinite coordinates")
    T = ref.deformation_gradients(deformed)
    if encoding == "exact":
        T = ref.closed_gradients(deformed, T)
    elif encoding == "bounded":
        T = ref.bounded_gradients(deformed, T, tolerance)
    R, S = polar(T)
    axis, theta = rotations.matrix_to_axis_angle(R)
    if consistency == "global":
        omega = consistent_log(axis, theta, ref.edges)
    elif consistency == "greedy":
        omega = greedy_log(axis, theta, ref.edges)
    elif consistency == "none":
        omega = axis * theta[:, None]
    else:
        raise ValueError(f"unknown consistency {consistency!r}")
    return pack_features(omega, S)


def _in_reference_order(vertices, faces, reference_faces):
    """``vertices (n, 3)`` of a mesh with ``faces (m, 3)`` renumbered to the reference's order.

    Raises
    ------
    InputError
      The triangles are not the reference's.
    """
    f = np.asarray(faces, dtype=np.int64)
    if f.shape == reference_faces.shape and np.array_equal(f, reference_faces):
        return vertices
    ordered = meshio.match_vertex_order(vertices, f, reference_faces)
    if ordered is None:
        raise InputError("faces", "differ from the reference's (encode needs one topology)")
    return ordered


def decode(
    features: ArrayLike,
    reference: Reference = None,
    center: ArrayLike | None = None,
    chunk: int = 4,
    check_finite: bool = True,
) -> FloatArray:
    """Vertex positions from ACAP features.

    Parameters
    ----------
    features : (n, 9) or (k, n, 9) float
      One part or a batch of parts on the same reference mesh. float32 (or float16)
      features are decoded with ``T = R S`` and the right-hand sides in float32 (within
      1e-7 of the diagonal of their float64 decode, the features' own precision; 1.3x
      faster), float64 ones in float64; the solve and the result are float64.
    reference : Template, ACAPReference or (vertices, faces), optional
      The mesh the features are relative to; default the template box.
    center : (3,) or (k, 3) float, optional
      Where to put each decoded part's vertex mean; default the reference's vertex mean
      (translation is not part of the features).
    chunk : int
      Parts decoded together (their ``3 chunk`` coordinates share one product and one
      Cholesky solve); small chunks keep the elementwise work in cache and bound memory
      on large batches (4-6 measured fastest here).
    check_finite : bool
      Raise :class:`~acapkit.errors.InputError` on NaN or infinite features (default);
      False lets them through to NaN vertices, for callers that check their own results
      (a training loss).

    Returns
    -------
    vertices : (n, 3) or (k, n, 3) float
    """
    ref = as_reference(reference)
    f = np.asarray(features)
    if not np.issubdtype(f.dtype, np.floating):
        f = f.astype(np.float64)
    single = f.ndim == 2
    f = f[None] if single else f
    n = len(ref.vertices)
    if f.ndim != 3 or f.shape[1:] != (n, N_CHANNELS):
        raise InputError("features", f"expected (k, {n}, 9) for this reference, got {np.shape(features)}")
    if center is None:
        centers = np.broadcast_to(ref.vertices.mean(axis=0), (len(f), 3))
    else:
        centers = np.broadcast_to(np.asarray(center, dtype=np.float64).reshape(-1, 3), (len(f), 3))
    out = np.empty((len(f), n, 3))
    mean = np.full(n, 1.0 / n)
    for lo in range(0, len(f), chunk):
        part = f[lo : lo + chunk]
        if check_finite and not np.isfinite(part).all():  # chunk by chunk, while it is in cache
            raise InputError("features", "contain NaN or infinite values")
        k = len(part)
        p = ref.decode_columns(part)  # (n, 3k): [vertex, (x, part)]
        shift = centers[lo : lo + k].T - (mean @ p).reshape(3, k)  # a BLAS product, not a strided mean
        np.add(p.reshape(n, 3, k).transpose(2, 0, 1), shift.T[:, None, :], out=out[lo : lo + k])
    return out[0] if single else out


def round_trip(features, vertices, reference=None):
    """How far the decode of ``features`` lies from ``vertices``: per-vertex distances over
    each mesh's bounding-box diagonal, decoded about the same centre.

    Parameters
    ----------
    features : (n, 9) or (k, n, 9) float
    vertices : (n, 3) or (k, n, 3) float   the meshes the features were encoded from

    Returns
    -------
    errors : (n,) or (k, n) float
    """
    x = np.asarray(vertices, dtype=np.float64)
    decoded = decode(features, reference=reference, center=x.mean(axis=-2))
    diagonal = np.linalg.norm(np.ptp(x, axis=-2), axis=-1)
    return np.linalg.norm(decoded - x, axis=-1) / np.asarray(diagonal)[..., None]
