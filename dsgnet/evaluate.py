"""The paper's benchmarks on a trained run: disentangled reconstruction, reconstruction, generation.

Conventions (:mod:`acapkit.metrics`, ``docs/metrics.md``): shapes are compared on
``points`` (default 2048) points sampled uniformly by area over the union of their part
meshes; **CD** is the mean of the two directions' mean *squared* nearest-neighbour
distances, printed x 1e3 as the paper does; **EMD** is the mean Euclidean distance of the
exact optimal matching, printed x 1e2; **HIS** is the tree distance of
:mod:`acapkit.parts.tree_distance` over the ground-truth tree's size (0 is a perfect tree; the paper
parses point clouds into trees with a segmentation network, we compare the decoded tree
itself). Codes of stored shapes are their posterior means.

- ``synchair-mix`` (Table 2): for pairs ``(A, B)`` of test shapes with other structures
  and other geometries, decode ``(S_A, G_B)`` and compare it with SynChair's generator
  output for A's structure and B's geometry; the tree with A's tree.
- ``reconstruction`` (Table 1): decode each test shape's own codes (``n`` of them drawn at
  random, seeded, or all); the ground truth is the stored registered part meshes (the
  shape as the network was given it).
- ``generation``: ``n`` samples of ``z_s, z_g`` from the prior (by default the Gaussian
  fitted to the training codes, or the paper's ``N(0, I)``: :mod:`dsgnet.apps.prior`) against the test shapes:
  coverage and quality (StructureNet's, lower is better) under CD and under HIS.

Every benchmark also scores **baselines** on the same shapes, point counts and seeds, with
no model (:func:`mix_baselines`, :func:`reconstruction_baselines`, :func:`generation_floor`):
a figure means little without what sampling alone reads (the truth against a second point
sample of itself) and what returning an input unchanged reads.

A decode with no parts has no points: it is counted (``empty``) and left out of the means.
``limits`` are the decoded trees' ``(max_parts, max_depth)``; ``workers`` run EMD in
processes and coverage / quality in threads.
"""

import time
from dataclasses import dataclass, field

import numpy as np

from acapkit import metrics
from acapkit.errors import InputError
from acapkit.geometry.template import get_template
from acapkit.parts.tree_distance import tree_score
from dsgnet.apps import decoded_geometry, registered_geometry, stored_geometry, synchair_pair, synchair_truth
from dsgnet.apps.prior import fit_prior, prior_codes

BENCHMARKS = ("synchair-mix", "reconstruction", "generation")
POINTS = 2048
CD_SCALE, EMD_SCALE = 1e3, 1e2
#: Added to a shape's seed for its second point sample (the sampling floor): clear of the first samples' 0..n-1.
RESAMPLE = 1 << 20


@dataclass
class Result:
    """One run's figures on one benchmark.

    Attributes
    ----------
    run, path, switches : str
    step : int
    figures : dict          name -> value (CD and EMD unscaled; see :func:`table_rows`)
    shapes : list of dict   per evaluated shape or pair
    seconds : float
    baselines : dict or None  name -> figures of a baseline on the same shapes (no model)
    """

    run: str
    path: str
    switches: str
    step: int
    figures: dict
    shapes: list = field(default_factory=list)
    seconds: float = 0.0
    baselines: dict = None

    def to_json(self):
        return {"run": self.run, "path": self.path, "switches": self.switches, "step": self.step,
                "figures": self.figures, "seconds": self.seconds, "shapes": self.shapes}  # fmt: skip


def shape_points(geometry, count=POINTS, seed=0):
    """``(count, 3)`` area-uniform points over a :class:`~dsgnet.apps.ShapeGeometry`, or None without parts."""
    if geometry.n_parts == 0:
        return None
    faces = get_template().faces
    return metrics.sample_shape([(v, faces) for v in geometry.vertices], count, seed=seed)


def stored_points(run, shape_id, count=POINTS, seed=0):
    """Points on a stored shape's registered part meshes ``(count, 3)``."""
    rec = run.shards.get(shape_id, features=False)
    faces = get_template().faces
    return metrics.sample_shape([(v, faces) for v in rec.vertices.astype(np.float64)], count, seed=seed)


def compare(pred_points, true_points, pred_tree, true_tree):
    """CD and HIS of one prediction (CD None for an empty prediction, HIS None without both trees); EMD comes
    from :func:`add_emd`."""
    his = None if pred_tree is None or true_tree is None else tree_score(true_tree, pred_tree)
    out = {"his": his, "emd": None}
    out["cd"] = None if pred_points is None else metrics.chamfer(pred_points, true_points)
    return out


def _emd_job(pair):
    return metrics.emd(*pair)


def add_emd(rows, clouds, workers=1):
    """Fill ``rows[k]["emd"]`` from ``clouds[k] = (pred, truth)`` (pred None: left None).

    Exact EMD is a dense assignment (about 1-7 s at 2048 points, slower the more the
    clouds differ), so pairs run in ``workers`` processes.
    """
    todo = [k for k, (pred, _t) in enumerate(clouds) if pred is not None]
    jobs = [clouds[k] for k in todo]
    if workers > 1 and len(jobs) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
            values = list(pool.map(_emd_job, jobs))
    else:
        values = [_emd_job(job) for job in jobs]
    for k, value in zip(todo, values):
        rows[k]["emd"] = value


def _means(rows):
    """Mean CD, EMD, HIS over rows (None values skipped) and the count of empty decodes."""

    def mean(key):
        values = [r[key] for r in rows if r.get(key) is not None]
        return float(np.mean(values)) if values else None

    return {"cd": mean("cd"), "emd": mean("emd"), "his": mean("his"), "count": len(rows),
            "empty": sum(r.get("cd") is None for r in rows)}  # fmt: skip


def split_ids(run, split="test"):
    """The shapes a benchmark uses: a split's (``"test"``, ``"train"``, ``"val"``) or ``"all"``."""
    if split == "all":
        return list(run.shards.ids)
    ids = run.shards.split(split)
    if not ids:
        raise InputError(run.shards.folder, f"the {split!r} split is empty (pass --split all)")
    return ids


def draw_ids(ids, n=None, seed=0):
    """``n`` of ``ids`` drawn at random without replacement (seeded), in their stored order; all when ``n`` is falsy.

    (The first ``n`` would be a few structures only: stored ids are sorted by structure.)
    """
    if not n or n >= len(ids):
        return list(ids)
    pick = np.sort(np.random.default_rng(seed).choice(len(ids), int(n), replace=False))
    return [ids[k] for k in pick]


#: Default limits of decoded trees: ``(max_parts, max_depth)`` of :meth:`DSGNet.decode_trees`.
LIMITS = (64, 6)


def _decode_in_chunks(run, z_s, z_g, limits=LIMITS, chunk=32, progress=None):
    """Decoded :class:`~dsgnet.apps.ShapeGeometry` and trees for codes ``(n, latent)``."""
    max_parts, max_depth = limits
    out = []
    for lo in range(0, len(z_s), chunk):
        for shape in run.decode(z_s[lo : lo + chunk], z_g[lo : lo + chunk], max_parts, max_depth):
            out.append(decoded_geometry(run, shape))
            if progress:
                progress()
    return out


def mix_pairs(run, n_pairs, seed=0, split="test"):
    """``n_pairs`` ordered pairs ``(A, B)`` of a split with different structures and geometries (seeded).

    Raises InputError when the shards are not SynChair or have no such pair.
    """
    ids = split_ids(run, split)
    if run.shards.category != "SynChair":
        raise InputError(run.shards.folder, f"synchair-mix needs SynChair shards, these are {run.shards.category}")
    meta = {sid: run.shards.get(sid, features=False, vertices=False).meta for sid in ids}
    candidates = [
        (a, b)
        for a in ids
        for b in ids
        if meta[a]["structure"] != meta[b]["structure"] and meta[a]["geometry"] != meta[b]["geometry"]
    ]
    if not candidates:
        raise InputError(run.shards.folder, f"no {split} pair with other structures and other geometries")
    pick = np.random.default_rng(seed).permutation(len(candidates))[:n_pairs]
    return [candidates[k] for k in sorted(pick)]


def check_synchair_seed(run, shape_id, synchair_seed, points=POINTS):
    """Raise InputError unless the generator with ``synchair_seed`` rebuilds a stored shape."""
    s, g = synchair_pair(run, shape_id, shape_id)
    truth = shape_points(synchair_truth(run, s, g, seed=synchair_seed), points)
    cd = metrics.chamfer(truth, stored_points(run, shape_id, points))
    if cd > 1e-5:
        raise InputError(
            "--synchair-seed",
            f"SynChair with seed {synchair_seed} does not rebuild {shape_id} "
            f"(CD {cd * CD_SCALE:.3f} x1e-3); pass the seed the set was made with",
        )


def evaluate_mix(run, pairs=100, points=POINTS, seed=0, synchair_seed=0, with_emd=True, limits=LIMITS, split="test",
                 workers=2, progress=None, baselines=True):  # fmt: skip
    """synchair-mix: decode ``(S_A, G_B)`` against the generator's ``(structure A, geometry B)``.

    ``baselines``: True scores :func:`mix_baselines` on the same pairs, a dict reuses one
    scored before (another run on the same shards), False skips them.
    """
    t0 = time.perf_counter()
    chosen = mix_pairs(run, pairs, seed, split)
    check_synchair_seed(run, chosen[0][0], synchair_seed, points)
    ids = sorted({sid for pair in chosen for sid in pair})
    sources = {sid: registered_geometry(run, sid) for sid in ids}
    truths = [synchair_truth(run, *synchair_pair(run, a, b), seed=synchair_seed) for a, b in chosen]
    z_s, z_g = run.encode(ids)
    row = {sid: k for k, sid in enumerate(ids)}
    za = z_s[[row[a] for a, _b in chosen]]
    zb = z_g[[row[b] for _a, b in chosen]]
    geoms = _decode_in_chunks(run, za, zb, limits)
    shapes, clouds = [], []
    for k, ((a, b), geom, truth_shape) in enumerate(zip(chosen, geoms, truths)):
        truth = shape_points(truth_shape, points, seed=k)
        pred = shape_points(geom, points, seed=k)
        shapes.append({"structure_of": a, "geometry_of": b, "truth": list(synchair_pair(run, a, b)),
                       "parts": geom.n_parts, **compare(pred, truth, geom.tree, sources[a].tree)})  # fmt: skip
        clouds.append((pred, truth))
        if progress:
            progress()
    if with_emd:
        add_emd(shapes, clouds, workers)
    if baselines is True:
        baselines = mix_baselines(truths, [sources[a] for a, _b in chosen], [sources[b] for _a, b in chosen], points,
                                  with_emd, workers)  # fmt: skip
    figures = {**_means(shapes), "pairs": len(shapes), **_over_floor(_means(shapes), baselines)}
    return _result(run, figures, shapes, t0, baselines or None)


def evaluate_reconstruction(run, n=None, points=POINTS, with_emd=True, limits=LIMITS, split="test", workers=2,
                            progress=None, seed=0, synchair_seed=0, baselines=True):  # fmt: skip
    """reconstruction: test shapes (``n`` drawn with ``seed``, or all) decoded from their own codes, against
    their registered parts. ``baselines`` as :func:`evaluate_mix`'s (:func:`reconstruction_baselines`)."""
    t0 = time.perf_counter()
    ids = draw_ids(split_ids(run, split), n, seed)
    z_s, z_g = run.encode(ids)
    geoms = _decode_in_chunks(run, z_s, z_g, limits)
    shapes, clouds = [], []
    for k, (sid, geom) in enumerate(zip(ids, geoms)):
        tree = run.shards.get(sid, features=False, vertices=False).tree
        pred, truth = shape_points(geom, points, seed=k), stored_points(run, sid, points, seed=k)
        shapes.append({"shape_id": sid, "parts": geom.n_parts, **compare(pred, truth, geom.tree, tree)})
        clouds.append((pred, truth))
        if progress:
            progress()
    if with_emd:
        add_emd(shapes, clouds, workers)
    if baselines is True:
        registered = [registered_geometry(run, sid) for sid in ids]
        encoded = [stored_geometry(run, sid) for sid in ids]
        baselines = reconstruction_baselines(registered, encoded, _true_surfaces(run, ids, synchair_seed, points),
                                             points, with_emd, workers)  # fmt: skip
    figures = {**_means(shapes), **_over_floor(_means(shapes), baselines)}
    return _result(run, figures, shapes, t0, baselines or None)


def _true_surfaces(run, ids, synchair_seed, points):
    """SynChair's generator output for each stored shape, or None off SynChair or with another generator seed."""
    if run.shards.category != "SynChair" or synchair_pair(run, ids[0], ids[0]) is None:
        return None
    try:
        check_synchair_seed(run, ids[0], synchair_seed, points)
    except InputError:
        return None
    return [synchair_truth(run, *synchair_pair(run, sid, sid), seed=synchair_seed) for sid in ids]


# -- baselines: the same comparisons with no model --------------------------------------------


def score_clouds(preds, truths, pred_trees, true_trees, with_emd=True, workers=1):
    """Per-shape CD, HIS (and EMD) of point clouds against their truths, and their means.

    Parameters
    ----------
    preds, truths : lists of (n, 3) float   one cloud per shape (a pred may be None: empty)
    pred_trees, true_trees : lists of dict  StructureNet JSON trees for HIS

    Returns
    -------
    dict: ``cd``, ``emd`` (None without ``with_emd``), ``his`` means, ``count``, ``empty``
    """
    rows = [compare(p, t, pt, tt) for p, t, pt, tt in zip(preds, truths, pred_trees, true_trees)]
    if with_emd:
        add_emd(rows, list(zip(preds, truths)), workers)
    return _means(rows)


def sampling_floor(truths, points=POINTS, true_trees=None, with_emd=True, workers=1):
    """Each true shape's point sample (seed k, as the benchmarks draw it) against a second one (seed k + RESAMPLE).

    What CD / EMD read for a prediction that is the true surface itself: no figure on
    these shapes and point counts goes below it.

    Parameters
    ----------
    truths : list of ShapeGeometry   (n,) the ground truths, in the benchmark's order
    true_trees : list of dict         (n,) their trees (default their own)
    """
    first = [shape_points(t, points, seed=k) for k, t in enumerate(truths)]
    second = [shape_points(t, points, seed=k + RESAMPLE) for k, t in enumerate(truths)]
    trees = [t.tree for t in truths] if true_trees is None else true_trees
    return score_clouds(second, first, trees, trees, with_emd, workers)


def copy_baseline(copies, truths, points=POINTS, true_trees=None, with_emd=True, workers=1):
    """Each copy returned unchanged as the prediction of its truth (the same seeds as the benchmark).

    Parameters
    ----------
    copies, truths : lists of ShapeGeometry   (n,) each; a copy's tree is its HIS prediction
    true_trees : list of dict                  the truths' trees (default their own)
    """
    preds = [shape_points(c, points, seed=k) for k, c in enumerate(copies)]
    targets = [shape_points(t, points, seed=k) for k, t in enumerate(truths)]
    trees = [t.tree for t in truths] if true_trees is None else true_trees
    return score_clouds(preds, targets, [c.tree for c in copies], trees, with_emd, workers)


def mix_baselines(truths, structure_sources, geometry_sources, points=POINTS, with_emd=True, workers=1):
    """synchair-mix's baselines on its pairs: name -> figures (``cd``, ``emd``, ``his``, ``count``, ``empty``).

    ``sampling_floor``: the truth against a second sample of itself; ``copy_structure_source``
    / ``copy_geometry_source``: A / B (registered, as stored) returned unchanged. A model
    that disentangles scores well under both copies.

    Parameters
    ----------
    truths : list of ShapeGeometry             (n,) the generator's (structure of A, geometry of B)
    structure_sources, geometry_sources : list  (n,) A and B, whose trees are A's and B's
    """
    trees = [a.tree for a in structure_sources]  # the mix's true tree is A's
    return {
        "sampling_floor": sampling_floor(truths, points, trees, with_emd, workers),
        "copy_structure_source": copy_baseline(structure_sources, truths, points, trees, with_emd, workers),
        "copy_geometry_source": copy_baseline(geometry_sources, truths, points, trees, with_emd, workers),
    }


def reconstruction_baselines(registered, encoded, true_surfaces=None, points=POINTS, with_emd=True, workers=1):
    """reconstruction's baselines on its shapes: name -> figures.

    ``sampling_floor``: the registered parts (the benchmark's truth) against a second sample
    of themselves; ``stored_features``: the stored ACAP features decoded (what a network
    that returns its input features exactly scores); ``representation`` (given the true
    surfaces: SynChair's generator): the registered parts against the true surface, what
    the representation itself loses before any network.

    Parameters
    ----------
    registered, encoded : lists of ShapeGeometry   (n,) the stored vertices; the stored features decoded
    true_surfaces : list of ShapeGeometry or None  (n,)
    """
    out = {"sampling_floor": sampling_floor(registered, points, None, with_emd, workers),
           "stored_features": copy_baseline(encoded, registered, points, None, with_emd, workers)}  # fmt: skip
    if true_surfaces is not None:
        trees = [r.tree for r in registered]
        out["representation"] = copy_baseline(registered, true_surfaces, points, trees, with_emd, workers)
    return out


def generation_floor(points_list, trees, seed=0, workers=2):
    """The reference set against itself: a random half (seeded) as the generated set, the other as references.

    What coverage / quality read for a generator that draws from the data's own
    distribution, at half the references (so a little above what the full set would read).

    Parameters
    ----------
    points_list : list of (n, 3) float   the references' clouds
    trees : list of dict                 their trees

    Returns
    -------
    dict of the generation figures' names, or None for fewer than 2 references
    """
    if len(points_list) < 2:
        return None
    order = np.random.default_rng(seed).permutation(len(points_list))
    gen, ref = order[: len(order) // 2], order[len(order) // 2 :]
    cq = metrics.coverage_quality([points_list[k] for k in gen], [points_list[k] for k in ref], workers=workers)
    his_cov, his_qual = tree_coverage_quality([trees[k] for k in gen], [trees[k] for k in ref])
    return {"coverage_cd": cq.coverage, "quality_cd": cq.quality, "coverage_fraction": cq.coverage_fraction,
            "coverage_his": his_cov, "quality_his": his_qual, "generated": len(gen), "references": len(ref),
            "empty": 0}  # fmt: skip


def _over_floor(means, baselines):
    """The model's CD and EMD over the sampling floor's (empty without baselines)."""
    floor = (baselines or {}).get("sampling_floor")
    if not floor:
        return {}
    return {f"{key}_over_floor": means[key] / floor[key] if means[key] is not None and floor[key] else None
            for key in ("cd", "emd")}  # fmt: skip


def tree_coverage_quality(generated, references):
    """Coverage and quality under HIS: ``D[i, j] = tree_score(reference i, generated j)``.

    Returns
    -------
    coverage : float   mean over references of the best generated score
    quality : float    mean over generated shapes of the best reference score
    """
    D = np.array([[tree_score(r, g) for g in generated] for r in references])
    return float(D.min(axis=1).mean()), float(D.min(axis=0).mean())


def evaluate_generation(run, n=1000, points=POINTS, seed=0, limits=LIMITS, workers=2, split="test", progress=None,
                        prior="fitted", baselines=True):  # fmt: skip
    """generation: ``n`` samples of ``prior`` against the test shapes, coverage / quality under CD and HIS.

    ``baselines`` as :func:`evaluate_mix`'s: ``test_halves``, :func:`generation_floor` on the references.
    """
    t0 = time.perf_counter()
    fitted = fit_prior(run) if prior == "fitted" else None
    t_prior = time.perf_counter() - t0
    z_s, z_g = prior_codes(run, n, seed, prior, fitted)
    geoms = _decode_in_chunks(run, z_s, z_g, limits, progress=progress)
    t_decode = time.perf_counter() - t0 - t_prior
    refs = split_ids(run, split)
    ref_points = [stored_points(run, sid, points, seed=k) for k, sid in enumerate(refs)]
    ref_trees = [run.shards.get(sid, features=False, vertices=False).tree for sid in refs]
    gen_points = [shape_points(g, points, seed=k) for k, g in enumerate(geoms)]
    keep = [k for k, p in enumerate(gen_points) if p is not None]
    if not keep:
        raise InputError(run.path, f"all {n} generated shapes are empty")
    t1 = time.perf_counter()
    cq = metrics.coverage_quality([gen_points[k] for k in keep], ref_points, workers=workers)
    t_cd = time.perf_counter() - t1
    t2 = time.perf_counter()
    his_cov, his_qual = tree_coverage_quality([geoms[k].tree for k in keep], ref_trees)
    figures = {"coverage_cd": cq.coverage, "quality_cd": cq.quality, "coverage_fraction": cq.coverage_fraction,
               "coverage_his": his_cov, "quality_his": his_qual, "generated": n, "references": len(refs),
               "empty": n - len(keep), "prior": prior, "seconds_prior": t_prior, "seconds_decode": t_decode,
               "seconds_cd": t_cd, "seconds_his": time.perf_counter() - t2}  # fmt: skip
    shapes = [{"sample": k, "parts": g.n_parts} for k, g in enumerate(geoms)]
    if baselines is True:
        halves = generation_floor(ref_points, ref_trees, seed, workers)
        baselines = {"test_halves": halves} if halves else None
    return _result(run, figures, shapes, t0, baselines or None)


def _result(run, figures, shapes, t0, baselines=None):
    return Result(run.name, run.path, run.switches, run.step, figures, shapes, time.perf_counter() - t0, baselines)


#: How the printed table names each baseline.
BASELINE_NAMES = {
    "sampling_floor": "sampling floor (truth vs a 2nd sample)",
    "copy_structure_source": "copy A (structure source)",
    "copy_geometry_source": "copy B (geometry source)",
    "stored_features": "stored features decoded",
    "representation": "registered vs true surface",
    "test_halves": "test set: half vs half",
}


def table_rows(benchmark, results, baselines=None):
    """Header and rows of the printed table (CD x1e3, EMD x1e2): the runs, then the baselines' rows."""

    def fmt(value, scale=1.0, digits=3):
        return "-" if value is None else f"{value * scale:.{digits}f}"

    baselines = baselines or {}
    if benchmark == "generation":
        header = ["run", "model", "prior", "n", "cov CD x1e-3", "qual CD x1e-3", "cov frac", "cov HIS", "qual HIS",
                  "empty", "s"]  # fmt: skip

        def cells(f):
            return [fmt(f["coverage_cd"], CD_SCALE), fmt(f["quality_cd"], CD_SCALE), fmt(f["coverage_fraction"]),
                    fmt(f["coverage_his"]), fmt(f["quality_his"]), str(f["empty"])]  # fmt: skip

        rows = [[r.run, r.switches, r.figures.get("prior", "standard"), str(r.figures["generated"]), *cells(r.figures),
                 f"{r.seconds:.0f}"] for r in results]  # fmt: skip
        rows += [["baseline", BASELINE_NAMES.get(name, name), "-", f"{f['generated']}/{f['references']}", *cells(f),
                  "-"] for name, f in baselines.items()]  # fmt: skip
        return header, rows
    header = ["run", "model", "step", "shapes", "CD x1e-3", "EMD x1e-2", "HIS", "empty", "CD/floor", "s"]
    floor = baselines.get("sampling_floor", {}).get("cd")

    def cells(f):
        ratio = f["cd"] / floor if floor and f["cd"] is not None else None
        return [str(f["count"]), fmt(f["cd"], CD_SCALE), fmt(f["emd"], EMD_SCALE), fmt(f["his"]), str(f["empty"]),
                fmt(ratio, digits=2)]  # fmt: skip

    rows = [[r.run, r.switches, str(r.step), *cells(r.figures), f"{r.seconds:.0f}"] for r in results]
    rows += [["baseline", BASELINE_NAMES.get(name, name), "-", *cells(f), "-"] for name, f in baselines.items()]
    return header, rows


def format_table(header, rows):
    """Fixed-width text: the first two columns left-aligned, the others right-aligned."""
    widths = [max(len(x) for x in col) for col in zip(header, *rows)]

    def line(cells):
        return "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def report(benchmark, results, points, settings):
    """The JSON document of a benchmark: conventions, settings, one row per run, the baselines.

    ``baselines`` are the first run's (name -> figures, unscaled as the rows'); a run on
    other shards carries its own in its row.
    """
    baselines = results[0].baselines if results else None
    rows = []
    for r in results:
        row = r.to_json()
        if r.baselines is not None and r.baselines is not baselines:
            row["baselines"] = r.baselines
        rows.append(row)
    return {"benchmark": benchmark, "points": points, "cd": "squared distances, mean of both directions",
            "cd_printed_scale": CD_SCALE, "emd": "exact matching, mean Euclidean distance",
            "emd_printed_scale": EMD_SCALE, "his": "tree_distance(gt, decoded) / size(gt)", "settings": settings,
            "rows": rows, "baselines": baselines}  # fmt: skip
