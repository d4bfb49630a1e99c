"""Issue 15: a damaged shard or manifest is found wherever shards are read, and named."""

import json
import os
import pickle
import shutil

import h5py
import numpy as np
import pytest
from test_reliability_cli import error_line, invoke
from test_shards import write_set

from acapkit import shards
from acapkit.errors import InputError


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean")
    write_set(out)
    return out


@pytest.fixture
def damaged(clean, tmp_path):
    """A copy of the set with one byte of shard 0's features changed (HDF5 still reads it)."""
    out = tmp_path / "damaged"
    shutil.copytree(clean, out)
    path = out / json.loads((out / "manifest.json").read_text())["shards"][0]["file"]
    with h5py.File(path, "r") as f:
        offset = f["features"].id.get_chunk_info(1).byte_offset + 4 * 1000 + 3  # a float's exponent byte
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x40
    path.write_bytes(bytes(data))
    return out, path


def test_a_changed_byte_is_found_when_the_shard_is_read(clean, damaged):
    out, path = damaged
    sid = json.loads((out / "manifest.json").read_text())["shards"][0]["shape_ids"][0]
    unchecked = shards.open_shards(out, verify=False).get(sid).features
    assert not np.array_equal(unchecked, shards.open_shards(clean).get(sid).features)  # read silently before
    ds = shards.open_shards(out)
    with pytest.raises(InputError, match="damaged: sha256 mismatch, not the file manifest.json lists") as info:
        ds.get(sid)
    assert info.value.source == str(path)
    other = json.loads((out / "manifest.json").read_text())["shards"][1]["shape_ids"][0]
    assert ds.get(other).shape_id == other  # the other shards stay readable


def test_a_truncated_shard_is_named(clean, tmp_path):
    out = tmp_path / "cut"
    shutil.copytree(clean, out)
    entry = json.loads((out / "manifest.json").read_text())["shards"][2]
    path = out / entry["file"]
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(InputError, match=rf"damaged: sha256 mismatch \(1000 bytes, manifest says {entry['bytes']}\)"):
        shards.open_shards(out).get(entry["shape_ids"][0])


def test_a_shard_is_hashed_once_per_set_and_workers_inherit_it(clean, monkeypatch):
    calls = []
    real = shards.sha256_file
    monkeypatch.setattr(shards.verify, "sha256_file", lambda path: calls.append(path) or real(path))
    ds = shards.open_shards(clean)
    for sid in ds.ids:
        ds.get(sid)
    assert len(calls) == len(ds.manifest["shards"])
    again = pickle.loads(pickle.dumps(ds))  # a spawned DataLoader worker
    again.get(ds.ids[0])
    assert len(calls) == len(ds.manifest["shards"])


def test_export_of_a_damaged_shard_fails_with_its_name(damaged, tmp_path):
    from acapkit.cli import main

    out, path = damaged
    sid = json.loads((out / "manifest.json").read_text())["shards"][0]["shape_ids"][0]
    line = error_line(invoke(main, "export", out, sid, "-o", tmp_path / "export", "--no-image", "-q"))
    assert line.startswith(f"Error: {path}: damaged")


def test_dsgnet_train_on_a_damaged_shard_fails_before_training(damaged, tmp_path):
    pytest.importorskip("torch")
    from dsgnet.cli import main

    out, path = damaged
    run = tmp_path / "run"
    line = error_line(invoke(main, "train", out, "--out", run, "--steps", "1", "--batch-size", "1", "-q"))
    assert line.startswith(f"Error: {path}: damaged")


def _edit_manifest(clean, tmp_path, edit):
    out = tmp_path / "edited"
    shutil.copytree(clean, out)
    manifest = json.loads((out / "manifest.json").read_text())
    edit(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


@pytest.mark.parametrize(
    "edit, reason",
    [
        (lambda m: m["shards"][0].update(file="../elsewhere.h5"), "file '../elsewhere.h5' is not a shard file name"),
        (lambda m: m["shards"][0].update(file="/etc/passwd"), "is not a shard file name in the shard folder"),
        (lambda m: m["shards"][0].update(bytes="many"), "bytes must be a count, got 'many'"),
        (lambda m: m["shards"][0].update(shape_ids=7), "shape_ids must be 2 strings"),
        (lambda m: m["shards"][1].update(sha256=None), "sha256 must be 64 hex digits"),
        (lambda m: m.update(split=["train"]), "split must map shape ids"),
        (lambda m: m.update(shards={"a": 1}), "shards must be a list"),
        (lambda m: m["shards"].append(3), "shards[3] must be an object"),
        (lambda m: m.update(feature_dtype=16), "feature_dtype must be one of float32, float16"),
        (lambda m: m["split"].pop("s00"), "shape s00 has no split"),
    ],
)
def test_a_malformed_manifest_is_one_error_naming_the_field(clean, tmp_path, edit, reason):
    out = _edit_manifest(clean, tmp_path, edit)
    with pytest.raises(InputError, match=r"manifest.json") as info:
        shards.open_shards(out)
    assert reason in info.value.reason


def test_inspect_of_a_malformed_manifest_is_one_line(clean, tmp_path):
    from acapkit.cli import main

    out = _edit_manifest(clean, tmp_path, lambda m: m["shards"][0].update(parts=None))
    assert "parts must be a count, got None" in error_line(invoke(main, "inspect", out))


def test_the_writer_refuses_to_replace_a_manifest_it_did_not_write(tmp_path):
    (tmp_path / "manifest.json").write_text('{"my": "notes"}')
    with pytest.raises(InputError, match="is not an acapkit shard manifest: not replacing it"):
        write_set(tmp_path)
    assert json.loads((tmp_path / "manifest.json").read_text()) == {"my": "notes"}


def test_remove_set_removes_what_the_manifest_lists_and_nothing_else(clean, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(clean, out)
    (out / "notes.txt").write_text("mine")
    removed = shards.remove_set(out)
    assert removed[0] == "manifest.json" and len(removed) == 4
    assert sorted(os.listdir(out)) == ["notes.txt"]
