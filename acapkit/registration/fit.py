"""Non-rigid registration of the template box onto part meshes.

The template is placed into the part's oriented box, or, where the part is bent (a
curved slat, a torus segment), into that box bent along the part's centre curve, or,
where that curve leaves an arm of a branching part uncovered (a T) or the part has a
sharp concave edge (an L), into the box following the part's cross-sections along one of
its axes, and deformed onto the
part's surface by a Gauss-Newton non-rigid ICP (in the spirit of
Zollhofer et al.):

- data terms: every template vertex is pulled to the tangent plane of its nearest target
  sample (point-to-plane), and a subset of target samples pulls its nearest template
  vertex (point-to-point), so thin protrusions and concave corners get covered;
- a local regulariser about the placed template, with a per-vertex linear map
  re-estimated each iteration and a weight that decays geometrically: by default the
  one-ring's own least-squares deformation gradient (it penalises a gradient that
  changes between neighbours, not a uniform shrink, so the box's faces compress onto
  narrow strips instead of buckling into pleats), or its rotation (ARAP);
- one sparse linear solve per iteration (the three coordinates share the matrix).

Where the result still folds, the fit is redone with steps that fold nothing new: the
last level from its start, then, if needed, the template straight from the start
placement. A flat sheet whose outline is star-shaped and not its box takes that fit
alone, from the box mapped onto the outline (:func:`_radial_placement`).

The target is sampled (area-weighted), so the cost does not grow with its triangle
count beyond the sampling itself; coordinates are normalised by the part's bounding-box
diagonal, so every weight is scale-free. The result keeps the template's vertex order
and faces: its ACAP features relative to the undeformed template describe the part.
"""

import time
from dataclasses import replace

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from acapkit.geometry import acap, topology
from acapkit.geometry import boxes as obb
from acapkit.geometry.proximity import closest_points_on_triangles
from acapkit.geometry.sampling import sample_surface
from acapkit.registration.folds import _fold_free_step, _folded_faces, _untangle
from acapkit.registration.levels import _level, _upsampling
from acapkit.registration.mesh import _barycentric, clean_mesh, outward_normals
from acapkit.registration.options import Registration, RegistrationOptions
from acapkit.registration.quality import quality_report
from acapkit.registration.sheets import sheet_faces, two_sided_sheets
from acapkit.registration.start import (
    COVERAGE,
    _has_reflex_edge,
    _outline_samples,
    _radial_placement,
    _SampleDistance,
    _sharp_edge_points,
    _start,
)


def register(vertices, faces, options=RegistrationOptions(), source="part"):  # noqa: B008 (frozen: safe to share)
    """Deform the template onto a part mesh.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
      The part: any triangle soup (several components, duplicated vertices, not
      watertight are all fine); it is cleaned first (:func:`clean_mesh`).
    options : RegistrationOptions
    source : str   names the part in errors

    Returns
    -------
    Registration

    Raises
    ------
    InputError
      Nothing usable in the mesh.
    """
    if not options.levels or options.levels[-1][0] != 30:
        raise ValueError("the last registration level must be the template (30 segments)")
    if options.local_model not in ("affine", "rigid"):
        raise ValueError(f"unknown local_model {options.local_model!r} (affine or rigid)")
    start = time.perf_counter()
    v, f, notes = clean_mesh(vertices, faces, source)
    box = obb.fit_obb(v, min_relative_size=max(options.min_thickness, obb.MIN_RELATIVE_SIZE), source=source)
    # normalised frame: centred on the box, unit bounding-box diagonal
    centre = box.center
    scale = float(np.linalg.norm(np.ptp(v, axis=0)))
    target_v = (v - centre) / scale
    samples, sample_faces = sample_surface(target_v, f, options.samples, options.seed, return_faces=True)
    face_normals = outward_normals(target_v, f, (box.rotation, box.size / scale))
    normals = face_normals[sample_faces]
    samples, normals, flat = _two_sided_if_flat(samples, normals, target_v, f, box, scale, seed=options.seed)
    sheet = np.zeros(len(f), dtype=bool) if flat else sheet_faces(target_v, f, face_normals)
    # the template placed in the box (the regulariser's rest shape): x = B p, B = R diag(size) * 2
    B = box.rotation * (box.size * 2.0) / scale
    ratio = 0.0 if flat else options.bent_start  # a sheet has no centre curve to bend along
    spacing = np.sqrt(topology.face_areas(target_v, f).sum() / len(samples))  # between samples

    def start_on(samples, coverage=COVERAGE):
        distance = _SampleDistance(samples)
        reflex = lambda: _has_reflex_edge(target_v, f, face_normals)  # noqa: E731 (asked only where needed)
        return (distance, *_start(samples, box.rotation, box.size / scale, B, distance, ratio, reflex, coverage))

    start_name = "box"
    if sheet.any():
        # one-layer pieces, not flat (a U strip, a bent panel): wrapped from both sides, as a
        # flat part is, where the template starts bent along them; its bent start rounds their
        # sharp bends (a U strip's corners: 5 times the box's farthest sample, so any coverage
        # test fails), and the fit from it is checked against the box's below. From the box,
        # the two-sided target only pulls the box's far faces through the sheet (186-252
        # folded faces on PartNet's bent base panels): the one-sided target is kept there
        half = 0.5 * options.min_thickness * box.size.max() / scale
        wrapped = two_sided_sheets(samples, normals, sample_faces, target_v, f, sheet, half, seed=options.seed)
        distance, place, start_name = start_on(wrapped[0], np.inf)
        if start_name == "bent":
            samples, normals = wrapped
    sheets_wrapped = bool(sheet.any() and start_name == "bent")
    if start_name != "bent":
        distance, place, start_name = start_on(samples)
    reverse = samples[:: max(1, len(samples) // options.reverse_samples)]
    target = _Target(samples, normals, spacing)
    asked = options
    if start_name in ("bent", "profile"):
        options = replace(options, reverse_weight=0.0)
    radial = _radial_placement(target_v, f, box.rotation, box.size / scale, B) if flat else None
    fine = _level(options.levels[-1][0])  # the template's own level: the result is on its vertices

    def fold_free_fit(first, options):
        iterations, rigid0, rigid1 = options.fold_free_restart
        rigidity = (rigid0, rigid1)
        edges = None  # a sheet's edges are its outline, which its rim samples already cover
        if options.sharp_edges and not flat:
            edges = _sharp_edge_points(target_v, f, face_normals, options.sharp_edges[0], spacing)
        y = _fit_level(
            fine, first(fine.vertices), B, target, reverse, iterations, rigidity, options, fold_free=True, edges=edges
        )
        z, steps = _untangle(y, fine, target.project)
        if _folded_faces(fine, z).sum() > _folded_faces(fine, y).sum():
            return y, 0  # the untangle made it worse (it can: 2 folded faces became 807 on a disc)
        return z, steps

    def levels_fit(place, options):
        """The coarse-to-fine fit from ``place``, then the fold-free refit and restart where
        it folds: ``(x, untangle_steps, refit, restart)``."""
        refit = restart = None
        x, level_start = _fit_levels(place, B, target, reverse, options)
        x, untangle_steps = _untangle(x, fine, target.project)
        # the refit never folds more than its start, the untangled coarse fit; where that is
        # folded too (the L parts, the torus segment) it cannot be relied on to end fold-free
        # and the restart below, from the fold-free start placement, is what helps
        if options.fold_free_refit and _folded_faces(fine, x).any() and not _folded_faces(fine, level_start).any():
            _, iterations, rigid0, rigid1 = options.levels[-1]
            y = _fit_level(fine, level_start, B, target, reverse, iterations, (rigid0, rigid1), options, fold_free=True)
            y, steps = _untangle(y, fine, target.project)
            refit = bool(_folded_faces(fine, y).sum() < _folded_faces(fine, x).sum())
            if refit:
                x, untangle_steps = y, steps
        if options.fold_free_restart and _folded_faces(fine, x).any():
            y, steps = fold_free_fit(place, options)
            fewer = _folded_faces(fine, y).sum() < _folded_faces(fine, x).sum()
            restart = bool(fewer and distance(y) <= 2.0 * distance(x))
            if restart:
                x, untangle_steps = y, steps
        return x, untangle_steps, refit, restart

    refit = restart = None
    t = fine.vertices
    radial_first = radial is not None and distance(radial(t)) < options.bent_start * distance(place(t))
    if options.fold_free_restart and radial_first:
        # a sheet whose outline is not its box (a disc): the fit from the box folds where
        # the box's corners must retract onto the outline (115 faces); from the radial start
        # with fold-free steps it does not, and the coarse levels would only cost time
        x, untangle_steps = fold_free_fit(radial, options)
        start_name = "radial"
    elif options.fold_free_restart and start_name == "profile":
        # a branching part (a T) or one with a sharp concave edge (an L): the profile start
        # is fold-free and already has the reflex corners; the coarse-to-fine fit from it
        # folded 88 faces on the T, which the restart then had to undo from this same
        # start, so it takes the fold-free fit alone
        x, untangle_steps = fold_free_fit(place, options)
    else:
        x, untangle_steps, refit, restart = levels_fit(place, options)
    uncovered = distance.uncovered(x)
    box_refit = None
    registered = x * scale + centre
    report = None
    if start_name in ("bent", "profile") and uncovered > asked.max_uncovered:
        # the part's centre curve missed a branch (a caster stem's post beside its slanted
        # fork: the fit from the bent box left the post bare, 0.18 of the diagonal away); the
        # box holds the whole part, and its fit, with the reverse pull, reaches the branch.
        # The quality reports decide (the lower Hausdorff distance): around a U strip the box
        # is a slab, which leaves no sample bare but lies far from the strip, and on a fork
        # of three boxes it spans the notch between post and arm
        y, steps, box_levels_refit, box_restart = levels_fit(lambda p: p @ B.T, asked)
        report = quality_report(registered, v, f, options.report_samples, options.seed, box=box)
        from_box = quality_report(y * scale + centre, v, f, options.report_samples, options.seed, box=box)
        box_refit = bool(from_box["hausdorff"] < report["hausdorff"])
        if box_refit:
            x, untangle_steps, refit, restart, start_name = y, steps, box_levels_refit, box_restart, "box"
            uncovered, registered, report = distance.uncovered(x), y * scale + centre, from_box
    seconds = time.perf_counter() - start
    if report is None:
        report = quality_report(registered, v, f, options.report_samples, options.seed, box=box)
    report.update(
        cleaning=notes,
        start=start_name,
        flat=flat,
        sheet_faces=int(sheet.sum()),
        sheets_wrapped=sheets_wrapped,
        untangle_steps=untangle_steps,
        fold_free_refit=refit,
        fold_free_restart=restart,
        box_refit=box_refit,
        uncovered=round(float(uncovered), 5),
        seconds=round(seconds, 4),
        report_seconds=round(time.perf_counter() - start - seconds, 4),
    )
    return Registration(registered, box, report)


def _fit_levels(place, B, target, reverse, options):
    """The coarse-to-fine fit from a placement: the template's vertices and the last
    level's start (the interpolated, untangled coarser fit)."""
    x, previous = None, None
    for segments, iterations, rigid0, rigid1 in options.levels:
        level = _level(segments)
        if x is None:
            x = place(level.vertices)
        else:  # interpolating a coarse fit folds a few fine faces where it bends sharply
            x, _ = _untangle(_upsampling(segments, previous) @ x, level, target.project)
        level_start = x
        x = _fit_level(level, x, B, target, reverse, iterations, (rigid0, rigid1), options)
        previous = segments
    return x, level_start


def _two_sided_if_flat(samples, normals, target_v, target_f, box, scale, rim_samples=2000, seed=0):
    """For a flat part (thinner than the registration box's minimum thickness), the target
    as the box sees it: a slab of the box's thickness around the part's outline.

    A zero-thickness sheet has one surface and one normal per face, and no rim; the
    template is a closed box, so without this its far side has nothing facing it to fit
    and its near side is pulled through the sheet onto the far side (every triangle
    inverted). The samples are put on the part's mid-plane, every other one moved half
    the box's thickness to each side, facing out; ``rim_samples`` of them go to the
    outline (edges whose faces all lie on one side in the plane), spread across the
    thickness, facing out in the plane, so the box's sides have a rim to fit.

    Returns
    -------
    samples, normals : (s, 3) float   unchanged where the part is not flat
    flat : bool
    """
    k = int(np.argmin(box.size))
    axis = box.rotation[:, k]
    height = target_v @ axis
    half = 0.5 * box.size[k] / scale
    if np.ptp(height) >= (1.0 - 1e-6) * 2.0 * half:  # the box is the part's own: not flat
        return samples, normals, False
    mid = float(np.median(height))
    plane = samples - np.outer(samples @ axis - mid, axis)
    rim, rim_normals = _outline_samples(target_v, target_f, axis, rim_samples, seed)
    n = len(samples) - len(rim)
    top, bottom = plane[0:n:2], plane[1:n:2]
    rng = np.random.default_rng(seed)
    across = rng.uniform(-half, half, len(rim))
    rim = rim - np.outer(rim @ axis - mid, axis) + across[:, None] * axis
    out = np.vstack([top + half * axis, bottom - half * axis, rim])
    facing = np.vstack([np.broadcast_to(axis, top.shape), np.broadcast_to(-axis, bottom.shape), rim_normals])
    return out, facing, True


class _Target:
    """The part as the registration sees it: oriented surface samples and a KD-tree."""

    def __init__(self, samples, normals, spacing):
        self.samples, self.normals, self.spacing = samples, normals, spacing
        self.tree = cKDTree(samples)

    def nearest(self, points):
        """Nearest samples' positions and normals, ``(k, 3)`` each."""
        _, i = self.tree.query(points)
        return self.samples[i], self.normals[i]

    def project(self, points):
        """Feet of points on the tangent planes of their nearest samples, ``(k, 3)``."""
        s, nrm = self.nearest(points)
        return points - np.einsum("ij,ij->i", points - s, nrm)[:, None] * nrm


def _fit_level(level, x, B, target, reverse, iterations, rigidity, options, fold_free=False, edges=None):
    """Gauss-Newton iterations of the non-rigid ICP on one template resolution
    (``fold_free``: each step through :func:`_fold_free_step`; ``edges``: points on the
    part's sharp edges, which pull their nearest template vertex where the template's
    surface is more than two sample spacings away, with ``options.sharp_edges[1]``)."""
    n = len(x)
    faces = level.faces
    rest = level.vertices @ B.T
    rest_normals = topology.vertex_normals(rest, faces)
    rest_edges = rest[level.acap.src] - rest[level.acap.dst]
    normal_weight = float(np.einsum("ij,ij->i", rest_edges, rest_edges).mean())
    moment_inv = _rest_moment_inverse(level, B, normal_weight * rest_normals[:, :, None] * rest_normals[:, None, :])
    w_reverse = options.reverse_weight * n / len(reverse)
    rigid0, rigid1 = rigidity
    folded = None  # the fold-free steps' folded faces at x, carried from step to step
    for k in range(iterations):
        progress = k / max(iterations - 1, 1)
        lam = rigid0 * (rigid1 / rigid0) ** progress
        normals_x = topology.vertex_normals(x, faces)
        # forward: template vertex -> tangent plane of its nearest sample, where the
        # surfaces face the same way (so the two sides of a thin panel stay apart)
        s, nrm = target.nearest(x)
        foot = x - np.einsum("ij,ij->i", x - s, nrm)[:, None] * nrm
        weight = np.where(np.einsum("ij,ij->i", normals_x, nrm) > options.min_facing, 1.0, 0.0)
        data = sp.diags(weight)
        rhs = weight[:, None] * foot
        # reverse: target samples far from the template pull the closest point of the
        # template's surface (barycentric, so the pull spreads over a triangle); it
        # fades out, having done its job of covering what the box start missed
        rev_w = w_reverse * (1.0 - progress)
        if rev_w > 0:
            W, far = _closest_on_template(level, x, reverse, 2.0 * target.spacing)
            if len(far):
                data = data + rev_w * (W.T @ W)
                rhs += rev_w * (W.T @ reverse[far])
        if edges is not None and len(edges):
            # sharp edges the template cuts across (the L's outer corner: one template edge
            # chamfers it) pull their nearest vertex into the edge; point-to-plane has no
            # force along the part's faces, so nothing else moves a vertex there
            gap, hit = cKDTree(x).query(edges)  # gated by the nearest vertex's distance
            far = gap > 2.0 * target.spacing
            hit = hit[far]
            if len(hit):
                count = np.bincount(hit, minlength=n).astype(np.float64)
                pulled = count > 0
                mean = np.stack([np.bincount(hit, edges[far, i], n) for i in range(3)], axis=1)[pulled]
                w_edge = options.sharp_edges[1]
                data = data + sp.diags(np.where(pulled, w_edge, 0.0))
                rhs[pulled] += w_edge * mean / count[pulled, None]
        # local maps from the one-ring covariances between the current shape and the
        # placed template, with the vertex normals as one more pair so flat one-rings
        # have full rank (the identity for x = rest)
        cov = (level.acap.encode_operator @ x.reshape(-1)).reshape(n, 3, 3) @ B.T
        cov += normal_weight * normals_x[:, :, None] * rest_normals[:, None, :]
        if options.local_model == "affine":
            M = cov @ moment_inv  # least-squares gradient: a shrinking region stays flat
        else:
            M, _ = acap.polar(cov)  # ARAP: edge lengths kept, so compression buckles
        rhs += lam * level.arap_rhs(M @ B)
        A = ((2.0 * lam) * level.laplacian + data).tocsr()
        step = _block_cg(A, rhs, x)
        if fold_free:
            x, folded = _fold_free_step(level, x, step, folded, return_folded=True)
        else:
            x = step
    return x


def _rest_moment_inverse(level, B, normal_pairs):
    """Inverse one-ring second moments of the placed template, ``(n, 3, 3)``.

    ``(sum_j w_ij (B e_ij)(B e_ij)^T + normal_pairs_i)^-1``, with the same edge weights as
    the covariances, so ``cov @ inverse`` is the one-ring's least-squares gradient
    relative to the placed template.

    Parameters
    ----------
    B : (3, 3) float              the template's placement
    normal_pairs : (n, 3, 3)      the normal pair's term, ``w n_rest n_rest^T``
    """
    ref = level.acap
    edge_moment = np.linalg.inv(ref.moment_inv) - ref.normal_rows[:, :, None] * ref.normal_rows[:, None, :]
    return np.linalg.inv(B @ edge_moment @ B.T + normal_pairs)


def _block_cg(A, B, X, tol=1e-6, max_iter=200):
    """Jacobi-preconditioned conjugate gradients on the columns of ``B`` at once.

    ``A`` is symmetric positive definite (a Laplacian plus a positive diagonal) and
    ``X`` the previous iterate, so a few dozen products suffice: far cheaper than a
    new factorisation each iteration. A relative residual of 1e-6 is ample for a
    Gauss-Newton step (1e-8 took ~10% longer for the same Chamfer to 3 digits; 1e-5 left
    a vertex of the bevelled bar with a zero gradient determinant).
    """
    inv_diag = 1.0 / A.diagonal()
    R = B - A @ X
    Z = inv_diag[:, None] * R
    P = Z.copy()
    rz = np.einsum("ij,ij->j", R, Z)
    limit = tol * np.linalg.norm(B, axis=0).max()
    for _ in range(max_iter):
        if np.linalg.norm(R, axis=0).max() <= limit:
            break
        AP = A @ P
        alpha = rz / np.maximum(np.einsum("ij,ij->j", P, AP), 1e-300)
        X = X + alpha * P
        R = R - alpha * AP
        Z = inv_diag[:, None] * R
        rz_new = np.einsum("ij,ij->j", R, Z)
        P = Z + (rz_new / np.maximum(rz, 1e-300)) * P
        rz = rz_new
    return X


def _closest_on_template(level, x, points, min_gap):
    """Closest template-surface points to those ``points`` farther than ``min_gap``.

    The candidates are the faces around each point's nearest template vertex.

    Returns
    -------
    W : (k, n) sparse   barycentric weights of the closest points of the far points
    far : (k,) int      which of ``points`` they are
    """
    gap, vertex = cKDTree(x).query(points)
    far = np.flatnonzero(gap > min_gap)
    if len(far) == 0:
        return None, far
    cand = level.vertex_faces[vertex[far]]  # (k, w), -1 padded
    rows, cols = np.nonzero(cand >= 0)  # every (point, candidate face) pair, in one call
    faces = cand[rows, cols]
    c = closest_points_on_triangles(points[far][rows], x[level.faces[faces]])
    d = np.full(cand.shape, np.inf)
    d[rows, cols] = np.einsum("ij,ij->i", c - points[far][rows], c - points[far][rows])
    pick = np.argmin(d, axis=1)  # the first of equals, as a sequential scan
    best = cand[np.arange(len(far)), pick]
    at = np.full(cand.shape, -1, dtype=np.int64)
    at[rows, cols] = np.arange(len(rows))
    best_c = c[at[np.arange(len(far)), pick]]
    bary = _barycentric(best_c, x[level.faces[best]])
    rows = np.repeat(np.arange(len(far)), 3)
    W = sp.csr_matrix((bary.ravel(), (rows, level.faces[best].ravel())), shape=(len(far), len(x)))
    return W, far
