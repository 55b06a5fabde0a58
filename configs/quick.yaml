# The adapt-after-evo job at a size that finishes in about a minute on a 2-core CPU
# (smoke runs, docs). Same protocol as adapt_after_evo.yaml, shorter and smaller.
name: quick
rollout:
  duration: 8.0
evolve:
  generations: 4
  population: 8
