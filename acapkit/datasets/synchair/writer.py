"""Writing a SynChair folder: which shapes, their split, their files and ``synchair.json``.

:func:`plan_shapes` lists the shapes ``(s, g)``, :func:`split_of` gives each its split,
and :func:`generate` writes a geometry's unique part meshes once into the pool
``.meshes/g{gid:04d}/``, hard-links them into the PartNet shape folders, and writes the
index :data:`INDEX_FILE` last (:func:`index_data`).
"""

import errno
import functools
import json
import os
import time
from dataclasses import dataclass

import numpy as np

from acapkit.datasets.synchair.geometry import (
    PARAMETERS,
    ChairGeometry,
    geometry_parameters,
    remesh_tessellation,
    template_tessellation,
)
from acapkit.datasets.synchair.structures import (
    STRUCTURES,
    partnet_hierarchy,
    structure_counts,
    structure_leaves,
    structure_tree,
)
from acapkit.errors import InputError
from acapkit.io.atomic import write_atomic
from acapkit.version import __version__

FORMAT_VERSION = 1

#: Variations in the paper's set; shapes = 54 x 200 = 10,800, split 8100 / 2700.
N_VARIATIONS = 200

#: One shape in this many is in the test split (3:1) of the ``shape`` rule.
TEST_EVERY = 4

#: How :func:`split_of` splits: ``shape`` (3:1 over the shapes, each structure and geometry
#: seen in training) or ``geometry`` (whole geometry ids held out, the same for every structure).
SPLIT_RULES = ("shape", "geometry")

#: The ``geometry`` rule: in every block of this many consecutive geometry ids, a seeded
#: choice of how many are train, val and test (70 / 10 / 20 %).
GEOMETRY_BLOCK = 10
GEOMETRY_SPLIT = (("train", 7), ("val", 1), ("test", 2))

INDEX_FILE = "synchair.json"
POOL_DIR = ".meshes"
RESULT_FILE = "result_after_merging.json"


# -- split --------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _structure_keys(seed):
    return np.random.default_rng([int(seed), 1]).permutation(len(STRUCTURES)) % TEST_EVERY


@functools.lru_cache(maxsize=4096)
def _block_keys(seed, block):
    return np.random.default_rng([int(seed), 2, int(block)]).permutation(TEST_EVERY)


def split_of(structure_id, geometry_id, seed=0, rule="shape"):
    """``"train"``, ``"val"`` or ``"test"`` for shape ``(s, g)`` under ``rule`` (:data:`SPLIT_RULES`).

    ``shape``: test iff ``(a_s + b_g) % 4 == 0``, with ``a`` a seeded permutation of the
    structures and ``b`` a seeded permutation of ``0..3`` in every block of four
    consecutive geometry ids. Every structure has exactly one test shape per block (50 of
    200), every geometry 13 or 14 test structures of 54; no val shapes.

    ``geometry``: the geometry id alone decides (:func:`geometry_split`), so every structure
    has the same train, val and test geometries, and the mix of two test shapes (the
    structure of one, the geometry of the other) is a test shape.

    Either way a shape's split does not depend on which others are generated.
    """
    if rule == "geometry":
        return geometry_split(geometry_id, seed)
    if rule != "shape":
        raise InputError("--split", f"is {rule!r}; choose one of {', '.join(SPLIT_RULES)}")
    g = int(geometry_id)
    key = _structure_keys(seed)[int(structure_id)] + _block_keys(seed, g // TEST_EVERY)[g % TEST_EVERY]
    return "test" if key % TEST_EVERY == 0 else "train"


@functools.lru_cache(maxsize=4096)
def _geometry_block(seed, block):
    """The splits of the geometry ids ``10 block .. 10 block + 9``, a seeded order of 7 train, 1 val, 2 test."""
    names = [name for name, count in GEOMETRY_SPLIT for _ in range(count)]
    order = np.random.default_rng([int(seed), 3, int(block)]).permutation(GEOMETRY_BLOCK)
    return tuple(names[k] for k in order)


def geometry_split(geometry_id, seed=0):
    """The ``geometry`` rule's split of a geometry id: in every block of ten consecutive ids,
    seven train, one val and two test, seeded."""
    g = int(geometry_id)
    return _geometry_block(seed, g // GEOMETRY_BLOCK)[g % GEOMETRY_BLOCK]


def split_rule_text(rule):
    """How ``rule`` splits, in words (``synchair.json``'s ``split_rule``)."""
    if rule == "geometry":
        counts = " / ".join(f"{count} {name}" for name, count in GEOMETRY_SPLIT)
        return (f"geometry: per block of {GEOMETRY_BLOCK} geometry ids {counts}, the same for every structure "
                "(seeded; see docs/synchair.md)")  # fmt: skip
    return f"test iff (a[structure] + b[geometry]) % {TEST_EVERY} == 0 (seeded; see docs/synchair.md)"


def shape_id(structure_id, geometry_id):
    """The shape's folder name, ``s03_g0042``."""
    return f"s{int(structure_id):02d}_g{int(geometry_id):04d}"


def plan_shapes(structures=None, variations=N_VARIATIONS, limit=None):
    """The shapes to generate: ``[(s, g)]`` sorted by structure, then geometry.

    Parameters
    ----------
    structures : list of int, optional   default all 54
    variations : int                     geometry ids ``0..variations-1``
    limit : int, optional                keep the first ``limit`` shapes
    """
    if structures is None:
        structures = range(len(STRUCTURES))
    variations = int(variations)
    if variations < 1:
        raise InputError("--variations", f"must be at least 1, got {variations}")
    if variations > 10000:
        raise InputError("--variations", f"at most 10000 (geometry ids have 4 digits), got {variations}")
    if limit is not None and int(limit) < 1:
        raise InputError("--limit", f"must be at least 1, got {limit}")
    shapes = [(int(s), g) for s in sorted(set(structures)) for g in range(variations)]
    return shapes if limit is None else shapes[: int(limit)]


# -- writing ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Job:
    """What a worker needs to write its geometry ids."""

    out: str
    seed: int
    remesh: bool


def _write_geometry(job, geometry_id, structure_ids):
    """Write one geometry's pool meshes and the folders of its shapes.

    Returns
    -------
    (shapes, meshes, objs, bytes, copied) : ints
      ``objs`` OBJ files in shape folders, of which ``copied`` are copies (the file
      system refused hard links); ``bytes`` written in all, copies included
    """
    tessellation = remesh_tessellation() if job.remesh else template_tessellation()
    geometry = ChairGeometry(geometry_parameters(geometry_id, job.seed))
    roles = sorted({role for s in structure_ids for _, role in structure_leaves(s)})
    pool = os.path.join(job.out, POOL_DIR, f"g{geometry_id:04d}")
    os.makedirs(pool, exist_ok=True)
    written = 0
    for role in roles:
        data = tessellation.obj_bytes(geometry.vertices(role, tessellation))
        write_atomic(os.path.join(pool, f"{role}.obj"), lambda fh, data=data: fh.write(data), mode="wb")
        written += len(data)
    objs = copied = 0
    for s in structure_ids:
        folder = os.path.join(job.out, shape_id(s, geometry_id))
        os.makedirs(os.path.join(folder, "objs"), exist_ok=True)
        for _, role in structure_leaves(s):
            size = _link(os.path.join(pool, f"{role}.obj"), os.path.join(folder, "objs", f"{role}.obj"))
            objs, copied, written = objs + 1, copied + bool(size), written + size
        data = _hierarchy_bytes(s)
        write_atomic(os.path.join(folder, RESULT_FILE), lambda fh, data=data: fh.write(data), mode="wb")
        written += len(data)
    return len(structure_ids), len(roles), objs, written, copied


@functools.cache
def _hierarchy_bytes(structure_id):
    return json.dumps(partnet_hierarchy(STRUCTURES[structure_id])).encode()


_LINK_FAILURES = (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EACCES)


def _link(source, target):
    """Hard-link ``target`` to ``source`` (replacing what is there); copy where the file
    system refuses links. Returns the bytes copied (0 for a link)."""
    try:
        os.link(source, target)
        return 0
    except FileExistsError:
        tmp = f"{target}.tmp.{os.getpid()}"
        try:
            os.link(source, tmp)
            os.replace(tmp, target)
            return 0
        except OSError as exc:
            if os.path.exists(tmp):
                os.remove(tmp)
            if exc.errno not in _LINK_FAILURES:
                raise
    except OSError as exc:
        if exc.errno not in _LINK_FAILURES:
            raise
    with open(source, "rb") as fh:
        data = fh.read()
    write_atomic(target, lambda fh: fh.write(data), mode="wb")
    return len(data)


_WORKER_JOB = None


def _init_worker(job):
    global _WORKER_JOB
    _WORKER_JOB = job


def _run_task(task):
    return _write_geometry(_WORKER_JOB, *task)


def check_writable(out):
    """Create ``out`` if needed and check a file can be written in it.

    Raises
    ------
    InputError   named ``out``, with the system's reason
    """
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, f".synchair-probe.{os.getpid()}")
        with open(probe, "wb"):
            pass
        os.remove(probe)
    except OSError as exc:
        raise InputError(out, f"cannot write ({exc.strerror or exc})") from None


def generate(out, structures=None, variations=N_VARIATIONS, limit=None, seed=0, remesh=False, workers=1,
             progress=None, split="shape"):  # fmt: skip
    """Write SynChair shapes into ``out``.

    Parameters
    ----------
    out : str                      the output folder (created)
    structures : list of int, optional   default all 54
    variations : int               geometry ids ``0..variations-1``
    limit : int, optional          write only the first ``limit`` shapes (by structure, then geometry)
    seed : int                     seeds the geometry parameters and the split
    remesh : bool                  build parts on :func:`remesh_tessellation` instead of the template
    workers : int                  processes; the output does not depend on it
    progress : callable, optional  ``progress(shapes_done, shapes_total)`` after each geometry
    split : str                    the split rule, ``shape`` or ``geometry`` (:func:`split_of`)

    Returns
    -------
    dict   counts (shapes, structures, geometries, meshes: unique part meshes, objs: OBJ
           files in shape folders, train, val, test), bytes written, copied (OBJ files copied
           because hard links failed), seconds
    """
    start = time.perf_counter()
    seed = int(seed)
    if seed < 0:
        raise InputError("--seed", f"must be >= 0, got {seed}")
    shapes = plan_shapes(structures, variations, limit)
    if split not in SPLIT_RULES:
        raise InputError("--split", f"is {split!r}; choose one of {', '.join(SPLIT_RULES)}")
    out = os.fspath(out)
    check_writable(out)
    by_geometry = {}
    for s, g in shapes:
        by_geometry.setdefault(g, []).append(s)
    tasks = sorted(by_geometry.items())
    job = _Job(out, seed, bool(remesh))
    totals = np.zeros(5, dtype=np.int64)
    done = 0
    for result in _map_tasks(job, tasks, workers):
        totals += result
        done += int(result[0])
        if progress is not None:
            progress(done, len(shapes))
    index = index_data(shapes, seed, variations, limit, remesh, structures, split)
    data = (json.dumps(index, indent=1) + "\n").encode()
    write_atomic(os.path.join(out, INDEX_FILE), lambda fh: fh.write(data), mode="wb")
    splits = [entry["split"] for entry in index["shapes"]]
    return {
        "shapes": len(shapes),
        "structures": len({s for s, _ in shapes}),
        "geometries": len(tasks),
        "meshes": int(totals[1]),
        "objs": int(totals[2]),
        "train": splits.count("train"),
        "val": splits.count("val"),
        "test": splits.count("test"),
        "bytes": int(totals[3]) + len(data),
        "copied": int(totals[4]),
        "seconds": time.perf_counter() - start,
    }


def _map_tasks(job, tasks, workers):
    workers = max(1, min(int(workers), len(tasks)))
    if workers == 1:
        for task in tasks:
            yield _write_geometry(job, *task)
        return
    import multiprocessing

    template_tessellation()  # built once, inherited by forked workers
    context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else None)
    with context.Pool(workers, initializer=_init_worker, initargs=(job,)) as pool:
        # each file is written by exactly one task, so the order tasks finish in is irrelevant
        yield from pool.imap_unordered(_run_task, tasks)


def index_data(shapes, seed=0, variations=N_VARIATIONS, limit=None, remesh=False, structures=None, split="shape"):
    """The contents of ``synchair.json`` for a list of shapes ``[(s, g)]``, split by rule ``split``.

    Returns
    -------
    dict   format version, seed, frame, selection, tessellation, parameter ranges,
           the 54 structure definitions (with their symbolic trees), and per shape its id,
           structure, geometry, split and parameters
    """
    tessellation = remesh_tessellation() if remesh else template_tessellation()
    parameters = {}
    entries = []
    for s, g in shapes:
        if g not in parameters:
            parameters[g] = geometry_parameters(g, seed)
        entries.append({"id": shape_id(s, g), "structure": s, "geometry": g, "split": split_of(s, g, seed, split),
                        "parameters": parameters[g]})  # fmt: skip
    return {
        "format": "synchair",
        "format_version": FORMAT_VERSION,
        "generator": f"acapkit {__version__}",
        "seed": int(seed),
        "frame": {"units": "m", "up": "+y", "front": "+z", "left": "+x", "floor": "y = 0"},
        "selection": {
            "structures": sorted({s for s, _ in shapes}) if structures is not None else "all",
            "variations": int(variations),
            "limit": None if limit is None else int(limit),
            "remesh": bool(remesh),
        },
        "tessellation": {
            "name": tessellation.name,
            "vertices": len(tessellation.unit),
            "faces": len(tessellation.faces),
        },  # fmt: skip
        "split_rule": split_rule_text(split),
        "parameters": [
            {"name": p.name, "low": p.low, "high": p.high, "unit": p.unit, "description": p.description}
            for p in PARAMETERS
        ],
        "structures": [
            {
                "id": s.id,
                "name": s.name,
                "back": s.back.name,
                "back_surface": s.back.surface,
                "back_frame": s.back.frame,
                "legs": s.legs,
                "arms": s.arms,
                "counts": structure_counts(s),
                "tree": structure_tree(s),
            }
            for s in STRUCTURES
        ],  # fmt: skip
        "shapes": entries,
    }
