"""The ``acapkit`` command line.

Commands are thin: parse, call one library function, print. Each topic adds its
commands to :data:`main` in its own module, imported below.
"""

import click

from acapkit import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="acapkit")
def main():
    """acapkit: part meshes -> oriented boxes -> ACAP features -> DSG-Net shards.

    Run `acapkit COMMAND --help` for what a command reads, writes and how long it takes.
    Every command accepts --quiet; errors are one line naming the input and the reason,
    with a non-zero exit code.
    """


# Register commands: each module attaches its commands to `main`. `preprocess` composes
# every stage, so it lives in `pipelines`, the layer above acapkit: the command line is
# where the layers meet.
import pipelines.cli  # noqa: E402,F401
from acapkit.cli import geometry, register, shards, synchair, tree  # noqa: E402,F401
