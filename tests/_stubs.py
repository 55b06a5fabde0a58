"""A cheap stand-in for the rollout, for tests of the evolution's bookkeeping (logs, checkpoints,
resume, faults): the strategy, decoding, logging and files are the real ones, only the physics is
replaced by `distance_fn`. Run as a script it is `mjx-fable` with the stub evaluator (for tests that
kill a real process): `python tests/_stubs.py evolve --out DIR ...`."""

import sys

import jax
import jax.numpy as jnp

from mjx_fable import cli, rollout

from mjx_fable import problem as problem_lib


def stub_problem(problem, distance_fn):
    """The problem with its evaluator replaced by `distance_fn(params, P, V, key) -> (distance, invalid)`."""

    def evaluate(model, variants, params, key):
        p, v = params.cpg.mu.shape[0], variants.hip_damping.shape[0]
        distance, invalid = distance_fn(params, p, v, key)
        zeros = jnp.zeros((p, v))
        fields = dict(distance=distance, forward=distance, distance_until_fall=distance, rmse=jnp.full((p, v), jnp.nan),
                      rmse_legs=jnp.zeros((p, v, 4)), rmse_window=jnp.full((p, v), jnp.nan),
                      share=jnp.zeros((p, v, 3)), share_window=jnp.zeros((p, v, 3)),
                      n_rfs_max=jnp.zeros((p, v, 4), jnp.int32), n_overflow=jnp.zeros((p, v, 4), jnp.int32),
                      mean_abs_torque=zeros, min_up=zeros + 1, fallen=zeros > 1, invalid=invalid)
        # Metrics the bookkeeping never reads are zero (so a new metric does not break the stub).
        return rollout.Metrics(**{name: fields.get(name, zeros) for name in rollout.Metrics._fields}), None

    return problem._replace(evaluate=evaluate)


def bowl(params, p, v, key):
    """A smooth landscape (best at omega = 4 rad/s) with key-dependent noise, so keys and genomes matter."""
    d = -jnp.sum((params.cpg.omega - 4.0) ** 2, axis=-1)[:, None] + 0.01 * jax.random.normal(key, (p, v))
    return d, jnp.zeros((p, v), bool)


def use_bowl(monkeypatch=None):
    """Make problem_lib.build_problem return the bowl stub (via monkeypatch in tests, directly in a script)."""
    real = problem_lib.build_problem

    def build(cfg):
        return stub_problem(real(cfg), bowl)

    if monkeypatch is None:
        problem_lib.build_problem = build
    else:
        monkeypatch.setattr(problem_lib, "build_problem", build)


if __name__ == "__main__":
    use_bowl()  # (cli.main enables the compilation cache itself)
    sys.exit(cli.main(sys.argv[1:]))
