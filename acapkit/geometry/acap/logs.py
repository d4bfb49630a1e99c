"""Rotation logs made consistent across neighbouring vertices.

A rotation's log is its axis times its angle up to multiples of 2 pi; the encode picks,
per vertex, the one closest to its neighbours' (greedily along a spanning tree, then
refined), so the features vary smoothly over the mesh.
"""

import functools
import hashlib

import numpy as np
from scipy.sparse.csgraph import breadth_first_order, dijkstra

from acapkit.geometry import topology

TWO_PI = 2.0 * np.pi


def _lattice_choice(axis, theta, target):
    """Per vertex, the log ``axis (theta + 2 pi k)`` closest to ``target``, ``(n, 3)``."""
    t = np.einsum("ni,ni->n", axis, target)
    k = np.round((t - theta) / TWO_PI)
    return axis * (theta + TWO_PI * k)[:, None]


def greedy_log(axis, theta, edges, root=None):
    """Rotation logs chosen by greedy propagation from a root (the authors' scheme).

    Breadth-first from ``root`` (default: the smallest rotation), each vertex takes the
    log of its rotation closest to its BFS parent's log. Vertices unreachable from the
    root start their own propagation at their smallest rotation.

    Parameters
    ----------
    axis : (n, 3) float    unit rotation axes
    theta : (n,) float     principal angles in [0, pi]
    edges : (e, 2) int
    root : int, optional

    Returns
    -------
    omega : (n, 3) float   rotation vectors; ``exp(skew(omega[i]))`` is unchanged
    """
    graph = _LogGraph.of(edges, len(theta))
    # omega_v = axis_v t_v with t_v in theta_v + 2 pi Z; the parent's log projected on
    # axis_v is (axis_v . axis_p) t_p, so only the scalars t need propagating. Arrays are
    # put in BFS order, which makes every depth level a contiguous slice.
    t = np.asarray(theta, dtype=np.float64).copy()
    done = np.zeros(len(theta), dtype=bool)
    starts = np.argsort(theta, kind="stable")
    if root is not None:
        starts = np.concatenate([[int(root)], starts])
    for start in starts:
        if done[start]:
            continue
        order, parent_pos, bounds = graph.bfs(int(start))
        cos = np.einsum("ni,ni->n", axis[order], axis[order[parent_pos]])
        th = t[order]
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            target = cos[lo:hi] * th[parent_pos[lo:hi]]
            th[lo:hi] += TWO_PI * np.round((target - th[lo:hi]) / TWO_PI)
        t[order] = th
        done[order] = True
    return axis * t[:, None]


def consistent_log(axis, theta, edges, max_sweeps=200):
    """Rotation logs as consistent as possible across the mesh.

    Two starts, the greedy propagation from the smallest rotation (:func:`greedy_log`)
    and the principal logs, are each refined by exact coordinate descent on the
    roughness ``sum_edges |omega_i - omega_j|^2`` over every vertex's choices
    ``axis_i (theta_i + 2 pi k)`` (:func:`refine_log`); the smoother result wins. Each
    step can only lower the roughness, so the result is never rougher than either
    start: greedy propagation breaks where rotation axes swing (angles near
    ``2 pi k``), and there the principal logs are sometimes the better start.

    Parameters and returns as :func:`greedy_log`.
    """
    best, best_roughness = None, np.inf
    greedy, principal = greedy_log(axis, theta, edges), axis * theta[:, None]
    starts = (greedy,) if np.array_equal(greedy, principal) else (greedy, principal)
    for start in starts:  # (parts that rotate less than pi everywhere have one start)
        omega = refine_log(axis, theta, edges, start, max_sweeps)
        r = roughness(omega, edges)
        if r < best_roughness - 1e-9:
            best, best_roughness = omega, r
    return best


def refine_log(axis, theta, edges, omega, max_sweeps=200):
    """Coordinate descent of the log roughness from ``omega`` (see :func:`consistent_log`).

    One colour class of a proper graph colouring is updated at a time (its vertices
    share no edge, so each update is exact), until no choice changes.
    """
    omega = np.array(omega, dtype=np.float64)
    graph = _LogGraph.of(edges, len(theta))
    for _ in range(max_sweeps):
        changed = 0
        for cls, rows, degree in graph.colour_classes:
            target = (rows @ omega) / degree[:, None]
            new = _lattice_choice(axis[cls], theta[cls], target)
            moved = np.abs(new - omega[cls]).max(axis=1) > 1e-9
            changed += int(moved.sum())
            omega[cls[moved]] = new[moved]
        if changed == 0:
            break
    return omega


def roughness(omega, edges):
    """``sum over edges |omega_i - omega_j|^2`` of a rotation-log field."""
    d = omega[edges[:, 0]] - omega[edges[:, 1]]
    return float(np.einsum("ij,ij->", d, d))


class _LogGraph:
    """Graph structures that log consistency reuses for every part on one mesh."""

    _cache = {}

    @classmethod
    def of(cls, edges, n):
        edges = np.ascontiguousarray(edges, dtype=np.int64)
        key = (hashlib.sha1(edges.tobytes()).hexdigest(), n)
        if key not in cls._cache:
            if len(cls._cache) > 8:
                cls._cache.clear()
            cls._cache[key] = cls(edges, n)
        return cls._cache[key]

    def __init__(self, edges, n):
        self.adjacency = topology.adjacency(edges, n)
        self._levels = {}

    def bfs(self, root):
        """Breadth-first order from ``root`` (its component only).

        Returns
        -------
        order : (k,) int         vertices by depth, ``order[0] == root``
        parent_pos : (k,) int    position in ``order`` of each vertex's BFS parent
        bounds : (d + 1,) int    ``order[bounds[i]:bounds[i+1]]`` is depth ``i + 1``
        """
        if root not in self._levels:
            order, pred = breadth_first_order(self.adjacency, root, directed=False)
            depth = dijkstra(self.adjacency, indices=root, unweighted=True)[order].astype(np.int64)
            position = np.empty(self.adjacency.shape[0], dtype=np.int64)
            position[order] = np.arange(len(order))
            parent_pos = np.where(pred[order] >= 0, position[np.maximum(pred[order], 0)], 0)
            # BFS order is sorted by depth: cut where the depth steps up
            bounds = np.concatenate([np.flatnonzero(np.diff(depth)) + 1, [len(order)]])
            if len(self._levels) > 64:
                self._levels.clear()
            self._levels[root] = (order, parent_pos, bounds)
        return self._levels[root]

    @functools.cached_property
    def colour_classes(self):
        """Greedy proper colouring: per colour (vertices, their adjacency rows, degrees)."""
        g = self.adjacency
        n = g.shape[0]
        colour = -np.ones(n, dtype=np.int64)
        for v in range(n):  # once per mesh; a few ms for the template
            nb = colour[g.indices[g.indptr[v] : g.indptr[v + 1]]]
            taken = set(nb[nb >= 0].tolist())
            c = 0
            while c in taken:
                c += 1
            colour[v] = c
        classes = []
        for c in range(colour.max() + 1):
            cls = np.flatnonzero(colour == c)
            rows = g[cls]
            classes.append((cls, rows, np.maximum(np.asarray(rows.sum(axis=1)).ravel(), 1.0)))
        return classes
