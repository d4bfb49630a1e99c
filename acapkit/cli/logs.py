"""The command lines' handler for the library's log: warnings and errors on stderr.

The libraries (``acapkit``, ``pipelines``, ``dsgnet``) log and never print; the package
attaches only a ``NullHandler``, so without a handler their warnings would be lost. The
command lines install this one: ``warning: <message>``, one line each, through
``click.echo`` (so it follows whatever stderr is current, as under ``CliRunner``).
"""

import logging

import click

#: The libraries whose records the command lines show.
LIBRARIES = ("acapkit", "pipelines", "dsgnet")


class _EchoHandler(logging.Handler):
    def emit(self, record):
        try:
            click.echo(f"{record.levelname.lower()}: {self.format(record)}", err=True)
        except Exception:  # noqa: BLE001 - logging must never raise into the caller
            self.handleError(record)


_HANDLER = _EchoHandler(level=logging.WARNING)


def install():
    """Show the libraries' warnings and errors on stderr (idempotent)."""
    for name in LIBRARIES:
        logger = logging.getLogger(name)
        if _HANDLER not in logger.handlers:
            logger.addHandler(_HANDLER)
