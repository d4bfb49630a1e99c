"""dsgnet train: a run stopped and resumed anywhere logs what the uninterrupted one logs; one run per folder."""

import copy
import os
import signal
import subprocess
import sys

import pytest
import torch
from click.testing import CliRunner
from test_dsgnet_train import PROCESS, small

from acapkit.io.locks import FolderLocked, output_lock
from dsgnet.cli import main
from dsgnet.train.trainer import Options, Run, read_metrics

#: Four shapes two at a time (an epoch is 2 steps); the rate decays after steps 3, 6 and 9,
#: the cycle joins at step 4, held-out checks at steps 1, 3, 6, 9 and 12, and from step 10
#: on no relation is predicted, so the decoders' message passing gets no gradient.
SCHEDULE = dict(steps=12, lr=3e-3, batch_size=2, vertex_parts=4, lr_decay_epochs=1.5, lr_decay_min_steps=1,
                cycle_after=3, eval_every=3, checkpoint_every=100, **PROCESS)  # fmt: skip
#: Wall-clock figures: the only keys two runs of the same steps need not share.
TIMING = ("seconds", "shapes_per_s")
EVAL = {"eval_geometry", "eval_box", "eval_vertex_rms"}


class Crash(Exception):
    """Stands for the process dying after a step."""


def _run(shards, out, resume=False, progress=None, **changes):
    options = Options(**{**SCHEDULE, **changes})
    run = Run(shards, out, options, None if resume else small(), resume=resume, log=lambda *_: None)
    try:
        run.train(progress and (lambda record: progress(run, record)))
    except Crash:
        pass
    return run


def _crash_after(step):
    def progress(run, record):
        if record["step"] == step:
            raise Crash

    return progress


def _edge_gradient(run):
    """The largest gradient entry of the structure decoder's first message-passing layer (None: no gradient)."""
    grad = run.model.struct_decoder.edge_ops[0].weight.grad
    return None if grad is None else grad.abs().max().item()


def test_resumed_anywhere_every_step_logs_what_the_uninterrupted_run_logs(synchair_shards, tmp_path):
    edges = {}
    straight = _run(
        synchair_shards, tmp_path / "straight", progress=lambda run, r: edges.update({r["step"]: _edge_gradient(run)})
    )
    expected = read_metrics(tmp_path / "straight" / "metrics.jsonl")
    assert [r["step"] for r in expected] == list(range(1, 13))
    assert [r["lr"] for r in expected][2:4] == pytest.approx([3e-3, 2.7e-3])  # the decay after step 3
    assert ["cycle_code" in r for r in expected][2:4] == [False, True]  # the cycle's start
    assert [r["step"] for r in expected if EVAL <= set(r)] == [1, 3, 6, 9, 12]
    assert edges[9] > 0 and edges[10] == 0  # step 10 gives message passing no gradient: Adam moves it on

    out = tmp_path / "stopped"
    _run(synchair_shards, out, steps=3)  # at the decay and the cycle's start
    _run(synchair_shards, out, resume=True, steps=5)  # mid-epoch, before a held-out check
    # killed after step 10 with the last checkpoint at 9: step 10's line is taken back and redone
    _run(synchair_shards, out, resume=True, checkpoint_every=9, progress=_crash_after(10))
    assert read_metrics(out / "metrics.jsonl")[-1]["step"] == 10
    resumed = _run(synchair_shards, out, resume=True)  # its first step gives message passing no gradient

    got = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in got] == list(range(1, 13))
    for want, have in zip(expected, got):
        # the step a shorter run stopped at is checked too, as every run's last step
        assert set(have) - set(want) == (EVAL if have["step"] == 5 else set()), have["step"]
        for key in set(want) - set(TIMING):
            assert have[key] == want[key], (want["step"], key)  # bit for bit, every term
    # the weights too: message passing, unused after step 9, moved on its moments in both
    for (name, p), q in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(p, q), name  # slot counts and running statistics included
    moments = (run.optimizer.state_dict()["state"].values() for run in (straight, resumed))
    for a, b in zip(*moments):
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_parameter_without_a_gradient_moves_on_after_a_resume_as_without_one():
    """A step that gives a parameter no gradient: Adam moves it on its moments in an
    uninterrupted run (its gradient is kept, zeroed) and so in a resumed one."""
    from dsgnet.train.trainer import _zero_gradients_of_stepped

    def build(state=None):
        torch.manual_seed(0)
        net = torch.nn.ModuleList([torch.nn.Linear(3, 3), torch.nn.Linear(3, 3)])
        adam = torch.optim.Adam(net.parameters(), lr=0.1)
        if state is not None:
            state = copy.deepcopy(state)  # Adam takes the tensors it is given and steps them in place
            net.load_state_dict(state[0])
            adam.load_state_dict(state[1])
        return net, adam

    def step(net, adam, both):
        adam.zero_grad(set_to_none=False)  # as Run.train_step
        x = torch.ones(2, 3)
        (net[0](x).sum() + (net[1](x).sum() if both else 0)).backward()
        adam.step()

    net, adam = build()
    step(net, adam, both=True)
    saved = copy.deepcopy((net.state_dict(), adam.state_dict()))
    step(net, adam, both=False)  # net[1] has no gradient this step
    plain = build(saved)
    step(*plain, both=False)
    assert not torch.equal(plain[0][1].weight, net[1].weight)  # skipped by Adam: the resume drifted
    resumed = build(saved)
    _zero_gradients_of_stepped(resumed[1])
    step(*resumed, both=False)
    for p, q in zip(net.parameters(), resumed[0].parameters()):
        assert torch.equal(p, q)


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
