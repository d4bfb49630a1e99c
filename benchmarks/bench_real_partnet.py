"""Registration on real PartNet-Mobility parts: acceptance of the shapes, then every leaf
registered and scored, per shape and overall, against the targets of issue 31.

Run: python benchmarks/bench_real_partnet.py [DIR] [--shapes ID ...] [--limit N] [--workers N]
     [--png DIR] [--results DIR | --no-results]   (writes benchmarks/results/real-partnet.json)
DIR holds PartNet shape folders (default ``../shared/partnet-samples`` from the repository
root: test data, not shipped; when absent the script says so and exits 0). Each shape's
tree is checked with ``validate_tree`` as the preprocess does (default label sets, at most
10 children), and with no bound on children and no label check, so that registration is
measured on every leaf. Each leaf is registered with the default options, one thread
(``--workers N``: N processes, one part each at a time); seconds are the registration's
CPU seconds (its process's, the figure to read on a shared machine, the quality report
included). Per shape and overall: Chamfer and Hausdorff over the part's diagonal,
folded parts, parts over the 5e-3 ACAP round trip, seconds per part; then the ten worst
parts by Chamfer. ``--png DIR``: the six worst parts, each beside its registration.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import collections  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from results import add_options, description_of, figure, write_result  # noqa: E402

from acapkit.parts.partnet import find_result_file, read_partnet  # noqa: E402
from acapkit.parts.tree import validate_tree  # noqa: E402

DEFAULT_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "partnet-samples"

#: Issue 31's targets, per part (the Chamfer p90 and max, Hausdorff max over the diagonal;
#: the round trip per part; the median seconds per part on one core).
TARGETS = {"chamfer_p90": 5e-3, "chamfer_max": 2e-2, "hausdorff_max": 5e-2, "folded": 0, "over_round_trip": 0,
           "seconds_median": 1.0}  # fmt: skip
ROUND_TRIP_LIMIT = 5e-3


def shape_folders(directory, only=None):
    """The shape folders (those with a hierarchy file) under ``directory``, sorted by name."""
    folders = sorted(p for p in Path(directory).iterdir() if p.is_dir() and find_result_file(p) is not None)
    return [p for p in folders if only is None or p.name in only]


def acceptance(tree):
    """``(default, unbounded)``: rejection counts by reason with the preprocess's checks, and
    with no bound on children and no label check."""
    default = collections.Counter(r.check for r in validate_tree(tree))
    loose = validate_tree(tree, max_children=np.iinfo(np.int64).max)
    unbounded = collections.Counter(r.check for r in loose if r.check not in ("unknown_label", "unlabeled"))
    return default, unbounded


def open_edges(faces):
    """How many edges of ``faces`` ``(m, 3)`` belong to one face only (an open surface has some).

    Faces are counted once whatever their winding: PartNet-Mobility's meshes carry every
    triangle twice, once each way (two-sided), which would close every edge."""
    faces = np.unique(np.sort(faces, axis=1), axis=0)
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, count = np.unique(e, axis=0, return_counts=True)
    return int((count == 1).sum())


def register_part(job):
    """Register one part; a dict of its figures (and the registered vertices)."""
    from acapkit.registration import clean_mesh, register

    shape, part_id, label, vertices, faces = job
    v, f, _ = clean_mesh(vertices, faces)
    cpu = time.process_time()
    r = register(vertices, faces)
    cpu = time.process_time() - cpu
    rep = r.report
    return {
        "shape": shape, "id": part_id, "label": label, "vertices": len(v), "faces": len(f),
        "open_edges": open_edges(f), "chamfer": rep["chamfer_mean"], "hausdorff": rep["hausdorff"],
        "folded": bool(rep["folded"]), "inverted": rep["inverted_triangles"], "round_trip": rep["acap_roundtrip_max"],
        "seconds": cpu, "start": rep["start"], "flat": bool(rep["flat"]),
        "fits": rep.get("fits", True), "fit_problem": rep.get("fit_problem"), "registered": r.vertices,
    }  # fmt: skip


def summary(rows):
    """The figures of a set of part rows, a dict."""
    c = np.array([r["chamfer"] for r in rows])
    s = np.array([r["seconds"] for r in rows])
    return {
        "parts": len(rows),
        "chamfer_p50": float(np.percentile(c, 50)),
        "chamfer_p90": float(np.percentile(c, 90)),
        "chamfer_max": float(c.max()),
        "hausdorff_max": float(max(r["hausdorff"] for r in rows)),
        "folded": sum(r["folded"] for r in rows),
        "over_round_trip": sum(r["round_trip"] > ROUND_TRIP_LIMIT for r in rows),
        "seconds_median": float(np.median(s)),
        "seconds_p90": float(np.percentile(s, 90)),
        "unfit": sum(not r["fits"] for r in rows),
    }


def print_summary(name, s):
    print(f"{name:8s} {s['parts']:5d} {s['chamfer_p50']:9.2e} {s['chamfer_p90']:9.2e} {s['chamfer_max']:9.2e} "
          f"{s['hausdorff_max']:9.2e} {s['folded']:6d} {s['over_round_trip']:5d} {s['unfit']:5d} "
          f"{s['seconds_median']:6.2f} {s['seconds_p90']:6.2f}")  # fmt: skip


def misses(r):
    """Which of the per-part targets a part row misses, a list of names."""
    checks = {
        "chamfer": r["chamfer"] > TARGETS["chamfer_max"],
        "hausdorff": r["hausdorff"] > TARGETS["hausdorff_max"],
        "folded": r["folded"],
        "round trip": r["round_trip"] > ROUND_TRIP_LIMIT,
    }
    return [name for name, miss in checks.items() if miss]


def print_worst(rows, count=10):
    print(f"{'shape':6s} {'id':>4s} {'label':34s} {'verts':>5s} {'faces':>5s} {'open':>4s} {'start':>7s} "
          f"{'chamfer':>9s} {'hausdorff':>9s} {'fold':>4s} {'rt max':>8s} {'fits':>4s} {'s':>5s}")  # fmt: skip
    for r in rows if count is None else worst(rows, count):
        print(f"{r['shape']:6s} {r['id']:4d} {r['label'][-34:]:34s} {r['vertices']:5d} {r['faces']:5d} "
              f"{'yes' if r['open_edges'] else 'no':>4s} {r['start']:>7s} {r['chamfer']:9.2e} {r['hausdorff']:9.2e} "
              f"{'yes' if r['folded'] else 'no':>4s} {r['round_trip']:8.1e} {'yes' if r['fits'] else 'no':>4s} "
              f"{r['seconds']:5.2f}")  # fmt: skip


def worst(rows, count):
    return sorted(rows, key=lambda r: -r["chamfer"])[:count]


def write_pictures(directory, rows, meshes, count=6):
    """For the ``count`` worst parts, the part beside its registration, one PNG each (a part
    with the label and mesh size of one already drawn, a copy such as a table's four
    caster stems, is skipped)."""
    from acapkit import render
    from acapkit.geometry.template import get_template

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    faces = get_template().faces
    paths, drawn = [], set()
    for r in worst(rows, len(rows)):
        key = (r["label"].split("/")[-1], r["vertices"], r["faces"])
        if key in drawn or len(paths) == count:
            continue
        drawn.add(key)
        k = len(paths)
        v, f = meshes[(r["shape"], r["id"])]
        title = f"{r['shape']}/{r['id']} {r['label'].split('/')[-1]}"
        cells = [
            {"meshes": [(v, f)], "colors": [render.label_color(1)], "title": f"{title}: part ({len(f)} faces)"},
            {"meshes": [(r["registered"], faces)], "colors": [render.label_color(0)],
             "title": f"registered: chamfer {r['chamfer']:.1e}, hausdorff {r['hausdorff']:.2f}"},
        ]  # fmt: skip
        path = directory / f"worst{k + 1}-{r['shape']}-{r['id']}.png"
        render.render_grid(str(path), cells, 2, cell_size=420)
        paths.append(path)
    return paths


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directory", nargs="?", default=str(DEFAULT_DIR), help="folder of PartNet shape folders")
    parser.add_argument("--shapes", nargs="+", metavar="ID", help="only these shape folders")
    parser.add_argument("--limit", type=int, metavar="N", help="register at most N parts (in order)")
    parser.add_argument("--workers", type=int, default=1, metavar="N", help="processes (default 1)")
    parser.add_argument("--png", metavar="DIR", help="pictures of the six worst parts beside their registration")
    add_options(parser)
    args = parser.parse_args()
    if not Path(args.directory).is_dir():
        print(f"no PartNet samples at {args.directory}: nothing to measure")
        return
    jobs, meshes = [], {}
    print(f"{'shape':8s} {'leaves':>6s}  rejections (default checks) | without the children bound and label check")
    for folder in shape_folders(args.directory, args.shapes):
        tree = read_partnet(folder)
        default, unbounded = acceptance(tree)
        leaves = [leaf for leaf in tree.leaves() if leaf.mesh is not None and len(leaf.mesh[1])]
        print(f"{folder.name:8s} {len(leaves):6d}  {dict(default) or 'accepted'} | {dict(unbounded) or 'accepted'}")
        for leaf in leaves:
            meshes[(folder.name, leaf.id)] = leaf.mesh
            jobs.append((folder.name, leaf.id, leaf.full_label, *leaf.mesh))
    jobs = jobs[: args.limit] if args.limit else jobs
    if not jobs:
        print("no parts to register")
        return
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            rows = list(pool.map(register_part, jobs))
    else:
        rows = [register_part(job) for job in jobs]
    print(f"\n{'shape':8s} {'parts':>5s} {'cham p50':>9s} {'cham p90':>9s} {'cham max':>9s} {'haus max':>9s} "
          f"{'folded':>6s} {'rt>':>5s} {'unfit':>5s} {'s p50':>6s} {'s p90':>6s}")  # fmt: skip
    figures = []
    for shape in sorted({r["shape"] for r in rows}):
        s = summary([r for r in rows if r["shape"] == shape])
        print_summary(shape, s)
        figures += [figure(f"{shape}: Chamfer p90", s["chamfer_p90"], "of diagonal"),
                    figure(f"{shape}: Hausdorff max", s["hausdorff_max"], "of diagonal")]  # fmt: skip
    total = summary(rows)
    print_summary("all", total)
    figures += [
        figure("parts", total["parts"], ""),
        figure("Chamfer p50", total["chamfer_p50"], "of diagonal"),
        figure("Chamfer p90", total["chamfer_p90"], "of diagonal", target=TARGETS["chamfer_p90"]),
        figure("Chamfer max", total["chamfer_max"], "of diagonal", target=TARGETS["chamfer_max"]),
        figure("Hausdorff max", total["hausdorff_max"], "of diagonal", target=TARGETS["hausdorff_max"]),
        figure("folded parts", total["folded"], "", target=TARGETS["folded"]),
        figure("parts over the 5e-3 round trip", total["over_round_trip"], "", target=TARGETS["over_round_trip"]),
        figure("seconds per part, median", total["seconds_median"], "s", target=TARGETS["seconds_median"]),
        figure("seconds per part, p90", total["seconds_p90"], "s"),
        figure("parts flagged as unfit", total["unfit"], ""),
    ]
    print("\nworst parts by Chamfer (over the diagonal; open: the part has boundary edges)")
    print_worst(rows)
    missed = [r for r in rows if misses(r)]
    print(f"\nparts that miss a per-part target ({len(missed)}: Chamfer over 2e-2, Hausdorff over 5e-2, folded, "
          "round trip over 5e-3)")  # fmt: skip
    print_worst(missed, None)
    unfit = [r for r in rows if not r["fits"]]
    print(f"\nparts one deformed box does not fit ({len(unfit)}; the report's fit_problem)")
    for r in unfit:
        print(f"{r['shape']}/{r['id']} {r['label'].split('/')[-1]}: {r['fit_problem']}")
    if args.png:
        for path in write_pictures(args.png, rows, meshes):
            print(f"picture: {path}")
    name = "real-partnet" + ("-subset" if args.shapes or args.limit else "")
    path = write_result(name, figures, args.results, enabled=not args.no_results, description=description_of(__doc__))
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    main()
