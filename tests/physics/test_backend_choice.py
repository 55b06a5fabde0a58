"""How the commands choose a physics backend per batch, and where a native run's program lives.

On this CPU machine auto is always native. On an accelerator machine (faked here by making
`jax.default_backend()` answer "gpu" to mjx_fable's own calls) auto is native up to
`physics.native_max_batch()` rollouts and MJX above, and a native evolution or test chunk runs on the host
CPU device (`physics.device`). The fake cannot move arrays between devices (there is one), so the
tests check the rule, that the host path runs end to end under its device context, and that it gives
the same result bit for bit.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mujoco import mjx

from mjx_fable import config, evolve, experiments, physics, robot, rollout, runfolder

from mjx_fable import study_config

from mjx_fable import problem as problem_lib
from mjx_fable.physics import native

TINY = ["evolve.generations=1", "evolve.population=4", "rollout.duration=0.2", "cerebellum.max_rfs=8"]


@pytest.fixture
def fake_gpu(monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.delenv("MJX_FABLE_NATIVE_MAX_BATCH", raising=False)


def test_on_the_cpu_auto_is_native_at_every_batch_and_mjx_when_sharded():
    for batch in (1, 10, 10**6):
        assert physics.choose("auto", batch) == "native"
    assert physics.choose("auto", 10, sharded=True) == "mjx"
    assert physics.choose("mjx", 1) == "mjx"
    assert not physics.on_host("native") and not physics.on_host("mjx")


def test_on_an_accelerator_auto_is_native_up_to_the_crossover_then_mjx(fake_gpu, monkeypatch):
    limit = physics.native_max_batch()
    assert limit == physics.NATIVE_BATCH_PER_THREAD * native.default_threads() > 0
    assert physics.choose("auto", limit) == "native"
    assert physics.choose("auto", limit + 1) == "mjx"
    assert physics.choose("auto", 1, sharded=True) == "mjx"
    assert physics.choose("native", 10**6) == "native"  # an explicit choice stands
    # Inside an already placed program auto stays MJX (physics.resolve is what jitted code calls).
    assert physics.resolve("auto", 1) == "mjx"
    assert physics.on_host("native") and not physics.on_host("mjx")
    monkeypatch.setenv("MJX_FABLE_NATIVE_MAX_BATCH", "5")
    assert physics.native_max_batch() == 5
    assert physics.choose("auto", 5) == "native" and physics.choose("auto", 6) == "mjx"
    monkeypatch.setenv("MJX_FABLE_NATIVE_MAX_BATCH", "many")
    with pytest.raises(config.ConfigError, match="MJX_FABLE_NATIVE_MAX_BATCH"):
        physics.native_max_batch()


def test_physics_device_places_new_arrays_and_programs_on_the_host(fake_gpu):
    cpu = jax.devices("cpu")[0]
    with physics.device("native"):
        x = jnp.ones(3)
        y = jax.jit(lambda a: a * 2)(x)
    assert x.devices() == {cpu} and y.devices() == {cpu}
    moved = physics.to_device("native", {"a": np.zeros(2)})
    assert moved["a"].devices() == {cpu}
    untouched = {"a": np.zeros(2)}
    assert physics.to_device("mjx", untouched) is untouched


def test_a_sweep_chooses_one_backend_for_the_batch_of_all_its_arms(fake_gpu, monkeypatch):
    sweep = config.sweep_from_data(study_config.PAPER_BOTH, ["evolve.n_runs=3"], "paper", "paper_both")
    arms = [runfolder.Arm(name, cfg, None) for name, cfg in sweep.arms]
    batch = sum(problem_lib.generation_batch(cfg) for _, cfg in sweep.arms)
    assert batch == 2 * 3 * 10  # two arms x 3 runs x population 10 x 1 variant
    monkeypatch.setenv("MJX_FABLE_NATIVE_MAX_BATCH", str(batch))
    assert evolve.arms_backend(arms) == "native"
    monkeypatch.setenv("MJX_FABLE_NATIVE_MAX_BATCH", str(batch - 1))
    assert evolve.arms_backend(arms) == "mjx"  # all arms or none: one program, one device
    mixed = config.sweep_from_data(study_config.PAPER_BOTH, ["arms.adapt_in_evo.robot.backend=mjx"], "paper", "paper_both")
    assert evolve.arms_backend([runfolder.Arm(n, c, None) for n, c in mixed.arms]) == "mixed"


def _evolve(tmp_path, name):
    cfg = config.load(None, TINY + ["rollout.controller=pid+cerebellum"])
    result = evolve.run(cfg, tmp_path / name)
    return result, result.physics


def test_a_native_evolution_on_an_accelerator_machine_runs_on_the_host_and_equals_the_cpu_run(tmp_path, monkeypatch):
    ref, used = _evolve(tmp_path, "cpu")
    assert used == ["native"]
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setenv("MJX_FABLE_NATIVE_MAX_BATCH", "4")
    entered = []
    real = physics.device

    def spy(backend):
        entered.append(backend)
        return real(backend)

    monkeypatch.setattr(physics, "device", spy)
    host, used = _evolve(tmp_path, "host")
    assert used == ["native"] and entered == ["native"]
    np.testing.assert_array_equal(host.best_distance, ref.best_distance)
    assert host.best_genome == ref.best_genome
    # The config on disk is the one given (auto), so the run resumes and compares as written.
    assert config.load(tmp_path / "host" / "config.yaml").robot.backend == "auto"


def test_a_test_chunk_on_an_accelerator_machine_runs_natively_on_the_host_up_to_the_crossover(monkeypatch):
    cfg = config.load(None, ["rollout.duration=0.2"])
    problem = problem_lib.build_problem(cfg)
    x = np.tile(problem_lib.initial_mean(cfg, problem.gspec), (3, 1))
    params = problem_lib.physical_population_to_params(problem, jnp.asarray(x, jnp.float32))
    variants = jax.tree.map(lambda a: jnp.stack([a] * 3), robot.make_variant())
    keys = jax.random.split(jax.random.key(1), 3)
    model = mjx.put_model(robot.load_model(cfg.robot))

    def run():
        m, _, used = experiments.evaluate_rollouts(problem.spec, model, variants, params, keys, max_batch=2)
        return m, [used]

    ref, used = run()
    assert used == ["native"]
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setenv("MJX_FABLE_NATIVE_MAX_BATCH", "2")
    host, used = run()
    assert used == ["native"]
    np.testing.assert_array_equal(host.distance, ref.distance)
    assert np.all(np.isfinite(ref.distance)) and ref.distance.shape == (3,)


_TWO_DEVICES = r'''
import json, os, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
os.environ["MJX_FABLE_NATIVE_MAX_BATCH"] = "64"
import jax
import numpy as np
dev0, host = jax.devices()
# device 0 plays the accelerator (the default device), device 1 the host CPU device
real_devices, real_local = jax.devices, jax.local_devices
jax.devices = lambda backend=None: [host] if backend == "cpu" else real_devices(backend)
# (the package places by this process's devices, physics.put_model / to_device: the same two here)
jax.local_devices = lambda process_index=None, backend=None, host_id=None: (
    [host] if backend == "cpu" else real_local(process_index, backend, host_id))
jax.default_backend = lambda: "gpu"
from mujoco import mjx
from mjx_fable import config, evolve, experiments, robot, rollout
from mjx_fable import problem as problem_lib

def on(tree):
    return sorted({str(d) for leaf in jax.tree.leaves(tree) for d in leaf.devices()})

seen = {}
real_build = problem_lib.build_problem
def build(cfg):
    seen["problem"] = p = real_build(cfg)
    return p
problem_lib.build_problem = build
cfg = config.load(None, ["evolve.generations=1", "evolve.population=4", "rollout.duration=0.1",
                         "cerebellum.max_rfs=8", "rollout.controller=pid+cerebellum"])
result = evolve.run(cfg, sys.argv[1])
p = seen["problem"]
out = {"model": on(p.model), "data0": on(p.spec.data0), "variants": on(p.variants),
       "distance": np.asarray(result.best_distance).tolist()}

real_fe = experiments._flat_evaluator
def flat(spec, key):
    fn = real_fe(spec, key)
    def call(*args):
        res = fn(*args)
        out["chunk_in"], out["chunk_out"] = on(args), on(res)
        return res
    return call
experiments._flat_evaluator = flat
x = np.tile(problem_lib.initial_mean(cfg, p.gspec), (2, 1)).astype(np.float32)
params = problem_lib.physical_population_to_params(p, jax.numpy.asarray(x))
variants = jax.tree.map(lambda a: jax.numpy.stack([a] * 2), robot.make_variant())
keys = jax.random.split(jax.random.key(1), 2)
m = experiments.evaluate_rollouts(p.spec, mjx.put_model(robot.load_model(cfg.robot)), variants, params, keys).metrics
out["host"], out["accelerator"], out["rollouts"] = str(host), str(dev0), np.asarray(m.distance).tolist()
print(json.dumps(out))
'''


def test_on_two_devices_a_native_run_keeps_every_array_on_the_host_device(tmp_path):
    """Two virtual CPU devices, the first playing the accelerator: a native evolution's model, initial
    state and variants, and a test chunk's inputs and outputs, all live on the host device. (One
    device cannot show this: there every array is on the host anyway.)"""
    import json
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", _TWO_DEVICES, str(tmp_path / "evo")], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    host = [out["host"]]
    assert out["host"] != out["accelerator"]
    for what in ("model", "data0", "variants", "chunk_in", "chunk_out"):
        assert out[what] == host, (what, out[what])
    assert np.all(np.isfinite(out["distance"])) and np.all(np.isfinite(out["rollouts"]))


def test_evaluate_and_render_choose_by_the_rule_too(fake_gpu, monkeypatch):
    """`mjx-fable evaluate` (experiments.evaluate_genome) and `mjx-fable render` (render.genome_trace) go
    through the same per-call rule: with room for their batch they step natively; with none, MJX (the
    spec each hands its evaluator says which)."""
    import pathlib

    from mjx_fable import render

    folder = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "evolve_default_cpu"  # a saved run
    cfg = config.load(folder / "config.yaml", ["rollout.duration=0.1", "rollout.trace_every=5"])
    x, _ = experiments.load_genome(folder / "best_genome.json", evolve.genome.genome_spec(evolve_pid=True))
    monkeypatch.setenv("MJX_FABLE_NATIVE_MAX_BATCH", "2")
    picked = []
    for name in ("make_evaluate", "make_evaluate_flat"):
        def spy(spec, *args, real=getattr(rollout, name)):
            picked.append(spec.backend)
            return real(spec, *args)

        monkeypatch.setattr(rollout, name, spy)
    experiments.evaluate_genome(cfg, folder / "best_genome.json", damping=[0.15], noise=[0.0], friction=[1.0, 0.5])  # 2 rollouts
    render.genome_trace(cfg, x, damping=0.15, noise=0.0, schedule=((0.0, 1.0),))  # 1 rollout
    assert picked == ["native", "native"]
    monkeypatch.setenv("MJX_FABLE_NATIVE_MAX_BATCH", "1")
    picked = []

    def stop(spec, *args):
        picked.append(spec.backend)
        raise RuntimeError("stop")

    monkeypatch.setattr(rollout, "make_evaluate_flat", stop)  # evaluate's evaluator (experiments.evaluate_rollouts)
    with pytest.raises(RuntimeError, match="stop"):
        experiments.evaluate_genome(cfg, folder / "best_genome.json", damping=[0.15], noise=[0.0], friction=[1.0, 0.5])
    assert picked == ["mjx"]  # 2 rollouts > 1: MJX (stopped before it compiles)
