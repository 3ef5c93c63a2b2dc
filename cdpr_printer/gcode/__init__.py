"""G-code, top to bottom: `parser` (lines → words) with `framing` (`N… *checksum`), `interpreter` (the
commands put together) over `dispatch` (the registry), `move`, `retraction`, `peripherals`, `limits`,
`arcs` and `box`; `hooks` holds the Protocols the interpreter drives (the planner, the host); `position`
converts a G-code position to the tip."""
