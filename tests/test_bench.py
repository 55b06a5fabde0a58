"""`mjx-fable bench` smoke test: the CLI reaches bench.main, which writes a JSON document with the
metadata, config and per-batch results that BENCHMARKS.md is built from.

Only the native MuJoCo part runs here: each JAX part costs ~20-30 s of XLA compilation on this CPU,
and rollout.make_evaluate is already covered by test_rollout.py; the timed JAX paths are exercised by
the recorded benchmark runs (benchmarks/*.json)."""

import json

import pytest

from mjx_fable import bench, cli
from mjx_fable import config as config_lib


def test_bench_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    args = cli.build_parser().parse_args(
        ["bench", "--batches", "1,2", "--steps", "2", "--repeats", "3",
         "--skip", "rollout,mjx_step,generation", "--out", str(out)]
    )
    assert args.fn(args) == 0
    doc = json.loads(out.read_text())
    assert {"schema", "meta", "config", "results", "generation", "latency_b1"} <= doc.keys()
    assert {"jax_backend", "device_kind", "cpu_count", "versions", "native_threads"} <= doc["meta"].keys()
    c = doc["config"]
    assert (c["steps"], c["substeps"], c["timestep"]) == (2, 5, 0.002)
    assert c["physics_steps"] == 10 and c["batches"] == [1, 2]
    assert [r["batch"] for r in doc["results"]] == [1, 2]
    for r in doc["results"]:
        native = r["native"]
        assert native["finite"] and len(native["wall_samples_s"]) == 3
        assert native["physics_steps_per_s"] > 0
    assert doc["latency_b1"]["us_per_physics_step_native"] > 0
    assert doc["generation"] is None


def test_bench_rejects_bad_batches():
    with pytest.raises(config_lib.ConfigError, match="--batches"):
        bench._parse_batches("1,x")
