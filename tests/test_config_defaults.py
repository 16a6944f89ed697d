"""Defaults live in one place: config/config.yaml's values are the schema's defaults, so a key
left out of a user's config means what the shipped config says."""

from __future__ import annotations

from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def _disagreements(config: dict, schema: dict, path: str = "") -> list[str]:
    out = []
    for key, value in config.items():
        spec = schema.get("properties", {}).get(key)
        if spec is None:
            out.append(f"{path}{key}: not in the schema")
        elif isinstance(value, dict) and "properties" in spec:
            out += _disagreements(value, spec, f"{path}{key}.")
        elif "default" in spec and spec["default"] != value:
            out.append(f"{path}{key}: config.yaml {value!r}, schema default {spec['default']!r}")
    return out


def test_config_yaml_values_are_the_schema_defaults():
    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    schema = yaml.safe_load((REPO / "workflow" / "schemas" / "config.schema.yaml").read_text())
    assert _disagreements(config, schema) == []
