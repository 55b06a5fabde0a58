# The paper's adapt-after-evo evolution (Massi et al. 2019, Sect. 2.4 and 3): CPG (Table 1) + PID
# gains (Table 2) evolved by CMA-ES, 16 generations x 10 individuals x 120 s, nominal robot.
# These are exactly the embedded defaults (mjx-fable evolve with no --config runs the same job).
name: adapt_after_evo
robot:
  timestep: 0.002
  control_period: 0.02  # the NRP transfer functions' period (docs/decisions.md)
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
  actuator: gazebo_effort # gazebo_effort (the authors' summed apply_joint_effort jobs) | direct (docs/decisions.md "Actuator")
  effort_duration: 0.08   # s, each gazebo_effort job's duration
  collision: sdf_hulls    # sdf_hulls (the NRP model's collision meshes as convex hulls) | sdf_boxes | feet
  leg_order: sdf          # sdf (legs 1-4 where the NRP model's leg1..leg4 stand) | table1 (Table 1's names' sides)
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
  max_rfs: 32  # 1.5 x the most fields a leg grew in 120 s (scripts/measure_rf_capacity.py)
  init_D: 0.7
  init_alpha: 500.0
  w_gen: 0.6
  add_threshold: 0.95
  beta: 0.07
  update_chunk: 0       # 0: every field slot per LWPR update; m > 0: only the active ones, m at a time (no faster at K = 32 on the CPU; docs/decisions.md)
  # The loop as the DTU group's code runs it (docs/decisions.md, "The cerebellum as its authors' code runs it"):
  update_D: false         # no distance-metric learning (authors); diag_only and meta as the library's defaults
  diag_only: true
  meta: false
  lwpr_inputs: desired    # desired (the references: feedback-error learning) | measured (the paper's text, the authors' code)
  lwpr_target: clipped    # clipped | unclipped (the authors'; measured worse here)
  purkinje_order: after   # Eq. 8 from the r Eq. 9 just updated (authors) | before
  purkinje_fields: trusted  # p_k of the fields the prediction used (authors) | all
  purkinje_output: pl     # pl (Eq. 8) | dcn (the authors' deep-nuclear weight; diverges here)
  purkinje_antiwindup: false
  purkinje_leak: 0.001    # per-step decay of r: bounds |u_pl| (a measured departure)
  output_ramp: 5.0        # s: u_lwpr + u_pl faded into the command from 0 (a measured departure; 0 = the paper)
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
  fitness_draws: 1     # encoder-noise draws per individual and robot (1: the paper; > 1 needs variants.noise_level > 0)
  fitness_fall: until_fall  # until_fall (the distance walked until the torso flipped) | ignore (the plain distance)
  learning_rate: 0.05  # Open_ES only (optax Adam on the mean)
  shard: false         # true: split the population over all devices
