"""The public verbs of :mod:`acapkit`: arrays in, arrays out, the functions the CLI calls.

Each is re-exported at the package top (``acapkit.encode``); docs/api.md has a worked
example per entry point. :func:`encode` and :func:`decode` are
:mod:`acapkit.geometry.acap`'s own (one implementation, one signature).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from acapkit import registration
from acapkit.geometry import boxes as obb
from acapkit.geometry.acap import decode, encode  # noqa: F401 (the verbs themselves, re-exported)
from acapkit.io import meshes as meshio
from acapkit.typed import ArrayLike, FloatArray, Mesh, PathLike

if TYPE_CHECKING:
    from acapkit.geometry.template import Template
    from acapkit.parts.tree import PartTree
    from acapkit.shards import ShardSet


def template() -> Template:
    """The DSG-Net template box: 5402 vertices, 10800 triangles, its caches shared process-wide.

    Returns
    -------
    Template   ``.vertices (5402, 3) float``, ``.faces (10800, 3) int``, ``.sha256``, ...
    """
    from acapkit.geometry.template import get_template

    return get_template()


def load_mesh(path: PathLike) -> Mesh:
    """Read a triangle mesh (OBJ by our parser; PLY, OFF, GLB, ... through trimesh; STL welded).

    Returns
    -------
    vertices : (n, 3) float
    faces : (m, 3) int
    """
    return meshio.load_mesh(path)


def save_mesh(path: PathLike, vertices: ArrayLike, faces: ArrayLike, colors: ArrayLike | None = None) -> None:
    """Write a mesh as OBJ, PLY, GLB, STL or OFF by the extension of ``path`` (atomically).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    colors : (n, 3) or (3,) float in [0, 1], optional
    """
    meshio.save_mesh(path, vertices, faces, colors)


def fit_obb(points: ArrayLike, min_relative_size: float = obb.MIN_RELATIVE_SIZE) -> obb.Box:
    """The near-minimal oriented box of a point set, in the canonical axis order.

    Parameters
    ----------
    points : (n, 3) float
    min_relative_size : float   smallest edge as a fraction of the longest (flat parts)

    Returns
    -------
    Box   ``.center (3,)``, ``.size (3,)``, ``.rotation (3, 3)``; ``.to_structurenet()`` the 12 numbers
    """
    return obb.fit_obb(np.asarray(points, dtype=np.float64), min_relative_size=min_relative_size)


def register(
    vertices: ArrayLike,
    faces: ArrayLike,
    seed: int = 0,
    repair: bool = False,
    options: registration.RegistrationOptions | None = None,
) -> registration.Registration:
    """Deform the template onto a part mesh (any triangle soup).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    seed : int       surface-sampling seed (results are deterministic)
    repair : bool    clean and isotropically remesh first (:func:`acapkit.geometry.repair.repair`,
                     the ``[remesh]`` extra)
    options : RegistrationOptions, optional   every other setting; its ``seed`` is replaced by ``seed``

    Returns
    -------
    Registration   ``.vertices (5402, 3)`` in the part's frame, ``.box``, ``.report``
                   (Chamfer and Hausdorff over the diagonal, inverted triangles, seconds)
    """
    from dataclasses import replace

    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    if repair:
        from acapkit.geometry.repair import repair as repair_mesh

        v, f = repair_mesh(v, f)
    opts = replace(options or registration.RegistrationOptions(), seed=seed)
    return registration.register(v, f, opts)


def read_tree(path: PathLike, semantics: Any = None) -> PartTree:
    """A part tree from a PartNet shape folder (with meshes and boxes) or a StructureNet JSON.

    Parameters
    ----------
    path : folder or ``.json`` file
    semantics : category name ("Chair", ...), Semantics or None (guessed from the root)

    Returns
    -------
    PartTree   ``.root`` (PartNode: ``label``, ``box (12,)``, ``children``, ``edges``, ``mesh``)
    """
    from acapkit.parts.partnet import read_shape

    return read_shape(path, semantics)


def write_tree(tree: PartTree, path: PathLike) -> None:
    """Write a part tree as StructureNet JSON."""
    from acapkit.parts.tree import write_structurenet

    write_structurenet(tree, path)


def detect_relations(tree: PartTree, **options: Any) -> PartTree:
    """Adjacency and symmetry edges among every node's children, in place; returns ``tree``."""
    from acapkit.parts.relations import detect_relations as _detect

    _detect(tree, **options)
    return tree


def tree_distance(a: dict, b: dict) -> int:
    """HierInsSeg tree edit distance between two JSON trees (nodes with ``label``, ``children``)."""
    from acapkit.parts.tree_distance import tree_distance as _distance

    return _distance(a, b)


def open_shards(path: PathLike) -> ShardSet:
    """Open a shard set for reading (``len``, ``.ids``, ``.get(id)``, ``.split("train")``).

    Returns
    -------
    ShardSet   ``.get(id)`` gives a ShapeRecord: ``.features (P, 5402, 9) float32``,
               ``.centers (P, 3)``, ``.vertices (P, 5402, 3)``, ``.labels``, ``.tree``
    """
    from acapkit.shards import open_shards as _open

    return _open(path)


def sample_shape(parts: Sequence[Mesh], count: int, seed: int = 0) -> FloatArray:
    """``(count, 3)`` points uniformly by area over the union of a shape's part meshes."""
    from acapkit.metrics import sample_shape as _sample

    return _sample(parts, count, seed)


def chamfer(a: ArrayLike, b: ArrayLike, squared: bool = True) -> float:
    """Symmetric Chamfer distance between point sets ``a (n, 3)`` and ``b (m, 3)``."""
    from acapkit.metrics import chamfer as _chamfer

    return _chamfer(a, b, squared)


def emd(a: ArrayLike, b: ArrayLike) -> float:
    """Exact earth mover's distance between two point sets of the same size ``(n, 3)``."""
    from acapkit.metrics import emd as _emd

    return _emd(a, b)


def coverage_quality(generated: Sequence[ArrayLike], references: Sequence[ArrayLike], workers: int = 2) -> Any:
    """StructureNet's coverage and quality under Chamfer, exact nearest neighbours.

    Parameters
    ----------
    generated : G point sets ``(n_i, 3)``;  references : R point sets ``(m_j, 3)``

    Returns
    -------
    CoverageQuality   ``.coverage``, ``.quality`` and the nearest-neighbour indices
    """
    from acapkit.metrics import coverage_quality as _cq

    return _cq(generated, references, workers=workers)
