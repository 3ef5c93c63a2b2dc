"""The host framing of a G-code line, `N<n> <command>*<checksum>`, as Marlin and Klipper read it.

  checksum(text) -> int                 XOR of the latin-1 bytes of everything before `*`
  unframe(text) -> HostFrame            the line number, the command between them and the checksum check

Both parts are optional here; what a missing part means is the caller's business: the file parser
(`gcode.parser`) checks a checksum when there is one, the serial front end asks for a resend when a line
number comes without a checksum. The line number may be negative: printcore resets with `N-1 M110*…`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

LINE_NUMBER = re.compile(r"[ \t]*[Nn][ \t]*(-?[0-9]+)[ \t]*")


def checksum(text: str) -> int:
    """The host checksum of `text` (everything before `*`): XOR of its bytes, as Marlin and Klipper."""
    cs = 0
    for ch in text.encode("latin-1", "replace"):
        cs ^= ch
    return cs


@dataclass(frozen=True, slots=True)
class HostFrame:
    """One line split into its framing. command: the text between the `N` word and `*`, stripped.
    line_number: the `N` word or None. sent: the checksum text after `*` ("" without one), computed: the
    checksum of the bytes before `*` (None without one)."""

    command: str
    line_number: int | None = None
    sent: str = ""
    computed: int | None = None

    @property
    def has_checksum(self) -> bool:
        return self.computed is not None

    @property
    def checksum_ok(self) -> bool:
        """A checksum was sent, is a number and matches (False without one)."""
        return self.computed is not None and self.sent.isdigit() and int(self.sent) == self.computed


def unframe(text: str) -> HostFrame:
    """Split `N<n> <command>*<checksum>`; a `;` comment after the checksum is ignored.

    The checksum covers the line as sent up to its last `*`, leading white space excluded.
    """
    body = text.strip()
    sent, computed = "", None
    if "*" in body:
        body, _, sent = body.rpartition("*")
        sent = sent.split(";", 1)[0].strip()
        computed = checksum(body)
    m = LINE_NUMBER.match(body)
    line_number = None
    if m:
        line_number = int(m.group(1))
        body = body[m.end():]
    return HostFrame(body.strip(), line_number, sent, computed)
