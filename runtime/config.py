"""Stage configs: one YAML file per stage in configs/, every value overridable from the
command line as `--set key.sub=value`, and the loaded config written next to each output.
"""
from __future__ import annotations

import argparse
import copy
from pathlib import Path

import yaml

from runtime.fileio import atomic_write_text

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
    return apply_overrides(cfg, overrides, source=str(path))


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
