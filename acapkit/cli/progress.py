"""Progress on stderr for long commands: count, rate and ETA, the one implementation.

Built on tqdm (``tqdm.auto``: a live bar on a terminal, a widget in a notebook). Where
stderr is not a terminal (logs, CI) a plain line at every tenth of the work instead of
carriage-return redraws, so a log file stays readable and long runs still show that
they move. Library code never prints: it takes a ``progress`` callback and the command
line passes :meth:`Progress.advance`.
"""

import math
import sys

import click
from tqdm.auto import tqdm


class _Lines:
    """A stream for tqdm that turns each redraw (``\\r`` + status) into one line of a log."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text):
        for part in text.replace("\n", "\r").split("\r"):
            if part.strip():
                self.stream.write(part.rstrip() + "\n")

    def flush(self):
        self.stream.flush()


class Progress:
    """Count, rate and ETA of ``total`` steps.

    Parameters
    ----------
    total : int
    quiet : bool      print nothing
    label : str       what is counted ("shapes"); may be changed while running
    """

    def __init__(self, total, quiet=False, label=""):
        self.total, self.count, self.quiet = total, 0, quiet
        self.live = not quiet and sys.stderr.isatty()
        self._label = label
        self._bar = None
        if quiet:
            return
        options = {"total": total, "desc": label or None, "unit": "", "leave": not self.live, "dynamic_ncols": True}
        if not self.live:  # a line per tenth, never a timed redraw, and no "0/N" line before any work
            options.update(file=_Lines(sys.stderr), miniters=max(1, total // 10), mininterval=0,
                           maxinterval=math.inf, ascii=True, delay=1e-9)  # fmt: skip
        else:
            options.update(file=sys.stderr)
        self._bar = tqdm(**options)

    @property
    def label(self):
        return self._label

    @label.setter
    def label(self, text):
        self._label = text
        if self._bar is not None:
            self._bar.set_description_str(text, refresh=False)

    def echo(self, line, err=False):
        """Print an output line without breaking the status line."""
        if self.live and self._bar is not None:
            self._bar.clear()
            click.echo(line, err=err)
            self._bar.refresh()
        else:
            click.echo(line, err=err)

    def advance(self, n=1):
        self.count += n
        if self._bar is not None:
            self._bar.update(n)

    def status(self):
        """``count/total label  rate/s  ETA s``, as one line of text."""
        if self._bar is None:
            return f"{self.count}/{self.total}"
        d = self._bar.format_dict
        rate = d["rate"] or (self.count / d["elapsed"] if d["elapsed"] > 0 else 0.0)
        eta = (self.total - self.count) / rate if rate > 0 else 0.0
        label = f" {self._label}" if self._label else ""
        return f"{self.count}/{self.total}{label}  {rate:.2f}/s  ETA {eta:.0f} s"

    def done(self):
        if self._bar is not None:
            if not self.live:  # the last count once, without close() printing it again
                if self._bar.last_print_n != self._bar.n:
                    self._bar.refresh()
                self._bar.leave = False
            self._bar.close()
            self._bar = None
