"""``python -m acapkit``: the ``acapkit`` command line."""

from acapkit.cli import main

main()
