"""The batch split over several devices (jax.sharding): on 4 CPU devices, a sharded test batch equals
the single-device one (float64, to the chunking tolerance) and a sharded evolution equals the unsharded
one bit for bit (bowl stub: elementwise fitness, so any difference would be the plumbing's)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def test_sharded_equals_single_device_on_four_cpu_devices(tmp_path):
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()}
    p = subprocess.run([sys.executable, str(HERE / "_sharded.py"), str(tmp_path)], env=env, cwd=HERE,
                       capture_output=True, text=True, timeout=1500)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(next(line for line in p.stdout.splitlines() if line.startswith("RESULT "))[len("RESULT "):])
    for k, (one, sharded) in res["grid"].items():
        # Float64: the same tolerance as chunked vs unchunked (only the per-device batch layout differs).
        np.testing.assert_allclose(sharded, one, rtol=0, atol=1e-8, err_msg=k)
    assert res["evolve"]["True"] == res["evolve"]["False"]
    assert "evolve.population: with evolve.shard it must be a multiple of the 4 devices, got 6" in res["error"]
    assert "evolve.shard=true needs robot.backend mjx or auto" in res["error_native"]
