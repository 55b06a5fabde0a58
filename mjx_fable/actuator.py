"""What reaches a hip from the command the controller sends: `robot.actuator`.

The controller emits one command per control period (N m, already clipped to the motor limit). The
actuator model maps the commands sent so far to the torque each physics substep applies:

* ``direct``: the command is held over the control period's substeps (a MuJoCo torque motor).
* ``gazebo_effort``: what the DTU group's NRP transfer functions got from Gazebo. They sent every command
  with ``/gazebo/apply_joint_effort`` and a duration of 0.08 s (``controller.py`` L85 and L349 of
  stolu/DTU_Neurorobotics ``analog_cerebellum/NRP/feed_forward/fable_robot/macca_12062018/experiment``)
  while a new command came every control period. gazebo_ros's ``forceJointSchedulerSlot`` keeps every
  such job and, at each physics step whose (already advanced) sim time t satisfies
  start <= t <= start + duration, calls ``Joint::SetForce``, which truncates that one effort to the
  joint's effort limit (``CheckAndTruncateForce``) and *adds* it to the efforts of the other jobs. So
  the substep ending at time t_k + (s + 1) h of control step k applies

      tau_s = sum_j  clip(u_{k-j}, +-limit) * [ j T + (s + 1) h <= duration ]

  with T the control (command) period and h the physics timestep: at T = 20 ms and 80 ms, four commands
  overlap at every substep, and the applied torque can reach 4 x 1.56 N m. Whether this is what acted in
  the paper's simulation is a hypothesis (docs/decisions.md, "Actuator"); the semantics above are Gazebo's.

Both are one static weight matrix A (substeps, J) over the last J commands (newest first), built here
once; the rollout carries the J commands and applies ``A @ history`` (tested on a hand-computed sequence
in tests/test_actuator.py). ``direct`` is A = ones((substeps, 1)).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

ACTUATORS = ("direct", "gazebo_effort")
_EPS = 1e-9  # s, float slack on the job-window comparison (Gazebo compares exact integer nanoseconds)


def weights(actuator: str, duration: float, control_period: float, timestep: float) -> np.ndarray:
    """A (substeps, J): row s weights the commands of the last J control steps (column 0 = this step's)
    into the torque of substep s. ``duration`` (s) is read only by ``gazebo_effort``."""
    substeps = int(round(control_period / timestep))
    if actuator == "direct":
        return np.ones((substeps, 1))
    if actuator != "gazebo_effort":
        raise ValueError(f"robot.actuator: must be one of {list(ACTUATORS)}, got {actuator!r}")
    if not duration >= timestep - _EPS:
        raise ValueError(f"robot.effort_duration: must be >= robot.timestep={timestep} s "
                         f"(Gazebo applies a job for at least one step), got {duration}")
    n_jobs = int(math.floor((duration - timestep + _EPS) / control_period)) + 1
    j = np.arange(n_jobs)[None, :]
    s = np.arange(substeps)[:, None]
    return (j * control_period + (s + 1) * timestep <= duration + _EPS).astype(np.float64)


def peak_gain(a: np.ndarray) -> float:
    """Most commands any substep sums: the applied torque's bound is this times the motor limit."""
    return float(np.max(np.sum(a, axis=1)))


def init(a: np.ndarray, n_hips: int, dtype) -> jax.Array:
    """No command sent yet: (J, n_hips) zeros."""
    return jnp.zeros((a.shape[1], n_hips), dtype)


def step(a: np.ndarray, history: jax.Array, command: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Send `command` (4,) N m: (new history (J, 4), applied torque per substep (substeps, 4))."""
    history = jnp.concatenate([command[None], history[:-1]], axis=0)
    return history, jnp.asarray(a, history.dtype) @ history
