"""G-code parsing: a streaming reader that turns text lines into `GCodeLine` words.

Reads what slicers write (PrusaSlicer, Cura, Slic3r, Simplify3D, OrcaSlicer): `;` and `( )` comments,
words without spaces (`G1X10Y20`), lower case, `N` line numbers with `*` checksums as hosts send them,
and Klipper-style extended commands with `NAME=VALUE` parameters. `;LAYER…` and `;TYPE:` comments are
kept as markers for progress and reports. Files stream line by line in constant memory; every line
carries its 1-based line number and the byte offset of its first byte (for resume and progress).

  parse_line(raw, line_no, offset, source) -> GCodeLine | None    one line (None: blank or comment only)
  parse_lines(lines, source) -> Iterator[GCodeLine]             lazily, with line numbers and offsets
  read_file(path) -> GCodeFile                                  a file, in constant memory: an Iterator[GCodeLine]
                                                                whose raw text lines an interpreter may read instead
  command_name(word) -> str                                     the normaliser: `G01` → `G1`, `g1` → `G1`
  command_word(text) -> str                                     a raw line's command, leniently (front ends)

Nothing here knows what a command does: see `interpreter.py` for that; the `N… *checksum` framing is
`framing.py`'s.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

from cdpr_printer.errors import GCodeError, GCodeErrorKind
from cdpr_printer.gcode.framing import checksum, unframe

__all__ = ["GCodeFile", "GCodeLine", "MARKER_PREFIXES", "PLAIN_LINE", "PLAIN_MOVE", "TEXT_COMMANDS", "checksum",
           "command_name", "command_word", "parse_line", "parse_lines", "read_file"]

# The common slicer shape, `G1 X10.5 Y-3 E.25`, upper case and spaced: parsed with str.split and float().
# A word here is a letter and characters of [-+.0-9] only, where float() reads exactly the numbers _WORD reads
# (`[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)`, to the same value) and raises ValueError on the rest (`X`, `X.`, `X1.2.3`),
# which then go to the full parser and its messages (tests/test_gcode_parser.py checks both on random words).
_FAST_LINE = re.compile(r"[GM][0-9]{1,3}(?:[ \t]++[A-Z][-+.0-9]*+)*+[ \t]*+")
# One word of a standard line, spaces allowed between letter and number (`G1X10 Y 20`).
_WORD = re.compile(r"[ \t]*([A-Z])[ \t]*([-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+))?[ \t]*")
# A standard command word: letter and number, possibly glued to its first parameter (G1X10).
_STANDARD_HEAD = re.compile(r"([GMTDgmtd])[ \t]*([0-9]+(?:\.[0-9]+)?)(?![0-9_.=])")
_EXTENDED_NAME = re.compile(r"[A-Z_][A-Z0-9_]*")
_EXTENDED_PARAM = re.compile(r"""([A-Za-z_][A-Za-z0-9_]*)=("[^"]*"|'[^']*'|\S*)""")
_PAREN_COMMENT = re.compile(r"\([^)]*\)")

# Commands whose argument is free text in the original case (Klipper treats M117/M118 the same way).
TEXT_COMMANDS = frozenset({"M117", "M118", "M23", "M28", "M30", "M32"})

# Comment prefixes that mark a layer change or a feature type, per slicer.
_LAYER_PREFIXES = ("LAYER_CHANGE", "LAYER:", "LAYER ", " LAYER", "layer ", " layer ", "LAYER")
_TYPE_PREFIXES = ("TYPE:", " TYPE:", "FEATURE:", " FEATURE:", " feature ", "feature ")

# a comment that starts with none of these marks nothing (`_marker` gives ("", ""))
MARKER_PREFIXES = _LAYER_PREFIXES + _TYPE_PREFIXES
PLAIN_LINE = _FAST_LINE  # for a reader of raw lines (interpreter.GCodeInterpreter): the shape parse_line splits
# The commonest of those lines whole, as raw text: G0 or G1, then words Z X Y Z E F in this order, each a single
# space after the one before and a number as _WORD reads it, then blanks, a comment that marks nothing and the
# newline. Its groups are the command and the numbers' text (Z before X, Z after Y; both is a Z repeated).
# A line it matches is one `plain_text`, PLAIN_LINE and str.split take as plain, with the same number texts;
# GCodeInterpreter reads it with one match instead of those steps (tests/test_parser_fast_path.py).
_NUMBER = r"([-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+))"
PLAIN_MOVE = re.compile(r"(G[01])" + "".join(rf"(?: {letter}{_NUMBER})?" for letter in "ZXYZEF") +
                        r"[ \t]*+(?:;(?!" + "|".join(re.escape(m) for m in MARKER_PREFIXES) + r")[^\n]*+)?\n?")

_command_names: dict[str, str] = {}
_BOM_LATIN1 = "\ufeff".encode().decode("latin-1")  # the UTF-8 byte-order mark, read one byte per character


@dataclass(slots=True)
class GCodeLine:
    """One parsed line.

    command: "G1", "M104", "T0", "SET_VELOCITY_LIMIT", or "" for a marker-only line. params: letter →
    float for standard commands (in G-code units, as written), NAME → str for extended ones. text: the
    free-text argument of M117/M118 (original case), else "". marker: "LAYER" or "TYPE" when the line's
    comment marks a layer change or feature type, with its value in marker_value. host_line: the `N`
    word when the line carried one. line_no is 1-based; offset is the byte offset of the line's start.
    """

    line_no: int
    offset: int
    command: str
    params: dict = field(default_factory=dict)
    text: str = ""
    marker: str = ""
    marker_value: str = ""
    host_line: int | None = None

    @property
    def extended(self) -> bool:
        return bool(self.command) and not _is_standard_name(self.command)

    def words(self) -> str:
        """The line re-written in canonical form (`G1 X10 Y2.5`), for messages and round trips."""
        if not self.command:
            return ""
        if self.text:
            return f"{self.command} {self.text}"
        if self.extended:
            return " ".join([self.command] + [f"{k}={v}" for k, v in self.params.items()])
        return " ".join([self.command] + [f"{k}{v:g}" for k, v in self.params.items()])


def _is_standard_name(name: str) -> bool:
    return len(name) >= 2 and name[0] in "GMTD" and (name[1].isdigit() or name[1] == ".")


def command_name(word: str) -> str:
    """A standard command word (letter and number) as the registry names it: `G01` → `G1`, `g1` → `G1`,
    `G29.1` stays; cached because slicers use a handful of names."""
    name = _command_names.get(word)
    if name is None:
        letter, number = word[0].upper(), word[1:]
        if "." in number:
            whole, _, frac = number.partition(".")
            frac = frac.rstrip("0")
            number = str(int(whole or "0")) + ("." + frac if frac else "")
        else:
            number = str(int(number))
        name = letter + number
        _command_names[word] = name
    return name


def command_word(text: str) -> str:
    """The command of a raw line as the parser would name it ("" for none), without raising: `N12 g01x10*7`
    → `G1`, `estop ; now` → `ESTOP`. For front ends that must act on a word before the line runs (ESTOP)."""
    body = text.split(";", 1)[0]
    if "(" in body:
        body = _PAREN_COMMENT.sub(" ", body)
    body = unframe(body.split("*", 1)[0]).command
    m = _STANDARD_HEAD.match(body)
    if m:
        return command_name(m.group(1) + m.group(2))
    return body.split(None, 1)[0].upper() if body else ""


def _marker(comment: str) -> tuple[str, str]:
    """("LAYER", value) / ("TYPE", value) when a comment marks a layer or feature, else ("", "")."""
    if comment.startswith(_LAYER_PREFIXES):
        body = comment.strip()
        upper = body.upper()
        if upper.startswith("LAYER_CHANGE"):
            return "LAYER", ""
        if upper.startswith("LAYER:"):
            return "LAYER", body[6:].strip()
        if upper.startswith("LAYER "):  # Simplify3D: "; layer 3, Z = 0.6"
            return "LAYER", body[6:].split(",")[0].strip()
        if upper == "LAYER":
            return "LAYER", ""
        return "", ""
    if comment.startswith(_TYPE_PREFIXES):
        body = comment.strip()
        if ":" in body:
            return "TYPE", body.partition(":")[2].strip()
        return "TYPE", body[len("feature "):].strip()  # Simplify3D: "; feature outer perimeter"
    return "", ""


def parse_line(raw: str, line_no: int = 1, offset: int = 0, source: str | None = None) -> GCodeLine | None:
    """Parse one line of text; None for a blank or comment-only line without a marker.

    Raises GCodeError naming the line for a wrong checksum or words that cannot be read.
    """
    s = raw
    marker = value = ""
    if ";" in s:
        s, _, comment = s.partition(";")
        if comment:
            marker, value = _marker(comment.rstrip("\r\n"))
    sent = s  # what the checksum covers: the line as sent, paren comments included
    if "(" in s:
        s = _PAREN_COMMENT.sub(" ", s)
        if "(" in s:
            raise GCodeError(f"unclosed '(' comment in {raw.strip()!r}", line_no, source, kind=GCodeErrorKind.SYNTAX)
    s = s.strip()
    if not s:
        if marker:
            return GCodeLine(line_no, offset, "", {}, "", marker, value)
        return None
    if _FAST_LINE.fullmatch(s):
        tokens = s.split()
        try:
            params = {t[0]: float(t[1:]) for t in tokens[1:]}
        except ValueError:  # a word without a number: the full parser words the error
            params = None
        if params is not None:
            name = _command_names.get(tokens[0]) or command_name(tokens[0])
            if name not in TEXT_COMMANDS:  # `M117 X0 X0` is text, not a repeated word
                if len(params) != len(tokens) - 1:
                    raise GCodeError(f"a word is repeated in {s!r}", line_no, source, command=name,
                                     kind=GCodeErrorKind.SYNTAX)
                return GCodeLine(line_no, offset, name, params, "", marker, value)
    return _parse_slow(s, sent, line_no, offset, source, marker, value)


def _parse_slow(s: str, sent: str, line_no: int, offset: int, source: str | None,
                marker: str, value: str) -> GCodeLine | None:
    # a '*' inside a paren comment is no checksum: frame the raw text only when the line has one outside
    frame = unframe(sent if "*" in s else s)
    if frame.has_checksum:
        if not frame.sent.isdigit():
            raise GCodeError(f"checksum {frame.sent!r} is not a number in {s!r}", line_no, source,
                             kind=GCodeErrorKind.CHECKSUM)
        if not frame.checksum_ok:
            raise GCodeError(f"checksum mismatch: line says {frame.sent}, computed {frame.computed} for "
                             f"{s.rpartition('*')[0].strip()!r}", line_no, source, kind=GCodeErrorKind.CHECKSUM)
    host_line = frame.line_number
    s = _PAREN_COMMENT.sub(" ", frame.command).strip() if "(" in frame.command else frame.command
    if not s:
        if host_line is not None:
            return GCodeLine(line_no, offset, "", {}, "", marker, value, host_line)
        return None
    cm = _STANDARD_HEAD.match(s)
    if cm:
        name = command_name(cm.group(1) + cm.group(2))
        remainder = s[cm.end():]
        if name in TEXT_COMMANDS:
            return GCodeLine(line_no, offset, name, {}, remainder.strip(), marker, value, host_line)
        params = _standard_params(remainder.upper(), s, line_no, source, name, valueless=name == "G28")
        return GCodeLine(line_no, offset, name, params, "", marker, value, host_line)
    first, _, rest = s.partition(" ")
    head = first.upper()
    if _EXTENDED_NAME.fullmatch(head):
        params = {}
        pos = 0
        rest_s = rest.strip()
        while pos < len(rest_s):
            if rest_s[pos] in " \t":
                pos += 1
                continue
            pm = _EXTENDED_PARAM.match(rest_s, pos)
            if not pm:
                raise GCodeError(f"{head}: expected NAME=VALUE at {rest_s[pos:]!r}", line_no, source, command=head,
                                 kind=GCodeErrorKind.SYNTAX)
            v = pm.group(2)
            if len(v) >= 2 and v[0] == v[-1] and v[0] in "\"'":
                v = v[1:-1]
            params[pm.group(1).upper()] = v
            pos = pm.end()
        return GCodeLine(line_no, offset, head, params, rest.strip(), marker, value, host_line)
    if s == "%":  # program delimiter some CAM tools write
        return None
    raise GCodeError(f"cannot read {s!r}: a command is a letter and a number (G1) or a NAME", line_no,
                     source, kind=GCodeErrorKind.SYNTAX)


def _standard_params(text: str, whole: str, line_no: int, source: str | None, command: str,
                     valueless: bool = False) -> dict:
    """Words of a standard line; `valueless` lets a letter stand alone (`G28 X Y`), read as 0."""
    params: dict[str, float] = {}
    pos = 0
    n = len(text)
    while pos < n:
        m = _WORD.match(text, pos)
        if not m:
            if text[pos:].strip() == "":
                break
            raise GCodeError(f"cannot read {text[pos:].strip()!r} in {whole!r}", line_no, source, command=command,
                             kind=GCodeErrorKind.SYNTAX)
        letter, number = m.group(1), m.group(2)
        if number is None and not valueless:
            raise GCodeError(f"word {letter} has no number in {whole!r}", line_no, source, command=command,
                             kind=GCodeErrorKind.SYNTAX)
        if letter in params:
            raise GCodeError(f"word {letter} is repeated in {whole!r}", line_no, source, command=command,
                             kind=GCodeErrorKind.SYNTAX)
        params[letter] = float(number) if number is not None else 0.0
        pos = m.end()
    return params


def plain_text(raw: str, markers: tuple = MARKER_PREFIXES) -> str | None:
    """The words of a line with its `;` comment cut off and the blanks around them stripped ("" for a blank or
    comment-only line), when nothing in it is parse_line's alone; None when it is: a `(` before the `;` (a
    parenthesised comment, or text) or a comment that marks something (`;LAYER_CHANGE`). The first step of the
    fast readers (`parse_lines`, `GCodeInterpreter.run`); a `(` inside the `;` comment is text and ignored."""
    s, _, comment = raw.partition(";")
    if "(" in s or (comment and comment.startswith(markers)):
        return None
    return s.strip()


def parse_lines(lines: Iterable[str], source: str | None = None, first_line: int = 1,
                first_offset: int = 0) -> Iterator[GCodeLine]:
    """Parse an iterable of text lines lazily; offsets count one byte per character (latin-1). A byte-order
    mark opening the first line (decoded, U+FEFF, or as latin-1 bytes) is skipped."""
    line_no = first_line - 1
    offset = first_offset
    fast = _FAST_LINE.fullmatch
    words_of = plain_text
    names = _command_names
    markers = MARKER_PREFIXES
    first = True
    for raw in lines:
        line_no += 1
        here = offset
        offset += len(raw)
        if first:
            first = False
            for bom in ("\ufeff", _BOM_LATIN1):
                if raw.startswith(bom):
                    raw = raw[len(bom):]
                    here += len(bom)
        # Inline fast path of parse_line for the shapes slicers write most: words, then perhaps a comment
        # that marks nothing (`G1 X1 E.2 ; perimeter`); everything else, errors included, is parse_line's.
        s = words_of(raw, markers)
        if s is not None:
            if not s:
                continue
            if fast(s):
                tokens = s.split()
                params = {}
                try:
                    for t in tokens[1:]:
                        params[t[0]] = float(t[1:])
                except ValueError:
                    params.clear()
                name = names.get(tokens[0])
                if name is not None and len(params) == len(tokens) - 1 and name not in TEXT_COMMANDS:
                    yield GCodeLine(line_no, here, name, params)
                    continue
        parsed = parse_line(raw, line_no, here, source)
        if parsed is not None:
            yield parsed


class GCodeFile:
    """A G-code file read lazily, once: iterating it gives its `GCodeLine`s (`parse_lines`); `raw_lines()`
    instead gives the text lines themselves, from `first_line` at byte `first_offset` (a leading UTF-8
    byte-order mark already counted in it), for a reader that parses the common lines its own way and hands
    the others to `parse_lines` (GCodeInterpreter.run). Either way the file is opened on the first read and
    closed at its end."""

    def __init__(self, path, first_line: int = 1, first_offset: int = 0):
        self.path = path
        self.source = str(path)
        self.first_line = first_line
        self.first_offset = first_offset
        self._lines: Iterator[GCodeLine] | None = None

    def __iter__(self) -> GCodeFile:
        return self

    def __next__(self) -> GCodeLine:
        if self._lines is None:
            self._lines = self._parsed()
        return next(self._lines)

    def _parsed(self) -> Iterator[GCodeLine]:
        with self._open() as f:
            yield from parse_lines(f, self.source, self.first_line, self.first_offset)

    def raw_lines(self) -> Iterator[str]:
        """The text lines (newlines kept), once: the file is opened here, and `first_offset` is then where the
        first of them starts."""
        if self._lines is not None:
            raise RuntimeError(f"{self.source} is already being read")
        self._lines = iter(())
        return self._text(self._open())

    @staticmethod
    def _text(f) -> Iterator[str]:
        with f:
            yield from f

    def _open(self):
        f = open(self.path, encoding="latin-1", newline="")
        try:
            if self.first_offset:
                f.seek(self.first_offset)
            elif f.read(len(_BOM_LATIN1)) == _BOM_LATIN1:
                self.first_offset = len(_BOM_LATIN1)
            else:
                f.seek(0)
        except BaseException:
            f.close()
            raise
        return f


def read_file(path, first_line: int = 1, first_offset: int = 0) -> GCodeFile:
    """Stream a G-code file line by line in constant memory, starting at a byte offset if given.

    first_offset must be the start of a line (an offset a previous `GCodeLine` reported) and
    first_line its line number. A UTF-8 byte-order mark at the start of the file is skipped (the offsets
    still count its 3 bytes).
    """
    return GCodeFile(path, first_line, first_offset)
