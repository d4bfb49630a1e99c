"""The per-shape stages of preprocessing, composed from acapkit (no geometry here).

ingest -> validate/filter -> OBB for all nodes -> register every leaf -> ACAP encode ->
relations. :func:`process_shape` runs them for one PartNet-format folder in a worker
process and caches its result under a hash of the folder's bytes and the parameters, so
a finished shape is never redone and a killed run resumes where it stopped.
"""

import os
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from acapkit import registration
from acapkit.errors import InputError
from acapkit.geometry import acap
from acapkit.geometry.template import get_template
from acapkit.parts.partnet import PartMeshError, read_partnet
from acapkit.parts.relations import detect_relations
from acapkit.parts.semantics import Semantics, format_semantics, is_shipped
from acapkit.parts.tree import MAX_CHILDREN, tree_to_structurenet, validate_tree, walk
from pipelines.cache import StageCache, content_key, folder_key

#: Bumped whenever a stage changes what it computes: old cache entries then miss.
PIPELINE_VERSION = "4"  # 4: a part's unreferenced vertices are dropped when it is read

STAGES = ("ingest", "validate", "register", "encode", "relations")
ACAP_ENCODINGS = acap.ENCODINGS


@dataclass(frozen=True)
class Params:
    """Everything a shape's result depends on besides its files (part of cache keys).

    Attributes
    ----------
    category : str or None      label set to use (None: guessed from each root's name)
    max_children : int          parents with more children are filtered out
    semantics : Semantics or None
      A label set of one's own (``--semantics FILE``): its category becomes ``category``.
      A shipped set is kept as its category's name only, so ``--semantics Table`` and
      ``--category Table`` share their cache.
    registration : dict         :class:`acapkit.registration.RegistrationOptions` fields to override
    relation_samples : int      surface samples per part for relation detection
    repair : bool               clean and remesh each leaf before registering it
                                (:func:`acapkit.geometry.repair.repair`, the ``[remesh]`` extra)
    acap_encoding : str         :func:`acapkit.geometry.acap.encode`'s ``encoding``: ``"bounded"``
                                (the fits corrected to decode back within
                                ``acap.ROUND_TRIP_TOLERANCE``), ``"reference"`` (the
                                authors' fits), ``"exact"``
    """

    category: str = None
    max_children: int = MAX_CHILDREN
    registration: dict = field(default_factory=dict)
    relation_samples: int = 2048
    repair: bool = False
    acap_encoding: str = "bounded"
    semantics: Semantics = None

    def __post_init__(self):
        if self.acap_encoding not in ACAP_ENCODINGS:
            raise ValueError(f"acap_encoding must be one of {ACAP_ENCODINGS}, not {self.acap_encoding!r}")
        if isinstance(self.max_children, bool) or not isinstance(self.max_children, int) or self.max_children < 1:
            raise ValueError(f"max_children must be a positive integer, not {self.max_children!r}")
        if self.semantics is not None:
            if self.category not in (None, self.semantics.category):
                raise ValueError(f"category {self.category!r} differs from the label set's {self.semantics.category!r}")
            object.__setattr__(self, "category", self.semantics.category)  # frozen: set once, here
            if is_shipped(self.semantics):
                object.__setattr__(self, "semantics", None)

    @property
    def label_set(self):
        """What :func:`acapkit.parts.tree.resolve_semantics` takes: the own set, the category, or None."""
        return self.category if self.semantics is None else self.semantics

    def to_json(self):
        # without an own label set, the keys are those of earlier versions: their caches stay valid
        own = {} if self.semantics is None else {"semantics": format_semantics(self.semantics)}
        fields = asdict(replace(self, semantics=None))
        del fields["semantics"]
        return {"pipeline_version": PIPELINE_VERSION, **fields, **own}


def process_shape(folder, params, cache_root):
    """Run every stage on one shape folder; cached.

    Returns
    -------
    dict
      ``shape_id``, ``status`` ("ok" or "rejected"), ``key`` (the cache key of the
      record, for :func:`load_record`), ``rejections`` (list of ``{check, node,
      reason}``), ``timings`` (seconds per stage), ``parts``, ``category``,
      ``registration`` (per leaf: method, chamfer_mean, hausdorff, inverted_triangles),
      ``cached`` (True when nothing had to be computed).
    """
    shape_id = os.path.basename(os.path.normpath(folder))
    shapes = StageCache(cache_root, "shapes")
    try:
        key = folder_key(folder, params.to_json())
    except OSError as exc:
        return _rejected(shape_id, None, "unreadable", shape_id, f"cannot read the folder ({exc.strerror})", {})
    hit = shapes.get(key)
    if hit is not None:
        return {**hit[1]["outcome"], "cached": True}
    outcome = _compute(folder, shape_id, key, params, cache_root, shapes)
    return {**outcome, "cached": False}


def load_record(cache_root, key):
    """The arrays and metadata :func:`process_shape` stored for an accepted shape."""
    hit = StageCache(cache_root, "shapes").get(key)
    if hit is None:
        raise InputError(key, "no cached record (was the cache deleted during the run?)")
    return hit


def _compute(folder, shape_id, key, params, cache_root, shapes):
    timings = {}
    clock = time.perf_counter()
    try:
        tree = read_partnet(folder, params.label_set)  # ingest + OBB of every node
    except PartMeshError as exc:  # named by the part, so the line says which one
        return _store(shapes, key, _rejected(shape_id, key, "unreadable", exc.leaf, exc.detail, timings))
    except InputError as exc:
        return _store(shapes, key, _rejected(shape_id, key, "unreadable", shape_id, exc.reason, timings))
    timings["ingest"] = time.perf_counter() - clock

    clock = time.perf_counter()
    problems = validate_tree(tree, max_children=params.max_children)
    timings["validate"] = time.perf_counter() - clock
    if problems:
        outcome = _rejected(shape_id, key, problems[0].check, problems[0].node, problems[0].reason, timings)
        outcome["rejections"] = [{"check": p.check, "node": p.node, "reason": p.reason} for p in problems]
        # what would admit it: the child slots it needs, the label set it was checked against
        outcome["most_children"] = max(len(node.children) for node, _ in walk(tree.root))
        outcome["category"] = tree.semantics.category if tree.semantics else None
        return _store(shapes, key, outcome)

    nodes = tree.nodes()
    leaves = [i for i, node in enumerate(nodes) if node.is_leaf]
    clock = time.perf_counter()
    leaf_cache = StageCache(cache_root, "register")
    registered, reports = [], []
    for i in leaves:
        vertices, report = register_leaf(nodes[i].mesh, params, leaf_cache, source=f"{shape_id}: {nodes[i].name}")
        registered.append(vertices)
        reports.append(report)
    timings["register"] = time.perf_counter() - clock

    clock = time.perf_counter()
    features = encode_parts(registered, encoding=params.acap_encoding)
    for report, error in zip(reports, acap.round_trip(features, registered)):
        report["acap_roundtrip_mean"], report["acap_roundtrip_max"] = float(error.mean()), float(error.max())
    timings["encode"] = time.perf_counter() - clock

    clock = time.perf_counter()
    detect_relations(tree, samples=params.relation_samples)
    timings["relations"] = time.perf_counter() - clock

    vertices = np.stack(registered)
    arrays = {
        "features": features,
        "centers": vertices.mean(axis=1),
        "vertices": vertices,
        "boxes": np.stack([node.box for node in nodes]),
        "leaf_nodes": np.asarray(leaves, dtype=np.int64),
        "semantic_ids": np.asarray([nodes[i].semantic_id for i in leaves], dtype=np.int64),
    }
    outcome = {
        "shape_id": shape_id,
        "status": "ok",
        "key": key,
        "rejections": [],
        "timings": timings,
        "parts": len(leaves),
        "category": tree.semantics.category if tree.semantics else None,
        "registration": [_summary(r) for r in reports],
    }
    meta = {
        "outcome": outcome,
        "tree": tree_to_structurenet(tree),
        "labels": [nodes[i].full_label for i in leaves],
        "reports": reports,
    }
    shapes.put(key, arrays, meta)
    return outcome


def encode_parts(registered, encoding="bounded"):
    """ACAP features ``(k, 5402, 9)`` of registered parts ``(k, 5402, 3)``."""
    template = get_template()
    return np.stack([acap.encode(v, template, encoding=encoding) for v in registered])


def register_leaf(mesh, params, cache, source="part"):
    """Registered template vertices ``(5402, 3)`` and the report for one leaf mesh.

    A mesh that already has the template's topology (its vertex count and faces; SynChair
    builds its parts that way) is taken as registered. Otherwise
    :func:`acapkit.registration.register` runs, cached by the mesh's bytes.
    """
    template = get_template()
    vertices, faces = mesh
    if len(vertices) == template.n_vertices and np.array_equal(faces, template.faces):
        report = {
            "method": "template topology",
            "chamfer_mean": 0.0,
            "hausdorff": 0.0,
            "inverted_triangles": registration.count_inverted(vertices),
        }
        report["folded"] = report["inverted_triangles"] > 0
        return np.asarray(vertices, dtype=np.float64), report
    options = registration.RegistrationOptions(**params.registration)
    key = content_key(
        np.ascontiguousarray(vertices, dtype=np.float64).tobytes(),
        np.ascontiguousarray(faces, dtype=np.int64).tobytes(),
        repr(options),
        PIPELINE_VERSION,
        *(["repair"] if params.repair else []),  # keys without --repair stay as they were
    )
    hit = cache.get(key)
    if hit is not None:
        return hit[0]["vertices"], hit[1]
    if params.repair:
        from acapkit.geometry.repair import repair

        vertices, faces = repair(vertices, faces, source=source)
    result = registration.register(vertices, faces, options, source=source)
    # timings stay out of the stored report: shards must not depend on the machine's load
    kept = {k: v for k, v in result.report.items() if k not in ("seconds", "report_seconds")}
    report = {"method": "registration", **kept, "box": result.box.to_structurenet().tolist()}
    cache.put(key, {"vertices": result.vertices}, report)
    return result.vertices, report


def _summary(report):
    keys = ("method", "chamfer_mean", "hausdorff", "inverted_triangles", "min_det", "folded",
            "acap_roundtrip_mean", "acap_roundtrip_max")  # fmt: skip
    return {k: report.get(k) for k in keys}


def _rejected(shape_id, key, check, node, reason, timings):
    return {
        "shape_id": shape_id,
        "status": "rejected",
        "key": key,
        "rejections": [{"check": check, "node": node, "reason": reason}],
        "timings": timings,
        "parts": 0,
        "category": None,
        "registration": [],
    }


def _store(shapes, key, outcome):
    """Cache a rejection too: an unchanged bad shape is not re-read on resume."""
    if key is not None:
        shapes.put(key, {}, {"outcome": outcome})
    return outcome
