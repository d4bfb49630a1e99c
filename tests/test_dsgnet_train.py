import json
import logging
import os
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from click.testing import CliRunner

from dsgnet.cli import main
from dsgnet.data import collate
from dsgnet.model import Config
from dsgnet.runs import load_run
from dsgnet.train.trainer import Options, Run, batch_indices, read_metrics

#: The process-wide settings every Run made before they were options: the runs below compare bits
PROCESS = dict(deterministic=True, retain_freed_memory=True)
FAST = dict(batch_size=4, eval_every=0, checkpoint_every=2, vertex_parts=8, cycle_after=1, **PROCESS)


def small(**switches):
    """A narrow network: the tests check the machinery, not the capacity."""
    return Config(feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(8, 4), **switches)


def losses(run_dir):
    return [r["loss"] for r in read_metrics(os.path.join(run_dir, "metrics.jsonl"))]


def test_batches_are_a_function_of_seed_and_step():
    a = [batch_indices(10, 4, s, seed=3) for s in range(5)]
    assert a == [batch_indices(10, 4, s, seed=3) for s in range(5)]
    first_epoch = sum(a[:2], []) + a[2][:2]
    assert sorted(first_epoch) == list(range(10))  # each epoch visits every shape once
    assert a != [batch_indices(10, 4, s, seed=4) for s in range(5)]


def test_stopped_and_resumed_run_ends_like_an_uninterrupted_one(synchair_shards, tmp_path):
    straight = Run(synchair_shards, tmp_path / "a", Options(steps=3, **FAST), small(), log=lambda *_: None)
    straight.train()
    Run(synchair_shards, tmp_path / "b", Options(steps=2, **FAST), small(), log=lambda *_: None).train()
    resumed = Run(synchair_shards, tmp_path / "b", Options(steps=3, **FAST), resume=True, log=lambda *_: None)
    assert resumed.step == 2
    resumed.train()
    assert len(losses(tmp_path / "b")) == 3
    assert losses(tmp_path / "a") == losses(tmp_path / "b")
    records = read_metrics(os.path.join(tmp_path / "b", "metrics.jsonl"))
    assert ["cycle_code" in r for r in records] == [False, True, True]  # the cycle joins after cycle_after steps
    for (name, p), q in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(p, q), name
    assert os.path.exists(tmp_path / "b" / "loss.png")


def test_precision_chooses_the_wide_layers_products_and_is_recorded(synchair_shards, tmp_path):
    from acapkit.errors import InputError
    from dsgnet.nn import WideLinear
    from dsgnet.train.trainer import resolve_precision

    assert resolve_precision("auto", "cuda") == "float32" and resolve_precision("float32", "cpu") == "float32"
    with pytest.raises(InputError, match="--precision"):
        Run(synchair_shards, tmp_path / "bad", Options(steps=1, precision="half", **FAST), small(), log=lambda *_: None)
    runs = {}
    for precision in ("float32", "bfloat16"):
        run = Run(synchair_shards, tmp_path / precision, Options(steps=2, precision=precision, **FAST), small(),
                  log=lambda *_: None)  # fmt: skip
        wide = [m for m in run.model.modules() if isinstance(m, WideLinear)]
        assert len(wide) == 2 and all(m.low_precision == (precision == "bfloat16") for m in wide)
        run.train()
        assert json.load(open(tmp_path / precision / "config.json"))["precision"] == precision
        runs[precision] = losses(tmp_path / precision)
    # the same first step (weights, batch, noise) to bfloat16's rounding, then apart
    np.testing.assert_allclose(runs["bfloat16"][0], runs["float32"][0], rtol=2e-2)
    assert runs["bfloat16"] != runs["float32"]


def test_inputs_made_ahead_in_a_thread_train_as_made_in_the_step(synchair_shards, tmp_path, monkeypatch):
    import threading

    made_in = []
    step_inputs = Run.step_inputs

    def recorded(self, step):
        made_in.append((step, threading.current_thread().name.startswith("dsgnet-inputs")))
        return step_inputs(self, step)

    monkeypatch.setattr(Run, "step_inputs", recorded)
    ahead = Run(synchair_shards, tmp_path / "a", Options(steps=3, **FAST), small(), log=lambda *_: None)
    ahead.train()
    assert made_in == [(0, False), (1, True), (2, True)] and ahead._pool is None
    monkeypatch.setattr(Run, "prefetch", False)
    made_in.clear()
    plain = Run(synchair_shards, tmp_path / "b", Options(steps=3, **FAST), small(), log=lambda *_: None)
    plain.train()
    assert made_in == [(0, False), (1, False), (2, False)]
    assert losses(tmp_path / "a") == losses(tmp_path / "b")
    for (name, p), q in zip(ahead.model.state_dict().items(), plain.model.state_dict().values()):
        assert torch.equal(p, q), name


def test_loss_falls_on_a_tiny_set(synchair_shards, tmp_path):
    options = Options(steps=15, lr=3e-3, batch_size=2, eval_every=0, checkpoint_every=15, vertex_parts=4, **PROCESS)
    run = Run(synchair_shards, tmp_path / "r", options, small(cycle=False), log=lambda *_: None)
    batch = collate([run.data[i] for i in range(len(run.data))])
    with torch.no_grad():
        before = run.model(batch)["terms"]
    run.train()
    with torch.no_grad():
        after = run.model(batch)["terms"]
    for name in ("box", "vertex"):
        assert after[name] < 0.7 * before[name], name
    for name in ("exists", "label", "edges", "geometry"):
        assert after[name] < before[name], name


def test_each_structure_decodes_to_its_own_tree(synchair_shards, tmp_path):
    """Overfit, small (benchmarks/bench_overfit.py is the full check): two structures (10 and
    16 parts) x two geometries, each decoded freely from its codes' means to exactly its
    own tree.

    Before the fixes of issue 13 every shape decoded to one tree. With boxes alone in the
    slot matching the 16-part trees were still wrong at step 120 (HIS 0.17; exact at 150);
    with the slots' scores they are exact from step 100, on one thread or two
    (docs/dsgnet.md, "Slot matching").
    """
    from dsgnet.evaluate import evaluate_reconstruction
    from dsgnet.runs import load_run

    options = Options(steps=120, batch_size=4, eval_every=0, checkpoint_every=120, split=None, **PROCESS)
    config = Config(feat=64, hidden=64, latent=32, part_hidden=64, part_channels=(8, 4), cycle=False)
    Run(synchair_shards, tmp_path / "r", options, config, log=lambda *_: None).train()
    result = evaluate_reconstruction(load_run(tmp_path / "r"), split="all", with_emd=False, workers=1)
    trees = {r["shape_id"]: (r["his"], r["parts"]) for r in result.shapes}
    assert all(his == 0 for his, _ in trees.values()), trees
    assert {sid: parts for sid, (_, parts) in trees.items()} == {"s00_g0000": 10, "s00_g0001": 10,
                                                                 "s21_g0000": 16, "s21_g0001": 16}  # fmt: skip
    assert result.figures["cd"] < 5e-3


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_config():
    # boxes alone in the matching (no scores, no slot history), from the geometry codes
    # alone: an untrained network's existence and label scores are near ties, which
    # rounding (one process or two) breaks either way, in the matching and, through the
    # slot labels, in the boxes (a 2.5e-4 loss difference at step 2 with them); this test
    # is about the averaged gradients
    return small(cycle=False, match_scores=0.0, slot_labels=False, slot_prior=0.0)


# bfloat16 products round differently on half a batch than on all of it; the gloo tests
# compare one process with two, so both run in float32
EXACT = "float32"


def _worker(rank, world, port, shards, out, result, config, steps=3):
    """One process of a gloo run; puts (rank, parameters, slot counts or None) on ``result``."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    try:
        options = Options(steps=steps, batch_size=4, eval_every=0, checkpoint_every=steps, vertex_parts=1000,
                          precision=EXACT, **PROCESS)
        run = Run(shards, out, options, config, log=lambda *_: None)
        run.train()
        counts = run.model.slot_counts.numpy().copy() if config.slot_prior else None
        result.put((rank, [p.detach().numpy() for p in run.model.parameters()], counts))
    finally:
        torch.distributed.destroy_process_group()


def _run_gloo(shards, out, config, steps=3):
    """A two-process run; ``{rank: (parameters, slot counts)}``."""
    ctx = mp.get_context("spawn")
    result, port = ctx.Queue(), _free_port()
    procs = [ctx.Process(target=_worker, args=(r, 2, port, shards, out, result, config, steps)) for r in range(2)]
    for p in procs:
        p.start()
    got = {rank: (params, counts) for rank, params, counts in (result.get(timeout=300) for _ in procs)}
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    return got


def test_two_gloo_processes_train_like_one(synchair_shards, tmp_path):
    """Each process takes half of every batch; averaged gradients give the single-process run."""
    params = _run_gloo(synchair_shards, str(tmp_path / "ddp"), _ddp_config())[0][0]
    torch.set_num_threads(1)
    options = Options(
        steps=3, batch_size=4, eval_every=0, checkpoint_every=3, vertex_parts=1000, precision=EXACT, **PROCESS
    )
    single = Run(synchair_shards, tmp_path / "one", options, _ddp_config(), log=lambda *_: None)
    single.train()
    np.testing.assert_allclose(losses(tmp_path / "ddp"), losses(tmp_path / "one"), rtol=1e-5)
    compared, off = 0, 0
    for a, b in zip(params, single.model.parameters()):
        # Adam moves an entry by ~1e-3 a step whatever its gradient's size, so entries whose
        # gradient is zero but for rounding (the batch-normalised codes are blind to a shift
        # common to all roots: the root label's weights) move in a direction rounding picks;
        # so do a handful whose gradient is small and changes sign between steps
        rms = single.optimizer.state[b]["exp_avg_sq"].sqrt().numpy()
        real = rms > 1e-6 * rms.max()
        diff = np.abs(a - b.detach().numpy())
        assert diff.max() <= 2 * 3 * 1e-3 + 1e-6  # never more than Adam's three steps apart
        compared, off = compared + real.sum(), off + (diff[real] > 1e-4).sum()
    total = sum(p.numel() for p in single.model.parameters())
    assert compared > 0.9 * total and off <= 1e-4 * compared, (off, compared)


def test_two_gloo_processes_share_one_slot_history(synchair_shards, tmp_path):
    """config.slot_prior: each process counts its half of the batch, and after every step
    all hold the same counts, of every matched child of the global batch."""
    config = small(cycle=False, slot_prior=1.0)
    counts = {rank: c for rank, (_, c) in _run_gloo(synchair_shards, str(tmp_path / "ddp"), config, steps=2).items()}
    options = Options(
        steps=2, batch_size=4, eval_every=0, checkpoint_every=2, vertex_parts=1000, precision=EXACT, **PROCESS
    )
    single = Run(synchair_shards, tmp_path / "one", options, config, log=lambda *_: None)
    single.train()
    np.testing.assert_array_equal(counts[0], counts[1])
    assert counts[0].sum() == single.model.slot_counts.sum() > single.model.slot_counts.numel()


def test_cli_train_writes_the_run_and_refuses_to_overwrite(synchair_shards, tmp_path):
    out = str(tmp_path / "run")
    args = ["train", synchair_shards, "--out", out, "--steps", "2", "--batch-size", "2", "--eval-every", "2",
            "--cycle-after", "1"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "shapes/s" in res.output and "held-out RMS vertex error" in res.output
    assert "cycle_code" in res.output  # the summary of a run the cycle joined halfway
    records = read_metrics(os.path.join(out, "metrics.jsonl"))
    assert [r["step"] for r in records] == [1, 2] and all(np.isfinite(r["loss"]) for r in records)
    assert {"geometry", "vertex", "cycle_code", "kl_s", "eval_vertex_rms"} <= set(records[-1])
    assert json.load(open(os.path.join(out, "config.json")))["config"]["cycle"] is True
    for name in ("checkpoint.pt", "loss.png"):
        assert os.path.exists(os.path.join(out, name))
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1 and "pass --resume" in res.output
    res = CliRunner().invoke(main, ["train", str(tmp_path / "nothing"), "--out", out + "2"])
    assert res.exit_code == 1 and "nothing: no such folder" in res.output and "Traceback" not in res.output


@pytest.mark.parametrize("flag", ["--no-cycle", "--no-edges"])
def test_cli_ablation_switches(synchair_shards, tmp_path, flag):
    out = str(tmp_path / "run")
    res = CliRunner().invoke(main, ["train", synchair_shards, "--out", out, "--steps", "1", "--batch-size", "2",
                                    "--eval-every", "0", "--cycle-after", "0", flag, "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert res.output == ""
    rec = read_metrics(os.path.join(out, "metrics.jsonl"))[0]
    assert ("cycle_code" in rec) == (flag != "--no-cycle")
    assert (rec["edges"] > 0) == (flag != "--no-edges")


def test_cli_cpu_time_limit_stops_with_a_checkpoint(synchair_shards, tmp_path):
    out = str(tmp_path / "run")
    # 0.001 minutes of CPU: crossed by the first step, so the run stops there, not at --steps
    res = CliRunner().invoke(main, ["train", synchair_shards, "--out", out, "--steps", "50", "--batch-size", "2",
                                    "--eval-every", "0", "--no-cycle", "--cpu-time-limit", "0.001"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "time limit reached after step 1" in res.output
    assert [r["step"] for r in read_metrics(os.path.join(out, "metrics.jsonl"))] == [1]
    assert os.path.exists(os.path.join(out, "checkpoint.pt"))
    assert json.load(open(os.path.join(out, "config.json")))["options"]["cpu_time_limit"] == pytest.approx(0.06)


def test_checkpoint_holds_the_exact_code_statistics(synchair_shards, tmp_path):
    # The running averages trail the weights (3 steps at momentum 0.1 leave them near
    # their start); the checkpoint's must be the training codes' own moments.
    options = Options(steps=3, batch_size=2, eval_every=0, checkpoint_every=3, vertex_parts=4, **PROCESS)
    run = Run(synchair_shards, tmp_path / "r", options, small(cycle=False), log=lambda *_: None)
    run.train()
    model = load_run(tmp_path / "r").model
    with torch.no_grad():
        roots = model.encode(collate([run.data[i] for i in range(len(run.data))]))
    for sampler, root in zip((model.struct_sampler, model.geom_sampler), roots):
        mu = sampler.mu(root).double()
        assert torch.allclose(sampler.norm.running_mean.double(), mu.mean(0), rtol=1e-4, atol=1e-6)
        assert torch.allclose(sampler.norm.running_var.double(), mu.var(0, unbiased=False), rtol=1e-3, atol=1e-9)


def _count_retains(monkeypatch):
    """Replace glibc's setting (it cannot be undone) by a counter: the list of calls."""
    calls = []
    monkeypatch.setattr("dsgnet.train.allocator.retain_freed_memory", lambda *args: calls.append(args) or True)
    return calls


@pytest.mark.parametrize("found", [False, True])
def test_a_run_with_default_options_leaves_the_process_as_it_found_it(synchair_shards, tmp_path, capsys, caplog,
                                                                      monkeypatch, found):  # fmt: skip
    """No determinism switched, no allocator set, nothing printed: the messages go to logging."""
    retains = _count_retains(monkeypatch)
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(found)
    caplog.set_level(logging.INFO, logger="dsgnet")
    try:
        options = Options(steps=1, batch_size=2, eval_every=0, checkpoint_every=1, vertex_parts=4)
        Run(synchair_shards, tmp_path / "r", options, small(cycle=False)).train()
        Run(synchair_shards, tmp_path / "r", options, resume=True).train()  # says "resumed ..."
        assert torch.are_deterministic_algorithms_enabled() == found
    finally:
        torch.use_deterministic_algorithms(before)
    assert retains == []
    assert capsys.readouterr().out == ""
    assert "resumed" in caplog.text


def test_a_run_asked_for_them_makes_the_process_settings(synchair_shards, tmp_path, monkeypatch):
    retains = _count_retains(monkeypatch)
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(False)
    try:
        options = Options(steps=1, batch_size=2, eval_every=0, vertex_parts=4, **PROCESS)
        Run(synchair_shards, tmp_path / "r", options, small(cycle=False), log=lambda *_: None)
        assert torch.are_deterministic_algorithms_enabled()
    finally:
        torch.use_deterministic_algorithms(before)
    assert len(retains) == 1


@pytest.mark.parametrize(
    ("flags", "expected"), [([], (True, True)), (["--nondeterministic", "--release-freed-memory"], (False, False))]
)
def test_cli_flags_reach_the_options(tmp_path, monkeypatch, flags, expected):
    """dsgnet train and dsgnet demo ask for both settings unless told otherwise; the group never does."""

    class Stop(Exception):
        pass

    seen = {}

    def fake_run(shards, out, options, *args, **kwargs):
        seen["train"] = (options.deterministic, options.retain_freed_memory)
        raise Stop

    def fake_demo(out_dir, **kwargs):
        seen["demo"] = (kwargs["deterministic"], kwargs["retain_freed_memory"])

    import dsgnet.demo  # noqa: F401  (imported first, it binds the real Run: later tests run the real demo)

    monkeypatch.setattr("dsgnet.train.trainer.Run", fake_run)
    monkeypatch.setattr("dsgnet.demo.run_demo", fake_demo)
    retains = _count_retains(monkeypatch)
    res = CliRunner().invoke(main, ["train", str(tmp_path / "shards"), "--out", str(tmp_path / "r"), *flags])
    assert isinstance(res.exception, Stop), res.output
    assert retains == []  # the run does it, from its options
    res = CliRunner().invoke(main, ["demo", "--out", str(tmp_path / "d"), "-q", *flags])
    assert res.exit_code == 0, res.output
    assert seen == {"train": expected, "demo": expected}
    assert len(retains) == expected[1]  # the demo's preprocessing too
    memory_flags = [f for f in flags if "memory" in f]
    res = CliRunner().invoke(main, ["mix", str(tmp_path / "no-run"), "--structure", "a", "--geometry", "b",
                                    "--out", str(tmp_path / "m"), *memory_flags])  # fmt: skip
    assert res.exit_code == 1, res.output
    assert len(retains) == 2 * expected[1]
