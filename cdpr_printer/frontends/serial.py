"""`cdpr-printer serve`: a pseudo-terminal that speaks the Marlin serial protocol, for OctoPrint, Pronterface
and other print hosts (what Klipper's /tmp/printer is for Klipper).

The protocol, as those hosts expect it from Marlin:
- every command is answered `ok` once it is accepted; a move is accepted when it is in the planner's
  look-ahead queue, which serves as Marlin's block buffer: `BLOCK_BUFFER_SIZE` moves, one of them released
  to the drives each time it is full (`Host.bound_lookahead`), so a streaming host gets one `ok` per move as
  the queue frees, never a burst;
- `N<n> <command>*<checksum>` lines are verified (`gcode.framing`, as the file parser does): a wrong
  checksum, a missing checksum or a line number other than the last + 1 is answered
  `Error:<why>, Last Line: <n>`, `Resend: <n + 1>`, `ok`; `M110 N<n>` sets the last line number;
- `M105` answers `ok T:<hotend> /<target> B:<bed> /<target> @:.. B@:..`; `M115` the firmware name and `Cap:`
  lines; `M155 S<s>` reports the temperatures every s seconds; `M113 S<s>` sets the busy interval;
  M20, M21, M27 answer as Marlin without an SD card;
- a refused command answers `echo:<why>` then `ok` and the machine keeps running (print hosts treat `!!`
  and most `Error:` lines as a firmware fault: OctoPrint sends M112 and disconnects); `!!` and
  `Error:Printer halted: <why>` are said once, when a real halt (M112, a drive or heater fault) happens;
  while halted the reports and the handshake answer as usual and motion answers an `echo:` refusal naming
  ENABLE;
- `echo:busy: processing` and the temperatures every 2 s of wall time (M113) while one command keeps the
  host busy (M109, M190, G28, G4, M400 and any move that waits for the queue);
- the emergency parser: M112 (the coordinated stop), M410 (quick stop: the queued motion is dropped with a
  coordinated stop, cables held, said as an `echo:`) and M108 (break a heat wait) act as soon as their line
  is read, even while another command runs and even when the line fails the framing checks.

The commands run on the same `Host` (planner, machine model, supervision) as `print`, one after the other on
a worker thread, through the guarded runner of `host.session`; the look-ahead queue is flushed when the host
has sent nothing for `idle_flush_s`. By default the simulated bus runs paced to wall time; --fast runs it
on virtual time (tests).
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
from cdpr_printer.frontends.options import add_fast_option, add_state_args, realtime_for, time_base
from cdpr_printer.gcode.framing import unframe
from cdpr_printer.gcode.parser import command_word, parse_line
from cdpr_printer.host import commands as console_commands
from cdpr_printer.host.host import Host
from cdpr_printer.host.runlog import LOG
from cdpr_printer.host.session import Session
from cdpr_printer.launch import open_host

DEFAULT_LINK = "/tmp/cdpr-printer"
BUSY_INTERVAL_S = 2.0  # Marlin's DEFAULT_KEEPALIVE_INTERVAL; M113 S<n> changes it
MAX_REPORT_INTERVAL_S = 60.0  # the most M113 and M155 take, as Marlin
IDLE_FLUSH_S = 0.25
BLOCK_BUFFER_SIZE = 16  # moves in the look-ahead while serving: Marlin's default BLOCK_BUFFER_SIZE
QUICK_STOP = "M410 quick stop from the print host"
# with the capabilities of the console, plus what only the port does
SERVE_CAPABILITIES = {**console_commands.CAPABILITIES, "AUTOREPORT_TEMP": 1}
_EMERGENCY = frozenset(("M108", "M112", "M410", "ESTOP"))
# refused at once while the drives are stopped (the stream would only fail on the stopped bus)
_MOTION = frozenset(("G0", "G1", "G2", "G3", "G4", "G10", "G11", "G28", "M400", "JOG", "SET_PRELOAD"))
_M110_HEAD = re.compile(r"^[Mm]0*110")
_N_WORD = re.compile(r"[Nn][ \t]*(-?[0-9]+)")  # M110's argument, not the line's framing
_RAW_PREFIXES = ("ok", "echo:", "!!", "Error:", "//", "Resend:", "FIRMWARE_NAME:", "Cap:", "X:", "T:")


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
    """Whether a raw line is one the emergency parser acts on (M108, M112, M410, ESTOP), whatever its line
    number and checksum say."""
    return command_word(raw) in _EMERGENCY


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
        try:
            self.link.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(self.name, self.link)
        except OSError as e:
            self.close()
            raise CdprError(f"--link {self.link}: cannot create the port's symlink there "
                            f"({e.strerror or e}): choose a writable path") from e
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
        self.busy_interval_s = BUSY_INTERVAL_S  # M113; 0: no busy lines
        self.autoreport_s = 0.0  # M155; 0: no temperature auto-report
        self._busy_since: float | None = None
        self._dirty = False
        self._count = 0
        self._halted = False  # a halt was announced; said once, until the machine runs again
        self._closing = threading.Event()
        self.session = Session(host, self, "serve")
        host.respond_fn = self.respond
        self.worker = threading.Thread(target=self._work, name="serve worker", daemon=True)
        self.keepalive = threading.Thread(target=self._keepalive, name="serve keep-alive", daemon=True)
        self.worker.start()
        self.keepalive.start()

    # --- reading (the port's thread) ------------------------------------------------------------------

    def receive(self, raw: str) -> None:
        """One line from the print host: framing and the emergency parser now, the rest in order on the
        worker."""
        framed = self.framer.accept(raw)
        if framed.replies:
            self.jobs.put(("reply", framed.replies, None))
        word = command_word(raw if framed.command is None else framed.command)
        if word in _EMERGENCY:
            # the emergency parser, as Marlin's: it acts on the line as it arrives, even when the line fails
            # the framing checks (a corrupted checksum, a skipped line number; the resend is still asked)
            self._emergency(word)
        if framed.command is None:
            return
        self._count += 1
        self.jobs.put(("run", framed.command, framed.line_number if framed.line_number is not None else self._count))

    def _emergency(self, word: str) -> None:
        if word == "M108":
            self._break_heat_wait()
            return
        reason = QUICK_STOP if word == "M410" else f"{word} from the print host"
        self.host.request_stop(reason)  # the running stream stops at its next chunk
        self.jobs.put(("stop", reason, None))  # and if nothing streams, the worker stops the machine

    def _break_heat_wait(self) -> None:
        """M108: end a running M109/M190 wait (the target stays), as Marlin's emergency parser does."""
        brk = getattr(self.host, "break_heat_wait", None)
        if brk is None:
            # a host without the method cannot be interrupted in a heat wait; say so rather than halt
            self.write("echo:M108: this host cannot break a heat wait; it ends at its target or timeout "
                       "(M112 stops everything)")
            return
        brk()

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
        last_busy = last_report = time.monotonic()
        while not self._closing.wait(0.1):
            now = time.monotonic()
            since, busy_s, report_s = self._busy_since, self.busy_interval_s, self.autoreport_s
            if since is not None and busy_s > 0 and now - since >= busy_s and now - last_busy >= busy_s:
                last_busy = now
                self.write("echo:busy: processing")
                self.write(self.host.heaters.report())  # print hosts keep their temperatures current
            if report_s > 0 and now - last_report >= report_s:
                last_report = now
                self.write(self.host.heaters.report())

    # --- the worker -----------------------------------------------------------------------------------

    def _drives_stopped(self) -> bool:
        bus = getattr(self.host, "bus", None)
        return bus is not None and bus.stopped

    def _work(self) -> None:
        while True:
            try:
                job = self.jobs.get(timeout=self.idle_flush_s)
            except queue.Empty:
                self._stop_while_idle()
                if self._dirty:
                    self._dirty = False
                    if not self._drives_stopped():  # a stopped bus has nothing to run
                        with self.gcode_lock:
                            self.session.flush()  # the host went quiet: run what the look-ahead holds
                continue
            if job is None:
                if self._dirty and not self._drives_stopped():
                    with self.gcode_lock:
                        self.session.flush()
                return
            kind, payload, line_no = job
            if kind == "reply":
                for line in payload:
                    self.write(line)
                continue
            if kind == "stop":
                self.session.stop(payload)  # unless the stream has stopped on it already
                continue
            self._busy_since = time.monotonic()
            try:
                with self.gcode_lock:
                    ok = self._run(payload, line_no)
            finally:
                self._busy_since = None
            self.write(ok)
            if self._halted and getattr(self.host, "enabled", False) and not self._drives_stopped():
                self._halted = False  # ENABLE: the next halt is announced again

    def _stop_while_idle(self) -> None:
        """A stop asked for while no command ran (a heater fault found by the heater loop, a drive fault on
        the real clock): the coordinated stop now, and its announcement, once."""
        reason = getattr(self.host, "stop_reason", None)
        if self._halted or (reason is None and not self._drives_stopped()):
            return
        if reason is None:
            reason = str(self.host.bus.fault)
        if self.session.guarded(lambda: console_commands.emergency_stop(self.host, reason), "stop"):
            self.stopped(reason)  # else guarded has said it (a fault, or the stop itself)

    def _run(self, text: str, line_no: int) -> str:
        """Run one command; returns its ok line."""
        word = command_word(text)
        if word == "M105":
            return "ok " + self.host.heaters.report()  # Marlin reports on the ok line itself
        if word in _EMERGENCY:
            return "ok"  # acted on when the line arrived (the stop job ahead of this one)
        if word in _PORT_COMMANDS:
            _PORT_COMMANDS[word](self, text, line_no)
            return "ok"
        if word in _MOTION and self._drives_stopped():
            self.write(f"echo:{word} refused: the drives are stopped ({self.host.bus.fault}); ENABLE to recover")
            return "ok"
        self._dirty = True
        self.session.run_line(text, line_no)
        return "ok"

    # --- what only the port answers (Marlin's forms) --------------------------------------------------

    def _seconds(self, text: str, line_no: int, word: str) -> float | None:
        """The S<seconds> of M113/M155 (None if not given); refused outside 0..60 s."""
        line = parse_line(text, line_no, 0, None)
        value = None if line is None else line.params.get("S")
        if value is None:
            return None
        value = float(value)
        if not 0.0 <= value <= MAX_REPORT_INTERVAL_S:
            raise ValueError(f"{word}: S{value:g} is outside 0..{MAX_REPORT_INTERVAL_S:g} s")
        return value

    def _m113(self, text: str, line_no: int) -> None:
        """M113 S<s>: the busy interval (0: none); M113 alone reports it."""
        try:
            value = self._seconds(text, line_no, "M113")
        except (ValueError, CdprError) as e:
            self.write(f"echo:{e}")
            return
        if value is not None:
            self.busy_interval_s = value
        self.write(f"echo:M113 S{self.busy_interval_s:g}")

    def _m155(self, text: str, line_no: int) -> None:
        """M155 S<s>: report the temperatures every s seconds (0: stop)."""
        try:
            value = self._seconds(text, line_no, "M155")
        except (ValueError, CdprError) as e:
            self.write(f"echo:{e}")
            return
        if value is not None:
            self.autoreport_s = value

    def _m115(self, text: str, line_no: int) -> None:
        self.write(console_commands.FIRMWARE)
        for name, value in SERVE_CAPABILITIES.items():
            self.write(f"Cap:{name}:{value}")

    def _no_sd_card(self, text: str, line_no: int) -> None:
        """M20, M21, M27: the answers of a Marlin without a card (there is none: files come over the port)."""
        word = command_word(text)
        if word == "M21":
            self.write("echo:SD init fail")
        elif word == "M20":
            self.write("Begin file list")
            self.write("End file list")
        else:
            self.write("Not SD printing")

    # --- session.Replies: refusals as `echo:`, a halt as `!!` and `Error:Printer halted`, once --------

    def quit(self) -> None:
        self.write("echo:QUIT is a console command; the print host disconnects on its side")

    def _halt(self, why: str) -> None:
        """A real halt, announced once: print hosts disconnect on it (OctoPrint sends M112)."""
        if self._halted:
            self.write(f"echo:stopped: {why}; ENABLE to recover")
            return
        self._halted = True
        self.write(f"!! {why}")
        self.write(f"Error:Printer halted: {why}; ENABLE to recover")

    def stopped(self, reason: str) -> None:
        """The coordinated stop: a halt, but for M410 (the host asked for it; it stays connected)."""
        if reason == QUICK_STOP:
            self._halted = True
            self.write("echo:M410 quick stop: the queued motion is dropped, every drive holds its cable, "
                       "heaters off; ENABLE to move again")
            return
        self._halt(f"emergency stop ({reason}): drives quick-stopped holding the cables, heaters off")

    def fault(self, error: CdprError) -> None:
        self._halt(str(error))

    def refused(self, error: CdprError) -> None:
        if isinstance(error, GCodeError) and error.kind is GCodeErrorKind.UNKNOWN_COMMAND:
            self.write(f'echo:Unknown command: "{error.command}"')  # what OctoPrint and Pronterface expect
            return
        why = error.reason if isinstance(error, GCodeError) else str(error)
        if self._drives_stopped() and "ENABLE" not in why:
            why += "; ENABLE to recover"
        self.write(f"echo:{why}")

    def internal(self, error: Exception) -> None:
        self.write(f"echo:internal error: {type(error).__name__}: {error} (see the run log)")


_PORT_COMMANDS = {"M113": SerialServer._m113, "M155": SerialServer._m155, "M115": SerialServer._m115,
                  "M20": SerialServer._no_sd_card, "M21": SerialServer._no_sd_card, "M27": SerialServer._no_sd_card}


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
    host = open_host(args, "serve", respond=lambda m: print(m, file=sys.stderr), realtime=realtime_for(args.fast))
    host.bound_lookahead(BLOCK_BUFFER_SIZE)  # one ok per move as the queue frees, as Marlin's block buffer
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
