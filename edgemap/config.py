"""Stage configs: one YAML file per stage in configs/, every value overridable from the
command line as `--set key.sub=value`, and the loaded config written next to each output.

A stage's own file (configs/train.yaml, dataset.yaml, recording.yaml, segment.yaml, export.yaml,
runtime.yaml) is its schema: it holds every key the stage reads, with its default. A variant
names its stage file as `base:` and holds only the values it changes (configs/train_qat.yaml,
train_paper.yaml); a key its base does not have is an error naming the file and the key, like
a `--set` of an unknown key.
"""
from __future__ import annotations

import argparse
import copy
from pathlib import Path

import yaml

from edgemap.fileio import atomic_write_text

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "configs"


class ConfigError(ValueError):
    pass


def add_config_args(parser: argparse.ArgumentParser, default: str) -> None:
    """Add `--config FILE` and repeatable `--set key=value` to a parser."""
    parser.add_argument("--config", default=str(CONFIG_DIR / default),
                        help=f"stage config YAML (default: configs/{default})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, dotted keys for nesting; YAML syntax for the value")


def load_config(path: str | Path, overrides: list[str] = ()) -> dict:
    path = Path(path)
    try:
        cfg = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(cfg, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    if "base" in cfg:
        base = cfg.pop("base")
        if not isinstance(base, str):
            raise ConfigError(f"{path}: field 'base' must name the stage's config file")
        cfg = merge_into(load_config(path.parent / base), cfg, f"{path} (base {base})")
    return apply_overrides(cfg, overrides, source=str(path))


def merge_into(base: dict, values: dict, source: str, prefix: str = "") -> dict:
    """`values` laid over `base`, mapping by mapping; every key must exist in `base`."""
    out = copy.deepcopy(base)
    for k, v in values.items():
        if k not in out:
            raise ConfigError(f"{source}: field '{prefix}{k}' is not a key of its base; known: {sorted(out)}")
        if isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = merge_into(out[k], v, source, f"{prefix}{k}.")
        else:
            out[k] = copy.deepcopy(v)
    return out


def apply_overrides(cfg: dict, overrides, source: str = "config") -> dict:
    cfg = copy.deepcopy(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = cfg
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"override {item!r}: {source} has no section {p!r}")
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"override {item!r}: {source} has no key {key!r}; known: {sorted(node)}")
        node[parts[-1]] = yaml.safe_load(raw)
    return cfg


def save_config(cfg: dict, out_dir: str | Path, name: str = "config.yaml") -> Path:
    """Write the config that was used beside an output, so the run can be repeated."""
    return atomic_write_text(Path(out_dir) / name, yaml.safe_dump(cfg, sort_keys=False))
