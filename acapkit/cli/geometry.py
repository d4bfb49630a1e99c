"""Geometry-core commands: template, obb, encode, decode."""

import json
import os

import click
import numpy as np

from acapkit.errors import InputError
from acapkit.geometry import acap
from acapkit.geometry import boxes as obb
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio
from acapkit.io.atomic import write_atomic

quiet_option = click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")


def fail(exc):
    """Turn a library error into the one-line CLI error."""
    return click.ClickException(str(exc))


def say(quiet, message):
    if not quiet:
        click.echo(message)


def _load_reference(path):
    if path is None:
        template = get_template()
        return template.vertices, template.faces
    return meshio.load_mesh(path)


@click.command()
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="OBJ file to write.")
@quiet_option
def template(output, quiet):
    """Write the template box mesh (5402 vertices, 10800 triangles) as OBJ.

    The cube [-0.25, 0.25]^3 with 30 segments per edge, in the vertex order of the
    published DSG-Net data. Takes well under a second.
    """
    t = get_template()
    try:
        meshio.save_obj(output, t.vertices, t.faces)
    except OSError as exc:
        raise fail(f"{output}: cannot write ({exc.strerror})") from None
    say(quiet, f"wrote {output}: {t.n_vertices} vertices, {len(t.faces)} faces, sha256 {t.sha256[:12]}")


@click.command(name="obb")
@click.argument("meshes", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print a JSON object instead of plain numbers.")
@click.option("--min-relative-size", default=obb.MIN_RELATIVE_SIZE, show_default=True,
              help="Smallest edge, as a fraction of the longest (keeps flat parts a volume).")
@quiet_option
def obb_command(meshes, as_json, min_relative_size, quiet):
    """Fit an oriented box to the union of MESHES and print its 12 numbers.

    Output: center(3) size(3) xdir(3) ydir(3), StructureNet's box form (zdir = xdir x
    ydir). The box is near-minimal in volume (convex-hull based) and its axes follow
    one canonical rule: each box axis goes to the world axis it is closest to, with
    xdir and ydir pointing to +x and +y.
    """
    try:
        vertices, _ = meshio.load_union(meshes)
        box = obb.fit_obb(vertices, min_relative_size=min_relative_size, source=", ".join(meshes))
    except InputError as exc:
        raise fail(exc) from None
    numbers = box.to_structurenet()
    if as_json:
        click.echo(json.dumps({"box": numbers.tolist(), "center": box.center.tolist(),
                               "size": box.size.tolist(), "xdir": box.xdir.tolist(),
                               "ydir": box.ydir.tolist(), "zdir": box.zdir.tolist(),
                               "volume": box.volume}))  # fmt: skip
    else:
        click.echo(" ".join(f"{x:.9g}" for x in numbers))
    if not quiet and not as_json:
        click.echo(f"volume {box.volume:.6g}", err=True)


@click.command()
@click.argument("deformed", type=click.Path(dir_okay=False))
@click.option("--reference", type=click.Path(dir_okay=False), default=None,
              help="Reference mesh with the same faces (default: the template box).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Where to write the (V, 9) float64 features (.npy).")
@click.option("--consistency", type=click.Choice(["global", "greedy", "none"]), default="global",
              show_default=True, help="How rotation logs are chosen across vertices.")
@click.option("--encoding", type=click.Choice(acap.ENCODINGS), default="bounded", show_default=True,
              help="reference: the authors' one-ring fits (off by up to an edge length at sharp creases); "
              "bounded: those fits corrected where needed so that `acapkit decode` gives DEFORMED back within "
              "2.5e-3 of its diagonal (as `acapkit preprocess` writes them); exact: to 1e-12. The corrections "
              "take 0.05-0.2 s for the template.")
@quiet_option
def encode(deformed, reference, output, consistency, encoding, quiet):
    """Encode DEFORMED as ACAP features relative to a reference mesh.

    Writes (V, 9) float64: per vertex [K01 K02 K12 S00 S01 S02 S11 S12 S22], K = log R
    and S the stretch of the deformation gradient's polar decomposition. About 20 ms
    for the template (the one-ring fits of the authors' algorithm; --encoding says how they
    are corrected).
    """
    try:
        ref_vertices, ref_faces = _load_reference(reference)
        vertices, faces = meshio.load_mesh(deformed)
        if len(vertices) != len(ref_vertices):
            raise InputError(deformed, f"has {len(vertices)} vertices, the reference has {len(ref_vertices)}")
        if faces.shape != ref_faces.shape or not np.array_equal(faces, ref_faces):
            vertices = meshio.match_vertex_order(vertices, faces, ref_faces)  # a welded STL: vertices renumbered
            if vertices is None:
                raise InputError(deformed, "faces differ from the reference's (encode needs one topology)")
        _check_deformed(deformed, vertices)
        try:
            with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below, in one line
                features = acap.encode(vertices, (ref_vertices, ref_faces), consistency=consistency, encoding=encoding)
        except np.linalg.LinAlgError:
            features = None
        if features is None or not np.isfinite(features).all():
            big = float(np.abs(vertices).max())
            raise InputError(deformed, f"cannot be encoded: its coordinates (up to {big:.3g}) overflow the "
                                       "least-squares fit; scale the mesh to a sane size")  # fmt: skip
    except InputError as exc:
        raise fail(_name_input(exc, {"deformed": deformed, "reference": reference or "template"})) from None
    _save_npy(output, features)
    say(quiet, f"wrote {output}: features {features.shape}")


@click.command()
@click.argument("features", type=click.Path(dir_okay=False))
@click.option("--reference", type=click.Path(dir_okay=False), default=None,
              help="Reference mesh the features are relative to (default: the template box).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Mesh to write, format by extension: .obj, .ply, .glb, .stl or .off.")
@click.option("--center", nargs=3, type=float, default=None,
              help="Put the decoded vertex mean here (default: the reference's).")
@quiet_option
def decode(features, reference, output, center, quiet):
    """Decode ACAP FEATURES (.npy, (V, 9), or (k, V, 9) for k parts) back into meshes.

    One part writes OUTPUT; k parts write OUTPUT's stem with _000, _001, ... (out_000.obj).
    One cotangent-Laplacian solve, factorised once per reference mesh (a few ms).
    """
    try:
        if center is not None and not np.isfinite(center).all():
            raise InputError("--center", f"must be three finite numbers, got {' '.join(map(str, center))}")
        ref_vertices, ref_faces = _load_reference(reference)
        f = _load_npy(features)
        if f.dtype.kind not in "iuf" or f.size == 0 or f.ndim not in (2, 3):
            raise InputError(features, f"expected (V, 9) or (k, V, 9) numbers, got {f.dtype} {f.shape}")
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below, in one line
            vertices = acap.decode(f, reference=(ref_vertices, ref_faces), center=center)
        if not np.isfinite(vertices).all():
            big = float(np.abs(f).max())
            raise InputError(features, f"decode to NaN or infinite positions (feature values up to {big:.3g} "
                                       "overflow): not ACAP features of a mesh")  # fmt: skip
    except InputError as exc:
        raise fail(_name_input(exc, {"features": features, "reference": reference or "template"})) from None
    meshes = [vertices] if vertices.ndim == 2 else list(vertices)
    stem, ext = os.path.splitext(output)
    paths = [output] if vertices.ndim == 2 else [f"{stem}_{k:03d}{ext or '.obj'}" for k in range(len(meshes))]
    for path, mesh in zip(paths, meshes):
        try:
            meshio.save_mesh(path, mesh, ref_faces)  # OBJ, PLY, GLB, STL or OFF by extension
        except InputError as exc:
            raise fail(exc) from None
        except OSError as exc:
            raise fail(f"{path}: cannot write ({exc.strerror})") from None
    if len(paths) == 1:
        say(quiet, f"wrote {output}: {len(vertices)} vertices")
    else:
        say(quiet, f"wrote {len(paths)} parts, {paths[0]} ... {paths[-1]}: {vertices.shape[1]} vertices each")


def _check_deformed(path, vertices):
    """Refuse a mesh that has no extent (every vertex at one point): it has no deformation to encode."""
    finite = vertices[np.isfinite(vertices).all(axis=1)]
    if len(finite) == len(vertices) and len(vertices) and np.ptp(finite, axis=0).max() == 0:
        where = " ".join(f"{x:.6g}" for x in finite[0])
        raise InputError(path, f"is collapsed to one point ({where}): there is no shape to encode")


def _name_input(exc, names):
    """Re-label a library error with the file the user gave for that input."""
    return f"{names.get(exc.source, exc.source)}: {exc.reason}"


def _load_npy(path):
    if not os.path.isfile(path):
        raise InputError(path, "no such file")
    try:
        return np.load(path, allow_pickle=False)
    except EOFError:
        raise InputError(path, "is empty (0 bytes): not a .npy file") from None
    except (ValueError, OSError) as exc:
        raise InputError(path, f"not a readable .npy file ({exc})") from None


def _save_npy(path, array):
    try:
        write_atomic(path, lambda fh: np.save(fh, array), mode="wb")
    except OSError as exc:
        raise fail(f"{path}: cannot write ({exc.strerror})") from None
