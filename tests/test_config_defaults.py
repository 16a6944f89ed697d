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


def _schema_leaves(schema: dict, path: str = "") -> dict[str, object]:
    """Every configurable key (dotted) with its default (``None`` where the schema gives none)."""
    out: dict[str, object] = {}
    for key, spec in schema.get("properties", {}).items():
        if key == "presets":
            continue  # documented field by field in uravatar/config.py (ScalePreset)
        if spec.get("type") == "object" and "properties" in spec:
            out.update(_schema_leaves(spec, f"{path}{key}."))
        else:
            out[f"{path}{key}"] = spec.get("default")
    return out


def _readme_defaults() -> dict[str, str]:
    """config/README.md's key table: `a.b` / `c` | `x` / `y` rows → {"a.b": "x", "a.c": "y"}."""
    rows: dict[str, str] = {}
    text = (REPO / "config" / "README.md").read_text().split("## `subjects.tsv`")[0]
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or not cells[0].startswith("`") or cells[0].startswith("`presets"):
            continue
        keys = [k.strip().strip("`") for k in cells[0].split("/")]
        values = [v.strip().strip("`") for v in cells[1].split(" / ")]
        prefix = keys[0].rsplit(".", 1)[0] + "." if "." in keys[0] else ""
        for k, key in enumerate(keys):
            full = key if k == 0 or "." in key else prefix + key
            rows[full] = values[k] if k < len(values) else ""
    return rows


def _as_readme(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return "[" + ", ".join(str(v) for v in value) + "]"
    if value == "":
        return '""'
    return str(value)


def _same(readme: str, default: object) -> bool:
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        try:
            return float(readme) == float(default)
        except ValueError:
            return False
    return readme == _as_readme(default)


def test_config_readme_documents_every_key_with_the_schema_default():
    schema = yaml.safe_load((REPO / "workflow" / "schemas" / "config.schema.yaml").read_text())
    leaves, readme = _schema_leaves(schema), _readme_defaults()
    missing = sorted(set(leaves) - set(readme))
    unknown = sorted(set(readme) - set(leaves))
    wrong = sorted(
        f"{k}: README {readme[k]!r}, schema {leaves[k]!r}"
        for k in set(leaves) & set(readme)
        if not _same(readme[k], leaves[k])
    )
    assert not missing and not unknown and not wrong, {
        "missing from config/README.md": missing,
        "not in the schema": unknown,
        "defaults that disagree": wrong,
    }


def _sheet_rows(title: str) -> dict[str, tuple[str, str]]:
    """config/README.md's table under the ``title`` heading: column → (required cell, meaning)."""
    text = (REPO / "config" / "README.md").read_text().split(f"## `{title}`")[1].split("\n## ")[0]
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = (cells[1], cells[2])
    return rows


def test_config_readme_describes_the_sheets_as_their_schemas_do():
    problems = []
    for title, schema_name in (("subjects.tsv", "subjects"), ("studio.tsv", "studio")):
        schema = yaml.safe_load((REPO / "workflow" / "schemas" / f"{schema_name}.schema.yaml").read_text())
        rows = _sheet_rows(title)
        conditional = set(schema.get("then", {}).get("required", []))
        for column, spec in schema["properties"].items():
            if column not in rows:
                problems.append(f"{title}: column {column} is not documented")
                continue
            required, meaning = rows[column]
            expected = (
                "yes"
                if column in schema["required"]
                else "unless `synthetic`"
                if column in conditional
                else "no"
            )
            if required != expected:
                problems.append(
                    f"{title}: {column} is documented as required={required!r}, the schema says {expected!r}"
                )
            problems += [
                f"{title}: {column} does not list {value!r}"
                for value in spec.get("enum", [])
                if f"`{value}`" not in meaning
            ]
        problems += [
            f"{title}: {column} is not in the schema" for column in set(rows) - set(schema["properties"])
        ]
    assert not problems, "\n".join(problems)
