# Beyond the paper: robust evolution. Both arms of the paper's sweep (configs/paper_both.yaml) score
# every individual on 8 robots drawn like the robustness grid's population (but from another seed, so
# the grid's 15 robots stay unseen) x the grid's 3 frictions, and rank by the lower quartile of those 24
# distances instead of the nominal robot's distance. Then the same tests as the paper:
#   mjx-fable reproduce --config configs/reproduce_robust.yaml --out runs/robust
# Compare its report's robustness grid with a plain `mjx-fable reproduce` run.
name: paper_both_robust
evolve:
  generations: 16
  population: 10
  n_runs: 1
  seed: 0
  fitness: quantile
  fitness_quantile: 0.25
variants:
  random_robots: 8
  random_seed: 1
  friction: [0.3, 0.5, 0.95]
arms:
  adapt_after_evo:
    rollout: {controller: pid}
    evolve: {evolve_pid: true}
  adapt_in_evo:
    rollout: {controller: pid+cerebellum}
    evolve: {evolve_pid: false}
