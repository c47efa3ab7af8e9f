"""The add-on's one family of domain errors.

The operator turns an ``SHProbesError`` into ``self.report({'ERROR'}, ...)``; the CLI prints it
as one line and exits non-zero. Anything else escaping is a bug.
"""


class SHProbesError(Exception):
    """Base class: a failure the user can act on, with a message that says what and where."""


class BakeError(SHProbesError):
    """The bake could not run or could not finish; the scene has been restored."""


class BakeCancelled(BakeError):
    """The user cancelled the bake (Esc, Ctrl-C, SIGTERM); the scene has been restored."""


class ProbeFileError(SHProbesError, ValueError):
    """A probe volume file is unreadable, inconsistent or unsupported; the message names the file."""
