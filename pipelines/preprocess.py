"""`acapkit preprocess`: PartNet-format folders -> HDF5 shards + manifest.

Every shape runs :func:`pipelines.stages.process_shape` on an executor; accepted shapes
are written into shards (:class:`acapkit.shards.ShardWriter`) from the stage cache, in
shape-id order, so the output depends only on the inputs and parameters; rejections go
to ``rejections.jsonl`` with their reasons; ``summary.json`` holds the run's figures.

A shard set holds one category and its label set, so an input folder of several
categories needs a chosen one (:func:`plan_shapes`); the others are skipped by their
root's name, without reading their meshes. One run at a time writes an output folder
(:func:`acapkit.io.locks.output_lock`).
"""

import dataclasses
import fnmatch
import functools
import json
import os
import shutil
import time
from collections import Counter

import numpy as np

from acapkit import shards
from acapkit.errors import InputError
from acapkit.geometry.template import get_template
from acapkit.io.atomic import read_json
from acapkit.io.locks import LOCK_FILE, output_lock
from acapkit.parts.partnet import find_result_file, read_root_label
from acapkit.parts.semantics import Semantics, guess_category, load_semantics, semantics_name
from pipelines import executors
from pipelines.cache import content_key
from pipelines.stages import STAGES, Params, load_record, process_shape

CACHE_DIR = ".cache"
#: The file that marks a folder as made by ``acapkit preprocess``: only a marked folder is
#: written into, and only what the pipeline writes there is ever removed.
MARKER = ".acapkit-preprocess"
#: What a run writes into its output folder (names and patterns), besides the marker.
OUTPUTS = ("manifest.json", "summary.json", "rejections.jsonl", CACHE_DIR, "shard-*.h5", ".staging-*", "*.tmp.*",
           ".write-test.*", LOCK_FILE)  # fmt: skip

#: Default bound on a shard's part arrays: 512 MiB, about 2000 parts (float32).
SHARD_MB = 512


def find_shapes(input_dir):
    """Shape folders under ``input_dir`` (sorted), or ``[input_dir]`` if it is one."""
    input_dir = os.fspath(input_dir)
    if not os.path.isdir(input_dir):
        raise InputError(input_dir, "no such folder")
    if find_result_file(input_dir) is not None:
        return [input_dir]
    names = sorted(n for n in os.listdir(input_dir) if not n.startswith("."))
    folders = [os.path.join(input_dir, n) for n in names if os.path.isdir(os.path.join(input_dir, n))]
    shapes = [f for f in folders if find_result_file(f) is not None]
    if not shapes:
        raise InputError(input_dir, "no shape folders (a folder with result_after_merging.json or result.json)")
    return shapes


def category_of(root_label):
    """The category a root label stands for (``chair`` -> Chair), or the label itself when
    no shipped category has it as its root (``sofa``)."""
    try:
        return guess_category(root_label)
    except InputError:
        return root_label


def plan_shapes(input_dir, category=None):
    """The shape folders a run processes, and those it skips for their category.

    Only each hierarchy file's root name is read. A folder whose hierarchy cannot be read
    is kept (reading it in full rejects it with the reason).

    Parameters
    ----------
    input_dir : str
    category : str or Semantics or None
      Keep the shapes whose root is this category's (or this label set's); None: all,
      which must then be of one category

    Returns
    -------
    folders : list of str                 sorted
    skipped : list of (shape_id, category)

    Raises
    ------
    InputError
      No shape folders, an unknown category, no shape of ``category``, or, without
      ``category``, shapes of several categories (named with their counts).
    """
    folders = find_shapes(input_dir)
    roots = {folder: read_root_label(folder) for folder in folders}
    if category is None:
        counts = Counter(category_of(root) for root in roots.values() if root is not None)
        if len(counts) > 1:
            found = ", ".join(f"{name} {count}" for name, count in sorted(counts.items()))
            raise InputError(input_dir, f"holds shapes of {len(counts)} categories ({found}): pass --category to "
                                        "choose one (a shard set holds one category and its label set)")  # fmt: skip
        return folders, []
    label_set = category if isinstance(category, Semantics) else load_semantics(category)
    wanted, category = label_set.root, label_set.category
    keep = [f for f in folders if roots[f] in (wanted, None)]
    skipped = [(_shape_id(f), category_of(roots[f])) for f in folders if roots[f] not in (wanted, None)]
    if not keep:
        found = Counter(name for _, name in skipped)
        listed = ", ".join(f"{name} {count}" for name, count in sorted(found.items()))
        raise InputError(input_dir, f"no {category} shapes (found {listed})")
    return keep, skipped


def _shape_id(folder):
    return os.path.basename(os.path.normpath(folder))


def synchair_index(input_dir):
    """``{shape_id: entry}`` from SynChair's ``synchair.json`` in ``input_dir``, or {}."""
    path = os.path.join(input_dir, "synchair.json")
    if not os.path.isfile(path):
        return {}
    return {e["id"]: e for e in read_json(path).get("shapes", []) if isinstance(e, dict) and "id" in e}


def splits_for(shape_ids, given=None, seed=0):
    """Train/test split per shape id.

    ``given`` (a split file's, or SynChair's own split) wins; otherwise a seeded hash of each id puts it in
    train (3 in 4) or test, independently of which other shapes are present.
    """
    given = given or {}
    return {
        shape_id: given.get(shape_id)
        or ("test" if int(content_key(str(seed), shape_id)[:8], 16) % 4 == 0 else "train")
        for shape_id in shape_ids
    }


def claim_output(out_dir):
    """Make ``out_dir`` a preprocess output folder, or refuse one that holds anything else.

    A missing or empty folder is created and marked (:data:`MARKER`); a marked one is
    taken as is; an unmarked one is taken (and marked) only when it holds nothing but
    what a run writes (:data:`OUTPUTS`) and its ``manifest.json``, if any, is a shard
    manifest (the output of a run from before the marker).

    Raises
    ------
    InputError
      Named by the folder: not a folder, not writable, or holding files this pipeline
      did not write (the first few are named); nothing in it is touched.
    """
    out_dir = os.fspath(out_dir)
    try:
        os.makedirs(out_dir, exist_ok=True)
        marker = os.path.join(out_dir, MARKER)
        if not os.path.isfile(marker):
            foreign = [n for n in sorted(os.listdir(out_dir)) if not any(fnmatch.fnmatch(n, p) for p in OUTPUTS)]
            manifest = os.path.join(out_dir, shards.MANIFEST)
            if not foreign and os.path.exists(manifest) and not shards.is_manifest(manifest):
                foreign = [shards.MANIFEST]
            if foreign:
                more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
                raise InputError(out_dir, f"holds files acapkit preprocess did not write ({', '.join(foreign[:3])}"
                                          f"{more}): choose a new or empty folder for --out")  # fmt: skip
        probe = os.path.join(out_dir, f".write-test.{os.getpid()}")
        with open(probe, "w") as fh:
            fh.write("ok")
        os.remove(probe)
        if not os.path.isfile(marker):
            shards.write_output(marker, lambda fh: json.dump({"written_by": "acapkit preprocess"}, fh))
    except OSError as exc:
        raise InputError(out_dir, f"cannot write the output folder ({exc.strerror})") from None


def preprocess(input_dir, out_dir, params=None, workers=None, executor="local", scheduler=None,
               progress=None, log=None, shard_mb=SHARD_MB, resume=True, splits=None, on_start=None):  # fmt: skip
    """Preprocess every shape folder under ``input_dir`` into shards in ``out_dir``.

    Parameters
    ----------
    params : Params, optional    stage parameters (default: :class:`Params` defaults);
                                 ``params.category`` also chooses the shapes of a folder
                                 of several categories (:func:`plan_shapes`)
    workers : int or None          local processes (default: all cores)
    executor : "local" or "dask"
    scheduler : str or Client       the Dask scheduler, for ``executor="dask"``
    progress : callable(outcome)    called once per shape as it finishes
    log : callable(str)             one line per rejection
    shard_mb : float or None        a shard ends before a shape that would take its part
                                    arrays past this many MiB (and at 256 shapes); None:
                                    256 shapes, whatever their size
    resume : bool                   False drops the stage cache first (once the input was
                                    found and ``out_dir`` claimed, :func:`claim_output`)
    splits : dict, optional         ``{shape_id: "train" | "val" | "test"}``
                                    (:func:`pipelines.splits.read_splits`); shapes not in it
                                    keep :func:`splits_for`'s rule; ids of no input shape
                                    are one warning line (``log``)
    on_start : callable(int)        called with the number of shapes to process, before any
                                    work (a progress bar's total)

    Returns
    -------
    dict   the run summary (also written to ``out_dir/summary.json``); ``shapes_skipped``
           counts the shapes skipped for their category, ``skipped`` lists them

    When no shape is accepted, the shard set of an earlier run in ``out_dir`` (its
    manifest and shards) is removed, so nothing reads it as this input's result; the
    summary's ``removed_previous_set`` says so.

    Raises
    ------
    InputError
      No input shapes, several categories and no ``params.category`` (:func:`plan_shapes`),
      ``workers`` below 1, an ``out_dir`` holding files this pipeline did not write
      (:func:`claim_output`) or being written by another run (:func:`output_lock`).
    acapkit.shards.WriteError
      A result, a shard or the manifest could not be written (a full disk): the run
      stops; the cached results of finished shapes and the shard set already in
      ``out_dir`` are kept as they were, and a later run resumes from them.
    """
    params = Params() if params is None else params
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InputError("--workers", f"must be at least 1, got {workers!r}")
    start = time.perf_counter()
    folders, skipped = plan_shapes(input_dir, params.label_set)
    synchair = synchair_index(input_dir)
    if synchair and params.category is None:  # its root is "chair", which would guess Chair
        params = dataclasses.replace(params, category="SynChair")
    claim_output(out_dir)
    with output_lock(out_dir):
        if on_start:
            on_start(len(folders))
        if log and skipped:
            log(_skipped_line(skipped, params.category))
        present = {_shape_id(f) for f in folders} | {shape_id for shape_id, _ in skipped}
        unknown = sorted(set(splits or {}) - present)
        if log and unknown:
            more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
            log(f"warning: --split lists {len(unknown)} ids of no shape in {input_dir}: {', '.join(unknown[:5])}{more}")
        summary = _run(folders, out_dir, params, synchair, splits or {}, workers, executor, scheduler, progress,
                       log, shard_mb, resume, start)  # fmt: skip
        summary["shapes_skipped"] = dict(sorted(Counter(name for _, name in skipped).items()))
        summary["skipped"] = [{"shape_id": sid, "category": name} for sid, name in skipped]
        summary["split_ids_unknown"] = len(unknown)
        shards.write_output(
            os.path.join(out_dir, "summary.json"), lambda fh: json.dump(summary, fh, indent=1, sort_keys=True)
        )
    return summary


def _skipped_line(skipped, category, shown=5):
    """One line for the shapes skipped for their category: counts, then the first ids."""
    by_category = {}
    for shape_id, name in skipped:
        by_category.setdefault(name, []).append(shape_id)
    parts = []
    for name, ids in sorted(by_category.items()):
        more = f" and {len(ids) - shown} more" if len(ids) > shown else ""
        parts.append(f"{name} {len(ids)} ({', '.join(ids[:shown])}{more})")
    return f"skipped {len(skipped)} shapes not of category {category}: {'; '.join(parts)}"


def _run(folders, out_dir, params, synchair, splits, workers, executor, scheduler, progress, log, shard_mb, resume,
         start):  # fmt: skip
    """The work of :func:`preprocess` once the input is planned and ``out_dir`` held."""
    cache_root = os.path.join(out_dir, CACHE_DIR)
    if not resume:
        shutil.rmtree(cache_root, ignore_errors=True)
    work = functools.partial(process_shape, params=params, cache_root=cache_root)
    outcomes = []

    def collect(outcome):
        outcomes.append(outcome)
        if log and outcome["status"] != "ok":
            first = outcome["rejections"][0]
            log(f"rejected {outcome['shape_id']}: {first['check']}: {first['node']}: {first['reason']}")
        if progress:
            progress(outcome)

    def crashed(folder, exc):
        if isinstance(exc, shards.WriteError):  # no room for results: no shape can finish, stop
            raise exc
        shape_id = os.path.basename(os.path.normpath(folder))
        reason = f"{type(exc).__name__}: {exc}"
        return {"shape_id": shape_id, "status": "rejected", "key": None, "parts": 0, "timings": {},
                "rejections": [{"check": "error", "node": shape_id, "reason": reason}],
                "registration": [], "category": None, "cached": False}  # fmt: skip

    if executor == "local":
        executors.run_local(work, folders, collect, crashed, workers)
    elif executor == "dask":
        executors.run_dask(work, folders, collect, crashed, scheduler)
    else:
        raise ValueError(f"unknown executor {executor!r} (one of {executors.EXECUTORS})")
    outcomes.sort(key=lambda o: o["shape_id"])
    accepted = [o for o in outcomes if o["status"] == "ok"]

    rejections = [{"shape_id": o["shape_id"], **r} for o in outcomes if o["status"] != "ok" for r in o["rejections"]]
    text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in rejections)
    shards.write_output(os.path.join(out_dir, "rejections.jsonl"), lambda fh: fh.write(text))

    write_start = time.perf_counter()
    manifest = None
    if accepted:
        category = params.category or Counter(o["category"] for o in accepted).most_common(1)[0][0]
        label_set = params.semantics or load_semantics(category)
        writer = shards.ShardWriter(
            out_dir,
            category=category,
            semantics=semantics_name(label_set),
            label_set=label_set,
            max_children=params.max_children,
            template_sha256=get_template().sha256,
            stage_params=params.to_json(),
            shard_bytes=None if shard_mb is None else int(shard_mb * 2**20),
        )
        for outcome in accepted:
            writer.add(_record(cache_root, outcome, synchair.get(outcome["shape_id"], {})))
        given = {**{sid: entry.get("split") for sid, entry in synchair.items()}, **splits}
        manifest = writer.close(splits_for([o["shape_id"] for o in accepted], given))
    removed = []
    if not accepted:  # an earlier run's set must not stand for this input
        try:
            removed = shards.remove_set(out_dir)
        except OSError as exc:
            raise shards.WriteError(out_dir, f"cannot remove the previous shard set ({exc.strerror})") from None
    write_seconds = time.perf_counter() - write_start

    summary = _summary(outcomes, rejections, time.perf_counter() - start, write_seconds)
    summary["shards"] = 0 if manifest is None else len(manifest.get("shards", []))
    summary["removed_previous_set"] = bool(removed)
    return summary


def _record(cache_root, outcome, synchair_entry):
    arrays, meta = load_record(cache_root, outcome["key"])
    return shards.ShapeRecord(
        shape_id=outcome["shape_id"],
        tree=meta["tree"],
        boxes=arrays["boxes"],
        leaf_nodes=arrays["leaf_nodes"],
        labels=meta["labels"],
        semantic_ids=arrays["semantic_ids"],
        features=arrays["features"],
        centers=arrays["centers"],
        vertices=arrays["vertices"],
        registration=meta["reports"],
        meta={k: synchair_entry[k] for k in ("structure", "geometry") if k in synchair_entry},
    )


#: A part whose written features decode further than this from it (over its diagonal) is
#: listed in the summary: twice what the bounded encoding leaves where it can correct.
ROUND_TRIP_LIMIT = 5e-3


def _round_trip(parts):
    """Mean and worst ACAP round trip (the decode of the written features against the
    registered part, over its diagonal) over the parts that report it."""
    mean = [r["acap_roundtrip_mean"] for r in parts if r.get("acap_roundtrip_mean") is not None]
    worst = [r["acap_roundtrip_max"] for r in parts if r.get("acap_roundtrip_max") is not None]
    return {"mean": float(np.mean(mean)), "max": float(np.max(worst))} if mean and worst else {}


def _summary(outcomes, rejections, wall, write_seconds):
    reasons = Counter(r["check"] for r in rejections)
    rejected = [o for o in outcomes if o["status"] != "ok"]
    shapes_rejected = Counter(o["rejections"][0]["check"] for o in rejected)
    with_reason = Counter(check for o in rejected for check in {r["check"] for r in o["rejections"]})
    crowded = [o.get("most_children") for o in rejected if "too_many_children" in {r["check"] for r in o["rejections"]}]
    registered = [r for o in outcomes for r in o["registration"] if r.get("method") == "registration"]
    chamfer = np.array([r["chamfer_mean"] for r in registered]) if registered else np.zeros(0)
    stage_seconds = {s: round(sum(o["timings"].get(s, 0.0) for o in outcomes), 3) for s in STAGES}
    computed = sum(1 for o in outcomes if not o.get("cached"))
    return {
        "shapes_in": len(outcomes),
        "shapes_written": sum(1 for o in outcomes if o["status"] == "ok"),
        "shapes_rejected": dict(sorted(shapes_rejected.items())),
        "rejection_reasons": dict(sorted(reasons.items())),
        # what would admit them (the CLI's hints): shapes per reason, whichever came first
        "shapes_with_reason": dict(sorted(with_reason.items())),
        "rejected_most_children": max(crowded) if crowded and None not in crowded else None,
        "rejected_label_sets": sorted(
            {o.get("category") for o in rejected if any(r["check"] == "unknown_label" for r in o["rejections"])},
            key=lambda name: name or "",
        ),
        "shapes_computed": computed,
        "shapes_from_cache": len(outcomes) - computed,
        "parts_written": sum(o["parts"] for o in outcomes if o["status"] == "ok"),
        "parts_registered": len(registered),
        "parts_template_topology": sum(
            1 for o in outcomes for r in o["registration"] if r.get("method") == "template topology"
        ),
        "registration_chamfer_percentiles": {
            f"p{q}": float(np.percentile(chamfer, q)) for q in (50, 90, 99, 100)
        } if len(chamfer) else {},
        "inverted_triangles": int(sum(r.get("inverted_triangles") or 0 for o in outcomes for r in o["registration"])),
        "acap_roundtrip": _round_trip([r for o in outcomes for r in o["registration"]]),
        "parts_folded": [
            {"shape_id": o["shape_id"], "part": k, "inverted_triangles": r.get("inverted_triangles"), "min_det": r.get("min_det")}
            for o in outcomes for k, r in enumerate(o["registration"]) if r.get("folded")
        ],  # fmt: skip
        "parts_over_round_trip_limit": [
            {"shape_id": o["shape_id"], "part": k, "acap_roundtrip_max": r["acap_roundtrip_max"]}
            for o in outcomes for k, r in enumerate(o["registration"])
            if (r.get("acap_roundtrip_max") or 0.0) > ROUND_TRIP_LIMIT
        ],  # fmt: skip
        "parts_not_fitted": [
            {"shape_id": o["shape_id"], "part": k, "hausdorff": r.get("hausdorff"), "reason": r.get("fit_problem")}
            for o in outcomes for k, r in enumerate(o["registration"])
            if r.get("fits") is False
        ],  # fmt: skip
        "stage_seconds": stage_seconds,
        "write_seconds": round(write_seconds, 3),
        "wall_seconds": round(wall, 3),
    }
