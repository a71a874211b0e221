"""Configs hold values, their stage files are the schema: every key of a variant exists in its
stage file, the merged variant is what the stage reads, and the edge node's dataclass has
exactly runtime.yaml's keys with runtime.yaml's values as its defaults."""
from __future__ import annotations

import dataclasses

import pytest
import yaml

from edgemap.config import CONFIG_DIR, ConfigError, load_config

VARIANTS = sorted(p.name for p in CONFIG_DIR.glob("*.yaml") if "base" in (yaml.safe_load(p.read_text()) or {}))


def test_the_training_variants_name_their_stage_file():
    assert {"train_qat.yaml", "train_paper.yaml"} <= set(VARIANTS)


@pytest.mark.parametrize("name", VARIANTS)
def test_a_variant_holds_only_keys_of_its_base(name):
    raw = yaml.safe_load((CONFIG_DIR / name).read_text())
    base = load_config(CONFIG_DIR / raw["base"])
    merged = load_config(CONFIG_DIR / name)  # raises on a key the base lacks
    assert "base" not in merged and set(merged) == set(base)


def test_a_variant_key_its_base_lacks_is_named(tmp_path):
    (tmp_path / "stage.yaml").write_text("a: 1\nb: {c: 2}\n")
    (tmp_path / "variant.yaml").write_text("base: stage.yaml\nb: {d: 3}\n")
    with pytest.raises(ConfigError, match=r"variant.yaml \(base stage.yaml\): field 'b.d' is not a key of its base"):
        load_config(tmp_path / "variant.yaml")
    (tmp_path / "variant.yaml").write_text("base: stage.yaml\nb: {c: 5}\n")
    assert load_config(tmp_path / "variant.yaml") == {"a": 1, "b": {"c": 5}}


def test_edge_config_defaults_are_runtime_yaml():
    from runtime.edge.node import EdgeConfig

    section = load_config(CONFIG_DIR / "runtime.yaml")["edge"]
    fields = {f.name: f.default for f in dataclasses.fields(EdgeConfig)}
    assert set(fields) == set(section)
    assert {k: v for k, v in fields.items() if v != section[k]} == {}
