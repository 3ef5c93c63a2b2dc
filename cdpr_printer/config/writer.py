"""Write calibrated values into machine.cfg in place, keeping its comments and layout.

A key path names one value the way config.py's messages do, with 0-based list indices:
`cables[2].pulley.position` is the third cable's pulley point, `print_volume.home_pose` the home pose.
Only the text of that value is replaced (found from the YAML node marks); block and one-line flow
mappings (`pulley: {position: [...], ...}`) both work. A key the file does not have — a cable whose
winch takes `theta_start` from `winch_defaults` — is inserted into that cable's mapping.

`write_config` checks the new text (every update reads back, nothing else changed, and
`config.load_machine` accepts it) before it keeps a backup of the old file (machine.cfg.bak, or
.bak.1, .bak.2, … when that exists) and replaces the file atomically (temporary file + os.replace).
"""

from __future__ import annotations

import copy
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml

from cdpr_printer.config.loader import load_machine
from cdpr_printer.config.yaml_lines import parse_yaml, to_plain
from cdpr_printer.errors import ConfigError

_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def parse_key_path(path: str) -> list:
    """'cables[2].pulley.position' → ['cables', 2, 'pulley', 'position']."""
    out: list = []
    for part in path.split("."):
        m = _PART.fullmatch(part)
        if not m:
            raise ConfigError(f"bad key path {path!r}: {part!r} is not a key with optional [index]")
        out.append(m.group(1))
        out += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return out


def format_value(value) -> str:
    """A value as YAML flow text: numbers rounded to 6 decimals without trailing zeros, lists as [a, b]."""
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        v = float(value)
        if not np.isfinite(v):
            raise ConfigError(f"cannot write a non-finite number ({v}) into machine.cfg")
        v = round(v, 6)
        if v == 0:
            v = 0.0
        s = f"{v:.6f}".rstrip("0").rstrip(".")
        return s if s not in ("", "-") else "0"
    if isinstance(value, np.ndarray):
        return format_value(value.tolist())
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {format_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, str):
        return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()
    raise ConfigError(f"cannot write a value of type {type(value).__name__} into machine.cfg")


def _nested(keys: list, value):
    for k in reversed(keys):
        if isinstance(k, int):
            raise ConfigError(f"cannot create a list entry [{k}] that the file does not have")
        value = {k: value}
    return value


def _locate(root, keys: list, src: str):
    """Walk the node tree: ('replace', node) or ('insert', mapping node, key, the nested new value)."""
    node = root
    for depth, k in enumerate(keys):
        shown = _show_path(keys[: depth + 1])
        if isinstance(k, int):
            if not isinstance(node, yaml.SequenceNode):
                raise ConfigError(f"{src}:{node.start_mark.line + 1}: {shown}: not a list")
            if k >= len(node.value):
                raise ConfigError(f"{src}:{node.start_mark.line + 1}: {shown}: the list has only "
                                  f"{len(node.value)} entries")
            node = node.value[k]
            continue
        if not isinstance(node, yaml.MappingNode):
            raise ConfigError(f"{src}:{node.start_mark.line + 1}: {shown}: the parent is not a mapping")
        for k_node, v_node in node.value:
            if k_node.value == k:
                node = v_node
                break
        else:
            return "insert", node, k, keys[depth + 1:]
    return "replace", node, None, None


def _show_path(keys: list) -> str:
    s = ""
    for k in keys:
        s += f"[{k}]" if isinstance(k, int) else (f".{k}" if s else str(k))
    return s


def _edits_for(text: str, root, path: str, value, src: str):
    """(start, end, new text) that puts value at path."""
    keys = parse_key_path(path)
    kind, node, key, rest = _locate(root, keys, src)
    if kind == "replace":
        if isinstance(node, yaml.MappingNode) and not node.flow_style and isinstance(value, dict):
            raise ConfigError(f"{src}:{node.start_mark.line + 1}: {path}: replace its keys one by one")
        start, end = node.start_mark.index, node.end_mark.index
        if isinstance(node, yaml.ScalarNode) or node.flow_style:
            return start, end, format_value(value)
        # a block list or mapping: a flow value in its place, on the key's line
        key_end = text.rfind(":", 0, start) + 1
        return key_end, _line_end_before(text, end), " " + format_value(value)
    new_value = _nested(rest, value)
    if node.flow_style:
        end = node.end_mark.index
        if text[end - 1] != "}":
            raise ConfigError(f"{src}:{node.start_mark.line + 1}: {path}: cannot find the end of the mapping")
        sep = ", " if node.value else ""
        return end - 1, end - 1, f"{sep}{key}: {format_value(new_value)}"
    if not node.value:
        raise ConfigError(f"{src}:{node.start_mark.line + 1}: {path}: cannot insert into an empty mapping")
    col = node.value[0][0].start_mark.column
    last = node.value[-1][1]
    pos = last.end_mark.index
    if pos > 0 and text[pos - 1] != "\n":
        nl = text.find("\n", pos)
        pos = len(text) if nl < 0 else nl + 1
    prefix = "" if pos == 0 or text[pos - 1] == "\n" else "\n"
    return pos, pos, f"{prefix}{' ' * col}{key}: {format_value(new_value)}\n"


def _line_end_before(text: str, end: int) -> int:
    """The end of a block node's last line (its end mark may point at the next line's start)."""
    while end > 0 and text[end - 1] in "\n\r \t":
        end -= 1
    return end


def update_text(text: str, updates: dict, src: str = "machine.cfg") -> str:
    """machine.cfg text with each key path of updates set to its value; comments and layout kept."""
    if not updates:
        return text
    for path, value in updates.items():
        try:
            root = yaml.compose(text, Loader=yaml.SafeLoader)
        except yaml.MarkedYAMLError as e:
            raise ConfigError(f"{src}: not valid YAML: {e.problem}") from None
        if root is None:
            raise ConfigError(f"{src}: the file is empty")
        start, end, new = _edits_for(text, root, path, value, src)
        # apply one at a time so that insertions into the same mapping see each other
        text = text[:start] + new + text[end:]
    return text


def _set_plain(data, keys: list, value):
    node = data
    for k in keys[:-1]:
        if isinstance(k, str) and k not in node:
            node[k] = {}
        node = node[k]
    node[keys[-1]] = value


def _plain_value(value):
    return yaml.safe_load(format_value(value))


def check_update(old_text: str, new_text: str, updates: dict, src: str) -> None:
    """ConfigError unless new_text is old_text's data with exactly the updates applied."""
    expected = copy.deepcopy(to_plain(parse_yaml(old_text, src)))
    for path, value in updates.items():
        _set_plain(expected, parse_key_path(path), _plain_value(value))
    got = to_plain(parse_yaml(new_text, src))
    if got != expected:
        raise ConfigError(f"{src}: internal error: the edited file does not read back as intended; "
                          "it was not written")


def backup_path(path: Path) -> Path:
    """machine.cfg.bak, or machine.cfg.bak.N with the first N not yet taken."""
    b = path.with_name(path.name + ".bak")
    n = 1
    while b.exists():
        b = path.with_name(f"{path.name}.bak.{n}")
        n += 1
    return b


def write_config(path: str | Path, updates: dict) -> tuple[Path, str]:
    """Apply updates to the machine.cfg at path: check, back up, replace atomically.

    Returns (backup path, new text). The file is left untouched if anything fails.
    """
    path = Path(path)
    try:
        old = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the machine configuration: {e.strerror}") from None
    new = update_text(old, updates, str(path))
    check_update(old, new, updates, str(path))
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(new)
            f.flush()
            os.fsync(f.fileno())
        try:
            load_machine(tmp)
        except ConfigError as e:
            msg = str(e).replace(tmp, str(path))
            raise ConfigError(f"the updated configuration would not load, {path} left unchanged: {msg}") from None
        backup = backup_path(path)
        shutil.copy2(path, backup)
        shutil.copymode(path, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return backup, new
