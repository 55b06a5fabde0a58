"""Import the package before any test module computes with jax: mjx_fable's import sets the XLA:CPU
workaround for jaxlib 0.10.2 (see mjx_fable/__init__.py), which only acts before the first computation.
The persistent compilation cache is on (mjx_fable.cache), so programs that several tests compile, and
reruns of the suite, load from disk instead of compiling again."""

import mjx_fable  # noqa: F401
from mjx_fable import cache

cache.enable()
