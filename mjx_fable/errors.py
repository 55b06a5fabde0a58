"""The errors a user's input raises: `ConfigError` (config keys, bounds, options, environment variables)
and `FileError` (a file the tool reads or writes), with `NewerFormatError`, a file of a newer format.

They sit at the bottom of the package, so that any module may raise them without importing the layers
above (`mjx_fable.config` re-exports ConfigError, `mjx_fable.files` FileError), and so that the command
line catches them without importing anything heavy. The command line prints them as one line naming
the problem, exit status 2.
"""


class ConfigError(ValueError):
    """A configuration problem; the message names the key."""


class FileError(ValueError):
    """A file the tool reads or writes is unusable; the message names the file and the problem."""


class NewerFormatError(FileError):
    """A file written in a newer format than this mjx_fable reads: refused, never replaced or worked around
    (a checkpoint's fallback to its previous one does not apply: the newer file would be overwritten)."""
