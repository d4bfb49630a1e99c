"""ACAP features: as-consistent-as-possible deformation encoding (Gao et al.).

Per vertex of a reference mesh, 9 numbers describe how its one-ring deforms:
``[K01, K02, K12, S00, S01, S02, S11, S12, S22]``, where ``K = log R`` is the skew
matrix of the rotation and ``S`` the symmetric stretch of the polar decomposition
``T = R S`` of the vertex's deformation gradient ``T``. The identity is
``[0, 0, 0, 1, 0, 0, 1, 0, 1]``.

- :func:`encode` follows the authors' algorithm: one-ring weighted least squares
  ``min sum_j w_ij |T e_ij - e'_ij|^2`` with ``w_ij = sqrt(sexp(c_ij))``, an extra row
  for the vertex normal (unit face normals averaged), an SVD polar
  decomposition with a reflection fix, and a rotation log made consistent across
  neighbours (:func:`consistent_log`). With ``encoding="exact"`` the fits are
  corrected, by the least change relative to themselves, so that the decode gives the
  mesh back (:meth:`ACAPReference.closed_gradients`); with ``"bounded"`` (what
  ``acapkit preprocess`` writes) by as much of that change as brings the decode within
  :data:`ROUND_TRIP_TOLERANCE` (:meth:`ACAPReference.bounded_gradients`).
- :func:`decode` rebuilds positions from features: Rodrigues, ``T = R S``, and one
  cotangent-Laplacian solve whose factorisation depends only on the reference mesh and
  is cached (:class:`ACAPReference`).

The modules, in the order they build on each other: :mod:`.channels` (the channel layout,
Rodrigues, polar decomposition), :mod:`.logs` (consistent rotation logs),
:mod:`.reference` (:class:`ACAPReference`: the fits, their corrections and the decode's
factorisation, cached per mesh) and :mod:`.codec` (:func:`encode`, :func:`decode`,
:func:`round_trip`).
"""

from acapkit.geometry.acap.channels import (
    IDENTITY_FEATURE,
    N_CHANNELS,
    batch_gradient_entries,
    cofactors,
    deformation_from_features,
    gradient_entries,
    pack_features,
    polar,
    unpack_features,
    work_dtype,
)
from acapkit.geometry.acap.codec import ENCODINGS, decode, encode, round_trip
from acapkit.geometry.acap.logs import TWO_PI, consistent_log, greedy_log, refine_log, roughness
from acapkit.geometry.acap.reference import (
    NORMAL_ROW_SCALE,
    ROUND_TRIP_TOLERANCE,
    SOLVE_COLUMNS,
    ACAPReference,
    as_reference,
    one_ring_operator,
    reference_for,
    sexp,
)

__all__ = [
    "ACAPReference",
    "ENCODINGS",
    "IDENTITY_FEATURE",
    "NORMAL_ROW_SCALE",
    "N_CHANNELS",
    "ROUND_TRIP_TOLERANCE",
    "SOLVE_COLUMNS",
    "TWO_PI",
    "as_reference",
    "batch_gradient_entries",
    "cofactors",
    "consistent_log",
    "decode",
    "deformation_from_features",
    "encode",
    "gradient_entries",
    "greedy_log",
    "one_ring_operator",
    "pack_features",
    "polar",
    "reference_for",
    "refine_log",
    "round_trip",
    "roughness",
    "sexp",
    "unpack_features",
    "work_dtype",
]
