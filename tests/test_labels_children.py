"""Label sets of one's own (``acapkit semantics``, ``--semantics``) and wider families
(``--max-children``): from the hierarchy files to the shards, the model and back."""

import json
import os
import shutil

import pytest
from click.testing import CliRunner
from partnet_shapes import leaf
from test_preprocess import template_chair

from acapkit import shards
from acapkit.cli import main
from acapkit.errors import InputError
from acapkit.parts.semantics import (
    format_semantics,
    load_semantics,
    parse_semantics,
    read_semantics,
    semantics_from_trees,
)
from conftest import fixture_path
from pipelines.cli import preprocess_command

SAMPLES = "/work/shared/partnet-samples"
PARTNET = fixture_path("partnet")
LEGS = 12


def run(*args, command=main):
    return CliRunner().invoke(command, [str(a) for a in args], catch_exceptions=False)


def hierarchy(folder):
    with open(os.path.join(folder, "result_after_merging.json")) as fh:
        return json.load(fh)[0]


def wide_chair(folder, bend=0.0):
    """A template-topology chair (no registration) whose leg base has 12 legs, one of them
    a ``caster``, a label outside the Chair set."""
    tree = template_chair(folder, bend)[0]
    for node in _walk(tree):  # a seat of one template mesh: nothing to register
        if node.get("objs") == ["new-6", "new-7"]:
            node["objs"] = ["new-6"]
    base = tree["children"][2]["children"][0]
    legs = base["children"]
    base["children"] = [leaf(40 + k, "leg", legs[k % len(legs)]["objs"]) for k in range(LEGS - 1)]
    base["children"].append(leaf(60, "caster", legs[0]["objs"]))
    with open(os.path.join(folder, "result_after_merging.json"), "w") as fh:
        json.dump([tree], fh)
    return folder


def _walk(node):
    yield node
    for child in node.get("children", []):
        yield from _walk(child)


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """Four wide chairs, and the label set ``acapkit semantics`` builds from them."""
    root = tmp_path_factory.mktemp("wide")
    for k in range(4):
        wide_chair(str(root / "shapes" / f"chair_{k}"), bend=0.1 * k)
    labels = root / "labels.txt"
    result = run("semantics", root / "shapes", "-o", labels)
    assert result.exit_code == 0, result.output
    return root / "shapes", labels


# -- acapkit semantics ------------------------------------------------------------------


def test_semantics_of_the_fixtures_round_trip(tmp_path):
    out = tmp_path / "sets"
    result = run("semantics", *(os.path.join(PARTNET, name) for name in ("v0", "mobility", "bad", "mixed")),
                 "-o", f"{out}/")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert sorted(os.listdir(out)) == ["Chair.txt", "StorageFurniture.txt", "Table.txt"]
    for name in os.listdir(out):
        text = (out / name).read_text()
        semantics = parse_semantics(text, name[:-4])
        assert format_semantics(semantics) == text
        assert read_semantics(out / name).category == name[:-4]  # the category of its root
        assert sorted(semantics.ids.values()) == list(range(1, len(semantics) + 1))
        assert semantics.ids[semantics.root] == 1
        for label in semantics.ids:  # leaf exactly when no label lies below it
            below = any(other.startswith(label + "/") for other in semantics.ids)
            assert semantics.is_leaf(label) == (not below)


def test_ids_do_not_depend_on_the_order_of_the_shapes():
    chair = hierarchy(os.path.join(PARTNET, "v0", "1001"))
    other = hierarchy(os.path.join(PARTNET, "bad", "3001"))
    a, b = semantics_from_trees([chair, other]), semantics_from_trees([other, chair])
    assert a == b and a.category == "Chair"
    ordered = sorted(a.ids, key=a.ids.get)
    assert ordered == sorted(ordered, key=lambda label: label.split("/"))  # depth-first, siblings sorted


def test_several_categories_are_refused_in_one_line(tmp_path):
    result = run("semantics", os.path.join(PARTNET, "mixed"), "-o", tmp_path / "labels.txt")
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"Error: {tmp_path / 'labels.txt'}: the shapes have 3 roots (chair 1, storage_furniture 1, table 1): a "
        "semantics file holds one category; give a folder as --out for one file per category"
    ]
    assert not (tmp_path / "labels.txt").exists()
    with pytest.raises(InputError, match="shapes of 2 roots \\(chair, table\\)"):
        semantics_from_trees([{"name": "chair"}, {"name": "table"}])
    assert "one file per category" in run("semantics", "--help").output


def test_a_label_a_file_cannot_hold_is_refused():
    with pytest.raises(InputError, match="'back rest' under chair cannot be written"):
        semantics_from_trees([{"name": "chair", "children": [{"name": "back rest"}]}])


# -- tree validate / show ---------------------------------------------------------------


def test_validate_says_which_option_admits_the_rejected(wide):
    shapes, labels = wide
    result = run("tree", "validate", shapes / "chair_0")
    assert result.exit_code == 1
    admit = f"too_many_children  1 shape (up to {LEGS} children: --max-children {LEGS} would admit them)"
    assert admit in result.stderr
    assert (f"unknown_label      1 shape (labels outside Chair: acapkit semantics {shapes / 'chair_0'} -o labels.txt, "
            "then --semantics labels.txt)") in result.stderr  # fmt: skip
    ok = run("tree", "validate", "--semantics", labels, "--max-children", LEGS, shapes / "chair_0")
    assert ok.exit_code == 0 and "1 accepted, 0 rejected" in ok.stderr
    shown = run("tree", "show", "--no-relations", "--semantics", labels, shapes / "chair_0")
    assert shown.exit_code == 0 and "caster (id 60, semantic id" in shown.stdout
    assert f"--max-children {LEGS} would admit it" in shown.stderr
    assert "warning" not in run("tree", "show", "--no-relations", "--max-children", LEGS, shapes / "chair_0").stderr


# -- preprocess -> shards -> train -> load_run -------------------------------------------


@pytest.fixture(scope="module")
def wide_shards(wide, tmp_path_factory):
    shapes, labels = wide
    out = tmp_path_factory.mktemp("wide_shards") / "shards"
    result = run(shapes, "--out", out, "--workers", 1, "--semantics", labels, "--max-children", 16,
                 "--acap-encoding", "reference", command=preprocess_command)  # fmt: skip
    assert result.exit_code == 0, result.output
    return out


def test_preprocess_records_the_label_set_and_max_children(wide, wide_shards):
    _, labels = wide
    manifest = json.loads((wide_shards / "manifest.json").read_text())
    assert manifest["label_set"] == labels.read_text() and manifest["max_children"] == 16
    assert manifest["category"] == "Chair" and manifest["semantics"] == "Chair (custom)"
    ds = shards.open_shards(wide_shards)
    assert ds.label_set == read_semantics(labels) and ds.max_children == 16 and len(ds) == 4
    rec = ds.get("chair_0", features=False, vertices=False)
    caster = rec.labels.index("chair/chair_base/regular_leg_base/caster")
    assert rec.semantic_ids[caster] == ds.label_set.ids["chair/chair_base/regular_leg_base/caster"]


def test_preprocess_without_the_options_says_what_would_admit_them(wide, tmp_path):
    shapes, _ = wide
    result = run(shapes, "--out", tmp_path / "out", "--workers", 1, "--acap-encoding", "reference",
                 command=preprocess_command)  # fmt: skip
    assert result.exit_code == 1  # no shape accepted
    assert f"4 shapes (up to {LEGS} children: --max-children {LEGS} would admit them)" in result.output
    assert f"4 shapes (labels outside Chair: acapkit semantics {shapes} -o labels.txt" in result.output


def test_older_sets_read_as_the_shipped_set_and_ten_children(wide_shards, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(wide_shards, old)
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["label_set"], manifest["max_children"]
    manifest["semantics"] = "Chair"
    (old / "manifest.json").write_text(json.dumps(manifest))
    ds = shards.open_shards(old)
    assert ds.label_set is load_semantics("Chair") and ds.max_children == 10
    manifest["max_children"] = 0
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="max_children must be a positive integer"):
        shards.open_shards(old)


def test_train_sizes_the_model_from_the_shards_and_load_run_reads_it_back(wide, wide_shards, tmp_path):
    from dsgnet.cli import main as dsgnet_main
    from dsgnet.cli.train import _child_slots
    from dsgnet.data import TreeDataset
    from dsgnet.model import Config
    from dsgnet.runs import load_run
    from dsgnet.train.trainer import Options, Run

    _, labels = wide
    out = tmp_path / "run"
    refused = run("train", wide_shards, "--out", out, "--max-children", 8, command=dsgnet_main)
    assert refused.exit_code == 2 and "--max-children 8 is below the 16 children" in refused.output
    assert _child_slots(str(wide_shards), None) == 16 and _child_slots(str(wide_shards), 20) == 20
    # what `dsgnet train --steps 2` runs, with a narrow network (the CLI's is 50x the work)
    config = Config(feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(8, 4),
                    max_children=_child_slots(str(wide_shards), None))  # fmt: skip
    options = Options(steps=2, batch_size=2, eval_every=0, checkpoint_every=2, vertex_parts=4, cycle_after=1,
                      split=None, deterministic=True, retain_freed_memory=True)  # fmt: skip
    Run(str(wide_shards), out, options, config, log=lambda *_: None).train()
    loaded = load_run(out)
    assert loaded.model.config.max_children == 16
    assert loaded.vocab.labels == sorted(read_semantics(labels).ids, key=read_semantics(labels).ids.get)
    assert loaded.vocab.labels == TreeDataset(wide_shards, split=None).vocab.labels
    z_s, z_g = loaded.encode(["chair_0"])
    assert z_s.shape == (1, loaded.model.config.latent)
    wider = tmp_path / "wider"
    shutil.copytree(wide_shards, wider)
    manifest = json.loads((wider / "manifest.json").read_text())
    (wider / "manifest.json").write_text(json.dumps({**manifest, "max_children": 20}))
    with pytest.raises(InputError, match="has 16 child slots, but the shards .* allow 20 children"):
        load_run(out, shards=str(wider))


def test_a_shipped_label_set_is_its_category():
    from pipelines.stages import Params

    assert Params(semantics=load_semantics("Table")) == Params(category="Table")
    assert Params(semantics=load_semantics("Table")).to_json() == Params(category="Table").to_json()
    assert "semantics" not in Params().to_json()  # the keys, and so the caches, of earlier runs
    own = parse_semantics("1 table subcomponents\n2 table/top leaf\n", "Table")
    assert Params(semantics=own).category == "Table"
    assert Params(semantics=own).to_json()["semantics"] == "1 table subcomponents\n2 table/top leaf\n"
    with pytest.raises(ValueError, match="differs from the label set's"):
        Params(category="Chair", semantics=own)


@pytest.mark.skipif(not os.path.isdir(SAMPLES), reason="the real PartNet samples are not here")
def test_real_samples_are_all_admitted_with_their_own_label_sets(tmp_path):
    ids = sorted(n for n in os.listdir(SAMPLES) if n.isdigit())
    assert len(run("tree", "validate", "-q", *(os.path.join(SAMPLES, i) for i in ids)).stdout.splitlines()) > 1
    made = run("semantics", SAMPLES, "-o", f"{tmp_path}/sets/")
    assert made.exit_code == 0, made.output
    assert sorted(os.listdir(tmp_path / "sets")) == ["StorageFurniture.txt", "Table.txt"]
    result = run("tree", "validate", "--semantics", tmp_path / "sets", "--max-children", 32,
                 *(os.path.join(SAMPLES, i) for i in ids))  # fmt: skip
    assert result.exit_code == 0, result.output
    assert f"{len(ids)} shapes: {len(ids)} accepted, 0 rejected" in result.stderr


def test_a_library_run_sizes_its_slots_from_the_shards(wide_shards, tmp_path):
    from dsgnet.model import Config
    from dsgnet.train.trainer import Options, Run

    options = Options(steps=1, batch_size=2, eval_every=0, vertex_parts=4, split=None)
    run = Run(str(wide_shards), tmp_path / "default", options, log=lambda *_: None)  # config=None
    assert run.config.max_children == 16
    run.close()
    with pytest.raises(InputError, match="allow 16 children a parent; the config has 8 child slots"):
        Run(str(wide_shards), tmp_path / "narrow", options, Config(max_children=8), log=lambda *_: None)
