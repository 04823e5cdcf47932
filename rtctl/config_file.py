"""Config override files as data: merge TOML tables, write them back (programs that start other processes).

``tomllib`` only reads TOML; the override files the project writes hold sections of scalars and lists,
which :func:`dump_toml` writes without another dependency.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def merge_tables(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``override`` merged in, table by table (a new dict; neither argument changes)."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = value
    return out


def toml_value(value: Any) -> str:
    """One TOML value: bool, int, float (nan / inf included), str, or a list of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def dump_toml(sections: dict[str, dict]) -> str:
    """TOML text of ``{section: {key: value}}``; nested tables and dotted section names both work."""
    lines: list[str] = []

    def emit(prefix: str, table: dict) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if scalars or not table:
            lines.append(f"[{prefix}]")
            lines.extend(f"{k} = {toml_value(v)}" for k, v in scalars.items())
            lines.append("")
        for k, v in table.items():
            if isinstance(v, dict):
                emit(f"{prefix}.{k}", v)

    for name, table in sections.items():
        emit(name, table)
    return "\n".join(lines)


def write_toml(path: str | Path, sections: dict[str, dict]) -> Path:
    """Write ``{section: {key: value}}`` to ``path`` (see :func:`dump_toml`)."""
    path = Path(path)
    path.write_text(dump_toml(sections))
    return path
