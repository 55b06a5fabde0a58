"""Import the package before any test module computes with jax: mjx_fable's import sets the XLA:CPU
workaround for jaxlib 0.10.2 (see mjx_fable/__init__.py), which only acts before the first computation."""

import mjx_fable  # noqa: F401
