"""Progress on stderr for long commands: count, rate and ETA.

On a terminal, one live status line kept below the output; elsewhere (logs, CI) a line
at every tenth of the work, so long runs still show that they move.
"""

import sys
import time

import click


class Progress:
    """Count, rate and ETA of ``total`` steps.

    Parameters
    ----------
    total : int
    quiet : bool      print nothing
    label : str       what is counted ("shapes")
    """

    def __init__(self, total, quiet=False, label=""):
        self.total, self.count, self.start = total, 0, time.monotonic()
        self.quiet, self.label = quiet, label
        self.live = not quiet and sys.stderr.isatty()
        self._next_report = max(1, total // 10)

    def echo(self, line, err=False):
        """Print an output line without breaking the status line."""
        if self.live:
            click.echo("\r\033[K", nl=False, err=True)  # clear the status line first
        click.echo(line, err=err)

    def advance(self, n=1):
        self.count += n
        if self.quiet:
            return
        if self.live:
            click.echo(f"\r\033[K{self.status()}", nl=False, err=True)
        elif self.count >= self._next_report or self.count == self.total:
            click.echo(self.status(), err=True)
            self._next_report = self.count + max(1, self.total // 10)

    def status(self):
        elapsed = time.monotonic() - self.start
        rate = self.count / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.count) / rate if rate > 0 else 0.0
        label = f" {self.label}" if self.label else ""
        return f"{self.count}/{self.total}{label}  {rate:.2f}/s  ETA {eta:.0f} s"

    def done(self):
        if self.live:
            click.echo("\r\033[K", nl=False, err=True)
