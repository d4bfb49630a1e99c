"""The ``dsgnet`` command line: training, the applications and the benchmarks."""

import click

from acapkit.cli import logs
from acapkit.version import __version__
from dsgnet.cli import apps, train


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="dsgnet")
def main():
    """dsgnet: DSG-Net on acapkit shards (torch).

    Run `dsgnet COMMAND --help` for what a command reads and writes.
    """
    logs.install()


for _command in (train.info, train.train, train.demo, apps.reconstruct, apps.generate, apps.interpolate, apps.grid,
                 apps.mix, apps.explore, apps.evaluate):
    main.add_command(_command)
