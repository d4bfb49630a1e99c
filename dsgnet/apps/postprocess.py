"""The paper's post-processing for detached parts (section 3.5): move only the leaf centres.

A decoded shape sometimes has floating parts. Keeping every part's geometry and
optimising only its translation ``delta_k`` (so its centre ``c_k + delta_k``), we
minimise

    L = 1 * L_struct + 100 * L_identity

- ``L_struct``, summed over the decoded relations: for every **ADJ** pair the squared
  distance between their closest points (adjacent parts touch), and for every
  **REF_SYM** pair ``|reflect(c_a) - c_b|^2`` (symmetric parts satisfy their symmetry).
  Decoded relations carry no parameters, so the reflection planes are fitted: the
  REF_SYM pairs of one parent are grouped by plane (parallel centre differences,
  midpoints on one plane: :func:`tree_relations`); a group shares one plane whose
  normal is the group's mean direction at the start, snapped to the nearest coordinate
  axis within 30 degrees (shapes come in a canonical frame), and whose offset is the
  mean of its pairs' midpoints, so the planes move with the parts. A group of one pair
  constrains nothing but the pair's own orientation about its plane. Node-level relations use the node's leaves: closest
  points over all of them, the mean of their centres for symmetry. ``TRANS_SYM`` and
  ``ROT_SYM`` constrain a part's orientation and shape, which translations cannot
  change; they are left out.
- ``L_identity``: the Chamfer distance (squared, mean of both directions, as
  :func:`acapkit.metrics.chamfer`) between the moved shape's surface points and the
  input's. It keeps the shape near its input (parts cannot collapse together) but lets
  a part slide along its own surface cheaply, which is how a leg reaches a seat.

Every term is a squared linear function of the translations once the closest points
are fixed, so each iteration finds the closest points (KD-trees) and then solves the
small ``3P x 3P`` normal equations exactly (ICP-style alternation); it stops when no
part moves by more than ``tol``. No torch: this runs on decoded numpy geometry.
"""

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from acapkit.geometry.sampling import sample_surface
from acapkit.geometry.template import box_mesh, get_template
from acapkit.geometry.topology import face_areas, vertex_normals
from dsgnet.data import EDGE_TYPES

STRUCTURE_WEIGHT = 1.0
IDENTITY_WEIGHT = 100.0
ADJ, REF_SYM = EDGE_TYPES.index("ADJ"), EDGE_TYPES.index("REF_SYM")


@dataclass
class Relations:
    """The relations of a decoded tree over its leaf parts.

    Attributes
    ----------
    adjacent : list of (list of int, list of int)   the leaf parts under each side of an ADJ edge
    planes : list of list of (list of int, list of int)
      REF_SYM pairs grouped into shared planes (one list per plane)
    """

    adjacent: list
    planes: list


@dataclass
class PostprocessResult:
    """What :func:`postprocess` did.

    Attributes
    ----------
    vertices : (P, V, 3) float     the moved parts
    offsets : (P, 3) float         the translation of each part
    gaps_before, gaps_after : (n_adj,) float    closest-point distance of each ADJ pair
    symmetry_before, symmetry_after : (n_sym,) float   ``|reflect(c_a) - c_b|`` per REF_SYM pair
    iterations : int
    loss_before, loss_after : float
    """

    vertices: np.ndarray
    offsets: np.ndarray
    gaps_before: np.ndarray
    gaps_after: np.ndarray
    symmetry_before: np.ndarray
    symmetry_after: np.ndarray
    iterations: int
    loss_before: float
    loss_after: float

    def summary(self):
        """JSON-ready figures: mean / max gap and mean symmetry error, before and after."""

        def stats(x):
            return {"mean": float(x.mean()) if len(x) else 0.0, "max": float(x.max()) if len(x) else 0.0}

        return {"adjacent_pairs": len(self.gaps_before), "symmetric_pairs": len(self.symmetry_before),
                "gap_before": stats(self.gaps_before), "gap_after": stats(self.gaps_after),
                "symmetry_before": stats(self.symmetry_before), "symmetry_after": stats(self.symmetry_after),
                "max_offset": float(np.linalg.norm(self.offsets, axis=1).max()) if len(self.offsets) else 0.0,
                "iterations": self.iterations, "loss_before": self.loss_before,
                "loss_after": self.loss_after}  # fmt: skip


def tree_relations(root, centers, cos_group=0.9, offset_group=0.1):
    """Collect a decoded tree's ADJ and REF_SYM relations over leaf parts.

    REF_SYM pairs of one parent share a plane when their centre differences are
    parallel (``|cos| > cos_group``) and their midpoints lie on one plane (offsets along
    that direction within ``offset_group`` of the pair's separation): the left/right
    legs of a chair share the plane ``x = 0``, neighbouring bars each have their own.

    Parameters
    ----------
    root : dict              decoded node ``{children, edges [(a, b, type)], part}``
    centers : (P, 3) float   the leaves' centres
    cos_group, offset_group : float

    Returns
    -------
    Relations
    """
    adjacent, planes = [], []

    def leaves(node):
        if node["part"] is not None:
            return [node["part"]]
        return [p for child in node["children"] for p in leaves(child)]

    def visit(node):
        under = [leaves(child) for child in node["children"]]
        groups = []  # (direction, offset, pairs) for this parent
        for a, b, t in node["edges"]:
            if t == ADJ:
                adjacent.append((under[a], under[b]))
            elif t == REF_SYM:
                ca, cb = centers[under[a]].mean(0), centers[under[b]].mean(0)
                separation = np.linalg.norm(cb - ca)
                if separation < 1e-9:
                    continue  # coincident parts: no plane between them
                d = (cb - ca) / separation
                for direction, offset, pairs in groups:
                    cos = direction @ d
                    if abs(cos) > cos_group and abs(direction @ (ca + cb) / 2.0 - offset) < offset_group * separation:
                        pairs.append((under[a], under[b]))
                        break
                else:
                    groups.append((d, d @ (ca + cb) / 2.0, [(under[a], under[b])]))
        planes.extend(pairs for _d, _o, pairs in groups)
        for child in node["children"]:
            visit(child)

    visit(root)
    return Relations(adjacent, planes)


def _plane_normal(pairs, centers):
    """The unit mean direction ``(3,)`` of a plane group's centre differences (signs aligned)."""
    dirs = np.array([centers[b].mean(0) - centers[a].mean(0) for a, b in pairs])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs *= np.sign(dirs @ dirs[0])[:, None]
    n = dirs.mean(0)
    return n / np.linalg.norm(n)


def _mean_rows(parts, n_parts):
    """``(n_parts,)`` weights averaging the centres of ``parts``."""
    w = np.zeros(n_parts)
    w[parts] = 1.0 / len(parts)
    return w


def _symmetry_rows(pairs, normal, n_parts):
    """Linear residuals ``reflect(c_a) - c_b`` of one plane group.

    Returns
    -------
    wa, wb : list of (P,) float   per pair, the weights of ``c_a = wa @ c`` and ``c_b = wb @ c``
    wm : (P,) float               the weights of the mean midpoint (the plane passes through it)

    The residual of a pair is ``(I - 2 n n^T) c_a - c_b + 2 n n^T (wm @ c)``.
    """
    wa = [_mean_rows(a, n_parts) for a, _b in pairs]
    wb = [_mean_rows(b, n_parts) for _a, b in pairs]
    wm = np.mean([(x + y) / 2.0 for x, y in zip(wa, wb)], axis=0)
    return wa, wb, wm


def symmetry_errors(relations, centers, normals):
    """``(n_sym,)``: ``|reflect(c_a) - c_b|`` for every REF_SYM pair, planes as in the module docstring."""
    out = []
    for pairs, n in zip(relations.planes, normals):
        wa, wb, wm = _symmetry_rows(pairs, n, len(centers))
        d = n @ (wm @ centers)
        for x, y in zip(wa, wb):
            ca, cb = x @ centers, y @ centers
            out.append(np.linalg.norm(ca - 2.0 * (n @ ca - d) * n - cb))
    return np.array(out)


def postprocess(vertices, faces, root, samples=256, dense=4096, max_iterations=20, tol=1e-4, seed=0,
                weights=(STRUCTURE_WEIGHT, IDENTITY_WEIGHT)):  # fmt: skip
    """Translate a decoded shape's leaf parts to close gaps (module docstring).

    Parameters
    ----------
    vertices : (P, V, 3) float     decoded parts, in the tree's part order
    faces : (F, 3) int             shared topology (the template's)
    root : dict                    the decoded tree (see :meth:`DSGNet.decode_trees`)
    samples : int                  surface points per part on average that carry the identity
                                   loss (spread by area over the whole shape)
    dense : int                    at least this many surface points per part they are measured against
    max_iterations : int
    tol : float                    stop when no part moves more than this (length units)
    weights : (float, float)       structure, identity (the paper: 1 and 100)

    Returns
    -------
    PostprocessResult
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    P = len(vertices)
    problem = _Problem(vertices, faces, root, samples, max(dense, samples), seed, weights)
    offsets = np.zeros((P, 3))
    state0 = state = problem.evaluate(offsets)
    iterations = 0
    while iterations < max_iterations and P:
        iterations += 1
        step = problem.solve(offsets, state) - offsets
        for t in (1.0, 0.5, 0.25, 0.125, 0.0625):  # backtrack on the true loss
            trial = problem.evaluate(offsets + t * step)
            if trial.loss < state.loss:
                break
        else:
            break
        offsets, state = offsets + t * step, trial
        if t * np.abs(step).max() < tol:
            break
    return PostprocessResult(vertices + offsets[:, None, :], offsets, state0.gaps, state.gaps, state0.symmetry,
                             state.symmetry, iterations, float(state0.loss), float(state.loss))  # fmt: skip


def _surface_samples(vertices, faces, counts, seed):
    """Per part ``k``, ``counts[k]`` points ``(c, 3)`` and the unit normals ``(c, 3)`` of their faces."""
    out = []
    for k, v in enumerate(vertices):
        p, f = sample_surface(v, faces, int(counts[k]), seed=seed + k, return_faces=True)
        tri = v[faces[f]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        out.append((p, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)))
    return out


def snap_to_axis(direction, cos_snap=0.866):
    """The world axis ``(3,)`` nearest to a unit direction when within 30 degrees, else the direction.

    Shapes come in a canonical frame (PartNet's, y up), where symmetry planes are
    coordinate planes; a plane fitted to one decoded pair would otherwise always fit.
    """
    k = int(np.argmax(np.abs(direction)))
    if abs(direction[k]) >= cos_snap:
        axis = np.zeros(3)
        axis[k] = np.sign(direction[k])
        return axis
    return direction


@functools.lru_cache(maxsize=1)
def _coarse_vertex_ids(segments=6):
    """Template vertex ids ``(6 s^2 + 2,)`` at the vertices of the ``segments``-box: spread evenly over every face."""
    fine = get_template().vertices
    coarse, _faces = box_mesh(segments)
    d, ids = cKDTree(fine).query(coarse)
    return ids[d < 1e-9]


@dataclass
class _State:
    """The loss at some offsets and the closest points that define it."""

    loss: float
    gaps: np.ndarray
    symmetry: np.ndarray
    pairs: list  # per ADJ pair (part i, point (3,), part j, point (3,)) at these offsets
    nn_moved: np.ndarray  # (n,) nearest dense input point of each moved sample
    nn_input: tuple  # (part (n,), dense index (n,)) nearest moved point of each input sample


class _Problem:
    """The loss of the module docstring over part offsets, and its Gauss-Newton step.

    Losses are carried by ``samples`` points per part and measured against ``dense``
    points per part (KD-trees per part in its own frame), so that sampling noise does
    not make a part's slide along its own surface look expensive.
    """

    def __init__(self, vertices, faces, root, samples, dense, seed, weights):
        P = len(vertices)
        area = np.array([face_areas(v, faces).sum() for v in vertices])
        share = area / max(area.sum(), 1e-300)
        counts = np.maximum(8, np.round(samples * P * share)).astype(int)  # area-uniform over the shape
        parts = _surface_samples(vertices, faces, np.maximum(counts, dense), seed)
        corners = _coarse_vertex_ids()
        self.dense = [np.concatenate([p, v[corners]]) for (p, _n), v in zip(parts, vertices)]
        self.dense_normals = [np.concatenate([n, vertex_normals(v, faces)[corners]]) for (_p, n), v in
                              zip(parts, vertices)]  # fmt: skip
        self.trees = [cKDTree(p) for p in self.dense]
        self.owner = np.repeat(np.arange(P), counts)
        self.base = np.concatenate([p[:c] for (p, _n), c in zip(parts, counts)])  # a uniform subsample
        self.contact = [v[corners] for v in vertices]  # where parts touch: box corners and edges too
        self.box_lo = np.array([p.min(axis=0) for p in self.dense])
        self.box_hi = np.array([p.max(axis=0) for p in self.dense])
        self.all_dense = np.concatenate(self.dense)
        self.all_normals = np.concatenate(self.dense_normals)
        self.tree0 = cKDTree(self.all_dense)
        self.centers0 = vertices.mean(axis=1)
        self.relations = tree_relations(root, self.centers0)
        self.planes = [snap_to_axis(_plane_normal(pairs, self.centers0)) for pairs in self.relations.planes]
        self.w_struct, self.w_id = weights

    def nearest_moved(self, query, parts, offsets):
        """Nearest dense point of the moved ``parts`` for each query point.

        Returns
        -------
        dist (m,), part (m,), index (m,)   the index within that part's dense points
        """
        best = np.full(len(query), np.inf)
        part = np.zeros(len(query), dtype=np.int64)
        index = np.zeros(len(query), dtype=np.int64)
        for k in parts:
            d, i = self.trees[k].query(query - offsets[k])
            better = d < best
            best[better], part[better], index[better] = d[better], k, i[better]
        return best, part, index

    def adjacency(self, offsets):
        """Closest-point distance ``(n_adj,)`` of each ADJ pair, and the closest points.

        Between two sets of leaves, leaf pairs are tried in increasing order of the
        distance between their bounding boxes (a lower bound) until the bound exceeds
        the best distance found.
        """
        lo, hi = self.box_lo + offsets, self.box_hi + offsets
        cache, gaps, pairs = {}, [], []
        for a, b in self.relations.adjacent:
            a, b = np.asarray(a), np.asarray(b)
            sep = np.maximum(0.0, np.maximum(lo[a][:, None] - hi[b][None], lo[b][None] - hi[a][:, None]))
            bound = np.linalg.norm(sep, axis=2).ravel()
            best = None
            for m in np.argsort(bound, kind="stable"):
                if best is not None and bound[m] > best[0]:
                    break
                i, j = int(a[m // len(b)]), int(b[m % len(b)])
                if (i, j) not in cache:
                    cache[(i, j)] = self.leaf_distance(i, j, offsets)
                if best is None or cache[(i, j)][0] < best[0]:
                    best = cache[(i, j)]
            gaps.append(best[0])
            pairs.append(best[1:])
        return np.array(gaps), pairs

    def leaf_distance(self, i, j, offsets):
        """``(distance, i, point on i (3,), j, point on j (3,))`` closest between two moved leaves."""
        query = self.contact[i] + offsets[i]
        d, k = self.trees[j].query(query - offsets[j])
        m = int(np.argmin(d))
        return float(d[m]), i, query[m], j, self.dense[j][k[m]] + offsets[j]

    def nearest_moved_all(self, query, offsets):
        """:meth:`nearest_moved` over all parts: the part from the moved samples, the point from its dense set."""
        _d, j = cKDTree(self.base + offsets[self.owner]).query(query)
        part = self.owner[j]
        best = np.empty(len(query))
        index = np.empty(len(query), dtype=np.int64)
        for k in np.unique(part):
            sel = part == k
            best[sel], index[sel] = self.trees[k].query(query[sel] - offsets[k])
        return best, part, index

    def evaluate(self, offsets):
        gaps, pairs = self.adjacency(offsets)
        sym = symmetry_errors(self.relations, self.centers0 + offsets, self.planes)
        d1, nn1 = self.tree0.query(self.base + offsets[self.owner])
        d2, k2, i2 = self.nearest_moved_all(self.base, offsets)
        cd = (np.mean(d1**2) + np.mean(d2**2)) / 2.0
        loss = self.w_struct * (np.sum(gaps**2) + np.sum(sym**2)) + self.w_id * cd
        return _State(float(loss), gaps, sym, pairs, nn1, (k2, i2))

    def solve(self, offsets, state, point_weight=0.05):
        """The offsets ``(P, 3)`` minimising the linearised loss with the closest points held fixed.

        The identity term is linearised point-to-plane (a part may slide along the
        surface it lies on) plus ``point_weight`` of its point-to-point form (which keeps
        the system regular); it is block-diagonal per part. The structure terms are a
        few dense rows.
        """
        base, owner, P = self.base, self.owner, len(self.centers0)
        H = np.zeros((3 * P, 3 * P))
        g = np.zeros(3 * P)
        coef = self.w_id / (2.0 * len(base))
        k2, i2 = state.nn_input
        moved_dense = np.array([self.dense[k][i] for k, i in zip(k2, i2)]).reshape(-1, 3)
        moved_normals = np.array([self.dense_normals[k][i] for k, i in zip(k2, i2)]).reshape(-1, 3)
        # moved sample i (part owner[i]) vs its nearest input point; input sample j vs its nearest moved point
        terms = ((owner, self.all_dense[state.nn_moved] - base, self.all_normals[state.nn_moved]),
                 (k2, base - moved_dense, moved_normals))  # fmt: skip
        blocks, rhs = np.zeros((P, 3, 3)), np.zeros((P, 3))
        for part, target, normal in terms:
            nnT = normal[:, :, None] * normal[:, None, :] + point_weight * np.eye(3)  # (n, 3, 3)
            np.add.at(blocks, part, nnT)
            np.add.at(rhs, part, np.einsum("nij,nj->ni", nnT, target))
        for k in range(P):
            H[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] += coef * blocks[k]
        g += coef * rhs.ravel()
        for J, t in self._structure_rows(offsets, state):
            H += self.w_struct * J.T @ J
            g += self.w_struct * J.T @ t
        H += 1e-12 * np.eye(3 * P)
        return np.linalg.solve(H, g).reshape(P, 3)

    def _structure_rows(self, offsets, state):
        """Residuals ``J d - t`` over the flattened offsets: ``[(J (3, 3P), t (3,))]``."""
        P = len(self.centers0)
        for i, pi, j, pj in state.pairs:
            J = np.zeros((3, 3 * P))
            J[:, 3 * i : 3 * i + 3] += np.eye(3)
            J[:, 3 * j : 3 * j + 3] -= np.eye(3)
            yield J, (pj - offsets[j]) - (pi - offsets[i])
        for group, normal in zip(self.relations.planes, self.planes):
            wa, wb, wm = _symmetry_rows(group, normal, P)
            R = np.eye(3) - 2.0 * np.outer(normal, normal)
            M = 2.0 * np.outer(normal, normal)
            for x, y in zip(wa, wb):
                A = np.kron(x, R) - np.kron(y, np.eye(3)) + np.kron(wm, M)  # residual A c, c = c0 + d
                yield A, -A @ self.centers0.ravel()
