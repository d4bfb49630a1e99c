"""dsgnet train: one run per folder."""

import os
import signal
import subprocess
import sys

import pytest
from click.testing import CliRunner
from test_dsgnet_train import small

from acapkit.io.locks import FolderLocked, output_lock
from dsgnet.cli import main
from dsgnet.train.trainer import Options, Run

HOLDER = """
import sys, time
from dsgnet.model import Config
from dsgnet.train.trainer import Options, Run
config = Config(feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(8, 4))
run = Run(sys.argv[1], sys.argv[2], Options(steps=1, batch_size=2), config, log=lambda *_: None)
print("locked", flush=True)
time.sleep(120)
"""


def test_a_second_run_into_a_folder_in_use_is_refused(synchair_shards, tmp_path):
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, synchair_shards, str(out)], stdout=subprocess.PIPE,
                              text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        files = {name: (out / name).read_bytes() for name in ("config.json", "metrics.jsonl")}
        result = CliRunner().invoke(main, ["train", synchair_shards, "--out", str(out), "--steps", "1", "--resume"])
        assert result.exit_code == 1
        assert result.output.splitlines() == [f"Error: {out}: another dsgnet train (pid {holder.pid}) is writing "
                                              "this folder: wait for it to finish or choose another --out"]  # fmt: skip
        assert {name: (out / name).read_bytes() for name in files} == files  # the first run's files untouched
        options = Options(steps=1, batch_size=2)
        with pytest.raises(FolderLocked):
            Run(synchair_shards, out, options, small(), resume=True, log=lambda *_: None)
        Run(synchair_shards, out, options, small(), resume=True, log=lambda *_: None, lock=False)  # opted out
    finally:
        holder.send_signal(signal.SIGKILL)  # a crash: the kernel releases the lock
        holder.wait()
    first = Run(synchair_shards, out, Options(steps=1, batch_size=2), small(), resume=True, log=lambda *_: None)
    with pytest.raises(FolderLocked, match=f"pid {os.getpid()}"):  # one process, two open runs: refused too
        Run(synchair_shards, out, Options(steps=1, batch_size=2), small(), resume=True, log=lambda *_: None)
    first.close()
    with output_lock(out, holder="dsgnet train"):
        pass
