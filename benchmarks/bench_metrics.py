"""Shape-metric figures: coverage / quality of 1000 generated vs 1000 reference shapes.

Run: python benchmarks/bench_metrics.py [--n 1000] [--points 2048] [--workers 2] [--results DIR | --no-results]

Shapes are SynChair chairs (coarse tessellation): the references are structures 0..53 x
geometries 0.., the "generated" set the same structures with other geometries (1000..),
each sampled with :func:`acapkit.metrics.sample_shape` (different seeds for the two sets).
Prints the time of :func:`acapkit.metrics.coverage_quality` beside the naive baseline (every
pair's exact Chamfer distance with KD-trees, and with a dense distance matrix), which is
timed on a subset of pairs and extrapolated to n x n; and checks on a subset that the
pruned search gives the brute force's nearest neighbours.
"""

import argparse
import time

import numpy as np
from results import add_options, description_of, figure, write_result
from scipy.spatial.distance import cdist

from acapkit import metrics
from acapkit.datasets import synchair

N_STRUCTURES = 54


def chair_clouds(count, first_geometry, points, seed):
    """``count`` SynChair shapes (structure k mod 54, geometry first + k div 54), sampled."""
    tessellation = synchair.preview_tessellation()
    clouds = []
    for k in range(count):
        leaves = synchair.shape_meshes(k % N_STRUCTURES, first_geometry + k // N_STRUCTURES, tessellation=tessellation)
        clouds.append(metrics.sample_shape([(v, f) for _, _, v, f in leaves], points, seed=seed + k))
    return clouds


def dense_chamfer(a, b):
    """Baseline: one pair from the full float64 distance matrix (``cdist``, no tree)."""
    d2 = cdist(a, b, "sqeuclidean")
    return (d2.min(axis=1).mean() + d2.min(axis=0).mean()) / 2.0


def timed(fn):
    """``(result, wall seconds, CPU seconds of this process)``."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="generated and reference shapes each")
    parser.add_argument("--points", type=int, default=2048)
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--baseline", type=int, default=20, help="baseline on a b x b subset of pairs")
    parser.add_argument("--check", type=int, default=40, help="exactness check on a c x c subset")
    add_options(parser)
    args = parser.parse_args()
    n, p = args.n, args.points

    (refs, gens), wall, _ = timed(lambda: (chair_clouds(n, 0, p, 0), chair_clouds(n, 1000, p, 10**6)))
    print(f"== {n} generated vs {n} reference SynChair shapes, {p} points each (sampled in {wall:.1f} s)")

    options = dict(resolution=args.resolution, workers=args.workers)
    cq, wall, cpu = timed(lambda: metrics.coverage_quality(gens, refs, **options))
    pairs = n * n
    print(f"  coverage_quality  {wall:8.1f} s wall, {cpu:.1f} s CPU "
          f"({args.workers} threads, resolution {args.resolution}): bounds {cq.seconds['bounds']:.1f} s, "
          f"pairs {cq.seconds['pairs']:.1f} s")  # fmt: skip
    print(f"  pairs started {cq.pairs_computed} ({100 * cq.pairs_computed / pairs:.2f} % of {pairs}), "
          f"completed {cq.pairs_completed}")  # fmt: skip
    print(f"  coverage {cq.coverage * 1e3:.3f} x1e-3, quality {cq.quality * 1e3:.3f} x1e-3, "
          f"coverage fraction {cq.coverage_fraction:.3f}")  # fmt: skip

    b = min(args.baseline, n)
    _, kd_wall, _ = timed(lambda: metrics.chamfer_matrix(gens[:b], refs[:b]))
    kd_total = kd_wall / (b * b) * pairs
    k = max(1, b // 4)
    _, dense_wall, _ = timed(lambda: [dense_chamfer(gens[i], refs[i]) for i in range(k)])
    dense_total = dense_wall / k * pairs
    print(f"  naive, every pair with KD-trees: {kd_wall / (b * b) * 1e3:.2f} ms/pair on {b}x{b} pairs "
          f"-> {kd_total:8.0f} s extrapolated to {pairs} pairs, {kd_total / wall:6.1f} x slower")  # fmt: skip
    print(f"  naive, every pair dense matrix:  {dense_wall / k * 1e3:.2f} ms/pair on {k} pairs "
          f"-> {dense_total:8.0f} s extrapolated, {dense_total / wall:6.1f} x slower")  # fmt: skip
    rows = [
        figure(f"coverage_quality, {n} x {n} shapes, {p} points", wall, "s", baseline=kd_total,
               baseline_name=f"every pair with KD-trees, extrapolated from {b}x{b}"),
        figure(f"coverage_quality, {n} x {n} shapes, {p} points", wall, "s", baseline=dense_total,
               baseline_name=f"every pair, dense matrix, extrapolated from {k}"),
        figure("pairs started", 100 * cq.pairs_computed / pairs, "% of pairs"),
    ]  # fmt: skip

    c = min(args.check, n)
    brute = metrics.coverage_quality_from_matrix(metrics.chamfer_matrix(gens[:c], refs[:c]))
    fast = metrics.coverage_quality(gens[:c], refs[:c], **options)
    same = (np.array_equal(brute.nearest_reference, fast.nearest_reference)
            and np.array_equal(brute.nearest_generated, fast.nearest_generated)
            and brute.coverage == fast.coverage and brute.quality == fast.quality)  # fmt: skip
    print(f"  exact on {c}x{c}: same nearest neighbours and scores as brute force: {same} "
          f"({fast.pairs_computed} of {c * c} pairs started)")  # fmt: skip
    rows.append(figure(f"same neighbours and scores as brute force on {c}x{c}", same, "", target=True, better=None))

    (value, emd_wall, _) = timed(lambda: metrics.emd(gens[0], refs[0]))
    print(f"== one pair, {p} points: CD {metrics.chamfer(gens[0], refs[0]) * 1e3:.3f} x1e-3, "
          f"EMD {value * 1e2:.3f} x1e-2 (exact EMD in {emd_wall:.2f} s)")  # fmt: skip
    rows.append(figure(f"exact EMD of one pair, {p} points", emd_wall, "s"))
    path = write_result("metrics", rows, args.results, enabled=not args.no_results,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    main()
