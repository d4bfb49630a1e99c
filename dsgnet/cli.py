"""The ``dsgnet`` command line (training and applications arrive with the model)."""

import time

import click

from dsgnet import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="dsgnet")
def main():
    """dsgnet: DSG-Net on acapkit shards (torch).

    Run `dsgnet COMMAND --help` for what a command reads and writes.
    """


@main.command()
@click.option("--device", default="cpu", show_default=True, help="Torch device to check (cpu, cuda, cuda:1 ...).")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing; the exit code tells.")
def info(device, quiet):
    """Check the torch setup: versions, the device, and the differentiable ACAP decode.

    Decodes a built-in part with the torch port and with acapkit's numpy decode and
    fails (exit 1) if they differ by more than 1e-5. A few seconds.
    """
    import numpy as np
    import torch

    from acapkit import acap
    from acapkit.demo import demo_part
    from acapkit.template import get_template
    from dsgnet.acap_torch import ACAPDecoder

    try:
        dev = torch.device(device)
        torch.zeros(1, device=dev)
    except (RuntimeError, AssertionError) as exc:
        raise click.ClickException(f"device {device}: not available ({exc})") from None
    template = get_template()
    features = acap.encode(template.vertices, template.faces, demo_part())
    expected = acap.decode(features)
    decoder = ACAPDecoder().to(dev)
    x = torch.tensor(features[None], dtype=torch.float32, device=dev)
    decoder(x)  # builds the device-side solver once
    t = time.perf_counter()
    got = decoder(x)[0].cpu().double().numpy()
    elapsed = time.perf_counter() - t
    error = float(np.abs(got - expected).max())
    if not quiet:
        click.echo(f"dsgnet {__version__}, torch {torch.__version__}, device {dev}")
        click.echo(f"torch ACAP decode vs numpy: max |diff| {error:.2e} (float32), {elapsed * 1e3:.1f} ms")
    if error > 1e-5:
        raise click.ClickException(f"torch decode differs from numpy by {error:.2e} (> 1e-5)")
