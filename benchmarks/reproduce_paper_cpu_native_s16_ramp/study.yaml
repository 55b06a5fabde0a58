format_version: 1
name: paper_both
arms:
  adapt_after_evo:
    robot:
      timestep: 0.002
      control_period: 0.02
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
      backend: auto
      actuator: gazebo_effort
      effort_duration: 0.08
      collision: sdf_hulls
      leg_order: sdf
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
      max_rfs: 32
      init_D: 0.7
      init_alpha: 500.0
      w_gen: 0.6
      add_threshold: 0.95
      beta: 0.07
      update_chunk: 0
      update_D: false
      diag_only: true
      meta: false
      lwpr_inputs: desired
      lwpr_target: clipped
      purkinje_order: after
      purkinje_fields: trusted
      purkinje_output: pl
      purkinje_antiwindup: false
      purkinje_leak: 0.001
      output_ramp: 5.0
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
      n_runs: 16
      seed: 0
      fitness: mean
      fitness_quantile: 0.25
      fitness_fall: until_fall
      fitness_draws: 1
      learning_rate: 0.05
      shard: false
  adapt_in_evo:
    robot:
      timestep: 0.002
      control_period: 0.02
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
      backend: auto
      actuator: gazebo_effort
      effort_duration: 0.08
      collision: sdf_hulls
      leg_order: sdf
    rollout:
      duration: 120.0
      window_start: 0.0
      window_end: null
      trace_every: 0
      cpg_r0: 0.1
      coupling: 5.0
      gamma: 4.0
      controller: pid+cerebellum
      rmse_window_start: null
    pid:
      kp: 0.81
      ki: 0.005
      kd: 0.04
    cerebellum:
      max_rfs: 32
      init_D: 0.7
      init_alpha: 500.0
      w_gen: 0.6
      add_threshold: 0.95
      beta: 0.07
      update_chunk: 0
      update_D: false
      diag_only: true
      meta: false
      lwpr_inputs: desired
      lwpr_target: clipped
      purkinje_order: after
      purkinje_fields: trusted
      purkinje_output: pl
      purkinje_antiwindup: false
      purkinje_leak: 0.001
      output_ramp: 5.0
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
      evolve_pid: false
      n_runs: 16
      seed: 0
      fitness: mean
      fitness_quantile: 0.25
      fitness_fall: until_fall
      fitness_draws: 1
      learning_rate: 0.05
      shard: false
study:
  selection: repeats
  select_top: 3
  select_repeats: 10
  select_noise: 0.02
  base_repeats: 10
  base_duration: 60.0
  base_window:
  - 30.0
  - 50.0
  base_noise: 0.0
  grid_robots: 15
  grid_seed: 0
  grid_damping:
  - 0.08
  - 0.25
  grid_noise:
  - 0.0
  - 0.1
  grid_frictions:
  - 0.3
  - 0.5
  - 0.95
  grid_repeats: 10
  grid_duration: 60.0
  grid_window:
  - 30.0
  - 50.0
  dynamic_noise: 0.02
  dynamic_damping: 0.19
  dynamic_schedule:
  - - 0.0
    - 1.0
  - - 50.0
    - 0.0
  - - 100.0
    - 0.5
  dynamic_repeats: 5
  dynamic_duration: 120.0
  dynamic_window:
  - 50.0
  - 120.0
  trace_every: 10
  max_batch: 0
  shard: false
  seed: 0
  video_runs: 1
scale: paper
