"""Issue 15: damaged checkpoints are named, bad training options refused before any work."""

import os
import shutil

import pytest

torch = pytest.importorskip("torch")

from test_reliability_cli import error_line, invoke  # noqa: E402

from acapkit.errors import InputError  # noqa: E402
from dsgnet.cli import main  # noqa: E402
from dsgnet.train import checkpoint  # noqa: E402

STATE = {"model": {"w": torch.arange(1000, dtype=torch.float32)}, "config": {"latent": 8}, "labels": ["chair"]}


def _flip(path, at):
    data = bytearray(open(path, "rb").read())
    data[at] ^= 0x10
    open(path, "wb").write(bytes(data))


def _weights_offset(path):
    """Where the stored float data lies in the file (the payload's bytes of ``w``)."""
    data = open(path, "rb").read()
    return data.index(torch.arange(1000, dtype=torch.float32).numpy().tobytes()[400:408]) + 2


def test_a_checkpoint_round_trips_and_a_flipped_byte_is_named(tmp_path):
    path = tmp_path / "checkpoint.pt"
    checkpoint.save(path, STATE)
    assert torch.equal(checkpoint.load(path)["model"]["w"], STATE["model"]["w"])
    _flip(path, _weights_offset(path))
    with pytest.raises(InputError, match="damaged checkpoint: its bytes differ from the sha256") as info:
        checkpoint.load(path)
    assert info.value.source == str(path)


def test_a_flipped_byte_in_a_bare_torch_save_loads_silently(tmp_path):
    path = tmp_path / "bare.pt"
    torch.save(STATE, path)  # what checkpoints were before: no check at all
    _flip(path, _weights_offset(path))
    assert not torch.equal(torch.load(path)["model"]["w"], STATE["model"]["w"])
    assert checkpoint.load(path)["labels"] == ["chair"]  # still read (unverified), as before


def test_a_truncated_checkpoint_is_one_error(tmp_path):
    path = tmp_path / "checkpoint.pt"
    checkpoint.save(path, STATE)
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"unreadable checkpoint \(\d+ bytes; truncated or damaged"):
        checkpoint.load(path)
    with pytest.raises(InputError, match=r"not a dsgnet checkpoint \(no optimizer, scheduler, step\)"):
        checkpoint.save(path, STATE) or checkpoint.load(path, keys=checkpoint.RESUME_KEYS)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--steps", "0"], "Invalid value for '--steps': 0 is not in the range x>=1"),
        (["--steps", "-1"], "Invalid value for '--steps': -1 is not in the range x>=1"),
        (["--batch-size", "0"], "Invalid value for '--batch-size': 0 is not in the range x>=1"),
        (["--checkpoint-every", "0"], "Invalid value for '--checkpoint-every': 0 is not in the range x>=1"),
    ],
)
def test_train_refuses_options_that_train_nothing(tmp_path, args, message):
    out = tmp_path / "run"
    result = invoke(main, "train", tmp_path, "--out", out, *args)
    assert result.exit_code == 2 and message in result.output and not out.exists()


def test_train_refuses_an_out_that_is_a_file(tmp_path):
    out = tmp_path / "run"
    out.write_text("not a folder")
    result = invoke(main, "train", tmp_path, "--out", out, "--steps", "1")
    assert result.exit_code == 2 and "is a file" in result.output and out.read_text() == "not a folder"


def test_train_that_fails_before_step_one_makes_no_folder(tmp_path):
    out = tmp_path / "run"
    line = error_line(invoke(main, "train", tmp_path / "nothing", "--out", out, "--steps", "1"))
    assert "nothing: no such folder" in line and not out.exists()


@pytest.fixture(scope="module")
def trained(synchair_shards, tmp_path_factory):
    out = tmp_path_factory.mktemp("trained") / "run"
    args = ["train", synchair_shards, "--out", out, "--steps", "1", "--batch-size", "2", "--eval-every", "0", "-q"]
    assert invoke(main, *args).exit_code == 0
    return out


def test_resume_from_a_truncated_checkpoint_is_one_line(trained, synchair_shards, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    path = run / "checkpoint.pt"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    args = ["train", synchair_shards, "--out", run, "--steps", "2", "--batch-size", "2", "--resume", "-q"]
    line = error_line(invoke(main, *args))
    assert line.startswith(f"Error: {path}: unreadable checkpoint") and os.path.exists(run)


def test_reconstruct_from_a_damaged_checkpoint_is_one_line(trained, synchair_shards, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    path = run / "checkpoint.pt"
    size = path.stat().st_size
    _flip(path, size // 2)  # inside the weights: they make up most of the file
    line = error_line(invoke(main, "reconstruct", run, "s00_g0000", "-o", tmp_path / "rec", "-q"))
    assert line.startswith(f"Error: {path}: ") and ("damaged checkpoint" in line or "unreadable" in line)
