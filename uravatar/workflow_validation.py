"""Validation of the workflow config and subject sheets against their JSON Schemas.

Snakemake's own `validate` reports jsonschema's full error dump; operators need one line that
names the file, the row, the field, the bad value and what is allowed. Validators are
compiled once per schema so a 342-row sheet validates in milliseconds (dry runs stay fast).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema
import pandas as pd
import yaml


class ConfigurationError(ValueError):
    """A config value or a sheet row violates its schema; the message says how to fix it."""


@lru_cache(maxsize=None)
def _load_schema(path: str) -> dict[str, Any]:
    return yaml.safe_load(Path(path).read_text())


def _with_defaults(validator_class):
    """Extends a jsonschema validator so validation also fills `default`s in place."""
    validate_properties = validator_class.VALIDATORS["properties"]

    def set_defaults(validator, properties, instance, schema):
        if isinstance(instance, dict):
            for name, sub in properties.items():
                if "default" in sub and name not in instance:
                    instance[name] = sub["default"]
        yield from validate_properties(validator, properties, instance, schema)

    return jsonschema.validators.extend(validator_class, {"properties": set_defaults})


@lru_cache(maxsize=None)
def _validator(path: str):
    schema = _load_schema(path)
    cls = _with_defaults(jsonschema.validators.validator_for(schema))
    cls.check_schema(schema)
    return cls(schema)


def _field_path(error: jsonschema.ValidationError) -> str:
    parts = [str(p) for p in error.absolute_path]
    if error.validator == "required":
        missing = error.message.split("'")[1] if "'" in error.message else "?"
        parts.append(missing)
    if error.validator == "additionalProperties":
        return ".".join(parts) or "(top level)"
    return ".".join(parts) or "(top level)"


def _explain(error: jsonschema.ValidationError) -> str:
    value = error.instance
    if error.validator == "enum":
        allowed = ", ".join(repr(v) for v in error.validator_value)
        return f"{value!r} is not allowed; allowed values: {allowed}"
    if error.validator == "pattern":
        hint = error.schema.get("description", f"it must match {error.validator_value}")
        return f"{value!r} is not allowed: {hint}"
    if error.validator == "required":
        return "is required but missing"
    if error.validator == "additionalProperties":
        return f"unknown key(s): {error.message.split('(')[-1].rstrip(')')}; allowed keys: {', '.join(sorted(error.schema.get('properties', {})))}"
    if error.validator in ("type", "minimum", "maximum", "exclusiveMinimum", "multipleOf"):
        hint = error.schema.get("description")
        return (
            f"{value!r}: {error.message.split(' ', 1)[-1] if error.validator != 'type' else 'must be ' + str(error.validator_value)}"
            + (f" ({hint})" if hint else "")
        )
    return error.message


def _first_error(validator, instance) -> jsonschema.ValidationError | None:
    errors = sorted(
        validator.iter_errors(instance), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path)))
    )
    return errors[0] if errors else None


def validate_config(
    config: dict[str, Any], schema_path: str | Path, source: str = "config"
) -> dict[str, Any]:
    """Validates `config` in place (filling defaults) and returns it.

    Raises ConfigurationError naming the field, the value and the allowed values.
    """
    error = _first_error(_validator(str(schema_path)), config)
    if error is not None:
        raise ConfigurationError(f"{source}: field '{_field_path(error)}' {_explain(error)}")
    _check_data_parallel(config, source)
    return config


DATA_PARALLEL_SECTIONS = ("prior_train", "finetune")  # sections whose step can run under torchrun


def _check_data_parallel(config: dict[str, Any], source: str) -> None:
    """Every data-parallel worker gets the same number of samples per step, so the global batch
    must be a multiple of the workers (the schema cannot say so: it relates two fields)."""
    for section in DATA_PARALLEL_SECTIONS:
        settings = config.get(section) or {}
        processes, batch = settings.get("processes", 1), settings.get("batch_size")
        if batch is not None and batch % processes != 0:
            raise ConfigurationError(
                f"{source}: field '{section}.batch_size' is {batch}, not a multiple of "
                f"'{section}.processes' ({processes}): give batch_size a multiple of processes, or set processes to 1"
            )


def read_sheet(path: str | Path, schema_path: str | Path) -> pd.DataFrame:
    """Reads a TSV subject sheet (all columns as strings), validates every row, fills
    defaults, checks ids are unique, and indexes it by subject_id."""
    path = Path(path)
    if not path.is_file():
        raise ConfigurationError(
            f"subject sheet {path} does not exist; set 'subjects'/'studio' in the config to an existing TSV"
        )
    sheet = pd.read_csv(path, sep="\t", dtype=str, keep_default_na=False, comment="#")
    validator = _validator(str(schema_path))
    rows = []
    for number, record in enumerate(sheet.to_dict(orient="records"), start=2):
        record = {k: v for k, v in record.items() if v != "" or k == "subject_id"}
        error = _first_error(validator, record)
        if error is not None:
            who = record.get("subject_id", "?")
            raise ConfigurationError(
                f"{path} line {number} (subject_id {who!r}): column '{_field_path(error)}' {_explain(error)}"
            )
        rows.append(record)
    table = pd.DataFrame(rows, dtype=str)
    if table.empty:
        raise ConfigurationError(f"subject sheet {path} lists no subjects")
    duplicated = table["subject_id"][table["subject_id"].duplicated()].tolist()
    if duplicated:
        raise ConfigurationError(
            f"{path}: subject_id {duplicated[0]!r} appears more than once; ids must be unique"
        )
    return table.set_index("subject_id", drop=False)
