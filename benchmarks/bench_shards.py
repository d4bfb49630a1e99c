"""Shard figures: read throughput against per-part .npy files, bytes per part, float16 error.

Run: python benchmarks/bench_shards.py [--shapes 400] [--parts 8] [--dir /tmp/bench_shards]
     [--results DIR | --no-results]

Parts are real registrations: the template registered onto the procedural parts of
`acapkit.datasets.procedural` (a few seconds), encoded as ACAP features. Shapes of `--parts`
parts each draw from that pool. The same arrays (per part: features and vertices; per
shape: centres and boxes) are written as shards and as per-part .npy files, and read
back warm (page cache; each measurement is the best of 3 passes), single thread:

- random: shapes in a shuffled order; sequential: in id order;
- "all arrays" reads features, vertices, centres and boxes (a ShardSet.get also parses
  the tree, labels and reports, which the .npy side does not have);
- "features only" reads features (plus centres) -- what training needs per part;
  "as float16" leaves float16 features unconverted (``get(..., feature_dtype=None)``).

Then bytes per part on disk for float32/float16 x none/gzip, and the decode error of
float16 features (against decoding the float32 ones) over each part's diagonal, beside
the registration's own Chamfer error and the representation's decode error.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from results import add_options, description_of, figure, write_result  # noqa: E402

from acapkit import registration, shards  # noqa: E402
from acapkit.datasets import procedural
from acapkit.geometry import acap
from acapkit.geometry.template import get_template  # noqa: E402
from acapkit.shards.export import decode_errors  # noqa: E402


def registered_pool():
    """Registered template vertices, features and reports for every procedural part."""
    t = get_template()
    pool = []
    for name, build in procedural.PARTS.items():
        v, f = build()
        reg = registration.register(v, f)
        feats = acap.encode(reg.vertices, t, encoding="reference")
        pool.append((name, reg.vertices, feats, reg.report))
    return pool


def make_record(k, pool, n_parts, rng):
    picks = [pool[(k * n_parts + j) % len(pool)] for j in range(n_parts)]
    offsets = rng.normal(scale=0.3, size=(n_parts, 3))
    vertices = np.array([p[1] for p in picks]) + offsets[:, None]
    tree = {"id": 0, "label": "chair", "box": [0.0] * 12,
            "children": [{"id": j + 1, "label": "leg", "box": [0.0] * 12} for j in range(n_parts)]}  # fmt: skip
    report_keys = ("chamfer_mean", "hausdorff", "inverted_triangles", "min_det")
    return shards.ShapeRecord(
        shape_id=f"shape{k:05d}",
        tree=tree,
        boxes=rng.normal(size=(n_parts + 1, 12)),
        leaf_nodes=np.arange(1, n_parts + 1),
        labels=["chair/leg"] * n_parts,
        semantic_ids=np.full(n_parts, 29),
        features=np.array([p[2] for p in picks]),
        centers=vertices.mean(axis=1),
        vertices=vertices,
        registration=[{key: p[3][key] for key in report_keys} for p in picks],
    )


def write_npy(folder, records):
    for rec in records:
        d = os.path.join(folder, rec.shape_id)
        os.makedirs(d, exist_ok=True)
        for j in range(rec.n_parts):
            np.save(os.path.join(d, f"features_{j}.npy"), rec.features[j].astype(np.float32))
            np.save(os.path.join(d, f"vertices_{j}.npy"), rec.vertices[j].astype(np.float32))
        np.save(os.path.join(d, "centers.npy"), rec.centers)
        np.save(os.path.join(d, "boxes.npy"), rec.boxes)


def read_npy(folder, sid, n_parts, vertices=True):
    d = os.path.join(folder, sid)
    feats = np.stack([np.load(os.path.join(d, f"features_{j}.npy")) for j in range(n_parts)])
    verts = np.stack([np.load(os.path.join(d, f"vertices_{j}.npy")) for j in range(n_parts)]) if vertices else None
    return feats, verts, np.load(os.path.join(d, "centers.npy")), np.load(os.path.join(d, "boxes.npy"))


def best_rate(read, ids, parts, passes=3):
    best = 0.0
    for _ in range(passes):
        start = time.perf_counter()
        for sid in ids:
            read(sid)
        best = max(best, parts / (time.perf_counter() - start))
    return best


def folder_bytes(folder):
    return sum(os.path.getsize(os.path.join(root, f)) for root, _, files in os.walk(folder) for f in files)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=400)
    parser.add_argument("--parts", type=int, default=8, help="parts per shape")
    parser.add_argument("--dir", default="/tmp/bench_shards", help="scratch folder (removed at the end)")
    add_options(parser)
    args = parser.parse_args()
    rows = []
    shutil.rmtree(args.dir, ignore_errors=True)
    t = get_template()

    start = time.perf_counter()
    pool = registered_pool()
    print(f"== {len(pool)} registered parts in {time.perf_counter() - start:.1f} s "
          f"({', '.join(p[0] for p in pool)})")  # fmt: skip
    rng = np.random.default_rng(0)
    records = [make_record(k, pool, args.parts, rng) for k in range(args.shapes)]
    n_parts = args.shapes * args.parts
    splits = {r.shape_id: "train" for r in records}

    print(f"== writing {args.shapes} shapes, {n_parts} parts")
    configs = [("float32", "none"), ("float32", "gzip"), ("float16", "none"), ("float16", "gzip")]
    sizes = {}
    for dtype, comp in configs:
        out = os.path.join(args.dir, f"{dtype}-{comp}")
        start = time.perf_counter()
        with shards.ShardWriter(out, category="Chair", semantics="Chair", template_sha256=t.sha256, stage_params={},
                                feature_dtype=dtype, compression=comp) as w:  # fmt: skip
            for rec in records:
                w.add(rec)
            w.close(splits)
        seconds = time.perf_counter() - start
        sizes[(dtype, comp)] = folder_bytes(out)
        print(f"  shards {dtype} {comp:4s}  {n_parts / seconds:7.0f} parts/s written")
    npy_dir = os.path.join(args.dir, "npy")
    start = time.perf_counter()
    write_npy(npy_dir, records)
    print(f"  .npy files           {n_parts / (time.perf_counter() - start):7.0f} parts/s written")
    sizes["npy"] = folder_bytes(npy_dir)

    ids = [r.shape_id for r in records]
    shuffled = list(rng.permutation(ids))
    print("== read throughput, parts/s (warm cache, single thread, best of 3)")
    print(f"  {'':44s} {'random':>9s} {'sequential':>11s}")
    modes = (("all arrays", True), ("features only", False))
    baseline = {}
    for label, vertices in modes:

        def npy(sid, vertices=vertices):
            return read_npy(npy_dir, sid, args.parts, vertices)

        best_rate(npy, ids, n_parts, passes=1)  # warm the page cache
        baseline[label] = (best_rate(npy, shuffled, n_parts), best_rate(npy, ids, n_parts))
        print(f"  {'.npy per part, ' + label:44s} {baseline[label][0]:9.0f} {baseline[label][1]:11.0f}")
    for dtype, comp in configs:
        ds = shards.open_shards(os.path.join(args.dir, f"{dtype}-{comp}"))
        for label, vertices in modes + ((("features only, as float16", False),) if dtype == "float16" else ()):
            as_stored = label.endswith("as float16")

            def shard(sid, ds=ds, vertices=vertices, as_stored=as_stored):
                return ds.get(sid, vertices=vertices, feature_dtype=None if as_stored else "float32")

            best_rate(shard, ids, n_parts, passes=1)
            rates = (best_rate(shard, shuffled, n_parts), best_rate(shard, ids, n_parts))
            base = baseline["features only" if as_stored else label]
            print(f"  {f'shards {dtype} {comp}, ' + label:44s} {rates[0]:9.0f} {rates[1]:11.0f}   "
                  f"x .npy: random {rates[0] / base[0]:.2f}, sequential {rates[1] / base[1]:.2f}")  # fmt: skip
            for order, rate, base_rate in zip(("random", "sequential"), rates, base):
                rows.append(figure(f"read, shards {dtype} {comp}, {label}, {order}", rate, "parts/s",
                                   baseline=base_rate, baseline_name=".npy per part", better="higher"))  # fmt: skip
        ds.close()

    print("== bytes per part on disk (features + vertices + the rest)")
    for key, size in sizes.items():
        name = ".npy files" if key == "npy" else f"shards {key[0]} {key[1]}"
        print(f"  {name:22s} {size / n_parts:9.0f} B   ({size / sizes['npy']:.2f} of .npy)")
        if key != "npy":
            rows.append(figure(f"bytes per part, {name}", size / n_parts, "B", baseline=sizes["npy"] / n_parts,
                               baseline_name=".npy files"))  # fmt: skip

    print("== float16 features: decode error over the part diagonal")
    f32 = np.array([p[2] for p in pool]).astype(np.float32)
    f16 = f32.astype(np.float16).astype(np.float32)
    registered = np.array([p[1] for p in pool])
    centers = registered.mean(axis=1)
    d32 = acap.decode(f32, center=centers)
    d16 = acap.decode(f16, center=centers)
    err16 = decode_errors(d16, d32)
    rep = decode_errors(d32, registered)
    chamfer = np.array([p[3]["chamfer_mean"] for p in pool])
    print(f"  {'part':16s} {'f16 vs f32':>11s} {'f32 vs registered':>18s} {'registration chamfer':>21s}")
    for (name, *_), a, b, c in zip(pool, err16, rep, chamfer):
        print(f"  {name:16s} {a:11.2e} {b:18.2e} {c:21.2e}")
    print(f"  float16 error: median {np.median(err16):.2e}, max {err16.max():.2e}; registration chamfer "
          f"median {np.median(chamfer):.2e}")  # fmt: skip
    rows.append(figure("float16 features: decode error, max over parts", err16.max(), "of diagonal",
                       baseline=np.median(chamfer), baseline_name="registration Chamfer, median"))  # fmt: skip
    shutil.rmtree(args.dir, ignore_errors=True)
    path = write_result("shards", rows, args.results, enabled=not args.no_results,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    main()
