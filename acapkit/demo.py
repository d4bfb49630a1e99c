"""The geometry-core part of the quick start: template -> demo part -> OBB -> ACAP
encode/decode -> pictures, on a built-in part (a tapered, bent and twisted chair leg
made from the template itself). ``pipelines.quickstart`` runs it first.
"""

import json
import os
import time

import numpy as np

from acapkit import render
from acapkit.geometry import acap
from acapkit.geometry import boxes as obb
from acapkit.geometry import deformations as deform
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio


def demo_part():
    """A curved chair leg on the template's topology, ``(5402, 3) float`` (y-up, metres)."""
    template = get_template()
    local = template.vertices / 0.5 * np.array([0.05, 0.7, 0.05])  # a 5 x 70 x 5 cm bar
    local = deform.taper(local, 0.6, axis=1)
    local = deform.bend(local, 0.5, axis=1, toward=2)
    local = deform.twist(local, 1.0, axis=1)
    tilt = np.radians(12.0)
    rotation = np.array([[np.cos(tilt), -np.sin(tilt), 0.0], [np.sin(tilt), np.cos(tilt), 0.0], [0, 0, 1]])
    return local @ rotation.T + np.array([0.2, 0.35, -0.1])


def run_demo(out_dir):
    """Write the demo's files into ``out_dir`` and return its summary (a dict).

    Files: ``template.obj``, ``part.obj``, ``box.json`` (12-number OBB),
    ``features.npy`` ((5402, 9) float64), ``decoded.obj``, ``demo.png``,
    ``summary.json``.
    """
    os.makedirs(out_dir, exist_ok=True)
    template = get_template()
    timings = {}

    t = time.perf_counter()
    part = demo_part()
    box = obb.fit_obb(part)
    timings["obb_s"] = time.perf_counter() - t

    t = time.perf_counter()
    features = acap.encode(part, template, encoding="reference")
    timings["encode_s"] = time.perf_counter() - t
    t = time.perf_counter()
    decoded = acap.decode(features, center=part.mean(axis=0))
    timings["decode_s"] = time.perf_counter() - t

    diagonal = float(np.linalg.norm(np.ptp(part, axis=0)))
    error = np.linalg.norm(decoded - part, axis=1) / diagonal
    omega, _ = acap.unpack_features(features)
    angle = np.linalg.norm(omega, axis=1)

    meshio.save_obj(os.path.join(out_dir, "template.obj"), template.vertices, template.faces)
    meshio.save_obj(os.path.join(out_dir, "part.obj"), part, template.faces)
    meshio.save_obj(os.path.join(out_dir, "decoded.obj"), decoded, template.faces)
    np.save(os.path.join(out_dir, "features.npy"), features)
    with open(os.path.join(out_dir, "box.json"), "w") as fh:
        json.dump({"box": box.to_structurenet().tolist(), "volume": box.volume}, fh, indent=1)

    import matplotlib

    heat = matplotlib.colormaps["viridis"](angle / max(angle.max(), 1e-12))[:, :3]
    faces = template.faces
    render.render_grid(
        os.path.join(out_dir, "demo.png"),
        [
            dict(meshes=[(template.vertices, faces)], colors=[render.label_color(1)], title="template box"),
            dict(meshes=[(part, faces)], colors=[render.label_color(0)], boxes=[box.corners()],
                 title="part + its OBB"),
            dict(meshes=[(part, faces)], colors=[heat],
                 title=f"|log R| per vertex (max {angle.max():.2f} rad)"),
            dict(meshes=[(decoded, faces)], colors=[render.label_color(2)],
                 title=f"decoded from ACAP (max err {error.max():.1e} diag)"),
        ],
        ncols=4,
        cell_size=320,
    )  # fmt: skip

    summary = {
        "vertices": int(len(part)),
        "box": box.to_structurenet().tolist(),
        "decode_error_over_diagonal": {"max": float(error.max()), "mean": float(error.mean())},
        "max_rotation_rad": float(angle.max()),
        **{k: round(v, 4) for k, v in timings.items()},
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1)
    return summary
