"""`acapkit register`: deform the template onto a part mesh."""

import json

import click

from acapkit import registration
from acapkit.errors import AcapkitError
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio
from acapkit.io.atomic import write_atomic


@click.command()
@click.argument("meshes", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="OBJ of the registered template (5402 vertices, template faces).")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), default=None,
              help="JSON file for the quality report and the OBB.")
@click.option("--seed", default=0, show_default=True, help="Surface-sampling seed (results are deterministic).")
@click.option("--repair", is_flag=True, help="Clean and isotropically remesh the part first "
              "(pymeshlab, GPL: pip install 'acapkit[remesh]'); about a second.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def register(meshes, output, report_path, seed, repair, quiet):
    """Register the template box onto a part: the union of MESHES (one PartNet leaf).

    The template is placed into the part's oriented box and deformed onto its surface
    (coarse-to-fine non-rigid ICP with a local-rigidity regulariser). The mesh is
    cleaned first (duplicate vertices welded, degenerate faces dropped); huge meshes
    are sampled, so the time stays about a second or two per part.

    Prints the quality: symmetric Chamfer distance (mean) and Hausdorff distance over
    the part's bounding-box diagonal, inverted triangles, the smallest
    deformation-gradient determinant and the ACAP round trip (decode of the encoded
    result against it, over the diagonal) of the features `acapkit preprocess` writes
    (within 2.5e-3 unless their correction would reflect a gradient) and of the authors'
    one-ring fits alone (about an edge length at a sharp crease); a folded result gets a
    warning, and ``"folded": true`` in the report.
    """
    source = ", ".join(meshes)
    try:
        vertices, faces = meshio.load_union(meshes)
        if repair:
            from acapkit.geometry.repair import repair as repair_mesh

            vertices, faces = repair_mesh(vertices, faces, source=source)
        result = registration.register(vertices, faces, registration.RegistrationOptions(seed=seed), source=source)
    except AcapkitError as exc:
        raise click.ClickException(str(exc)) from None
    template_faces = get_template().faces
    try:
        meshio.save_obj(output, result.vertices, template_faces)
        if report_path:
            data = {"inputs": list(meshes), "output": output, "box": result.box.to_structurenet().tolist(),
                    **result.report}  # fmt: skip
            write_atomic(report_path, lambda fh: json.dump(data, fh, indent=1, sort_keys=True))
    except OSError as exc:
        raise click.ClickException(f"{exc.filename or output}: cannot write ({exc.strerror})") from None
    if not quiet:
        r = result.report
        click.echo(
            f"{source}: chamfer {r['chamfer_mean']:.2e}  hausdorff {r['hausdorff']:.2e} (of the diagonal)  "
            f"inverted {r['inverted_triangles']}  min det {r['min_det']:.3f}  "
            f"ACAP round trip {r['acap_roundtrip_mean']:.1e} mean / {r['acap_roundtrip_max']:.1e} max "
            f"(the fits alone {r['acap_fits_roundtrip_max']:.1e} max)  {r['seconds']:.2f} s"
        )
        if r["folded"]:
            click.echo(f"{source}: warning: the registration folds ({r['inverted_triangles']} inverted triangles, "
                       f"min det {r['min_det']:.3f}); its ACAP features there are reflections", err=True)  # fmt: skip
        click.echo(f"wrote {output}" + (f" and {report_path}" if report_path else ""))
