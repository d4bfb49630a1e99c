"""What finding damaged shards costs: sha256 on first open against HDF5 per-chunk checksums.

Run: python benchmarks/bench_reliability.py [--parts 400] [--dir /tmp] [--results DIR | --no-results]

Writes one shard of ``--parts`` registered-size parts (the template's 5402 vertices,
float32 features; about 0.26 MB a part), warms the page cache, then times (single
thread, best of 3):

- the sha256 of the file (what ``open_shards(verify=True)`` adds once per shard and
  process, on first open);
- opening the set and reading the first shape, and every shape, with and without that
  check;
- the alternative: the same feature chunks written with HDF5's Fletcher-32 filter, read
  one part at a time (a cost on every read, not once).
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import h5py  # noqa: E402
import numpy as np  # noqa: E402
from results import add_options, description_of, figure, write_result  # noqa: E402

from acapkit import shards  # noqa: E402
from acapkit.geometry.template import N_VERTICES, get_template  # noqa: E402

PARTS_PER_SHAPE = 6


def record(shape_id, rng):
    """A shape of PARTS_PER_SHAPE leaves under one root, with random features."""
    template = get_template()
    children = [{"label": "leaf"} for _ in range(PARTS_PER_SHAPE)]
    return shards.ShapeRecord(
        shape_id=shape_id, tree={"label": "root", "children": children},
        boxes=np.tile([0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0.0], (PARTS_PER_SHAPE + 1, 1)),
        leaf_nodes=np.arange(1, PARTS_PER_SHAPE + 1), labels=["root/leaf"] * PARTS_PER_SHAPE,
        semantic_ids=np.ones(PARTS_PER_SHAPE, dtype=int),
        features=rng.standard_normal((PARTS_PER_SHAPE, N_VERTICES, 9)),
        centers=np.zeros((PARTS_PER_SHAPE, 3)),
        vertices=np.broadcast_to(template.vertices, (PARTS_PER_SHAPE, N_VERTICES, 3)),
        registration=[{}] * PARTS_PER_SHAPE,
    )  # fmt: skip


def best(fn, n=3):
    times = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=400)
    ap.add_argument("--dir", default=tempfile.gettempdir())
    add_options(ap)
    args = ap.parse_args()
    rows = []
    rng = np.random.default_rng(0)
    out = tempfile.mkdtemp(prefix="bench_reliability-", dir=args.dir)
    try:
        n_shapes = max(1, args.parts // PARTS_PER_SHAPE)
        with shards.ShardWriter(out, category="Bench", semantics="Bench", template_sha256=get_template().sha256,
                                stage_params={}, shapes_per_shard=n_shapes) as w:  # fmt: skip
            for k in range(n_shapes):
                w.add(record(f"s{k:05d}", rng))
            manifest = w.close({f"s{k:05d}": "train" for k in range(n_shapes)})
        path = os.path.join(out, manifest["shards"][0]["file"])
        size = os.path.getsize(path)
        shards.sha256_file(path)  # warm the page cache
        print(f"one shard: {size / 1e6:.1f} MB, {manifest['parts']} parts, {n_shapes} shapes")
        digest = best(lambda: shards.sha256_file(path))
        print(f"sha256 of the file: {digest * 1e3:.0f} ms ({size / digest / 1e9:.2f} GB/s)")
        rows.append(figure(f"sha256 of a {size / 1e6:.0f} MB shard", size / digest / 1e9, "GB/s", better="higher"))
        opened = {}
        for verify in (False, True):

            def every_shape(verify=verify):
                ds = shards.open_shards(out, verify=verify)
                for sid in ds.ids:
                    ds.get(sid)

            first = best(lambda verify=verify: shards.open_shards(out, verify=verify).get("s00000"))
            opened[verify] = first, best(every_shape)
            print(f"verify={verify!s:5}: open + first shape {first * 1e3:6.0f} ms, "
                  f"open + every shape {opened[verify][1] * 1e3:6.0f} ms")  # fmt: skip
        rows += [
            figure("open + first shape, verify=True", opened[True][0] * 1e3, "ms", baseline=opened[False][0] * 1e3,
                   baseline_name="verify=False"),
            figure("open + every shape, verify=True", opened[True][1] * 1e3, "ms", baseline=opened[False][1] * 1e3,
                   baseline_name="verify=False"),
        ]  # fmt: skip
        rates = {}
        with h5py.File(path, "r") as f:
            features = f["features"][...]
        for fletcher in (False, True):
            p = os.path.join(out, f"fletcher-{fletcher}.h5")
            with h5py.File(p, "w") as f:
                f.create_dataset("features", data=features, chunks=(1, N_VERTICES, 9), fletcher32=fletcher)
            with h5py.File(p, "r") as f:
                ds = f["features"]
                ds[...]

                def parts(ds=ds):
                    for i in range(len(ds)):
                        ds[i : i + 1]

                seconds = best(parts)
            rates[fletcher] = len(features) / seconds
            print(f"features, fletcher32={fletcher!s:5}: {rates[fletcher]:6.0f} parts/s one at a time")
        rows.append(figure("feature reads one part at a time, Fletcher-32", rates[True], "parts/s",
                           baseline=rates[False], baseline_name="no checksum filter", better="higher"))  # fmt: skip
    finally:
        shutil.rmtree(out, ignore_errors=True)
    path = write_result("reliability", rows, args.results, enabled=not args.no_results,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    main()
