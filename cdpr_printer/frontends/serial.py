"""`cdpr-printer serve`: a pseudo-terminal that speaks the Marlin serial protocol, for OctoPrint, Pronterface
and other print hosts (what Klipper's /tmp/printer is for Klipper).

The protocol, as those hosts expect it from Marlin:
- every command is answered `ok` once it is accepted; a move is accepted when it is in the planner's
  look-ahead queue, so that queue is the buffer and a host streaming G1s never waits on the motion itself
  (it waits when the queue is full, as with Marlin's block buffer);
- `N<n> <command>*<checksum>` lines are verified (`gcode.framing`, as the file parser does): a wrong
  checksum, a missing checksum or a
  line number other than the last + 1 is answered `Error:<why>, Last Line: <n>`, `Resend: <n + 1>`, `ok`;
  `M110 N<n>` sets the last line number;
- `M105` answers `ok T:<hotend> /<target> B:<bed> /<target> @:.. B@:..`; `M115` the firmware name and `Cap:`
  lines; messages come as `echo:` lines, refused commands as `!! <why>` (then `ok`), a stop as `!!` plus
  `Error:Printer halted: <why>`;
- `echo:busy: processing` every 2 s of wall time while one command keeps the host busy (M109, M190, G28,
  G4, M400 and any move that waits for the queue), with the temperatures while heating;
- M112 acts as soon as its line is read (the emergency parser), even while another command runs.

The commands run on the same `Host` (planner, machine model, supervision) as `print`, one after the other on
a worker thread, through the guarded runner of `host.session`; the look-ahead queue is flushed when the host
has sent nothing for `idle_flush_s`. By
default the simulated bus runs paced to wall time; --fast runs it on virtual time (tests).
"""

from __future__ import annotations

import errno
import os
import queue
import re
import select
import signal
import sys
import termios
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path

from cdpr_printer.errors import CdprError, GCodeError, GCodeErrorKind
from cdpr_printer.frontends.api_socket import add_api_args, gcode_dir_of
from cdpr_printer.frontends.options import add_fast_option, add_state_args, pace, time_base
from cdpr_printer.gcode.framing import unframe
from cdpr_printer.gcode.parser import command_word
from cdpr_printer.host import commands as console_commands
from cdpr_printer.host.host import Host
from cdpr_printer.host.runlog import LOG
from cdpr_printer.host.session import Session
from cdpr_printer.launch import open_host

DEFAULT_LINK = "/tmp/cdpr-printer"
BUSY_INTERVAL_S = 2.0
IDLE_FLUSH_S = 0.25
_M110_HEAD = re.compile(r"^[Mm]0*110")
_N_WORD = re.compile(r"[Nn][ \t]*(-?[0-9]+)")  # M110's argument, not the line's framing
_RAW_PREFIXES = ("ok", "echo:", "!!", "Error:", "//", "Resend:", "FIRMWARE_NAME:", "Cap:", "X:", "T:")
_HEATING = frozenset(("M109", "M190"))


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="a virtual serial port (Marlin protocol) for OctoPrint, Pronterface and "
                                     "other print hosts")
    p.add_argument("--link", type=Path, default=Path(DEFAULT_LINK),
                   help=f"stable symlink to the pseudo-terminal (default: {DEFAULT_LINK})")
    add_fast_option(p)
    add_state_args(p)
    add_api_args(p)
    p.set_defaults(func=run)


# --- framing: line numbers and checksums ---------------------------------------------------------------


@dataclass
class Framed:
    """One received line: the command to run (None if nothing), and the replies due at once (a resend)."""

    command: str | None
    replies: list[str] = field(default_factory=list)
    line_number: int | None = None


class LineFramer:
    """Marlin's host framing: `N<n> ... *<checksum>`, the expected line number and M110."""

    def __init__(self):
        self.last_line = 0

    def _resend(self, why: str) -> Framed:
        return Framed(None, [f"Error:{why}, Last Line: {self.last_line}", f"Resend: {self.last_line + 1}", "ok"])

    def accept(self, raw: str) -> Framed:
        if not raw.strip():
            return Framed(None)
        frame = unframe(raw)
        n = frame.line_number
        if frame.has_checksum:
            if n is None:
                return self._resend("No Line Number with checksum")
            if not frame.checksum_ok:
                return self._resend("checksum mismatch")
        elif n is not None:
            return self._resend("No Checksum with line number")
        command = frame.command
        if command_word(command) == "M110":
            word = _N_WORD.search(_M110_HEAD.sub("", command, count=1))
            if word is not None:
                self.last_line = int(word.group(1))
            elif n is not None:
                self.last_line = n
        elif n is not None:
            if n != self.last_line + 1:
                return self._resend("Line Number is not Last Line Number+1")
            self.last_line = n
        return Framed(command or None, [], n)


def is_emergency_line(raw: str) -> bool:
    """Whether a raw line is M112, whatever its line number and checksum say."""
    return command_word(raw) == "M112"


# --- the pseudo-terminal ------------------------------------------------------------------------------


class PtyPort:
    """A pseudo-terminal in raw mode with a stable symlink; the server keeps the slave open so a host may
    disconnect and reconnect."""

    def __init__(self, link: Path):
        self.link = Path(link)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing, no CR/LF translation
        os.set_blocking(self.master, False)
        self.name = os.ttyname(self.slave)
        if self.link.is_symlink():
            self.link.unlink()  # a stale one from an earlier run
        elif self.link.exists():
            self.close()
            raise CdprError(f"--link {self.link} exists and is not a symlink: choose another path")
        self.link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(self.name, self.link)
        self._lock = threading.Lock()
        self._buffer = b""
        self._overflowed = False

    def write_line(self, text: str) -> None:
        data = (text + "\n").encode("latin-1", "replace")
        with self._lock:
            if self._overflowed:
                # what nobody read is stale: a host that connects now must not see old replies
                termios.tcflush(self.slave, termios.TCIFLUSH)
                self._overflowed = False
            deadline = time.monotonic() + 0.25
            while data:
                try:
                    data = data[os.write(self.master, data):]
                except BlockingIOError:
                    # nobody reads the port: wait a little, then drop rather than stall the printer
                    if time.monotonic() > deadline:
                        LOG.warning("serve: nobody reads %s, replies dropped from %r on", self.link, text)
                        self._overflowed = True
                        return
                    select.select([], [self.master], [], 0.05)

    def read_lines(self, timeout_s: float) -> list[str]:
        """Complete lines received within timeout_s (LF or CR ends a line)."""
        ready, _, _ = select.select([self.master], [], [], timeout_s)
        if not ready:
            return []
        try:
            chunk = os.read(self.master, 4096)
        except BlockingIOError:
            return []
        except OSError as e:
            if e.errno == errno.EIO:  # no slave open at the moment
                time.sleep(timeout_s)
                return []
            raise
        self._buffer += chunk.replace(b"\r", b"\n")
        *lines, self._buffer = self._buffer.split(b"\n")
        return [line.decode("latin-1") for line in lines if line.strip()]

    def close(self) -> None:
        try:
            if self.link.is_symlink() and os.readlink(self.link) == self.name:
                self.link.unlink()
        except OSError:
            pass
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


# --- the server ---------------------------------------------------------------------------------------


class SerialServer:
    """Marlin protocol on top of a `Host`. `write(line)` sends one line to the print host."""

    def __init__(self, host: Host, write, idle_flush_s: float = IDLE_FLUSH_S, gcode_lock=None):
        self.host = host
        self.gcode_lock = gcode_lock if gcode_lock is not None else threading.RLock()  # shared with the API socket
        self.write = write
        self.idle_flush_s = idle_flush_s
        self.framer = LineFramer()
        self.jobs: queue.Queue = queue.Queue()
        self._busy_word = ""
        self._busy_since: float | None = None
        self._dirty = False
        self._count = 0
        self._closing = threading.Event()
        self.session = Session(host, self, "serve")
        host.respond_fn = self.respond
        self.worker = threading.Thread(target=self._work, name="serve worker", daemon=True)
        self.keepalive = threading.Thread(target=self._keepalive, name="serve keep-alive", daemon=True)
        self.worker.start()
        self.keepalive.start()

    # --- reading (the port's thread) ------------------------------------------------------------------

    def receive(self, raw: str) -> None:
        """One line from the print host: framing now, M112 now, the rest in order on the worker."""
        framed = self.framer.accept(raw)
        if framed.replies:
            self.jobs.put(("reply", framed.replies, None))
        if framed.command is None:
            if is_emergency_line(raw):
                # the emergency parser, as Marlin's: M112 stops the machine even when its line fails the
                # framing checks (a corrupted checksum, a skipped line number); the resend is still asked
                self.host.request_stop("M112 from the print host")
                self._count += 1
                self.jobs.put(("run", "M112", self._count))
            return
        word = command_word(framed.command)
        if word in ("M112", "ESTOP"):
            self.host.request_stop(f"{word} from the print host")  # the running stream stops at its next chunk
        self._count += 1
        self.jobs.put(("run", framed.command, framed.line_number if framed.line_number is not None else self._count))

    def close(self) -> None:
        """Finish the queued commands and stop the worker (a long stream is asked to stop)."""
        if self._busy_since is not None:
            self.host.request_stop("serve stopped")
        self.jobs.put(None)
        self.worker.join()
        self._closing.set()

    # --- replies --------------------------------------------------------------------------------------

    def respond(self, message: str) -> None:
        """Host messages as protocol lines: `echo:` unless already in a protocol form."""
        for line in str(message).splitlines():
            self.write(line if line.startswith(_RAW_PREFIXES) else "echo:" + line)

    def _keepalive(self) -> None:
        last = 0.0
        while not self._closing.wait(0.1):
            since = self._busy_since
            now = time.monotonic()
            if since is None or now - since < BUSY_INTERVAL_S or now - last < BUSY_INTERVAL_S:
                continue
            last = now
            self.write("echo:busy: processing")
            if self._busy_word in _HEATING:
                self.write(self.host.heaters.report())

    # --- the worker -----------------------------------------------------------------------------------

    def _work(self) -> None:
        while True:
            try:
                job = self.jobs.get(timeout=self.idle_flush_s)
            except queue.Empty:
                if self._dirty:
                    self._dirty = False
                    with self.gcode_lock:
                        self.session.flush()  # the host went quiet: run what the look-ahead holds
                continue
            if job is None:
                if self._dirty:
                    with self.gcode_lock:
                        self.session.flush()
                return
            kind, payload, line_no = job
            if kind == "reply":
                for line in payload:
                    self.write(line)
                continue
            self._busy_word = command_word(payload)
            self._busy_since = time.monotonic()
            try:
                with self.gcode_lock:
                    ok = self._run(payload, line_no)
            finally:
                self._busy_since = None
            self.write(ok)

    def _run(self, text: str, line_no: int) -> str:
        """Run one command; returns its ok line."""
        word = command_word(text)
        if word == "M105":
            return "ok " + self.host.heaters.report()  # Marlin reports on the ok line itself
        if word in ("M112", "ESTOP"):
            self.session.stop(f"{word} from the print host")  # unless the stream has stopped on it already
            return "ok"
        self._dirty = True
        self.session.run_line(text, line_no)
        return "ok"

    # --- session.Replies: refusals as `!!`, a stop as `!!` and `Error:Printer halted` -----------------

    def quit(self) -> None:
        self.write("!! QUIT is a console command; the print host disconnects on its side")

    def stopped(self, reason: str) -> None:
        """The coordinated stop, said the way print hosts expect a halted printer to say it."""
        self.write(f"!! emergency stop ({reason}): drives quick-stopped holding the cables, heaters off")
        self.write(f"Error:Printer halted: {reason}; ENABLE to recover")

    def fault(self, error: CdprError) -> None:
        self.write(f"!! {error}")
        self.write(f"Error:Printer halted: {error}; ENABLE to recover")

    def refused(self, error: CdprError) -> None:
        if isinstance(error, GCodeError) and error.kind is GCodeErrorKind.UNKNOWN_COMMAND:
            self.write(f'echo:Unknown command: "{error.command}"')  # what OctoPrint and Pronterface expect
        else:
            self.write(f"!! {error.reason if isinstance(error, GCodeError) else error}")

    def internal(self, error: Exception) -> None:
        self.write(f"!! internal error: {type(error).__name__}: {error} (see the run log)")


def start_api(host: Host, args, gcode_lock):
    """The Klippy API socket of `serve --api-socket` (frontends/api_socket.py) on the same host."""
    from cdpr_printer.frontends.api_socket import ApiServer
    from cdpr_printer.host import ui_commands
    from cdpr_printer.host.print_job import PrintJob

    job = PrintJob(host, gcode_dir_of(args, host.machine))
    ui_commands.register(host)
    api = ApiServer(host, job, args.api_socket, config_file=args.config, gcode_lock=gcode_lock)
    api.start()
    return api


def run(args) -> int:
    host = open_host(args, "serve", respond=lambda m: print(m, file=sys.stderr))
    pace(host, args.fast)
    console_commands.register(host)
    port = None
    server = None
    api = None
    stop = threading.Event()
    gcode_lock = threading.RLock()  # one front end at a time runs G-code on the host

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        try:
            host.start()
        except CdprError as e:
            print(f"error: {e}\nmotion is refused until the cause is fixed and ENABLE is sent", file=sys.stderr)
        port = PtyPort(args.link)
        server = SerialServer(host, port.write_line, gcode_lock=gcode_lock)
        if args.api_socket is not None:
            api = start_api(host, args, gcode_lock)
            print(f"serving the Klippy API on {args.api_socket}", file=sys.stderr, flush=True)
        print(f"serving the Marlin protocol on {args.link} -> {port.name} "
              f"({time_base(args.fast)}); Ctrl-C stops", file=sys.stderr, flush=True)
        server.write("start")
        while not stop.is_set():
            try:
                for line in port.read_lines(0.2):
                    server.receive(line)
            except KeyboardInterrupt:
                stop.set()
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        try:
            if api is not None:
                api.close()
            if server is not None:
                server.close()
        finally:
            if port is not None:
                port.close()
            host.close()
    return 0
