# Both of the paper's evolutions (Massi et al. 2019, Sect. 2.4 and 3) as one sweep: the arms step in
# lockstep, one jitted call per generation advancing both; each keeps its own genome, controller and
# strategy states, and writes its own folder (run/<arm>/). 16 generations x 10 individuals x 120 s,
# evolve.n_runs seeds per arm (the paper had one run per arm; raise it on a GPU).
name: paper_both
evolve:
  generations: 16
  population: 10
  n_runs: 1
  seed: 0
arms:
  # 17-D genome (Table 1 CPG + Table 2 PID gains), PID alone while evolving; the cerebellum is added after.
  adapt_after_evo:
    rollout: {controller: pid}
    evolve: {evolve_pid: true}
  # 14-D genome, PID fixed at Table 2's gains, the cerebellum learning from scratch in every evaluation.
  adapt_in_evo:
    rollout: {controller: pid+cerebellum}
    evolve: {evolve_pid: false}
