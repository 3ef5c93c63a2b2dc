"""`cdpr-printer console`: an interactive prompt on the same `Host` as `print`, simulated bus by default.

Lines are G-code or the commands of `console_commands` (HELP lists all). A worker thread runs them one
after the other, each to the end of its motion, so the prompt stays free while the platform moves: ESTOP
(or M112, or Ctrl-C) typed during a move asks the stream to stop at its next chunk, and the worker then
makes the coordinated stop. Errors are printed and the console goes on; after a stop it stays up with
motion refused and says how to recover (ENABLE).

On a terminal it uses readline: history in STATE_DIR/console_history and tab completion of command names.
On a pipe it reads plain lines and prints no prompt, so it can be scripted and tested.
"""

from __future__ import annotations

import queue
import sys
import threading
from pathlib import Path

from cdpr_printer.cli.print import add_state_args
from cdpr_printer.errors import CdprError, DriveFault, GCodeError
from cdpr_printer.host import commands as console_commands
from cdpr_printer.host.factory import default_state_dir, open_host
from cdpr_printer.host.heaters import HeaterFault
from cdpr_printer.host.host import Host, StopRequested
from cdpr_printer.host.runlog import LOG

PROMPT = "cdpr> "
HISTORY_FILE = "console_history"
HISTORY_LENGTH = 1000
_STOP_WORDS = frozenset(("ESTOP", "M112"))
_QUIT_WORDS = frozenset(("QUIT", "EXIT"))


def add_parser(sub) -> None:
    p = sub.add_parser("console", help="interactive G-code and machine console (simulated bus by default)")
    p.add_argument("--fast", action="store_true",
                   help="simulated bus: run on virtual time as fast as the CPU allows (default: wall time)")
    add_state_args(p)
    p.set_defaults(func=run)


def first_word(text: str) -> str:
    """The command word of a console line, upper case, without an `N` line number or comment."""
    body = text.split(";", 1)[0].strip()
    word = body.split(None, 1)[0].upper() if body else ""
    if word.startswith("G") or word.startswith("M"):
        digits = word[1:].lstrip("0")
        word = word[0] + (digits or "0") if word[1:].isdigit() else word
    return word


class Console:
    """The worker and the line handling of the console; `write` takes one message (may be multi-line)."""

    def __init__(self, host: Host, write):
        self.host = host
        self.write = write
        self.jobs: queue.Queue = queue.Queue()
        self.busy = threading.Event()
        self.quit = threading.Event()
        self.line_no = 0
        self.worker = threading.Thread(target=self._work, name="console worker", daemon=True)
        self.worker.start()

    # --- the prompt side --------------------------------------------------------------------------------

    def handle(self, text: str) -> None:
        """One typed line: ESTOP/M112 act at once, QUIT stops reading, the rest goes to the worker."""
        word = first_word(text)
        if not word:
            return
        if word in _STOP_WORDS:
            self.estop(word)
        elif word in _QUIT_WORDS:
            self.quit.set()
        else:
            self.line_no += 1
            self.jobs.put(("line", self.line_no, text))

    def estop(self, reason: str) -> None:
        """Drop the queued lines, stop a running stream at its next chunk, then the coordinated stop."""
        dropped, finishing = 0, False
        while True:
            try:
                job = self.jobs.get_nowait()
            except queue.Empty:
                break
            if job is None:
                finishing = True
            else:
                dropped += 1
        if dropped:
            self.write(f"{reason}: {dropped} queued line(s) dropped")
        self.host.request_stop(reason)
        self.jobs.put(("stop", 0, reason))
        if finishing:
            self.jobs.put(None)

    def finish(self) -> None:
        """Wait for the queued lines (Ctrl-C stops them), then end the worker."""
        self.jobs.put(None)
        while self.worker.is_alive():
            try:
                self.worker.join(0.2)
            except KeyboardInterrupt:
                self.write("^C: emergency stop")
                self.estop("Ctrl-C")

    # --- the worker side --------------------------------------------------------------------------------

    def _work(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            kind, line_no, text = job
            self.busy.set()
            try:
                if kind == "stop":
                    if not (self.host.bus is not None and self.host.bus.stopped):
                        console_commands.emergency_stop(self.host, text)  # nothing was streaming
                else:
                    self._run(line_no, text)
            finally:
                self.busy.clear()

    def _run(self, line_no: int, text: str) -> None:
        host = self.host
        try:
            host.run_line(text, line_no)
            host.flush()
        except console_commands.QuitRequested:
            self.quit.set()
        except StopRequested as e:
            console_commands.emergency_stop(host, str(e) or "stop requested")
        except (DriveFault, HeaterFault) as e:
            host.coordinated_stop(str(e))  # Host.execute has stopped already; this covers flush and hold
            self.write(f"error: {e}")
            self.write(console_commands.RECOVERY)
        except CdprError as e:
            self.write(f"error: {e.reason if isinstance(e, GCodeError) else e}")
            if host.bus is not None and host.bus.stopped:
                self.write("the drives are stopped: ENABLE to recover")
            if console_commands.left_motion_queued(e):
                self._after_error()
        except Exception as e:  # a bug must not take the console (and the machine's state) with it
            LOG.exception("console: %s", text)
            self.write(f"internal error: {type(e).__name__}: {e} (see the run log)")
            self._after_error()

    def _after_error(self) -> None:
        """A refused or failed line: forget its queued motion, stay where the platform is."""
        host = self.host
        if host.bus is not None and not host.bus.stopped and host.pose is not None:
            try:
                console_commands.resync(host)
            except CdprError as e:
                self.write(f"error: {e}")


def _setup_readline(host: Host, history: Path):
    """readline with history and completion of command names; None where readline is missing."""
    try:
        import readline
    except ImportError:  # pragma: no cover - not on Linux
        return None
    names = sorted(set(host.gcode.commands) | _QUIT_WORDS)

    def complete(text, state):
        if readline.get_begidx() != 0:
            return None
        matches = [n + " " for n in names if n.startswith(text.upper())]
        return matches[state] if state < len(matches) else None

    readline.set_completer(complete)
    readline.set_completer_delims(" \t")
    readline.parse_and_bind("tab: complete")
    readline.set_history_length(HISTORY_LENGTH)
    try:
        readline.read_history_file(history)
    except (FileNotFoundError, OSError):
        pass
    return readline


def run(args) -> int:
    out_lock = threading.Lock()

    def write(message: str) -> None:
        with out_lock:
            sys.stdout.write(str(message).rstrip("\n") + "\n")
            sys.stdout.flush()

    host = open_host(args, "console", respond=write)
    if not args.fast:
        # the simulated bus stays on its virtual clock, the host paces it to wall time
        host.realtime = True
    console_commands.register(host)
    interactive = sys.stdin.isatty()
    state_dir = args.state_dir or default_state_dir()
    rl = None
    try:
        try:
            host.start()
        except CdprError as e:
            write(f"error: {e}")
            write("motion is refused; fix the cause, then ENABLE (or HOME_CALIBRATE on the fixture)")
        bus = "simulated bus" + (", virtual time" if args.fast else ", wall time") if host.simulated else "CAN bus"
        write(f"cdpr-printer console ({bus}): HELP lists the commands, STATUS shows the machine, QUIT leaves")
        console = Console(host, write)
        if interactive:
            rl = _setup_readline(host, state_dir / HISTORY_FILE)
        while not console.quit.is_set():
            try:
                text = input(PROMPT) if interactive else sys.stdin.readline()
            except EOFError:
                break
            except KeyboardInterrupt:
                if console.busy.is_set():
                    write("^C: emergency stop")
                    console.estop("Ctrl-C")
                else:
                    write("^C (QUIT leaves the console)")
                continue
            if not interactive and text == "":
                break
            console.handle(text.strip())
        console.finish()
    finally:
        if rl is not None:
            try:
                state_dir.mkdir(parents=True, exist_ok=True)
                rl.write_history_file(state_dir / HISTORY_FILE)
            except OSError as e:
                LOG.warning("console history not saved: %s", e)
        host.close()
    return 0
