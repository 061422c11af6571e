"""Loading YAML data files into strict pydantic models, with errors that name the file and the field.

Every fixture (board, object, C-arm, lab, simulator knobs) and later every plan goes through :func:`load_model`, so
an unknown key, a wrong type or a value out of range is reported the same way everywhere.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from xray6d.errors import ConfigError

M = TypeVar("M", bound=BaseModel)

# libyaml's parser where PyYAML was built with it (the wheels are): the same documents (the constructors and
# resolvers are PyYAML's own Python either way), read 8x faster. A labeling run reads the plan, the lab, the
# instrument and three calibrations, 0.5 s of its start with the pure-Python parser.
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def yaml_load(text: str | bytes) -> Any:
    """``yaml.safe_load`` with libyaml's parser where it is available; raises ``yaml.YAMLError`` as it does."""
    return yaml.load(text, Loader=_LOADER)


class Strict(BaseModel):
    """Base for data-file schemas: unknown keys are errors, not silent no-ops, and NaN or infinite numbers are
    refused (``.inf`` in a plan would otherwise reach the grid as an overflow)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping from ``path``; raise :class:`ConfigError` if it is missing or not a mapping."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "file not found") from None
    except IsADirectoryError:
        raise ConfigError(path, "<file>", "is a folder; a YAML file was expected") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "<file>", f"not UTF-8 text (byte {exc.start}): a YAML file was expected") from None
    except OSError as exc:
        raise ConfigError(path, "<file>", f"cannot read: {exc.strerror}") from None
    try:
        data = yaml_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "<yaml>"
        raise ConfigError(path, where, f"not valid YAML: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(data, dict):
        raise ConfigError(path, "<root>", f"expected a mapping of keys, got {type(data).__name__}")
    return data


def validation_error_to_config_error(path: str | Path | None, exc: ValidationError) -> ConfigError:
    """Turn pydantic's first complaint into one line: file, dotted field, value, and what is allowed."""
    err = exc.errors()[0]
    field = ".".join(str(p) for p in err["loc"]) or "<root>"
    msg = err["msg"].removeprefix("Value error, ")  # pydantic's prefix for a validator's own message
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif "input" in err and err["type"] != "missing":
        got = repr(err["input"])
        msg = f"{msg} (got {got if len(got) <= 60 else got[:50] + ' ...'})"
    return ConfigError(path, field, msg)


def parse_model(model: type[M], data: dict[str, Any], path: str | Path | None = None) -> M:
    """Validate ``data`` against ``model``; a failure raises :class:`ConfigError` naming ``path`` and the field."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise validation_error_to_config_error(path, exc) from None


def load_model(model: type[M], path: str | Path) -> M:
    """Read the YAML file at ``path`` and validate it against ``model``."""
    return parse_model(model, read_yaml(path), path)


def resolve_relative(base_file: str | Path, ref: str | Path) -> Path:
    """Resolve a path written inside a data file relative to that file's folder."""
    ref = Path(ref)
    return ref if ref.is_absolute() else (Path(base_file).parent / ref).resolve()
