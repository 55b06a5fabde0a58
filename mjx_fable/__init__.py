"""mjx_fable: the Massi et al. (2019) Fable quadruped study, vectorised in JAX/MJX.

Library API (see README):

    cfg = mjx_fable.config.load("configs/quick.yaml")
    problem = mjx_fable.evolve.build_problem(cfg)          # robot, variants, jitted evaluator
    metrics, trace = problem.evaluate(problem.model, problem.variants, params, key)
"""

import contextlib
import io

# mujoco-mjx prints "Failed to import warp" on import when its optional Warp backend is absent;
# the JAX backend used here does not need it, so keep that line out of users' output.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401

__version__ = "0.1.0"
