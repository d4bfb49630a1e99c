"""Exceptions raised for bad input.

Every error that a user can cause carries the offending input and the reason, so a
command line can print it as one line (``click.ClickException``) and a batch job can
log it and go on with the next shape.
"""


class AcapkitError(Exception):
    """Base class: an input the toolkit cannot work with."""


class InputError(AcapkitError, ValueError):
    """An input exists but is unusable (wrong shape, NaNs, degenerate, ...).

    Parameters
    ----------
    source : str
      What the input is (a file name, an argument name, a shape id).
    reason : str
      Why it is unusable.
    """

    def __init__(self, source, reason):
        self.source = str(source)
        self.reason = str(reason)
        super().__init__(f"{self.source}: {self.reason}")


class MeshReadError(InputError):
    """A mesh file is missing, unreadable or holds no usable triangles."""
