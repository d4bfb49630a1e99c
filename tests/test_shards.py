import errno
import functools
import hashlib
import json
import multiprocessing
import os
import pickle
import re

import numpy as np
import pytest
from test_reliability_cli import invoke

from acapkit import render, shards
from acapkit.cli import main
from acapkit.errors import InputError
from acapkit.geometry import acap, rotations
from acapkit.geometry import deformations as deform
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio
from acapkit.parts.semantics import load_semantics
from acapkit.parts.tree import PartNode, PartTree, compute_boxes, tree_to_structurenet
from acapkit.shards.authors import hash_split
from acapkit.shards.export import decode_errors

T = get_template()
CHAIR = load_semantics("Chair")
LEG = "chair/chair_base/regular_leg_base/leg"


def run(*args):
    return invoke(main, *args)  # fails the test when an exception escapes


def part(size, center, bend=0.0, twist=0.0):
    """The template scaled to ``size``, bent and twisted along y, moved to ``center``."""
    v = T.vertices * (np.asarray(size) / 0.5)
    v = deform.twist(deform.bend(v, bend), twist)
    return v - v.mean(axis=0) + center


@functools.cache
def chair_record(shape_id, seed=0):
    """A chair (back, seat, four legs) from deformed templates, with fake registration reports."""
    rng = np.random.default_rng(seed)
    leaves = {
        "back": part((0.5, 0.6, 0.05), (0, 0.75, -0.225), bend=rng.uniform(-0.3, 0.3)),
        "seat": part((0.5, 0.05, 0.5), (0, 0.425, 0), twist=rng.uniform(-0.2, 0.2)),
    }
    legs = [part((0.05, 0.4, 0.05), (x, 0.2, z), bend=rng.uniform(-0.5, 0.5))
            for x, z in [(0.2, 0.2), (-0.2, 0.2), (-0.2, -0.2), (0.2, -0.2)]]  # fmt: skip

    def leaf(label, v):
        return PartNode(label, mesh=(v, T.faces))

    root = PartNode("chair", children=[
        PartNode("chair_back", children=[PartNode("back_surface", children=[leaf("back_single_surface",
                                                                               leaves["back"])])]),
        PartNode("chair_seat", children=[PartNode("seat_surface", children=[leaf("seat_single_surface",
                                                                               leaves["seat"])])]),
        PartNode("chair_base", children=[PartNode("regular_leg_base", children=[leaf("leg", v) for v in legs])]),
    ])  # fmt: skip
    tree = PartTree(root, shape_id, CHAIR)
    compute_boxes(tree)
    nodes = tree.nodes()
    leaf_idx = [k for k, n in enumerate(nodes) if n.is_leaf]
    vertices = np.array([nodes[k].mesh[0] for k in leaf_idx])
    features = np.array([acap.encode(v, T, encoding="reference") for v in vertices])
    reports = [{"chamfer_mean": float(rng.uniform(1e-3, 5e-3)), "hausdorff": float(rng.uniform(0.01, 0.03)),
                "inverted_triangles": int(rng.integers(0, 3)), "min_det": 0.5, "seconds": np.float64(1.5)}
               for _ in leaf_idx]  # fmt: skip
    return shards.ShapeRecord(
        shape_id=shape_id,
        tree=tree_to_structurenet(tree),
        boxes=np.array([n.box for n in nodes]),
        leaf_nodes=np.array(leaf_idx),
        labels=[nodes[k].full_label for k in leaf_idx],
        semantic_ids=np.array([nodes[k].semantic_id for k in leaf_idx]),
        features=features,
        centers=vertices.mean(axis=1),
        vertices=vertices,
        registration=reports,
        meta={"seed": seed},
    )


IDS = ["s03", "s00", "s04", "s01", "s02"]
SPLITS = {"s00": "train", "s01": "train", "s02": "val", "s03": "test", "s04": "train"}


def write_set(out, ids=IDS, splits=SPLITS, **options):
    options = {"shapes_per_shard": 2, **options}
    with shards.ShardWriter(out, category="Chair", semantics="Chair", template_sha256=T.sha256,
                            stage_params={"register": {"iterations": 3}}, **options) as w:  # fmt: skip
        for sid in ids:
            w.add(chair_record(sid, seed=int(sid[1:])))
        return w.close(splits)


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    write_set(out)
    return out


def test_round_trip_random_access_iteration_and_splits(shard_dir):
    ds = shards.open_shards(shard_dir)
    assert len(ds) == 5 and ds.ids == sorted(IDS)
    assert [s["shapes"] for s in ds.manifest["shards"]] == [2, 2, 1]
    for sid in ["s04", "s00", "s02"]:  # any order
        want, got = chair_record(sid, int(sid[1:])), ds.get(sid)
        assert got.features.dtype == np.float32 and got.vertices.dtype == np.float32
        assert np.array_equal(got.features, want.features.astype(np.float32))
        assert np.array_equal(got.vertices, want.vertices.astype(np.float32))
        assert np.array_equal(got.centers, want.centers) and np.array_equal(got.boxes, want.boxes)
        assert got.leaf_nodes.tolist() == want.leaf_nodes.tolist() == [3, 6, 9, 10, 11, 12]
        assert got.labels == want.labels and got.labels[2:] == [LEG] * 4
        assert got.semantic_ids.tolist() == want.semantic_ids.tolist()
        assert got.tree == want.tree and got.meta == {"seed": int(sid[1:])}
        assert got.registration[0]["seconds"] == 1.5 and got.registration == json.loads(json.dumps(
            [dict(r, seconds=1.5) for r in want.registration]))  # fmt: skip
    assert [r.shape_id for r in ds] == ds.ids
    assert ds[1].shape_id == "s01" and ds[-1].shape_id == "s04" and ds["s02"].shape_id == "s02"
    assert ds.split("train") == ["s00", "s01", "s04"] and ds.split("val") == ["s02"] and ds.split("test") == ["s03"]
    assert ds.get("s01", features=False, vertices=False).features is None
    with pytest.raises(InputError, match="not in"):
        ds.get("nope")
    with pytest.raises(InputError, match="split"):
        ds.split("tran")


def test_manifest_lists_shards_with_checksums_counts_and_parameters(shard_dir):
    m = json.loads((shard_dir / "manifest.json").read_text())
    assert m["format"] == "acapkit-shards" and m["format_version"] == "1.0"
    assert m["template_sha256"] == T.sha256 and m["category"] == "Chair" and m["semantics"] == "Chair"
    assert m["feature_dtype"] == "float32" and m["stage_params"] == {"register": {"iterations": 3}}
    assert m["shapes"] == 5 and m["parts"] == 30 and m["nodes"] == 65
    assert m["split"] == SPLITS and m["split_counts"] == {"train": 3, "val": 1, "test": 1}
    for s in m["shards"]:
        path = shard_dir / s["file"]
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        assert s["sha256"] == digest and s["file"].endswith(f"-{digest[:8]}.h5") and s["bytes"] == path.stat().st_size
        assert s["parts"] == 6 * s["shapes"]
    assert sorted(os.listdir(shard_dir)) == sorted([s["file"] for s in m["shards"]] + ["manifest.json"])


def test_one_shape_reads_without_the_other_shards(shard_dir, tmp_path):
    out = tmp_path / "copy"
    write_set(out)
    m = json.loads((out / "manifest.json").read_text())
    os.remove(out / m["shards"][0]["file"])
    ds = shards.open_shards(out)
    assert ds.get("s04").shape_id == "s04"  # shard 2 alone
    with pytest.raises(InputError, match="no such file"):
        ds.get("s00")


def test_output_is_byte_identical_whatever_the_order_and_buffering(shard_dir, tmp_path):
    write_set(tmp_path / "again", ids=list(reversed(IDS)), buffer_bytes=0)  # every record spilled to disk
    for name in os.listdir(shard_dir):
        a, b = (shard_dir / name).read_bytes(), (tmp_path / "again" / name).read_bytes()
        assert a == b, name
    assert not [n for n in os.listdir(tmp_path / "again") if n.startswith(".")]  # staging removed


def test_gzip_chunks_are_deterministic_and_smaller(shard_dir, tmp_path):
    first = write_set(tmp_path / "g1", compression="gzip")
    second = write_set(tmp_path / "g2", ids=list(reversed(IDS)), compression="gzip", buffer_bytes=0)
    assert first == second and first["compression"] == "gzip"
    for s in first["shards"]:
        assert (tmp_path / "g1" / s["file"]).read_bytes() == (tmp_path / "g2" / s["file"]).read_bytes()
    plain = json.loads((shard_dir / "manifest.json").read_text())
    assert sum(s["bytes"] for s in first["shards"]) < sum(s["bytes"] for s in plain["shards"])
    ds = shards.open_shards(tmp_path / "g1")
    assert np.array_equal(ds.get("s03").features, chair_record("s03", 3).features.astype(np.float32))


def test_newer_major_version_and_other_template_are_refused(shard_dir, tmp_path):
    out = tmp_path / "v"
    write_set(out, ids=["s00"], splits={"s00": "train"})
    m = json.loads((out / "manifest.json").read_text())
    for version, ok in [("1.7", True), ("2.0", False)]:
        (out / "manifest.json").write_text(json.dumps({**m, "format_version": version}))
        if ok:
            assert len(shards.open_shards(out)) == 1
        else:
            with pytest.raises(InputError, match="format version 2.0 is newer than this reader"):
                shards.open_shards(out)
    assert len(shards.open_shards(shard_dir, expect_template_sha256=T.sha256)) == 5
    with pytest.raises(InputError, match="another template"):
        shards.open_shards(shard_dir, expect_template_sha256="0" * 64)
    result = run("inspect", out)
    assert result.exit_code == 1 and "newer than this reader" in result.output
    with pytest.raises(InputError, match="no manifest.json"):
        shards.open_shards(tmp_path)


def test_inspect_reports_counts_labels_ranges_and_registration(shard_dir):
    result = run("inspect", shard_dir)
    assert result.exit_code == 0, result.output
    assert "3 shards, 5 shapes, 30 parts, 65 nodes" in result.output and "sha256: 3 of 3 shards match" in result.output
    assert re.search(rf"^  {LEG} +20$", result.output, re.M)
    data = json.loads(run("inspect", shard_dir, "--json").output)
    assert data["labels"][LEG] == 20 and data["split_counts"] == {"train": 3, "val": 1, "test": 1}
    feats = np.concatenate([chair_record(s, int(s[1:])).features for s in sorted(IDS)]).astype(np.float32)
    ranges = data["features"]["channels"]
    assert np.allclose([ranges[c]["min"] for c in shards.CHANNELS], feats.min(axis=(0, 1)))
    assert np.allclose([ranges[c]["max"] for c in shards.CHANNELS], feats.max(axis=(0, 1)))
    chamfer = [r["chamfer_mean"] for s in sorted(IDS) for r in chair_record(s, int(s[1:])).registration]
    assert np.isclose(data["registration"]["chamfer_mean"]["p90"], np.percentile(chamfer, 90))
    assert data["registration"]["chamfer_mean"]["max"] == max(chamfer)
    inverted = sum(r["inverted_triangles"] for s in IDS for r in chair_record(s, int(s[1:])).registration)
    assert data["registration"]["inverted_triangles"]["total"] == inverted
    sampled = json.loads(run("inspect", shard_dir, "--json", "--feature-parts", 7).output)["features"]
    assert sampled["parts_read"] == 7 and sampled["sampled"]
    assert run("inspect", shard_dir, "-q").output == ""


def test_inspect_catches_a_flipped_byte_and_a_truncated_shard(tmp_path):
    out = tmp_path / "bad"
    write_set(out)
    m = json.loads((out / "manifest.json").read_text())
    flipped, truncated = out / m["shards"][1]["file"], out / m["shards"][2]["file"]
    data = bytearray(flipped.read_bytes())
    data[len(data) // 2] ^= 0xFF
    flipped.write_bytes(bytes(data))
    truncated.write_bytes(truncated.read_bytes()[:5000])
    result = run("inspect", out)
    assert result.exit_code == 1
    assert f"{m['shards'][1]['file']}: sha256 mismatch" in result.output
    assert f"{m['shards'][2]['file']}: sha256 mismatch (5000 bytes" in result.output
    assert "sha256: 1 of 3 shards match" in result.output and "2 shapes, 12 parts" in result.output
    unverified = run("inspect", out, "--no-verify", "--json")
    assert unverified.exit_code == 1  # the truncated file is unreadable even without checksums
    assert m["shards"][2]["file"] in [p["file"] for p in json.loads(unverified.output)["problems"]]


def test_export_writes_a_mesh_per_part_the_merged_shape_and_a_png(shard_dir, tmp_path):
    out = tmp_path / "export"
    result = run("export", shard_dir, "s02", "-o", out)
    assert result.exit_code == 0, result.output
    files = sorted(os.listdir(out))
    meshes = [f for f in files if f.endswith(".obj")]
    assert len(meshes) == 6 + 1 and "s02.obj" in meshes and "s02.png" in files
    assert "s02_part02_leg.obj" in meshes and "s02_part00_back_single_surface.obj" in meshes
    rec = chair_record("s02", 2)
    v, f = meshio.load_mesh(out / "s02_part03_leg.obj")
    assert np.array_equal(f, T.faces)
    assert decode_errors(v[None], rec.vertices[3:4])[0] < 2e-3  # decode of the stored features
    colours = np.loadtxt(out / "s02_part03_leg.obj", usecols=(4, 5, 6), max_rows=3, comments=("f", "#"))
    assert np.allclose(colours, render.label_color(CHAIR.semantic_id(LEG)), atol=1e-6)
    merged, _ = meshio.load_mesh(out / "s02.obj")
    assert merged.shape == (6 * 5402, 3)
    index = json.loads((out / "s02.json").read_text())
    assert [p["label"] for p in index["parts"]] == rec.labels and index["decode_error_max"] < 2e-3
    from PIL import Image

    assert Image.open(out / "s02.png").size == (512, 512)
    for fmt in ("ply", "glb"):
        assert run("export", shard_dir, "s02", "-o", out, "--format", fmt, "--no-image", "-q").exit_code == 0
        import trimesh

        loaded = trimesh.load(out / f"s02.{fmt}", force="mesh", process=False)
        assert len(loaded.vertices) == 6 * 5402 and len(loaded.faces) == 6 * 10800
    bad = run("export", shard_dir, "nope", "-o", out)
    assert bad.exit_code == 1 and "shape nope: not in" in bad.output


def test_float16_features_halve_the_bytes_and_keep_the_decode_error_small(shard_dir, tmp_path):
    m16 = write_set(tmp_path / "f16", feature_dtype="float16")
    m32 = json.loads((shard_dir / "manifest.json").read_text())
    assert m16["feature_dtype"] == "float16"
    ds16, ds32 = shards.open_shards(tmp_path / "f16"), shards.open_shards(shard_dir)
    assert sum(s["bytes"] for s in m16["shards"]) < 0.85 * sum(s["bytes"] for s in m32["shards"])
    worst = 0.0
    for sid in ds16.ids:
        r16, r32 = ds16.get(sid), ds32.get(sid)
        assert r16.features.dtype == np.float32
        d16 = acap.decode(r16.features, center=r16.centers)
        d32 = acap.decode(r32.features, center=r32.centers)
        worst = max(worst, decode_errors(d16, d32).max())
    # float16 keeps 11 significant bits: about 1e-3 of the diagonal, the size of the
    # representation's own error on non-rigid parts and of a good registration
    assert 1e-5 < worst < 2.5e-3, worst


def _read_all(ds, ids):
    return [float(ds.get(sid).features.sum()) for sid in ids]


def test_reader_is_safe_in_forked_workers(shard_dir):
    ds = shards.open_shards(shard_dir)
    expected = _read_all(ds, ds.ids)  # the parent holds open handles before the fork
    with multiprocessing.get_context("fork").Pool(2) as pool:
        chunks = pool.starmap(_read_all, [(ds, ds.ids[::2]), (ds, ds.ids[1::2])])
    assert chunks[0] == expected[::2] and chunks[1] == expected[1::2]
    clone = pickle.loads(pickle.dumps(ds))  # what a spawned worker receives
    assert _read_all(clone, ds.ids) == expected


def test_reader_in_torch_dataloader_workers(shard_dir):
    torch = pytest.importorskip("torch")
    ds = shards.open_shards(shard_dir)
    ds.get("s00")
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, collate_fn=list)
    ids = [rec.shape_id for batch in loader for rec in batch]
    assert ids == ds.ids


def test_a_failed_write_keeps_the_previous_set(tmp_path, monkeypatch):
    out = tmp_path / "keep"
    before = write_set(out)
    files = {n: (out / n).read_bytes() for n in os.listdir(out)}
    calls = []

    def full_disk(path, records, header, totals=None):
        calls.append(path)
        if len(calls) == 2:
            with open(path, "wb") as fh:
                fh.write(b"partial")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        return real(path, records, header, totals)

    real = shards.write_shard
    monkeypatch.setattr(shards.writer, "write_shard", full_disk)
    w = shards.ShardWriter(out, category="Chair", semantics="Chair", template_sha256=T.sha256, stage_params={},
                           shapes_per_shard=1)  # fmt: skip
    w.add(chair_record("s00", 0))
    w.add(chair_record("s01", 1))
    with pytest.raises(InputError, match="No space left on device"):
        w.close({"s00": "train", "s01": "test"})
    assert {n: (out / n).read_bytes() for n in os.listdir(out)} == files  # untouched, no temporary files
    assert shards.open_shards(out).verify() == [] and before["shapes"] == 5
    after = w.close({"s00": "train", "s01": "test"})  # room again: the writer still has its records
    assert after["shapes"] == 2 and sorted(os.listdir(out)) == sorted([s["file"] for s in after["shards"]]
                                                                      + ["manifest.json"])  # fmt: skip
    assert shards.open_shards(out).verify() == []


def test_bad_records_and_folders_are_refused_with_the_reason(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(InputError, match="cannot create the shard folder"):
        shards.ShardWriter(blocker / "out", category="Chair", semantics="Chair", template_sha256=T.sha256,
                           stage_params={})  # fmt: skip
    w = shards.ShardWriter(tmp_path / "w", category="Chair", semantics="Chair", template_sha256=T.sha256,
                           stage_params={})  # fmt: skip
    good = chair_record("s00", 0)
    cases = [
        (dict(features=good.features[:, :100]), "features must have shape"),
        (dict(leaf_nodes=good.leaf_nodes[::-1]), "not the tree's leaves in DFS order"),
        (dict(labels=["chair/leg"] * 6), "differs from the tree's full label"),
        (dict(boxes=good.boxes[:3]), "the tree has 13 nodes but there are 3 boxes"),
        (dict(centers=np.full((6, 3), np.nan)), "centers hold NaN"),
        (dict(meta={"x": object()}), "JSON-serialisable"),
    ]
    for change, reason in cases:
        with pytest.raises(InputError, match=reason):
            w.add(shards.ShapeRecord(**{**good.__dict__, **change}))
    w.add(good)
    with pytest.raises(InputError, match="added twice"):
        w.add(good)
    with pytest.raises(InputError, match="split must be one of"):
        w.close({})


# -- DSG-Net data --------------------------------------------------------------------------


def dsgnet_shape(folder, shape_id, seed):
    """A shape in the authors' layout: node ids in a non-DFS order, one npz row per id,
    every part a similarity transform of the template (rotation, scale, translation)."""
    rng = np.random.default_rng(seed)
    ids = {"chair": 0, "chair_seat": 3, "seat_surface": 1, "seat_single_surface": 5, "chair_base": 2,
           "regular_leg_base": 6, "leg0": 4, "leg1": 7}  # fmt: skip
    rows = len(ids)
    logr, S, parts_v = np.zeros((rows, 5402, 3)), np.zeros((rows, 5402, 6)), np.zeros((rows, 5402, 3))
    box = rng.normal(size=(rows, 12))
    for name in ("seat_single_surface", "leg0", "leg1"):
        axis = rng.normal(size=3)
        angle = rng.uniform(0.1, 1.0)
        R = rotations.exp_so3(axis / np.linalg.norm(axis) * angle)
        scale = rng.uniform(0.3, 1.5)
        v = scale * T.vertices @ R.T + rng.normal(size=3)
        f = acap.encode(v, T, encoding="reference")
        r = ids[name]
        logr[r], S[r], parts_v[r] = f[:, :3], f[:, 3:], v
    node = lambda name, label, children=None: {"id": ids[name], "label": label,
                                               **({"children": children} if children else {})}  # fmt: skip
    tree = node("chair", "chair", [
        node("chair_seat", "chair_seat", [node("seat_surface", "seat_surface",
                                               [node("seat_single_surface", "seat_single_surface")])]),
        node("chair_base", "chair_base", [node("regular_leg_base", "regular_leg_base",
                                               [node("leg0", "leg"), node("leg1", "leg")])]),
    ])  # fmt: skip
    (folder / f"{shape_id}.json").write_text(json.dumps(tree))
    np.savez(folder / f"{shape_id}.npz", LOGR=logr, S=S, partsV=parts_v, box=box)
    return {"LOGR": logr, "S": S, "partsV": parts_v, "box": box, "leaf_rows": [5, 4, 7], "dfs_rows": [0, 3, 1, 5, 2,
            6, 4, 7]}  # fmt: skip


def test_import_dsgnet_round_trip(tmp_path):
    src = tmp_path / "dsgnet"
    src.mkdir()
    shapes = {sid: dsgnet_shape(src, sid, k) for k, sid in enumerate(["1001", "1002", "1003"])}
    out = tmp_path / "shards"
    result = run("import-dsgnet", src, "--out", out)
    assert result.exit_code == 0, result.output
    assert "3 shapes, 9 parts in 1 shards" in result.output
    ds = shards.open_shards(out, expect_template_sha256=T.sha256)
    assert ds.ids == ["1001", "1002", "1003"]
    assert ds.manifest["split"] == {sid: hash_split(sid) for sid in ds.ids}
    for sid, data in shapes.items():
        rec = ds.get(sid)
        rows = data["leaf_rows"]
        assert rec.leaf_nodes.tolist() == [3, 6, 7]
        assert rec.labels == ["chair/chair_seat/seat_surface/seat_single_surface", LEG, LEG]
        assert rec.semantic_ids.tolist() == [50, 29, 29]
        want = np.concatenate([data["LOGR"][rows], data["S"][rows]], axis=2)
        assert np.array_equal(rec.features, want.astype(np.float32))
        assert np.array_equal(rec.boxes, data["box"][data["dfs_rows"]])
        assert rec.tree["children"][0]["box"] == data["box"][3].tolist()
        assert np.allclose(rec.vertices, data["partsV"][rows], atol=1e-6)
        decoded = acap.decode(rec.features.astype(np.float64), center=np.zeros(3))
        moved = decoded - decoded.mean(axis=1, keepdims=True)
        target = data["partsV"][rows] - data["partsV"][rows].mean(axis=1, keepdims=True)
        assert np.abs(moved - target).max() < 1e-5  # exact up to float32 storage for similarities
        assert max(r["decode_error"] for r in rec.registration) < 1e-8
        assert rec.meta["node_ids"] == data["dfs_rows"]
    assert run("inspect", out, "-q").exit_code == 0
    assert run("export", out, "1002", "-o", tmp_path / "e", "-q", "--no-image").exit_code == 0


def test_import_dsgnet_skips_bad_shapes_and_names_them(tmp_path):
    src = tmp_path / "dsgnet"
    src.mkdir()
    dsgnet_shape(src, "good", 0)
    dsgnet_shape(src, "nonpz", 1)
    os.remove(src / "nonpz.npz")
    dsgnet_shape(src, "wing", 2)
    tree = json.loads((src / "wing.json").read_text())
    tree["children"][0]["label"] = "chair_wing"
    (src / "wing.json").write_text(json.dumps(tree))
    result = run("import-dsgnet", src, "--out", tmp_path / "out", "--split", "train")
    assert result.exit_code == 1
    assert "skipped nonpz:" in result.output and "nonpz.npz: no such file" in result.output
    assert "skipped wing:" in result.output and "not in the Chair semantics" in result.output
    ds = shards.open_shards(tmp_path / "out")
    assert ds.ids == ["good"] and ds.split("train") == ["good"]
    empty = run("import-dsgnet", tmp_path / "nothing", "--out", tmp_path / "o2")
    assert empty.exit_code == 1 and "no such folder" in empty.output


def test_shards_are_cut_by_bytes_as_well_as_by_shapes(tmp_path):
    ids = ["a", "b", "c", "d", "e"]
    assert shards.cut_shards(ids, [1, 1, 1, 1, 1], 2) == [["a", "b"], ["c", "d"], ["e"]]
    assert shards.cut_shards(ids, [3, 1, 1, 5, 1], 9, max_bytes=4) == [["a", "b"], ["c"], ["d"], ["e"]]
    assert shards.cut_shards([], [], 3, 4) == []
    # each record of chair_record holds 3 to 5 parts; one part's arrays are 259,296 bytes
    assert shards.part_nbytes() == 5402 * 48 and shards.part_nbytes("float16") == 5402 * 30
    manifest = write_set(tmp_path / "bytes", shapes_per_shard=256, shard_bytes=8 * shards.part_nbytes())
    sizes = [s["parts"] for s in manifest["shards"]]
    assert all(parts <= 8 or s["shapes"] == 1 for parts, s in zip(sizes, manifest["shards"]))
    assert sum(s["shapes"] for s in manifest["shards"]) == 5 and len(sizes) > 1
    ds = shards.open_shards(tmp_path / "bytes")
    assert ds.verify() == [] and sorted(ds.ids) == sorted(IDS)
    with pytest.raises(InputError, match="shard_bytes: must be positive"):
        write_set(tmp_path / "bad", shard_bytes=0)


def test_write_errors_cross_process_boundaries():
    import pickle

    error = pickle.loads(pickle.dumps(shards.WriteError("out/x.npz", "cannot write (No space left on device)")))
    assert isinstance(error, InputError) and str(error) == "out/x.npz: cannot write (No space left on device)"
