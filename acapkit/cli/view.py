"""``acapkit view``: look at a part, a registered part or a shard shape."""

import click

from acapkit.errors import AcapkitError


@click.command()
@click.argument("target", type=click.Path(exists=False))
@click.argument("shape_id", required=False)
@click.option("--registered", is_flag=True,
              help="From shards: the stored registered vertices, not the decoded features.")
@click.option("--png", "png", type=click.Path(dir_okay=False), default=None,
              help="Write a picture here instead of opening a window (headless, no Open3D needed).")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def view(target, shape_id, registered, png, quiet):
    """Show TARGET: a mesh file (a part, a registered part) or SHAPE_ID of a shard folder.

    Opens an interactive Open3D window (the [viz] extra: pip install 'acapkit[viz]'; on
    Debian it also needs `apt-get install libusb-1.0-0`). With --png, renders the same
    scene to a PNG instead. Under a second, plus the window's own start.
    """
    from acapkit import render
    from acapkit.render.window import show
    from acapkit.shards.export import scene

    try:
        meshes, colors, title = scene(target, shape_id, registered)
        if png:
            render.render(png, meshes, colors, title=title)
        else:
            show(meshes, colors, title)
    except AcapkitError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"{exc.filename or png}: cannot write ({exc.strerror})") from None
    if png and not quiet:
        click.echo(f"wrote {png}: {title}")
