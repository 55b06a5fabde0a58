"""MJX physics: `robot.backend: mjx`, MuJoCo's JAX port stepping inside the rollout's own program.

The physics substeps of a control step are a `lax.scan` of `mjx.step` over the robot's `mjx.Model`,
which already carries the rollout's hip damping and current ground friction (robot.apply_variant,
robot.set_friction): the program stays on the JAX device, and a vmapped batch is one batched program
(a GPU pays at large batches; on a CPU native MuJoCo is faster, BENCHMARKS.md).
"""

import dataclasses

import jax
import mujoco
from mujoco import mjx

NAME = "mjx"


@dataclasses.dataclass(frozen=True, eq=False)
class Engine:
    """Steps one robot `substeps` times per control step with `mjx.step`.

    data0: the initial `mjx.Data` (the standing keyframe, forward-computed; dtypes as the step returns
    them). substeps: physics steps per control step.
    """

    data0: mjx.Data
    substeps: int
    name: str = NAME

    def initial_state(self, dtype) -> mjx.Data:
        """The standing keyframe (`dtype` is data0's already: it was put in the rollout's precision)."""
        return self.data0

    def step(self, state: mjx.Data, torque: jax.Array, damping: jax.Array, friction: jax.Array,
             model: mjx.Model) -> mjx.Data:
        """`substeps` physics steps of `model` with `torque` (nu,) held, or `torque` (substeps, nu) one row
        per substep. The damping and friction are read from `model` (the rollout wrote them there)."""
        if torque.ndim == 1:
            state, _ = jax.lax.scan(lambda d, _: (mjx.step(model, d), None), state.replace(ctrl=torque), None,
                                    length=self.substeps)
        else:
            state, _ = jax.lax.scan(lambda d, u: (mjx.step(model, d.replace(ctrl=u)), None), state, torque)
        return state


def build(m: mujoco.MjModel, index, substeps: int, data0: mjx.Data) -> Engine:
    """The MJX engine of model `m` (registry signature, mjx_fable.physics.ENGINES; `index` unused)."""
    return Engine(data0=data0, substeps=int(substeps))
