"""A part mesh through the geometry core: box, registration, ACAP encode and decode.

Reads a mesh (default: a built-in bent plank, a PartNet-like soup of its own
tessellation), fits its oriented box, registers the 5402-vertex template box onto it,
encodes the registered template as ACAP features (5402 x 9), decodes them back, prints
the registration and round-trip errors and writes ``OUT/part_to_features.png``.

    python examples/part_to_features.py [--mesh PART.obj] [--out examples-out]

About 2 seconds on one core.
"""

import argparse
import os
import time

import numpy as np

import acapkit
from acapkit import render
from acapkit.datasets import procedural


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", help="a part mesh (OBJ, PLY, STL, ...); default: a built-in bent plank")
    parser.add_argument("--out", default="examples-out", help="folder for the picture")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    vertices, faces = acapkit.load_mesh(args.mesh) if args.mesh else procedural.bent_plank()
    box = acapkit.fit_obb(vertices)
    print(f"part: {len(vertices)} vertices, {len(faces)} faces; box size {np.round(box.size, 3)}")

    started = time.perf_counter()
    reg = acapkit.register(vertices, faces)
    print(f"registered in {time.perf_counter() - started:.2f} s: Chamfer {reg.report['chamfer_mean']:.2e} of the "
          f"diagonal, {reg.report['inverted_triangles']} inverted triangles")

    template = acapkit.template()
    features = acapkit.encode(reg.vertices)  # (5402, 9) relative to the template box
    decoded = acapkit.decode(features, center=reg.vertices.mean(axis=0))  # (5402, 3)
    diagonal = np.linalg.norm(np.ptp(reg.vertices, axis=0))
    error = np.linalg.norm(decoded - reg.vertices, axis=1).max() / diagonal
    print(f"features {features.shape}; encode -> decode round trip: max {error:.2e} of the diagonal")

    picture = os.path.join(args.out, "part_to_features.png")
    faces_t = template.faces
    render.render_grid(picture, [
        {"meshes": [(vertices, faces)], "colors": [render.label_color(7)], "boxes": [box.corners()],
         "title": "part + its oriented box"},
        {"meshes": [(reg.vertices, faces_t)], "colors": [render.label_color(1)], "title": "template registered"},
        {"meshes": [(decoded, faces_t)], "colors": [render.label_color(2)],
         "title": f"decoded from ACAP (max err {error:.1e})"},
    ], ncols=3, cell_size=300)  # fmt: skip
    print(f"wrote {picture}")
    return error


if __name__ == "__main__":
    main()
