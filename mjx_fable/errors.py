"""The error a user's input raises: `ConfigError` (config keys, bounds, options, environment variables).

It sits at the bottom of the package, so that any module may raise it without importing the config layer
above it (`mjx_fable.config` re-exports it as `config.ConfigError`). The command line prints it as one
line naming the problem, exit status 2; `files.FileError` is its sibling for files.
"""


class ConfigError(ValueError):
    """A configuration problem; the message names the key."""
