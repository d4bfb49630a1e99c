"""The applications, post-processing and evaluate on a tiny run (2 steps: junk shapes, real files)."""

import json
import os
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from acapkit import metrics
from acapkit.geometry.template import get_template
from acapkit.parts.tree import read_structurenet
from acapkit.parts.tree_distance import tree_score
from dsgnet import apps
from dsgnet import evaluate as ev
from dsgnet.apps.postprocess import postprocess
from dsgnet.cli import main
from dsgnet.runs import load_run

TINY = ["--max-parts", "4", "--max-depth", "1", "--threads", "2"]  # junk trees stay small


@pytest.fixture(scope="module")
def ids(tiny_run):
    return load_run(tiny_run).shards.ids


def invoke(*args):
    result = CliRunner().invoke(main, [str(a) for a in args])
    return result


def check_outputs(out, command):
    """Every shape folder of a summary holds its parts, the GLB and (decoded) the tree."""
    import trimesh
    from PIL import Image

    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["command"] == command
    with Image.open(os.path.join(out, f"{command}.png")) as im:
        assert im.size[0] >= 256 and im.size[1] >= 256
    V = get_template().n_vertices
    for shape in summary["shapes"]:
        folder = os.path.join(out, shape["name"])
        for f in shape["files"]:
            assert os.path.getsize(os.path.join(out, f)) > 0, f
        parts = [f for f in os.listdir(folder) if f.startswith("part")]
        assert len(parts) == shape["parts"]
        if shape["parts"]:
            mesh = trimesh.load(os.path.join(folder, "shape.glb"), force="mesh", process=False)
            assert len(mesh.vertices) == shape["parts"] * V
        if shape["kind"] == "decoded":
            tree = read_structurenet(os.path.join(folder, "tree.json"))
            assert len(tree.leaves()) == shape["parts"]
    return summary


def test_every_application_writes_meshes_trees_and_a_picture(tiny_run, ids, tmp_path):
    a, b = ids[0], ids[-1]
    commands = {
        "reconstruct": ["reconstruct", tiny_run, a],
        "generate": ["generate", tiny_run, "--n", "2", "--format", "obj"],
        "interpolate": ["interpolate", tiny_run, a, b, "--mode", "structure", "--steps", "2"],
        "grid": ["grid", tiny_run, a, b, "--size", "2"],
        "mix": ["mix", tiny_run, "--structure", a, "--geometry", b],
        "explore": ["explore", tiny_run, a, "--fix", "geometry", "--n", "1"],
    }
    counts = {"reconstruct": 2, "generate": 2, "interpolate": 4, "grid": 4, "mix": 4, "explore": 3}
    for command, args in commands.items():
        out = tmp_path / command
        result = invoke(*args, "-o", out, *TINY)
        assert result.exit_code == 0, result.output
        assert f"-> {out}" in result.output
        summary = check_outputs(str(out), command)
        assert len(summary["shapes"]) == counts[command], command
    names = [s["name"] for s in json.load(open(tmp_path / "grid" / "summary.json"))["shapes"]]
    assert names == ["r0_c0", "r0_c1", "r1_c0", "r1_c1"]
    kinds = [s["kind"] for s in json.load(open(tmp_path / "mix" / "summary.json"))["shapes"]]
    assert kinds == ["input", "input", "decoded", "truth"]  # SynChair: the ground truth is drawn too
    assert any(f.endswith(".obj") for f in os.listdir(tmp_path / "generate" / "sample_000"))


def test_codes_of_interpolations_and_grids(tiny_run, ids):
    run = load_run(tiny_run)
    a, b = ids[0], ids[-1]
    z_s, z_g = run.encode([a, b])
    plan = apps.plan_interpolate(run, a, b, "geometry", steps=3)
    decoded = [it for it in plan.items if it.kind == "decoded"]
    assert torch.equal(decoded[0].z_g, z_g[0]) and torch.allclose(decoded[-1].z_g, z_g[1])
    assert all(torch.equal(it.z_s, z_s[0]) for it in decoded)  # geometry mode keeps A's structure
    grid = apps.plan_grid(run, a, b, size=3).items
    assert torch.equal(grid[0].z_s, z_s[0]) and torch.equal(grid[0].z_g, z_g[0])  # A top left
    assert torch.allclose(grid[-1].z_s, z_s[1]) and torch.allclose(grid[-1].z_g, z_g[1])  # B bottom right
    assert torch.equal(grid[1].z_s, grid[0].z_s) and torch.equal(grid[3].z_g, grid[0].z_g)  # rows: structure


def test_bad_inputs_fail_with_one_line(tiny_run, tmp_path):
    cases = [
        (["reconstruct", tiny_run, "no_such_shape"], "shape no_such_shape: not in the run's shards"),
        (["generate", tmp_path / "missing", "--n", "1"], "no such run folder"),
        (["mix", tiny_run, "--structure", "nope", "--geometry", "nope"], "not in the run's shards"),
        (["evaluate", tmp_path / "missing", "-b", "generation"], "no such run folder"),
    ]
    broken = tmp_path / "broken"
    broken.mkdir()
    shutil.copy(os.path.join(tiny_run, "config.json"), broken / "config.json")
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")
    cases.append((["generate", broken, "--n", "1"], "unreadable checkpoint"))
    empty = tmp_path / "empty"
    empty.mkdir()
    cases.append((["generate", empty, "--n", "1"], "not a run folder"))
    for args, message in cases:
        result = invoke(*args, "-o", tmp_path / "out") if args[0] != "evaluate" else invoke(*args)
        assert result.exit_code == 1, result.output
        assert message in result.output
        assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1


def _box(size, center):
    return get_template().vertices * np.asarray(size) / 0.5 + np.asarray(center)


def test_postprocess_closes_a_gap_and_restores_a_symmetry():
    seat = _box((0.5, 0.05, 0.5), (0.0, 0.45, 0.0))  # bottom at y = 0.425
    left = _box((0.04, 0.4, 0.04), (0.2, 0.15, 0.0))  # top at 0.35: a 7.5 cm gap
    right = _box((0.04, 0.4, 0.04), (-0.2, 0.2, 0.0))  # top at 0.40: 2.5 cm, and not the mirror of left
    leaves = [{"label": 1, "box": np.zeros(12), "children": [], "edges": [], "part": k} for k in range(3)]
    root = {"label": 0, "box": np.zeros(12), "children": leaves, "edges": [(0, 1, 0), (0, 2, 0), (1, 2, 3)],
            "part": None}  # fmt: skip
    r = postprocess(np.stack([seat, left, right]), get_template().faces, root)
    np.testing.assert_allclose(r.gaps_before, [0.075, 0.025], atol=5e-3)  # sampled surfaces
    assert r.gaps_after.max() < 0.2 * r.gaps_before.max()
    assert r.symmetry_before[0] == pytest.approx(0.05, abs=1e-6) and r.symmetry_after[0] < 0.01
    assert np.abs(r.offsets[:, [0, 2]]).max() < 5e-3  # the legs moved up, not sideways
    assert r.loss_after < r.loss_before
    assert np.allclose(r.vertices - np.stack([seat, left, right]), r.offsets[:, None])


def test_postprocess_flag_reports_gaps(tiny_run, ids, tmp_path):
    result = invoke("reconstruct", tiny_run, ids[1], "-o", tmp_path, "--postprocess", *TINY)
    assert result.exit_code == 0, result.output
    assert "gap before" in result.output
    shape = json.load(open(tmp_path / "summary.json"))["shapes"][1]
    pp = shape["postprocess"]
    assert pp["loss_after"] <= pp["loss_before"]
    if pp["adjacent_pairs"]:
        assert pp["gap_after"]["mean"] <= pp["gap_before"]["mean"] + 1e-9


def test_evaluate_agrees_with_direct_metric_calls(tiny_run, ids, tmp_path):
    out = tmp_path / "rec.json"
    result = invoke("evaluate", tiny_run, tiny_run, "-b", "reconstruction", "--split", "all", "--n", "1",
                    "--points", "128", *TINY[:4], "-o", out)  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "CD x1e-3" in result.output and "128 points" in result.output
    assert "sampling floor" in result.output and "CD/floor" in result.output
    data = json.load(open(out))
    assert data["points"] == 128 and len(data["rows"]) == 2  # one row per run
    row = data["rows"][0]["shapes"][0]
    (sid,) = ev.draw_ids(ids, 1, seed=0)
    assert row["shape_id"] == sid
    run = load_run(tiny_run)
    z_s, z_g = run.encode([sid])
    geom = apps.decoded_geometry(run, run.decode(z_s, z_g, 4, 1)[0])
    pred, truth = ev.shape_points(geom, 128, seed=0), ev.stored_points(run, sid, 128, seed=0)
    assert row["cd"] == pytest.approx(metrics.chamfer(pred, truth), rel=1e-12)
    assert row["emd"] == pytest.approx(metrics.emd(pred, truth), rel=1e-12)
    assert row["his"] == tree_score(run.shards.get(sid, features=False).tree, geom.tree)
    figures = data["rows"][0]["figures"]
    assert figures["cd"] == pytest.approx(row["cd"])
    floor = data["baselines"]["sampling_floor"]
    assert floor["cd"] == pytest.approx(metrics.chamfer(ev.stored_points(run, sid, 128, seed=ev.RESAMPLE), truth))
    assert figures["cd_over_floor"] == pytest.approx(figures["cd"] / floor["cd"])
    assert set(data["baselines"]) == {"sampling_floor", "stored_features", "representation"}  # SynChair: all three
    assert "baselines" not in data["rows"][1]  # the same shards: the top-level baselines are its own

    gen = tmp_path / "gen.json"
    result = invoke("evaluate", tiny_run, "-b", "generation", "--split", "all", "--n", "3", "--points", "128",
                    *TINY[:4], "-o", gen)  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.load(open(gen))
    figures = data["rows"][0]["figures"]
    assert figures["generated"] == 3 and figures["references"] == len(ids)
    assert figures["coverage_cd"] > 0 and 0 <= figures["coverage_fraction"] <= 1
    halves = data["baselines"]["test_halves"]
    assert halves["generated"] + halves["references"] == len(ids) and halves["coverage_cd"] > 0


def test_mix_truth_is_the_generator_s_shape_with_a_s_structure_and_b_s_geometry(tiny_run, tmp_path):
    """The truth is rebuilt here from the shards' generator ids and acapkit.datasets.synchair, not read
    from the output under test: with A and B swapped anywhere in evaluate_mix this fails."""
    from acapkit.datasets import synchair

    mix = tmp_path / "mix.json"
    result = invoke("evaluate", tiny_run, "-b", "synchair-mix", "--split", "all", "--pairs", "2", "--points", "128",
                    *TINY[:4], "--no-emd", "-o", mix)  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "copy A (structure source)" in result.output
    data = json.load(open(mix))
    run = load_run(tiny_run)
    for k, pair in enumerate(data["rows"][0]["shapes"]):
        a, b = pair["structure_of"], pair["geometry_of"]
        meta_a, meta_b = (run.shards.get(x, features=False, vertices=False).meta for x in (a, b))
        assert meta_a["structure"] != meta_b["structure"] and meta_a["geometry"] != meta_b["geometry"]
        meshes = synchair.shape_meshes(meta_a["structure"], meta_b["geometry"], seed=0)
        truth = metrics.sample_shape([(m[2], m[3]) for m in meshes], 128, seed=k)
        za, _ = run.encode([a])
        _, zb = run.encode([b])
        geom = apps.decoded_geometry(run, run.decode(za, zb, 4, 1)[0])
        expected = metrics.chamfer(ev.shape_points(geom, 128, seed=k), truth)
        assert pair["cd"] == pytest.approx(expected, rel=1e-6) and pair["emd"] is None  # batched vs single encode
        assert pair["his"] == tree_score(run.shards.get(a, features=False).tree, geom.tree)
    baselines = data["baselines"]
    assert set(baselines) == {"sampling_floor", "copy_structure_source", "copy_geometry_source"}
    assert all(baselines[name]["count"] == 2 and baselines[name]["emd"] is None for name in baselines)
    figures = data["rows"][0]["figures"]
    assert figures["cd_over_floor"] == pytest.approx(figures["cd"] / baselines["sampling_floor"]["cd"])


def _registered(shards, sid):
    rec = shards.get(sid, features=False)
    return apps.ShapeGeometry(rec.vertices.astype(np.float64), list(rec.labels), np.asarray(rec.semantic_ids), rec.tree)


def test_mix_baselines_order_when_a_and_b_differ(synchair_shards):
    """No model: the sampling floor is below both copies; copying A has A's tree (HIS 0), copying B not."""
    from acapkit.datasets import synchair
    from acapkit.shards import open_shards

    shards = open_shards(synchair_shards)
    meta = {sid: shards.get(sid, features=False, vertices=False).meta for sid in shards.ids}
    a, b = next(
        (a, b)
        for a in meta
        for b in meta
        if meta[a]["structure"] != meta[b]["structure"] and meta[a]["geometry"] != meta[b]["geometry"]
    )
    meshes = synchair.shape_meshes(meta[a]["structure"], meta[b]["geometry"], seed=0)
    truth = apps.ShapeGeometry(np.stack([m[2] for m in meshes]), [m[0] for m in meshes], np.zeros(len(meshes)))
    A, B = _registered(shards, a), _registered(shards, b)
    out = ev.mix_baselines([truth], [A], [B], points=512, with_emd=True)
    floor, copy_a, copy_b = out["sampling_floor"], out["copy_structure_source"], out["copy_geometry_source"]
    assert 0 < floor["cd"] < copy_a["cd"] and floor["cd"] < copy_b["cd"]
    assert 0 < floor["emd"] < copy_a["emd"] and floor["emd"] < copy_b["emd"]
    assert floor["his"] == 0 and copy_a["his"] == 0 and copy_b["his"] > 0
    assert truth.tree is None  # the baselines left their inputs alone
    # the truth returned as its own prediction, on the same seeds: zero, below the floor
    assert ev.copy_baseline([truth], [truth], 512, [A.tree], with_emd=False)["cd"] == 0.0


def test_draws_are_seeded_and_spread_over_the_stored_order():
    ids = [f"s{k:03d}" for k in range(100)]
    first = ev.draw_ids(ids, 10, seed=0)
    assert first == ev.draw_ids(ids, 10, seed=0) and first != ev.draw_ids(ids, 10, seed=1)
    assert first == sorted(first) and len(set(first)) == 10 and first != ids[:10]
    assert max(first) > "s050"  # not the first structures only
    assert ev.draw_ids(ids, None) == ids and ev.draw_ids(ids, 200) == ids


def test_generation_floor_splits_the_references_in_seeded_halves(rng):
    clouds = [rng.normal(size=(64, 3)) + k for k in range(6)]
    trees = [{"label": "chair", "children": []} for _ in clouds]
    out = ev.generation_floor(clouds, trees, seed=3, workers=1)
    assert out == ev.generation_floor(clouds, trees, seed=3, workers=1)
    assert out["generated"] == 3 and out["references"] == 3 and out["coverage_his"] == 0
    assert ev.generation_floor(clouds[:1], trees[:1]) is None
