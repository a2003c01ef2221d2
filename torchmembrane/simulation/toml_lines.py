"""Line numbers of the keys of a TOML text, so that a scene error can name the file's line.

tomllib gives values, not positions; :func:`key_lines` maps every dotted field path
(``effects.tether.f_max``, ``obstacles[2].motion``) to the 1-based line of its key or
table header, and :func:`line_of` falls back to the nearest enclosing key or table.
"""
from __future__ import annotations

import re

from ..config import join_path

_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\[\]#]+?)\s*\]\]?")


def _split_key(key: str) -> list[str]:
    """A TOML key (bare, quoted or dotted) as its parts; approximate for odd quoting."""
    return [part.strip().strip("\"'") for part in key.split(".")]


def _bracket_depth(text: str, depth: int) -> int:
    """Depth of [ and { after ``text``, skipping strings and the comment."""
    quote = None
    i = 0
    while i < len(text):
        c = text[i]
        if quote:
            if c == "\\" and quote == '"':
                i += 1
            elif c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c == "#":
            break
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        i += 1
    return depth


def key_lines(text: str) -> dict[str, int]:
    """Dotted field path -> line, for table headers and keys (1-based).

    Array-of-tables entries get indices (``obstacles[2].position``).  Keys inside
    inline tables and multi-line arrays are not listed; :func:`line_of` falls back
    to the enclosing key.  Multi-line strings are not handled.
    """
    lines: dict[str, int] = {}
    arrays: dict[str, int] = {}
    table = ""
    depth = 0
    for lineno, raw in enumerate(text.splitlines(), 1):
        if depth > 0:
            depth = _bracket_depth(raw, depth)
            continue
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        header = _HEADER.match(raw)
        if header:
            parts = _split_key(header.group(2))
            is_array = header.group(1) == "[["
            if is_array:
                name = ".".join(parts)
                arrays[name] = arrays.get(name, -1) + 1
            path = ""
            for i in range(len(parts)):
                path = join_path(path, parts[i])
                prefix = ".".join(parts[: i + 1])
                if prefix in arrays:
                    path += f"[{arrays[prefix]}]"
            table = path
            lines.setdefault(table, lineno)
            continue
        if "=" in stripped:
            key, value = stripped.split("=", 1)
            path = table
            for part in _split_key(key):
                path = join_path(path, part)
            lines.setdefault(path, lineno)
            depth = _bracket_depth(value, 0)
    return lines


def line_of(path: str, lines: dict[str, int]) -> int | None:
    """The line of ``path`` or of the nearest enclosing key or table that has one."""
    while path:
        if path in lines:
            return lines[path]
        cut = max(path.rfind("."), path.rfind("["))
        path = path[:cut] if cut > 0 else ""
    return None
