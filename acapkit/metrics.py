"""Shape metrics on sampled surface points: Chamfer distance, EMD, coverage and quality.

Conventions (those of StructureNet and DSG-Net, whose code computes
``(dist1.mean(1) + dist2.mean(1)) / 2`` on the squared distances of a CUDA Chamfer
kernel, and EMD as the matched distance sum over the number of points):

- **Chamfer distance** ``CD(A, B) = (mean_a min_b |a - b|^2 + mean_b min_a |a - b|^2) / 2``:
  the *mean* of the two directions' mean squared nearest-neighbour distances (not
  their sum). ``squared=False`` uses ``|a - b|`` instead. Papers print it x 1e3.
- **EMD** ``EMD(A, B) = min over bijections pi of mean_a |a - pi(a)|``: the mean
  Euclidean (not squared) distance of an optimal one-to-one matching between two sets
  of the same size, solved exactly by :func:`scipy.optimize.linear_sum_assignment`.
  Papers print it x 1e2. Sets of different sizes raise :class:`InputError` (subsample
  the larger one with a seed you record).
- **Coverage** (StructureNet): for each reference shape the Chamfer distance to its
  nearest generated shape, averaged over references. **Quality**: for each generated
  shape the distance to its nearest reference, averaged over generated shapes. Both
  are distances: lower is better (DSG-Net's table divides them by its own scores).
  The **coverage fraction** is the share of references that are the nearest
  reference of at least one generated shape (higher is better).

Points are whatever the caller samples; :func:`sample_shape` samples a shape's part
meshes uniformly by area. The figures of ``docs/metrics.md`` use 2048 points per shape.

Nearest neighbours in :func:`coverage_quality` are exact. A voxel grid over all the
clouds gives every pair a lower bound on its Chamfer distance as one sparse product
(moments of one cloud's point offsets from their voxel centres times the exact distances
of those centres to the other cloud); only pairs whose bound does not exceed the best
distance found so far for their generated shape or their reference are computed, with
KD-trees, and those stop as soon as they are known to be too far.
"""

import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from acapkit.errors import InputError
from acapkit.geometry.sampling import sample_surface

# The bounds are sums of float64 products with some cancellation (D^2 - 2 D o + o^2);
# pairs are pruned against them lowered by this fraction, far above their rounding error.
BOUND_SAFETY = 1e-6


def check_points(points, source="points"):
    """``(n, 3) float64`` copy of a point set, or :class:`InputError` naming ``source``."""
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"not an array of numbers ({exc})") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(source, f"points must be an (n, 3) array, got shape {p.shape}")
    if len(p) == 0:
        raise InputError(source, "point set is empty")
    if not np.isfinite(p).all():
        raise InputError(source, f"{int((~np.isfinite(p)).any(axis=1).sum())} points are NaN or infinite")
    return p


def check_clouds(clouds, source="clouds"):
    """A non-empty list of checked point sets (see :func:`check_points`)."""
    if isinstance(clouds, np.ndarray) and clouds.ndim == 3:
        clouds = list(clouds)
    clouds = list(clouds)
    if not clouds:
        raise InputError(source, "no point sets given")
    return [check_points(c, f"{source}[{k}]") for k, c in enumerate(clouds)]


def sample_shape(parts, count, seed=0):
    """Points uniformly by area over the union of a shape's part meshes.

    Parameters
    ----------
    parts : list of (vertices (n_i, 3) float, faces (m_i, 3) int)
    count : int   number of points over the whole shape
    seed : int

    Returns
    -------
    points : (count, 3) float   the same for the same parts, count and seed
    """
    parts = list(parts)
    if not parts:
        raise InputError("parts", "a shape needs at least one part mesh")
    if int(count) < 1:
        raise InputError("count", f"need at least one point, got {count}")
    vertices, faces, offset = [], [], 0
    for k, (v, f) in enumerate(parts):
        v = check_points(v, f"parts[{k}] vertices")
        f = np.asarray(f, dtype=np.int64)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise InputError(f"parts[{k}] faces", f"must be a non-empty (m, 3) array, got shape {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(f"parts[{k}] faces", f"index out of range for {len(v)} vertices")
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return sample_surface(np.concatenate(vertices), np.concatenate(faces), int(count), seed=seed)


def _mean_nn(tree, points, squared):
    """Mean (squared) distance from each of ``points`` to its nearest point in ``tree``."""
    d = tree.query(points)[0]
    return float(np.mean(d * d if squared else d))


def chamfer(a, b, squared=True):
    """Symmetric Chamfer distance (module docstring): the mean of the two directions.

    Parameters
    ----------
    a : (n, 3) float
    b : (m, 3) float
    squared : bool   average squared nearest-neighbour distances (the papers' CD)

    Returns
    -------
    float   0 for identical sets; in units of length squared when ``squared``
    """
    a, b = check_points(a, "a"), check_points(b, "b")
    return (_mean_nn(cKDTree(b), a, squared) + _mean_nn(cKDTree(a), b, squared)) / 2.0


def emd(a, b):
    """Exact Earth Mover's distance: mean Euclidean distance of an optimal bijection.

    Parameters
    ----------
    a, b : (n, 3) float   the same number of points (else :class:`InputError`)

    Returns
    -------
    float   in units of length; takes about a second for n = 2048
    """
    a, b = check_points(a, "a"), check_points(b, "b")
    if len(a) != len(b):
        raise InputError("b", f"EMD needs sets of the same size, got {len(a)} and {len(b)} points "
                              "(subsample the larger set)")  # fmt: skip
    cost = cdist(a, b)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def _pool_map(fn, items, workers):
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(workers) as pool:  # cKDTree.query runs without the GIL
        return list(pool.map(fn, items))


def chamfer_matrix(A, B, squared=True, workers=1):
    """All-pairs Chamfer distances, exact, one KD-tree per cloud.

    Parameters
    ----------
    A : sequence of (n_i, 3) float
    B : sequence of (m_j, 3) float
    squared : bool
    workers : int   threads

    Returns
    -------
    D : (len(A), len(B)) float   ``D[i, j] == chamfer(A[i], B[j], squared)``
    """
    A, B = check_clouds(A, "A"), check_clouds(B, "B")
    trees_a, trees_b = [cKDTree(p) for p in A], [cKDTree(p) for p in B]

    def row(i):
        return [(_mean_nn(tb, A[i], squared) + _mean_nn(trees_a[i], b, squared)) / 2.0 for tb, b in zip(trees_b, B)]

    return np.array(_pool_map(row, list(range(len(A))), workers), dtype=np.float64).reshape(len(A), len(B))


def _nn_terms(tree, points, squared, budget, rest, first=128):
    """``(n,) float``: each point's (squared) nearest-neighbour distance in ``tree``, or None
    as soon as their running sum plus the lower bounds ``rest (n,)`` of the points not yet
    queried exceeds ``budget`` (checked after 128, 384, 896, ... points)."""
    tail = np.append(np.cumsum(rest[::-1])[::-1], 0.0)  # tail[k] = sum of rest[k:]
    parts, total, start, step = [], 0.0, 0, first
    while start < len(points):
        d = tree.query(points[start : start + step])[0]
        parts.append(d * d if squared else d)
        total += float(parts[-1].sum())
        start, step = min(start + step, len(points)), 2 * step
        if total + tail[start] > budget:
            return None
    return np.concatenate(parts)


def _bounded_chamfer(first, second, squared, limit):
    """Chamfer distance of one pair if it can be <= ``limit``, else None.

    ``first`` and ``second`` are the two directions as ``(tree of the target, source
    points, (n,) lower bound on each source point's term)``. The value is computed as
    :func:`chamfer` computes it, so it is the same float.
    """
    margin = 1.0 + 1e-9  # stop only when the distance is clearly above the limit, never at a tie
    (tree1, points1, rest1), (tree2, points2, rest2) = first, second
    terms = _nn_terms(tree1, points1, squared, (2.0 * limit - rest2.mean()) * len(points1) * margin, rest1)
    if terms is None:
        return None
    s1 = float(np.mean(terms))
    terms = _nn_terms(tree2, points2, squared, (2.0 * limit - s1) * len(points2) * margin, rest2)
    if terms is None:
        return None
    return (s1 + float(np.mean(terms))) / 2.0


# -- lower bounds on a voxel grid ---------------------------------------------------------


@dataclass(frozen=True)
class VoxelGrid:
    """Cubic voxels of edge ``size`` from corner ``origin``, ``shape`` per axis.

    A point p lies in voxel ``floor((p - origin) / size)``, at most :attr:`reach` from its
    centre ``origin + (index + 1/2) size``.
    """

    origin: np.ndarray
    size: float
    shape: tuple

    @classmethod
    def around(cls, clouds, resolution):
        """The grid over the bounding box of all clouds, ``resolution`` voxels along its longest side."""
        lo = np.min([c.min(axis=0) for c in clouds], axis=0)
        hi = np.max([c.max(axis=0) for c in clouds], axis=0)
        size = max(float((hi - lo).max()), 1e-9) / resolution
        shape = tuple(int(k) for k in np.floor((hi - lo) / size).astype(np.int64) + 1)
        return cls(lo, size, shape)

    @property
    def reach(self):
        """The largest distance from a point to its voxel's centre: half the voxel diagonal."""
        return self.size * math.sqrt(3.0) / 2.0

    def locate(self, points):
        """Flat voxel index ``(n,) int`` of each point and its distance ``(n,) float`` to the voxel centre."""
        ijk = np.clip(np.floor((points - self.origin) / self.size).astype(np.int64), 0, np.array(self.shape) - 1)
        offset = np.linalg.norm(points - self.origin - (ijk + 0.5) * self.size, axis=1)
        return np.ravel_multi_index(ijk.T, self.shape), offset

    def centres(self, flat):
        """``(k, 3) float``: centres of the voxels with flat indices ``flat``."""
        ijk = np.stack(np.unravel_index(flat, self.shape), axis=1)
        return self.origin + (ijk + 0.5) * self.size


def _round_down(d):
    """``float32`` copy of ``d`` that is nowhere larger than ``d``: still a lower bound."""
    f = d.astype(np.float32)
    return np.where(f > d, np.nextafter(f, np.float32(0)), f)


def _moments(columns, offsets, n_columns, power):
    """``(S, (power + 1) U)`` CSR: block k holds, per source and voxel, the sum of its points'
    offset**k over its point count."""
    rows = np.concatenate([np.full(len(c), i) for i, c in enumerate(columns)])
    cols = np.concatenate(columns)
    offset = np.concatenate(offsets)
    weight = np.concatenate([np.full(len(c), 1.0 / len(c)) for c in columns])
    data = np.concatenate([weight * offset**k for k in range(power + 1)])
    index = np.concatenate([cols + k * n_columns for k in range(power + 1)])
    shape = (len(columns), (power + 1) * n_columns)
    moments = sparse.csr_matrix((data, (np.tile(rows, power + 1), index)), shape=shape)
    moments.sum_duplicates()
    return moments


def _coefficients(d, reach, power):
    """``(k, (power + 1) U)``: the other side of :func:`_moments`' product, from the
    distances ``d (k, U)`` of the voxel centres to k clouds.

    A point at offset o from a centre at distance D from a cloud is at least ``D - o`` from
    it. Where ``D >= reach`` (so ``D >= o``) the bound's power expands into moments of o:
    ``(D - o)^2 = D^2 - 2 D o + o^2``. Voxels nearer than ``reach`` bound nothing (0).
    """
    d = np.where(d >= reach, d, 0.0)
    keep = (d > 0).astype(np.float64)
    if power == 2:
        return np.concatenate([d * d, -2.0 * d, keep], axis=1)
    return np.concatenate([d, -keep], axis=1)


@dataclass
class _OneWay:
    """Lower bounds on one direction's mean, from each of S sources to each of T targets.

    ``bound[s, t] <= mean over the points a of source s of d(a, target t)^power``; with the
    voxel distances kept, :meth:`point_bounds` gives the bound of each point.
    """

    bound: np.ndarray  # (S, T) float
    columns: list  # per source, (n_s,) int: each point's voxel, a column of ``distances``
    offsets: list  # per source, (n_s,) float: each point's distance to its voxel centre
    distances: np.ndarray  # (T, U) float32 rounded down, or None
    power: int

    def point_bounds(self, s, t):
        """``(n_s,) float``: ``max(0, D - o)^power`` for each point of source s to target t."""
        d = np.maximum(self.distances[t, self.columns[s]] - self.offsets[s], 0.0)
        return d * d if self.power == 2 else d


def _one_way(grid, sources, target_trees, power, block=32, workers=1, keep=False):
    """:class:`_OneWay` bounds: one sparse product of voxel moments by centre distances."""
    located = [grid.locate(c) for c in sources]
    used = np.unique(np.concatenate([v for v, _ in located]))
    columns = [np.searchsorted(used, v) for v, _ in located]
    offsets = [o for _, o in located]
    moments = _moments(columns, offsets, len(used), power)
    centres = grid.centres(used)
    distances = np.empty((len(target_trees), len(used)), dtype=np.float32) if keep else None

    def part(start):
        d = np.stack([tree.query(centres)[0] for tree in target_trees[start : start + block]])
        if keep:
            distances[start : start + len(d)] = _round_down(d)
        return np.asarray(moments @ _coefficients(d, grid.reach, power).T)

    bound = np.concatenate(_pool_map(part, list(range(0, len(target_trees), block)), workers), axis=1)
    return _OneWay(np.maximum(bound, 0.0), columns, offsets, distances, power)


def chamfer_lower_bounds(A, B, squared=True, resolution=64, block=32, workers=1):
    """Lower bounds on all-pairs Chamfer distances from a shared voxel grid.

    One direction's mean, ``mean_a d(a, B)^p``, is at least ``mean_a max(0, d(c_a, B) -
    |a - c_a|)^p`` with c_a the centre of a's voxel. The distances ``d(c, B)`` are exact
    (KD-tree queries at the centres of the voxels the other set occupies), so the bound
    only loses the points' offsets from their voxel centres; expanded in moments of the
    offsets, it is one sparse product for all pairs.

    Parameters
    ----------
    A, B : sequences of (n_i, 3) float
    squared : bool
    resolution : int   voxels along the longest side of all clouds' bounding box
    block : int   clouds whose centre distances are held at once
    workers : int   threads

    Returns
    -------
    ab, ba : (len(A), len(B)) float
      ``(ab + ba) / 2 <= chamfer(A[i], B[j], squared)``; ``ab`` bounds the A-to-B mean.
    """
    A, B = check_clouds(A, "A"), check_clouds(B, "B")
    power = 2 if squared else 1
    grid = VoxelGrid.around(A + B, resolution)
    ab = _one_way(grid, A, [cKDTree(c) for c in B], power, block, workers).bound
    ba = _one_way(grid, B, [cKDTree(c) for c in A], power, block, workers).bound
    return ab, ba.T


# -- coverage and quality -----------------------------------------------------------------


@dataclass(frozen=True)
class CoverageQuality:
    """Coverage and quality of generated shapes against references (module docstring).

    Attributes
    ----------
    coverage : float   mean over references of the distance to the nearest generated shape
    quality : float   mean over generated shapes of the distance to the nearest reference
    coverage_fraction : float   share of references nearest to at least one generated shape
    nearest_reference : (G,) int   for each generated shape, its nearest reference
    quality_distances : (G,) float
    nearest_generated : (R,) int   for each reference, its nearest generated shape
    coverage_distances : (R,) float
    pairs_computed : int   pairs whose Chamfer distance was started (of G x R)
    pairs_completed : int   of those, pairs not stopped early by their bound
    seconds : dict   wall time of the phases: ``bounds`` (trees and voxel bounds), ``pairs``
    """

    coverage: float
    quality: float
    coverage_fraction: float
    nearest_reference: np.ndarray
    quality_distances: np.ndarray
    nearest_generated: np.ndarray
    coverage_distances: np.ndarray
    pairs_computed: int
    pairs_completed: int
    seconds: dict = field(default_factory=dict)


class _Nearest:
    """Best distance and index so far per generated shape (rows) and per reference (columns).

    Ties keep the lower index, as ``np.argmin`` does.
    """

    def __init__(self, n_rows, n_cols):
        self.row_best, self.row_arg = np.full(n_rows, np.inf), np.full(n_rows, -1)
        self.col_best, self.col_arg = np.full(n_cols, np.inf), np.full(n_cols, -1)

    def limit(self, i, j):
        """A pair matters while its distance can be <= the best of its row or column."""
        return max(self.row_best[i], self.col_best[j])

    def update(self, i, j, value):
        if value < self.row_best[i] or (value == self.row_best[i] and j < self.row_arg[i]):
            self.row_best[i], self.row_arg[i] = value, j
        if value < self.col_best[j] or (value == self.col_best[j] and i < self.col_arg[j]):
            self.col_best[j], self.col_arg[j] = value, i


def coverage_quality(generated, references, squared=True, resolution=64, workers=2, chunk=256):
    """StructureNet's coverage and quality under the Chamfer distance, with exact nearest neighbours.

    Every pair's Chamfer distance is bounded from below on a voxel grid
    (:func:`chamfer_lower_bounds`); pairs are then visited in increasing order of their
    bound, skipping those whose bound exceeds the best distance found so far both for their
    generated shape and for their reference. A visited pair is first bounded again point by
    point (tighter), then its KD-tree queries run in growing batches and stop as soon as the
    exact part plus the bounds of the points not yet queried exceeds that limit. The result
    is what the brute force over all pairs gives, to the bit (ties go to the lower index).

    Memory: the voxel-centre distances are kept in float32, ``G x U_R + R x U_G`` numbers
    for U the occupied voxels of a set (an estimated 250 MB for 1000 x 1000 chairs at resolution 64).

    Parameters
    ----------
    generated : sequence of (n_i, 3) float   G point sets
    references : sequence of (m_j, 3) float   R point sets
    squared : bool   the Chamfer convention (see :func:`chamfer`)
    resolution : int   voxels along the longest side of all clouds' bounding box
    workers : int   threads (KD-tree queries and distance fields run without the GIL)
    chunk : int   pairs computed between two updates of the best distances

    Returns
    -------
    CoverageQuality
    """
    gen, ref = check_clouds(generated, "generated"), check_clouds(references, "references")
    power = 2 if squared else 1
    started = time.perf_counter()
    gen_trees = _pool_map(cKDTree, gen, workers)
    ref_trees = _pool_map(cKDTree, ref, workers)
    grid = VoxelGrid.around(gen + ref, resolution)
    to_ref = _one_way(grid, gen, ref_trees, power, workers=workers, keep=True)
    to_gen = _one_way(grid, ref, gen_trees, power, workers=workers, keep=True)
    bound = (to_ref.bound + to_gen.bound.T) / 2.0 * (1.0 - BOUND_SAFETY)
    nearest = _Nearest(len(gen), len(ref))
    done = np.zeros(bound.shape, dtype=bool)
    seconds = {"bounds": time.perf_counter() - started}

    def compute(task):
        """The pair's distance, or None when it is above its limit (False: found without KD-trees)."""
        i, j, limit = task
        g = (ref_trees[j], gen[i], to_ref.point_bounds(i, j) * (1.0 - BOUND_SAFETY))
        r = (gen_trees[i], ref[j], to_gen.point_bounds(j, i) * (1.0 - BOUND_SAFETY))
        if (g[2].mean() + r[2].mean()) / 2.0 > limit:  # the points' own bounds are tighter than the voxels'
            return False
        # Start with the direction whose bound is larger: it is likelier to end the pair early.
        first, second = (g, r) if g[2].mean() >= r[2].mean() else (r, g)
        return _bounded_chamfer(first, second, squared, limit)

    def run(pairs):
        tasks = [(i, j, nearest.limit(i, j)) for i, j in pairs if bound[i, j] <= nearest.limit(i, j)]
        for (i, j, _), value in zip(tasks, _pool_map(compute, tasks, workers)):
            done[i, j] = True
            if value is not False:
                counts[0] += 1
            if value is not None and value is not False:
                nearest.update(i, j, value)
                counts[1] += 1

    # Seed every row and column with its most promising pair, then sweep the rest by bound.
    seeds = {(i, int(j)) for i, j in enumerate(bound.argmin(axis=1))}
    seeds |= {(int(i), j) for j, i in enumerate(bound.argmin(axis=0))}
    counts = [0, 0]  # pairs started, pairs finished
    run(sorted(seeds))
    open_ = ~done & (bound <= np.maximum(nearest.row_best[:, None], nearest.col_best[None, :]))
    rows, cols = np.nonzero(open_)
    order = np.argsort(bound[rows, cols], kind="stable")
    rows, cols = rows[order], cols[order]
    for start in range(0, len(rows), chunk):
        run(zip(rows[start : start + chunk].tolist(), cols[start : start + chunk].tolist()))

    seconds["pairs"] = time.perf_counter() - started - seconds["bounds"]
    hit = np.zeros(len(ref), dtype=bool)
    hit[nearest.row_arg] = True
    return CoverageQuality(
        coverage=float(nearest.col_best.mean()),
        quality=float(nearest.row_best.mean()),
        coverage_fraction=float(hit.mean()),
        nearest_reference=nearest.row_arg,
        quality_distances=nearest.row_best,
        nearest_generated=nearest.col_arg,
        coverage_distances=nearest.col_best,
        pairs_computed=counts[0],
        pairs_completed=counts[1],
        seconds=seconds,
    )


def coverage_quality_from_matrix(D):
    """Coverage and quality from a full distance matrix (the brute-force definition).

    Parameters
    ----------
    D : (G, R) float   ``D[i, j]`` between generated shape i and reference j

    Returns
    -------
    CoverageQuality   with ``pairs_computed = G * R``
    """
    D = np.asarray(D, dtype=np.float64)
    if D.ndim != 2 or 0 in D.shape or not np.isfinite(D).all():
        raise InputError("D", f"need a finite non-empty (G, R) matrix, got shape {D.shape}")
    row_arg, col_arg = D.argmin(axis=1), D.argmin(axis=0)
    hit = np.zeros(D.shape[1], dtype=bool)
    hit[row_arg] = True
    return CoverageQuality(
        coverage=float(D.min(axis=0).mean()),
        quality=float(D.min(axis=1).mean()),
        coverage_fraction=float(hit.mean()),
        nearest_reference=row_arg,
        quality_distances=D.min(axis=1),
        nearest_generated=col_arg,
        coverage_distances=D.min(axis=0),
        pairs_computed=int(D.size),
        pairs_completed=int(D.size),
    )
