"""The small settings files of the rig: a JSON or YAML mapping, validated by a pydantic model.

The pattern specification (:func:`rig.patterns.load_spec`) and the rig
configuration (:func:`rig.config.load_rig_config`) are read the same way,
with errors that name the file and the field.
"""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from pydantic import ValidationError

__all__ = ["read_mapping", "validation_problems"]


def read_mapping(path: Path, what: str, error: type[Exception]) -> dict:
    """The mapping in ``path`` (YAML, or JSON by its ``.json`` suffix); an empty file gives ``{}``.

    Raises ``error`` with a message starting ``"{what} {path}: "`` when the file is missing,
    unparsable, or holds something other than a mapping.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path}: no such file")
    is_json = path.suffix.lower() == ".json"
    try:
        text = path.read_text()
        data = json.loads(text) if is_json else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise error(f"{what} {path}: not valid {'JSON' if is_json else 'YAML'} ({exc})") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise error(f"{what} {path}: expected a mapping of fields, got {type(data).__name__}")
    return data


def validation_problems(exc: ValidationError) -> str:
    """One line naming each field pydantic refused and why (``"a.b: must be > 0, got -1; c: ..."``)."""
    out = []
    for e in exc.errors():
        loc = ".".join(str(x) for x in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if "input" in e and e["type"] not in ("value_error", "missing") and not isinstance(e["input"], dict):
            msg = f"{msg}, got {e['input']!r}"
        out.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(out)
