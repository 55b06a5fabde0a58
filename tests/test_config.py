"""Configs: the shipped files load and the paper file is exactly the embedded default."""

import dataclasses
from pathlib import Path

import pytest
import yaml

from mjx_fable import config

from mjx_fable import study_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_paper_config_is_the_embedded_default():
    assert config.load(CONFIGS / "adapt_after_evo.yaml") == config.ExperimentConfig()
    # Every key written out, so the file documents the whole default (a key missing from the file would
    # still load to the default and hide a stale file).
    assert yaml.safe_load((CONFIGS / "adapt_after_evo.yaml").read_text()) == config.to_dict(config.ExperimentConfig())


def test_paper_protocol_numbers():
    cfg = config.ExperimentConfig()
    assert (cfg.evolve.generations, cfg.evolve.population, cfg.rollout.duration) == (16, 10, 120.0)
    assert cfg.evolve.evolve_pid and cfg.evolve.strategy == "CMA_ES"
    assert (cfg.pid.kp, cfg.pid.ki, cfg.pid.kd) == (0.81, 0.005, 0.040)


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    if config.is_sweep(path):
        assert len(config.load_sweep(path).arms) >= 2
        if path.name.startswith("reproduce"):
            assert study_config.load_study(path).sweep.name == config.load_sweep(path).name
        return
    cfg = config.load(path)
    assert config.load(None, []) != cfg or path.name == "adapt_after_evo.yaml"


def test_overrides_and_round_trip(tmp_path):
    cfg = config.load(CONFIGS / "quick.yaml", ["evolve.seed=3", "variants.friction=[0.3, 0.5]"])
    assert cfg.evolve.seed == 3 and cfg.variants.friction == (0.3, 0.5)
    p = tmp_path / "c.yaml"
    p.write_text(config.dump(cfg))
    assert config.load(p) == cfg


def test_paper_sweep_arms_are_the_two_protocol_files():
    sweep = config.load_sweep(CONFIGS / "paper_both.yaml")
    strip = lambda c: dataclasses.replace(c, name="arm")  # the names differ by design (and must name a folder)
    assert strip(sweep.arm("adapt_after_evo")) == strip(config.load(CONFIGS / "adapt_after_evo.yaml"))
    assert strip(sweep.arm("adapt_in_evo")) == strip(config.load(CONFIGS / "adapt_in_evo.yaml"))
