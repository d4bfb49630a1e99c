"""Structure of one shape, geometry of another: DSG-Net's disentangled mixing from Python.

Loads a trained run (``dsgnet train SHARDS --out RUN``, or ``dsgnet demo``'s ``demo/run``)
and decodes the structure code of shape A with the geometry code of shape B. Without
``--run`` it first trains a tiny run itself (four SynChair shapes, a narrow network, a
few steps: it shows the calls, not a good model; ``dsgnet demo --steps 200`` gives one).
Writes ``OUT/mix_from_python.png`` (A, B and the mix) and the mix's meshes in ``OUT/mix/``.

    python examples/mix_from_python.py [--run RUN --structure A --geometry B] [--out examples-out]

About 30 seconds on 2 cores with the tiny run.
"""

import argparse
import os

import acapkit
import dsgnet
from acapkit import render
from acapkit.datasets import synchair


def tiny_run(out, steps):
    """Four SynChair shapes -> shards -> a narrow DSG-Net trained for ``steps`` steps; the run folder."""
    from dsgnet.model import Config
    from pipelines.preprocess import preprocess

    shapes, shards, run = (os.path.join(out, name) for name in ("synchair", "shards", "run"))
    if not os.path.exists(os.path.join(run, "checkpoint.pt")):
        synchair.generate(shapes, structures=[0, 21], variations=2, workers=1)
        preprocess(shapes, shards, workers=2, log=lambda line: None)
        config = Config(feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(8, 4))
        options = dsgnet.TrainOptions(steps=steps, batch_size=4, eval_every=0, checkpoint_every=steps,
                                      vertex_parts=8)  # fmt: skip
        dsgnet.TrainRun(shards, run, options, config, log=lambda *_: None).train()
        print(f"trained a tiny run for {steps} steps: {run}")
    return run


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a trained run folder; default: train a tiny one in OUT/run")
    parser.add_argument("--structure", default=None, help="shape id giving the structure (default: the first)")
    parser.add_argument("--geometry", default=None, help="shape id giving the geometry (default: the last)")
    parser.add_argument("--steps", type=int, default=10, help="training steps of the tiny run")
    parser.add_argument("--out", default="examples-out", help="folder for the picture and meshes")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    try:
        run = dsgnet.load_run(args.run or tiny_run(args.out, args.steps))
    except acapkit.InputError as exc:  # not a run folder, shards missing, a checkpoint of another network
        raise SystemExit(f"error: {exc}") from None
    a = args.structure or run.shards.ids[0]
    b = args.geometry or run.shards.ids[-1]
    mixed = dsgnet.mix(run, structure=a, geometry=b)  # ShapeGeometry: vertices (P, 5402, 3), labels, tree
    files = dsgnet.save(mixed, os.path.join(args.out, "mix"))
    print(f"{run.name} (step {run.step}): structure of {a} + geometry of {b} -> {mixed.n_parts} parts, "
          f"{len(files)} files in {os.path.join(args.out, 'mix')}")

    faces = acapkit.template().faces
    cells = []
    for title, shape in ((f"structure: {a}", dsgnet.stored(run, a)), (f"geometry: {b}", dsgnet.stored(run, b)),
                         (f"mix: {mixed.n_parts} parts", mixed)):  # fmt: skip
        cells.append({"meshes": [(v, faces) for v in shape.vertices],
                      "colors": [render.label_color(s) for s in shape.semantic_ids], "title": title})  # fmt: skip
    picture = os.path.join(args.out, "mix_from_python.png")
    render.render_grid(picture, cells, ncols=3, cell_size=280)
    print(f"wrote {picture}")
    return mixed


if __name__ == "__main__":
    main()
