"""YAML with line numbers: the reader under machine.cfg's messages.

`parse_yaml(text, src)` → nested `LineMap` (a dict with `.line` and `.key_lines`) / `LineList` (a list with
`.line` and `.item_lines`) / scalars, lines 1-based; a syntax error or a duplicate key is a ConfigError
naming the file and line. `to_plain(value)` strips the line numbers again (dict/list), for reports.
"""

from __future__ import annotations

import yaml

from cdpr_printer.errors import ConfigError

SHOW_CHARS = 80  # a value quoted in a message: enough to recognise it, one line of a terminal at most


def cut(s: str) -> str:
    """s as a message quotes it: at most SHOW_CHARS characters."""
    return s if len(s) <= SHOW_CHARS else s[: SHOW_CHARS - 1] + "…"


class LineMap(dict):
    """A YAML mapping that remembers the line of every key (1-based) and of itself."""

    line: int
    key_lines: dict


class LineList(list):
    line: int
    item_lines: list


def _convert(node, loader, src: str):
    if isinstance(node, yaml.MappingNode):
        out = LineMap()
        out.line = node.start_mark.line + 1
        out.key_lines = {}
        for k_node, v_node in node.value:
            key = loader.construct_object(k_node, deep=True)
            if key in out:
                raise ConfigError(f"{src}:{k_node.start_mark.line + 1}: duplicate key {cut(repr(key))}")
            out[key] = _convert(v_node, loader, src)
            # a scalar's line is its value's; a section's is its key's (block style puts them apart)
            at = v_node if isinstance(v_node, yaml.ScalarNode) else k_node
            out.key_lines[key] = at.start_mark.line + 1
        return out
    if isinstance(node, yaml.SequenceNode):
        out = LineList(_convert(n, loader, src) for n in node.value)
        out.line = node.start_mark.line + 1
        out.item_lines = [n.start_mark.line + 1 for n in node.value]
        return out
    return loader.construct_object(node, deep=True)


def parse_yaml(text: str, src: str):
    """YAML text → nested LineMap/LineList/scalars with line numbers; YAML syntax errors become ConfigError."""
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            raise ConfigError(f"{src}: the file is empty")
        return _convert(node, loader, src)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark
        line = mark.line + 1 if mark is not None else "?"
        raise ConfigError(f"{src}:{line}: not valid YAML: {e.problem}") from None
    finally:
        loader.dispose()


def to_plain(value):
    """LineMap/LineList → dict/list (for reports and JSON)."""
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [to_plain(v) for v in value]
    return value
