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


class ClusterError(ValueError):
    """A bad --coordinator / --num-processes / --process-id, or a cluster that could not be formed
    (mjx_fable.cluster)."""


class PeerLost(ClusterError):
    """Another process of a run over several went away during an exchange: printed as one line, exit status
    EXIT_PEER_LOST (the run resumes from its last checkpoint)."""


EXIT_PEER_LOST = 75  # EX_TEMPFAIL: the run stopped because another process did; --resume continues it
