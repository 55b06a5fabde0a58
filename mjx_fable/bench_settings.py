"""Split into `mjx_fable.bench.settings`, `.warm_start`, `.backends` and `.sweep` (issue 19); the old
names keep working, with a DeprecationWarning, for one release."""

from mjx_fable import _deprecated
from mjx_fable.bench import backends, settings, sweep, warm_start

_deprecated.warn_moved(__name__)


def __getattr__(name: str):
    return _deprecated.moved_name(__name__, name, backends, settings, sweep, warm_start)
