# The paper's adapt-after-evo evolution (Massi et al. 2019, Sect. 2.4 and 3): CPG (Table 1) + PID
# gains (Table 2) evolved by CMA-ES, 16 generations x 10 individuals x 120 s, nominal robot.
# These are exactly the embedded defaults (mjx-fable evolve with no --config runs the same job).
name: adapt_after_evo
robot:
  timestep: 0.002
  control_period: 0.01
  solver: newton
  cone: elliptic
  iterations: 8
  ls_iterations: 8
  fixed_joint_deg: 90.0
  armature: 0.001
  hip_frictionloss: 0.1
  leg_inertial: sdf
  hip_convention: nrp
  foot: box
  torso_contact: true
  backend: auto  # auto: native MuJoCo on a CPU, MJX on a GPU (mjx | native | auto)
rollout:
  duration: 120.0
  window_start: 0.0
  window_end: null
  trace_every: 0
  cpg_r0: 0.1
  coupling: 5.0
  gamma: 4.0
  controller: pid
  rmse_window_start: null
pid:
  kp: 0.81
  ki: 0.005
  kd: 0.04
cerebellum:
  max_rfs: 128
  init_D: 0.7
  init_alpha: 500.0
  w_gen: 0.6
  add_threshold: 0.95
  beta: 0.07
  update_chunk: 0       # 0: every field slot per LWPR update; 16: only the gated ones, 16 at a time (CPU: faster at B >= 64)
variants:
  hip_damping:
  - 0.15
  noise_level:
  - 0.0
  friction:
  - 1.0
  random_robots: 0
  random_seed: 0
  random_damping:
  - 0.08
  - 0.25
  random_noise:
  - 0.0
  - 0.1
evolve:
  strategy: CMA_ES
  generations: 16
  population: 10
  sigma_init: 0.3
  evolve_pid: true
  n_runs: 1
  seed: 0
  fitness: mean
  fitness_quantile: 0.25
  learning_rate: 0.05  # Open_ES only (optax Adam on the mean)
  shard: false         # true: split the population over all devices
