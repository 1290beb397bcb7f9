"""Reading the project's TOML files (cells, scenarios, stacks) with errors a person can act on.

One place turns an unreadable file, bad TOML or a pydantic validation error into a
ConfigError that names the file, the field (list items by their ``id`` or ``name``, as the
person wrote them), the value and what was expected.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from common.errors import ConfigError


def read_toml(path: Path, what: str = "TOML file") -> dict[str, Any]:
    """Parse a TOML file; ConfigError when it cannot be read or is not TOML."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, "<file>", str(path), f"a readable {what} ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<file>", "<toml>", f"valid TOML: {exc}") from None


def field_path(loc: tuple[Any, ...], data: Any, *, skip: tuple[str, ...] = ()) -> tuple[str, Any]:
    """A pydantic error location as the person wrote it — ``robots[gp4-a1].base_xyz_m`` — and
    the value found there (None when absent). Parts in ``skip`` (tags of discriminated unions)
    are left out; an index past a list's end names the list itself."""
    parts: list[str] = []
    node = data
    for p in loc:
        if isinstance(p, int) and isinstance(node, list):
            if p >= len(node):
                break  # a missing element: the list itself is at fault
            item = node[p]
            ident = (item.get("id") or item.get("name")) if isinstance(item, dict) else None
            parts[-1] = f"{parts[-1]}[{ident}]" if isinstance(ident, str) else f"{parts[-1]}[{p}]"
            node = item
        elif p in skip and not (isinstance(node, dict) and p in node):
            continue
        else:
            parts.append(str(p))
            node = node.get(p) if isinstance(node, dict) else None
    return ".".join(parts) or "<file>", node


def config_error(path: Path | str, exc: ValidationError, data: Any, *, skip: tuple[str, ...] = (),
                 missing_types: tuple[str, ...] = ("missing",), extend_loc: dict[str, str] | None = None) -> ConfigError:
    """The first validation error as a ConfigError (field, value, what was expected).
    ``extend_loc`` maps an error type to a field appended to its location (e.g. the union tag)."""
    err = exc.errors(include_url=False)[0]
    loc = tuple(err.get("loc", ()))
    kind = err.get("type", "")
    if extend_loc and kind in extend_loc:
        loc = (*loc, extend_loc[kind])
    field, value = field_path(loc, data, skip=skip)
    if kind in missing_types and value is None:
        value = "<missing>"
    elif value is None:
        value = err.get("input")
    return ConfigError(path, field, value, err.get("msg", "invalid"))
