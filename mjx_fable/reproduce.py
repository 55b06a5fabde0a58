"""Moved to `mjx_fable.study.reproduce` (issue 19); this path keeps working, with a DeprecationWarning, for one release."""

from mjx_fable import _deprecated
from mjx_fable.study import reproduce as _new

_deprecated.alias(__name__, _new)
