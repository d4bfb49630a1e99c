"""The ``acapkit`` command line.

Commands are thin: parse, call one library function, print. Each topic defines its
commands in its own module; :data:`main` gathers them.

Commands that compose several layers (``preprocess`` and ``demo`` run the staged
pipeline) live in the layer above, :mod:`pipelines`, and join this group through the
``acapkit.commands`` entry-point group of the installed metadata: acapkit never imports
them by name, so the layers still point down (docs/design.md) while ``acapkit preprocess``
and ``python -m acapkit preprocess`` work as one command line.
"""

import functools
from importlib import metadata

import click

from acapkit.cli import geometry, importer, logs, register, semantics, shards, synchair, tree, view
from acapkit.version import __version__

#: Entry-point group through which other installed packages add commands.
PLUGIN_GROUP = "acapkit.commands"


class _Group(click.Group):
    """acapkit's own commands, then those registered under :data:`PLUGIN_GROUP`."""

    @functools.cached_property
    def _plugins(self):
        return {ep.name: ep for ep in metadata.entry_points(group=PLUGIN_GROUP)}

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(self._plugins))

    def get_command(self, ctx, name):
        command = super().get_command(ctx, name)
        if command is None and name in self._plugins:
            command = self._plugins[name].load()
        return command


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="acapkit")
def main():
    """acapkit: part meshes -> oriented boxes -> ACAP features -> DSG-Net shards.

    Run `acapkit COMMAND --help` for what a command reads, writes and how long it takes.
    Every command accepts --quiet; errors are one line naming the input and the reason,
    with a non-zero exit code.
    """
    logs.install()


for _command in (
    geometry.template, geometry.obb_command, geometry.encode, geometry.decode, register.register,
    shards.inspect, shards.export, shards.import_dsgnet_command, semantics.semantics_command,
    synchair.synchair_command, tree.tree, tree.tree_distance_command, importer.import_parts_command, view.view,
):  # fmt: skip
    main.add_command(_command)
