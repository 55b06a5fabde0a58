# The paper's adapt-in-evo evolution (Massi et al. 2019, Sect. 2.4 and 3): only the 14 CPG parameters
# (Table 1) are evolved; the PID is fixed at Table 2's gains and the cerebellum (four ULMs, Table 2's
# LWPR hyper-parameters) learns from scratch in every 120 s evaluation. 16 generations x 10 individuals.
name: adapt_in_evo
rollout:
  duration: 120.0
  controller: pid+cerebellum
pid:
  kp: 0.81
  ki: 0.005
  kd: 0.04
cerebellum:
  init_D: 0.7
  init_alpha: 500.0
  w_gen: 0.6
  add_threshold: 0.95
  beta: 0.07
  update_chunk: 0       # 0: every field slot per LWPR update; m > 0: only the active ones, m at a time (no faster at K = 32 on the CPU; docs/decisions.md)
evolve:
  generations: 16
  population: 10
  evolve_pid: false
