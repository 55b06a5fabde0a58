"""Run by tests/test_sharding.py in a process with 4 CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=4, set before jax starts): sharded and single-device
results of a test batch (float64, real physics) and of an evolution (bowl stub), as JSON on stdout."""

import json
import sys

import jax
import numpy as np

from _stubs import use_bowl
from mjx_fable import cache, config, evolve, experiments, genome

cache.enable()  # as the suite's conftest: reruns load compiled programs

assert jax.device_count() == 4, jax.devices()
# robot.backend=mjx on both sides: a sharded run steps MJX (auto resolves to it), and the single-device
# reference must step the same physics (auto would pick native MuJoCo on a CPU). The split is what is
# tested, not the contacts: the feet alone (robot.collision=feet) compile in 31 s against the SDF hulls'
# 45 s per program here (measured), and this test compiles two.
cfg = config.load(overrides=["evolve.evolve_pid=false", "rollout.controller=pid+cerebellum", "cerebellum.max_rfs=8",
                             "robot.backend=mjx", "robot.collision=feet"])
x = np.asarray(genome.genome_spec(evolve_pid=False).initial, np.float32)
ctrls = [experiments.Controller("a", "adapt_in_evo", 0, cfg, x)]
args = dict(damping=[0.15, 0.22, 0.1], noise=[0.0, 0.05, 0.02], schedules=[((0.0, 1.0),), ((0.0, 0.3),)],
            ground_labels=[1.0, 0.3], repeats=1, duration=0.2, window=(0.1, 0.2), seed=5, x64=True)
one, _, _ = experiments.run_test(ctrls, **args)  # 6 rollouts: padded to 8 when sharded over 4 devices
sharded, _, _ = experiments.run_test(ctrls, shard=True, **args)
out = {"grid": {k: [np.asarray(one[k], np.float64).tolist(), np.asarray(sharded[k], np.float64).tolist()]
                for k in ("distance", "rmse", "rmse_window")}}

use_bowl()
runs = {}
for shard in (False, True):
    folder = sys.argv[1] + f"/shard_{shard}"
    res = evolve.run(config.load(None, ["rollout.duration=0.2", "evolve.generations=3", "evolve.population=8",
                                        "evolve.n_runs=2", f"evolve.shard={str(shard).lower()}",
                                        "robot.backend=mjx"]), folder)
    runs[str(shard)] = [json.loads(line)["best_distance_per_run"] for line in open(folder + "/generations.jsonl")]
out["evolve"] = runs
try:
    evolve.run(config.load(None, ["rollout.duration=0.2", "evolve.population=6", "evolve.shard=true"]), sys.argv[1] + "/bad")
except config.ConfigError as e:
    out["error"] = str(e)
try:
    evolve.run(config.load(None, ["rollout.duration=0.2", "evolve.population=8", "evolve.shard=true",
                                  "robot.backend=native"]), sys.argv[1] + "/bad_native")
except config.ConfigError as e:
    out["error_native"] = str(e)
print("RESULT " + json.dumps(out))
