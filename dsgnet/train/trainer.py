"""Training DSG-Net on shards: deterministic, checkpointed, exactly resumable, multi-process.

A run folder holds:

- ``checkpoint.pt``   model, optimiser, scheduler, step and the rest of the resume state (written atomically)
- ``config.json``     the network config, the options and the shard set it trained on
- ``metrics.jsonl``   one JSON object per step: ``step``, ``loss``, every loss term, ``lr``,
  ``seconds``, ``shapes_per_s``; every ``eval_every`` steps also ``eval_*`` keys
- ``loss.png``        the loss curve and the held-out reconstruction error
- ``tensorboard/``    the same records as TensorBoard events, with a reconstruction picture
  at each evaluation (:mod:`dsgnet.train.tensorboard`; only with the ``[tensorboard]`` extra)
- ``.lock``           held while a run writes the folder (:func:`acapkit.io.locks.output_lock`):
  one run per folder

Batches are a pure function of the seed and the step (each epoch a seeded permutation),
and so is each shape's sampling noise (seeded by seed, step and shape), so a run over
several processes sees the same noise as one process. The checkpoint holds the rest of
what a step depends on (the weights with their slot history, Adam's moments, the
schedule's position, torch's random state, the codes' running statistics as training had
them), and writing it changes none of them; a resumed process gives the stepped
parameters zeroed gradients, as an uninterrupted one has them. So a run stopped after any
checkpoint and resumed logs every step as the uninterrupted run does.

The run changes process-wide settings only when its options ask:
``Options.deterministic`` (torch's deterministic algorithms, for bit-for-bit repeatable
runs) and ``Options.retain_freed_memory`` (glibc keeps freed memory on the heap); both are
off for library callers and on for ``dsgnet train``. Its messages go to this module's logger
unless a ``log`` callback is given.

Multi-GPU / multi-node: start with ``torchrun --nproc-per-node N dsgnet train ...``; every
process takes an equal share of each global batch and gradients are averaged with
``torch.distributed`` (gloo on CPU, NCCL on CUDA) before each step.
"""

import json
import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from acapkit.errors import InputError
from acapkit.io.atomic import write_atomic
from acapkit.io.locks import output_lock
from dsgnet.data import TreeDataset, collate, shape_item
from dsgnet.model import Config, DSGNet
from dsgnet.nn import LatentNorm, native_bfloat16
from dsgnet.train import allocator as memory
from dsgnet.train import checkpoint, tensorboard

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"

logger = logging.getLogger(__name__)


@dataclass
class Options:
    """Training options (the CLI's)."""

    steps: int = 1000
    batch_size: int = 16
    lr: float = 1e-3
    lr_decay: float = 0.9  # the paper's factor
    # The paper decays every 100 steps, which takes the rate to 5e-6 by step 5000: here
    # every few epochs (at least every 100 steps), down to lr_min, so a run can last days.
    lr_decay_epochs: float = 5.0
    lr_decay_min_steps: int = 100
    lr_min: float = 1e-5
    weight_decay: float = 1e-5  # the authors' code (Adam's L2 term)
    seed: int = 0
    device: str = "cpu"
    vertex_parts: int = 16  # leaves per batch that get the vertex loss (the decode costs ~3 ms each)
    checkpoint_every: int = 100
    eval_every: int = 50
    eval_shapes: int = 8
    split: str = "train"
    time_limit: float = 0.0  # seconds; > 0 stops (with a checkpoint) after the step that crosses it
    # the same in CPU seconds of this process (all its threads): a fair budget on a shared machine
    cpu_time_limit: float = 0.0
    part_vae_first: int = 0  # cascaded training (the supplement): this many steps of the part VAE alone
    # The cycle decodes C = (S_A, G_B); before the model reconstructs anything, C is noise
    # and its terms only slow the rest down (measured: docs/benchmarks.md, the overfit table)
    cycle_after: int = 200
    # Training shapes (a seeded sample, all when fewer) over which each checkpoint's code
    # statistics are computed exactly (DSGNet.calibrate_latent_norm)
    calibration_shapes: int = 512
    # The part VAE's widest products while training (dsgnet.nn.WideLinear): "float32";
    # "bfloat16" (1.1-1.2x a step on a CPU with bfloat16 arithmetic, but it fit the overfit
    # benchmark's mixes less closely: docs/benchmarks.md); "auto": bfloat16 where native
    precision: str = "float32"
    # Process-wide settings, made by Run only when asked (``dsgnet train`` asks for both):
    # torch.use_deterministic_algorithms(True) from the run's start on, so that one seed gives
    # the same losses bit for bit (no cost measured on the CPU: docs/benchmarks.md)
    deterministic: bool = False
    # on a CPU, glibc keeps freed memory on the heap (dsgnet.train.allocator): 1.41x a cycle
    # step on 2 threads, 1.15x without (docs/benchmarks.md); the process then holds its peak
    # memory until it exits
    retain_freed_memory: bool = False


PRECISIONS = ("auto", "float32", "bfloat16")


def resolve_precision(name, device):
    """``Options.precision`` made concrete: "auto" is bfloat16 on a CPU with bfloat16
    arithmetic (:func:`~dsgnet.nn.native_bfloat16`), float32 elsewhere."""
    if name != "auto":
        return name
    return "bfloat16" if torch.device(device).type == "cpu" and native_bfloat16() else "float32"


def batch_indices(n, batch_size, step, seed):
    """Dataset indices of the global batch at ``step``: consecutive slices of seeded epoch permutations."""
    start = step * batch_size
    out = []
    while len(out) < batch_size:
        epoch, offset = divmod(start + len(out), n)
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        out.extend(perm[offset : offset + batch_size - len(out)].tolist())
    return out


def pair_items(items):
    """The cycle's targets: the shapes followed by the shapes rolled by one (B_i = A_{i+1})."""
    return list(items) + list(items[1:]) + list(items[:1])


class Run:
    """A training run in a folder: build or resume, step, checkpoint, log.

    Parameters
    ----------
    shards : str
    out : str
    options : Options
    config : Config or None     network config (ignored when resuming: the checkpoint's)
    resume : bool               continue from ``out/checkpoint.pt`` when it exists
    log : callable or None      one line of text per message (rank 0 only); None: this module's logger, at INFO
    lock : bool                 hold ``out/.lock`` (:func:`acapkit.io.locks.output_lock`) from here until
                                :meth:`close` (or the end of a ``with`` block, or of :meth:`train`), so a
                                second run into ``out`` is refused; False: the caller guards the folder

    Raises
    ------
    acapkit.io.locks.FolderLocked
      Another process (or another open Run) holds ``out``'s lock.
    """

    #: Read and collate the next step's shapes during a step (:meth:`step_inputs`).
    prefetch = True

    def __init__(self, shards, out, options, config=None, resume=False, log=None, lock=True):
        self.options, self.out = options, str(out)
        self._pool = self._ahead = self._lock = None
        self.rank, self.world = _dist_info()
        if options.deterministic:
            torch.use_deterministic_algorithms(True)  # sorted, not atomic, accumulation: repeatable runs
        log = logger.info if log is None else log
        self.log = log if self.rank == 0 else (lambda *_: None)
        self.device = torch.device(options.device)
        if options.retain_freed_memory and self.device.type == "cpu":
            memory.retain_freed_memory()  # a step's large tensors reuse the heap: 1.15-1.8x (dsgnet/train/allocator.py)
        if options.precision not in PRECISIONS:
            raise InputError("--precision", f"is {options.precision!r}; choose one of {', '.join(PRECISIONS)}")
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise InputError("--device", "cuda is not available on this machine")
        self.precision = resolve_precision(options.precision, self.device)
        self.data = TreeDataset(shards, split=options.split)
        held_out = self.data.shards.split("test")
        self.eval_ids = sorted(held_out or self.data.ids)[: options.eval_shapes]
        if options.batch_size % self.world:
            raise InputError("--batch-size", f"{options.batch_size} does not split over {self.world} processes")
        os.makedirs(self.out, exist_ok=True)
        self._wants_lock = lock
        self._hold_lock()
        try:
            self._open(config, resume)
        except BaseException:
            self.close()
            raise

    def _open(self, config, resume):
        """Resume from ``out``'s checkpoint, or build the network and start ``out``'s files."""
        options, path = self.options, os.path.join(self.out, CHECKPOINT)
        if resume and os.path.exists(path):
            self._load(path)
        else:
            if os.path.exists(path) and not resume:
                raise InputError(self.out, "holds a run already; pass --resume to continue it or choose another --out")
            torch.manual_seed(options.seed)  # the initial weights
            mean, std = self.data.feature_stats(seed=options.seed)
            wanted = self.data.vocab.max_children  # the shards' families (their manifest's max_children)
            self.config = config or Config(max_children=max(Config.max_children, wanted))
            if self.config.max_children < wanted:
                raise InputError(self.out, f"the shards allow {wanted} children a parent; the config has "
                                           f"{self.config.max_children} child slots")
            self.model = self._build_model(mean, std)
            self._make_optimizer()
            self.step = 0
            if self.rank == 0:
                open(os.path.join(self.out, METRICS), "w").close()
                self._write_config()
        self.model.set_low_precision(self.precision == "bfloat16")
        if self.world > 1:  # every process starts from rank 0's parameters
            for p in self.model.parameters():
                torch.distributed.broadcast(p.data, 0)

    # -- the folder's lock ---------------------------------------------------------------

    def _hold_lock(self):
        """Take ``out``'s lock on rank 0 (the folder's one writer), when asked and not held yet;
        every rank stops if another process holds it."""
        error = None
        if self._wants_lock and self._lock is None and self.rank == 0:
            held = output_lock(self.out, holder="dsgnet train")
            try:
                held.__enter__()
                self._lock = held
            except InputError as exc:
                error = exc
        if _agree(error is not None, self.world):
            raise error if error is not None else InputError(self.out, "another dsgnet train is writing this folder")

    def close(self):
        """Release ``out``'s lock (a no-op when not held); :meth:`train` takes it again."""
        held, self._lock = self._lock, None
        if held is not None:
            held.__exit__(None, None, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- state ------------------------------------------------------------------------

    def _write_config(self):
        info = {"config": self.config.to_json(), "options": vars(self.options),
                "lr_decay_every_steps": self.decay_every, "precision": self.precision,
                "shards": os.path.abspath(self.data.path),
                "template_sha256": self.data.shards.template_sha256, "category": self.data.shards.category,
                "semantics": self.data.shards.semantics, "labels": self.data.vocab.labels}  # fmt: skip
        text = json.dumps(info, indent=2) + "\n"
        write_atomic(os.path.join(self.out, "config.json"), lambda fh: fh.write(text))

    def _load(self, path):
        state = checkpoint.load(path, self.device, keys=checkpoint.RESUME_KEYS)  # InputError if damaged or cut
        if state["labels"] != self.data.vocab.labels:
            raise InputError(path, "was trained on another label set than these shards'")
        self.config = Config.from_json(state["config"])
        self.model = self._build_model()
        self.model.load_state_dict(state["model"])
        if "running_statistics" in state:  # the running averages training had, not the calibrated ones
            _set_running_statistics(self.model, state["running_statistics"])
        self._make_optimizer()
        self.optimizer.load_state_dict(state["optimizer"])
        _zero_gradients_of_stepped(self.optimizer)
        self.scheduler.load_state_dict(state["scheduler"])
        if "rng" in state:
            _set_rng_state(state["rng"], self.device)
        self.step = state["step"]
        if self.rank == 0:
            _truncate_metrics(os.path.join(self.out, METRICS), self.step)
        self.log(f"resumed {self.out} at step {self.step}")

    def _build_model(self, mean=None, std=None):
        vocab = self.data.vocab
        return DSGNet(len(vocab), vocab.allowed, self.config, mean, std, leaf_kind=vocab.leaf_kind).to(self.device)

    @property
    def decay_every(self):
        """Steps between learning-rate decays: ``lr_decay_epochs`` epochs, at least ``lr_decay_min_steps``."""
        o = self.options
        steps_per_epoch = math.ceil(len(self.data) / min(o.batch_size, len(self.data)))
        return max(o.lr_decay_min_steps, round(o.lr_decay_epochs * steps_per_epoch))

    def _make_optimizer(self):
        """Adam with weight decay; ``x lr_decay`` every :attr:`decay_every` steps, never below ``lr_min``."""
        o = self.options
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
        every, floor = self.decay_every, min(1.0, o.lr_min / o.lr)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: max(floor, o.lr_decay ** (step // every)))

    def calibrate(self):
        """Exact code statistics over :attr:`calibration_ids`, for the checkpoint's inference."""
        ids = self.calibration_ids
        chunks = (ids[k : k + 32] for k in range(0, len(ids), 32))
        self.model.calibrate_latent_norm(collate([self.data[i] for i in c], None, device=self.device) for c in chunks)

    @property
    def calibration_ids(self):
        n, size = len(self.data), self.options.calibration_shapes
        return list(range(n)) if n <= size else sorted(np.random.default_rng(self.options.seed).permutation(n)[:size])

    def save(self):
        """Write ``checkpoint.pt``: the model with exact code statistics (:meth:`calibrate`) for
        inference, and what resuming needs to go on as if never stopped: the optimiser, the
        schedule, the step, torch's random state and the running statistics training had.

        Saving leaves the training state as it was, so a run checkpointed often trains like
        one checkpointed rarely.
        """
        if self.rank != 0:
            return
        running = _running_statistics(self.model)
        self.calibrate()
        state = {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "scheduler": self.scheduler.state_dict(), "step": self.step,
                 "config": self.config.to_json(), "labels": self.data.vocab.labels,
                 "template_sha256": self.data.shards.template_sha256,
                 "running_statistics": running, "rng": _rng_state(self.device)}  # fmt: skip
        try:
            checkpoint.save(os.path.join(self.out, CHECKPOINT), state)  # atomic, with its sha256
        finally:
            _set_running_statistics(self.model, running)  # the calibration is the checkpoint's, not training's

    # -- steps ------------------------------------------------------------------------

    def noise(self, items):
        """The sampling noise of each shape at this step, from (seed, step, shape).

        Returns ``(B, 2, latent)`` for the shape codes and ``(P, feat)`` for the part codes
        (the items' parts in order).
        """
        c = self.config
        rngs = [np.random.default_rng([self.options.seed, self.step, self.data.position[it.shape_id]]) for it in items]
        codes = np.stack([rng.standard_normal((2, c.latent)) for rng in rngs])
        parts = np.concatenate([rng.standard_normal((len(it.centers), c.feat)) for rng, it in zip(rngs, items)])
        return tuple(torch.as_tensor(x, dtype=torch.float32, device=self.device) for x in (codes, parts))

    def local_items(self, step):
        o = self.options
        size = min(o.batch_size, len(self.data)) if self.world == 1 else o.batch_size
        idx = batch_indices(len(self.data), size, step, o.seed)
        share = size // self.world
        return [self.data[i] for i in idx[self.rank * share : (self.rank + 1) * share]]

    def step_inputs(self, step):
        """A step's shapes and batches, ``(items, batch, pair)``; ``pair`` (the cycle's) is None
        where the step does not cycle."""
        o = self.options
        items = self.local_items(step)
        seed = [o.seed, step, self.rank]
        batch = collate(items, o.vertex_parts // self.world, seed=seed, device=self.device)
        cycling = self.config.cycle and len(items) > 1 and step >= max(o.part_vae_first, o.cycle_after)
        pair = collate(pair_items(items), o.vertex_parts // self.world, seed=seed + [1], device=self.device,
                       features=False) if cycling else None  # fmt: skip
        return items, batch, pair

    def _inputs(self, step):
        """:meth:`step_inputs`, made in a background thread during the step before (the
        shards' reads on the first epoch, and collating, about 3% of a cycle step, overlap
        the network's work), and the next step's started."""
        ahead, self._ahead = self._ahead, None
        inputs = ahead[1].result() if ahead is not None and ahead[0] == step else self.step_inputs(step)
        if self.prefetch and step + 1 < self.options.steps:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dsgnet-inputs")
            self._ahead = (step + 1, self._pool.submit(self.step_inputs, step + 1))
        return inputs

    def train_step(self):
        """One optimiser step; returns the logged record (rank 0's view of the global batch)."""
        o, t0 = self.options, time.perf_counter()
        self.model.train()
        items, batch, pair = self._inputs(self.step)
        parts_only = self.step < o.part_vae_first
        noise, part_noise = self.noise(items)
        out = self.model(batch, pair, noise=noise, part_noise=part_noise, parts_only=parts_only)
        if not torch.isfinite(out["loss"]):
            raise FloatingPointError(f"step {self.step + 1}: the loss is {out['loss'].item()}; lower --lr")
        self.optimizer.zero_grad(set_to_none=False)
        out["loss"].backward()
        terms = {k: v.item() for k, v in out["terms"].items()}
        if self.world > 1:
            _average_gradients(self.model)
            self.model.sync_slot_counts()
            terms = _average_scalars(terms)
        self.optimizer.step()
        lr = self.scheduler.get_last_lr()[0]
        self.scheduler.step()
        self.step += 1
        seconds = time.perf_counter() - t0
        w = self.config.weights
        record = {"step": self.step, "loss": sum(w[k] * v for k, v in terms.items()), **terms, "lr": lr,
                  "seconds": seconds, "shapes_per_s": len(items) * self.world / seconds}  # fmt: skip
        return record

    @torch.no_grad()
    def evaluate(self):
        """Held-out reconstruction (teacher-forced, codes = means): geometry and vertex error."""
        self.model.eval()
        items = [shape_item(self.data.shards.get(i), self.data.vocab) for i in self.eval_ids]
        batch = collate(items, None, device=self.device)
        out = self.model(batch)
        v = out["shape_terms"]["vertex"].sum() / max(1, len(batch.centers))
        return {"eval_geometry": out["terms"]["geometry"].item(), "eval_box": out["terms"]["box"].item(),
                "eval_vertex_rms": torch.sqrt(v).item()}  # fmt: skip

    def train(self, progress=None):
        """Step to ``options.steps`` (or the time limit); returns every record of ``metrics.jsonl``.
        Holds ``out``'s lock while it runs (when the Run was made with ``lock``) and releases it at the end."""
        self._hold_lock()
        try:
            return self._train(progress)
        finally:
            self.close()

    def _train(self, progress):
        o = self.options
        metrics = open(os.path.join(self.out, METRICS), "a") if self.rank == 0 else None
        board = tensorboard.open_board(self) if self.rank == 0 else None  # RUN/tensorboard/, if installed
        start, cpu_start = time.monotonic(), time.process_time()
        try:
            while self.step < o.steps:
                record = self.train_step()
                due = self.step % o.eval_every == 0 or self.step in (1, o.steps) if o.eval_every else False
                if due and self.rank == 0:
                    record.update(self.evaluate())
                if metrics:
                    metrics.write(json.dumps(record) + "\n")
                    metrics.flush()
                if board:
                    board.add(record)
                if progress:
                    progress(record)
                over = (o.time_limit > 0 and time.monotonic() - start > o.time_limit) or (
                    o.cpu_time_limit > 0 and time.process_time() - cpu_start > o.cpu_time_limit)
                out_of_time = (o.time_limit > 0 or o.cpu_time_limit > 0) and _agree(over, self.world)
                if self.step % o.checkpoint_every == 0 or self.step == o.steps or out_of_time:
                    self.save()
                if out_of_time:
                    self.log(f"time limit reached after step {self.step}")
                    break
        finally:
            if self._pool is not None:
                self._pool.shutdown(cancel_futures=True)
                self._pool, self._ahead = None, None
            if metrics:
                metrics.close()
            if board:
                board.close()
        if self.rank == 0:
            plot_metrics(os.path.join(self.out, METRICS), os.path.join(self.out, "loss.png"))
        return read_metrics(os.path.join(self.out, METRICS))


# -- state between steps --------------------------------------------------------------------


def _running_statistics(model):
    """Copies of every :class:`~dsgnet.nn.LatentNorm`'s running mean and variance, ``{name: (latent,)}``."""
    return {f"{name}.{key}": getattr(module, key).detach().clone()
            for name, module in model.named_modules() if isinstance(module, LatentNorm)
            for key in ("running_mean", "running_var")}  # fmt: skip


def _set_running_statistics(model, stats):
    """Put back what :func:`_running_statistics` copied."""
    buffers = dict(model.named_buffers())
    with torch.no_grad():
        for name, value in stats.items():
            buffers[name].copy_(value)


def _zero_gradients_of_stepped(optimizer):
    """Zero gradients for the parameters the optimiser has stepped, as an uninterrupted run has them.

    Steps zero the gradients and keep them (``zero_grad(set_to_none=False)``), so there a
    parameter that once had a gradient still has one in a step that gives it none, and
    Adam moves it on its moments; a resumed process starts without gradients, and Adam
    would skip it.
    """
    for group in optimizer.param_groups:
        for p in group["params"]:
            if p.grad is None and optimizer.state.get(p):
                p.grad = torch.zeros_like(p)


def _rng_state(device):
    """torch's random state: the CPU generator's and, on CUDA, the device's (nothing draws
    from them after the initial weights today; a layer that does would still resume exactly)."""
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state, device):
    torch.set_rng_state(state["cpu"].cpu())
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


# -- distributed ----------------------------------------------------------------------------


def _dist_info():
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def init_distributed(device):
    """Join the process group torchrun describes (no-op when not started by torchrun)."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or torch.distributed.is_initialized():
        return
    backend = "nccl" if str(device).startswith("cuda") else "gloo"
    torch.distributed.init_process_group(backend)
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))


def _agree(flag, world):
    """Rank 0's decision, on every rank (so all stop at the same step)."""
    if world == 1:
        return flag
    t = torch.tensor([float(flag)])
    torch.distributed.broadcast(t, 0)
    return bool(t.item())


def _average_gradients(model):
    world = torch.distributed.get_world_size()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    torch.distributed.all_reduce(flat)
    flat /= world
    offset = 0
    for g in grads:
        g.copy_(flat[offset : offset + g.numel()].view_as(g))
        offset += g.numel()


def _average_scalars(values):
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    torch.distributed.all_reduce(t)
    t /= torch.distributed.get_world_size()
    return dict(zip(keys, t.tolist()))


# -- metrics files --------------------------------------------------------------------------


def read_metrics(path):
    """The records of a ``metrics.jsonl`` (a truncated last line is skipped)."""
    records = []
    with open(path) as f:
        for line in f:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return records


def _truncate_metrics(path, step):
    """Keep the records up to ``step``: a resumed run rewrites what came after its checkpoint."""
    if not os.path.exists(path):
        return
    kept = [r for r in read_metrics(path) if r["step"] <= step]
    text = "".join(json.dumps(r) + "\n" for r in kept)
    write_atomic(path, lambda fh: fh.write(text))


def plot_metrics(path, png):
    """The loss curve (log scale, smoothed) and the held-out reconstruction error, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(path)
    if not records:
        return
    steps = np.array([r["step"] for r in records])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    for key in ("loss", "geometry", "box", "vertex", "cycle_recon"):
        values = np.array([r.get(key, math.nan) for r in records], dtype=float)
        if np.isfinite(values).any():
            ax.plot(steps, values, alpha=0.25, lw=0.8)
            ax.plot(steps, _smooth(values), label=key, color=ax.lines[-1].get_color())
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title("training loss terms (unweighted; loss = weighted sum)")
    ax.legend(fontsize=8)
    ev = [(r["step"], r["eval_vertex_rms"]) for r in records if "eval_vertex_rms" in r]
    ax = axes[1]
    if ev:
        ax.plot(*zip(*ev), marker="o")
    ax.set_xlabel("step")
    ax.set_title("held-out reconstruction: RMS vertex error")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def _smooth(values, window=20):
    out = np.empty_like(values)
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1) : i + 1]
        chunk = chunk[np.isfinite(chunk)]
        out[i] = chunk.mean() if len(chunk) else math.nan
    return out
