"""The Klippy API socket (`serve --api-socket PATH`): the Unix-socket protocol Moonraker speaks to Klipper, so
Moonraker, and through it Mainsail and Fluidd, drive this host. Specified in docs/moonraker.md.

    ApiServer(host, job: PrintJob, path, *, config_file=None, gcode_lock=None)
        .start()  bind PATH (a stale socket file is replaced), accept, serve ; .close()
        .state, .state_message      Klipper's webhooks state: startup, ready, error or shutdown

The protocol (Klipper's webhooks.py): every message is one JSON object followed by the byte 0x03, both ways.
A request `{"id", "method", "params"}` is answered `{"id", "result"}` or `{"id", "error": {"error":
"WebRequestError", "message"}}`, matched by id: Moonraker pipelines its requests. Each connection has a
reader thread, so queries (`info`, `objects/*`, `gcode/help`, …) are answered at once, from any number of
connections, while G-code runs. G-code (`gcode/script`, `pause_resume/*`, restarts) goes to one G-code
worker thread, which runs it under the host's G-code lock (shared with the serial port of the same `serve`)
and interleaves it with the lines of a running print (`host.print_job`), as Klipper yields to its clients.
A status thread sends each connection's subscribed objects every 0.25 s (`SUBSCRIPTION_REFRESH_S`), only
the fields that changed; G-code output goes to every connection that asked for it. No NaN or infinity is
ever sent: a browser's JSON.parse rejects them.

After a coordinated stop (emergency_stop, M112, a drive or heater fault) the state is `shutdown` and only
queries, RESTART and FIRMWARE_RESTART are served; a restart drops every connection, as Klipper does (so that
Moonraker reconnects and re-initialises), restarts stopped drives and re-reads the pose from the encoders
(what ENABLE does), then reports `ready`.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import sys
import threading
import time
from pathlib import Path

from cdpr_printer import __version__
from cdpr_printer.errors import CdprError, GCodeError, GCodeErrorKind
from cdpr_printer.frontends.api_wire import Connection, RequestError, jsonable
from cdpr_printer.gcode.parser import GCodeLine, command_word, parse_line
from cdpr_printer.host import commands as host_commands
from cdpr_printer.host.printer_objects import PrinterObjects, klipper_path_dirs
from cdpr_printer.host.runlog import LOG
from cdpr_printer.host.session import Session

SUBSCRIPTION_REFRESH_S = 0.25  # Klipper's SUBSCRIPTION_REFRESH_TIME
READY_MESSAGE = "Printer is ready"
SHUTDOWN_HELP = ('Once the underlying issue is corrected, use the "FIRMWARE_RESTART" command to restart the drives '
                 "and re-read the pose from the encoders.\nPrinter is shutdown")
RESTARTS = frozenset(("RESTART", "FIRMWARE_RESTART"))
# what list_endpoints reports; pause_resume/* are called by Moonraker without being listed
ENDPOINTS = ("list_endpoints", "info", "emergency_stop", "register_remote_method", "gcode/help", "gcode/script",
             "gcode/restart", "gcode/firmware_restart", "gcode/subscribe_output", "objects/list", "objects/query",
             "objects/subscribe", "pause_resume/cancel", "pause_resume/pause", "pause_resume/resume")
_RAW_PREFIXES = ("//", "!!", "echo:", "ok", "File opened:", "File selected", "Done printing file")


class _ScriptReplies:
    """session.Replies for one G-code script: what went wrong, as the client will be told."""

    def __init__(self):
        self.error: str | None = None
        self.unknown: str | None = None
        self.halted = False  # the machine stopped (a stop request, a fault, M112)

    def quit(self) -> None:
        self.error = "QUIT is a console command"

    def stopped(self, reason: str) -> None:
        self.error = reason
        self.halted = True

    def fault(self, error: CdprError) -> None:
        self.error = str(error)
        self.halted = True

    def refused(self, error: CdprError) -> None:
        if isinstance(error, GCodeError) and error.kind is GCodeErrorKind.UNKNOWN_COMMAND:
            self.unknown = error.command
        elif isinstance(error, GCodeError) and error.kind is GCodeErrorKind.EMERGENCY_STOP:
            self.error = "emergency stop (M112)"
            self.halted = True
        else:
            self.error = str(error)

    def internal(self, error: Exception) -> None:
        self.error = f"internal error: {type(error).__name__}: {error} (see the run log)"


class ApiServer:
    """See the module docstring."""

    def __init__(self, host, job, path: str | Path, *, config_file: str | None = None,
                 gcode_lock: threading.RLock | None = None):
        self.host = host
        self.job = job
        self.path = Path(path)
        self.config_file = None if config_file is None else str(Path(config_file).resolve())
        self.gcode_lock = gcode_lock if gcode_lock is not None else threading.RLock()
        self.state = "startup"
        self.state_message = "cdpr-printer is starting"
        self.objects = PrinterObjects(host, job, self._webhooks, config_file=self.config_file,
                                      busy=lambda: self._pending > 0)
        self._pending = 0  # G-code requests queued or running: idle_timeout says Printing
        self._connections: list[Connection] = []
        self._conn_lock = threading.Lock()
        self._count = 0
        self._work: queue.Queue = queue.Queue()
        self._closing = threading.Event()
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._respond_before = host.respond_fn
        host.respond_fn = self._respond
        self._dirty = False

    # --- life cycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        if self.path.is_socket() or self.path.is_symlink():
            self.path.unlink()  # a stale socket of an earlier run
        elif self.path.exists():
            raise CdprError(f"--api-socket {self.path} exists and is not a socket: choose another path")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.bind(str(self.path))
        sock.listen(8)
        sock.settimeout(SUBSCRIPTION_REFRESH_S)  # closing a socket does not wake accept(): look at _closing
        self._listener = sock
        for target, name in ((self._accept_loop, "api accept"), (self._worker, "api G-code worker"),
                             (self._status_loop, "api status")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._set_ready()

    def _set_ready(self) -> None:
        host = self.host
        if host.enabled:
            self._set_state("ready", READY_MESSAGE)
        else:
            # the UIs work only with a ready host: say why motion is refused (ENABLE, HOME_CALIBRATE fix it)
            why = "no home calibration (HOME_CALIBRATE)" if host.offsets is None else "motion is disabled (ENABLE)"
            self._set_state("ready", f"{READY_MESSAGE}; motion is refused: {why}")

    def _set_state(self, state: str, message: str) -> None:
        self.state, self.state_message = state, message
        LOG.info("api: %s: %s", state, message.splitlines()[0] if message else "")

    def close(self) -> None:
        self._closing.set()
        self._work.put(None)
        if self._listener is not None:
            try:
                self._listener.close()
            finally:
                self._listener = None
        for c in self._snapshot_connections():
            c.close()
        for t in self._threads:
            t.join(timeout=30)
        try:
            if self.path.is_socket():
                self.path.unlink()
        except OSError:
            pass
        self.host.respond_fn = self._respond_before

    def _accept_loop(self) -> None:
        listener = self._listener
        while not self._closing.is_set():
            try:
                sock, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.settimeout(None)
            self._count += 1
            conn = Connection(sock, self, self._count)
            with self._conn_lock:
                self._connections.append(conn)
            threading.Thread(target=conn.read_loop, name=f"api connection {conn.number}", daemon=True).start()

    def forget(self, conn: Connection) -> None:
        with self._conn_lock:
            if conn in self._connections:
                self._connections.remove(conn)

    def _snapshot_connections(self) -> list[Connection]:
        with self._conn_lock:
            return list(self._connections)

    def drop_connections(self) -> None:
        for c in self._snapshot_connections():
            c.close()

    # --- requests (each connection's reader thread) -------------------------------------------------

    def handle(self, conn: Connection, frame: bytes) -> None:
        try:
            msg = json.loads(frame.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            LOG.warning("api: connection %d sent unreadable JSON: %s", conn.number, e)
            return
        if not isinstance(msg, dict):
            return
        req_id = msg.get("id")
        method = msg.get("method")
        params = msg.get("params") or {}
        if not isinstance(params, dict):
            conn.reply(req_id, error="Invalid argument: params must be an object")
            return
        handler = self._quick.get(method) if isinstance(method, str) else None
        if handler is not None:
            try:
                conn.reply(req_id, handler(self, conn, params))
            except RequestError as e:
                conn.reply(req_id, error=str(e))
            except Exception as e:  # a bug must not take the connection down
                LOG.exception("api: %s", method)
                conn.reply(req_id, error=f"internal error: {type(e).__name__}: {e}")
            return
        if method in self._gcode_methods:
            self._enqueue((conn, req_id, method, params))
            return
        conn.reply(req_id, error=f"No registered callback for path '{method}'")

    def _webhooks(self) -> dict:
        return {"state": self.state, "state_message": self.state_message}

    def _info(self, conn, params) -> dict:
        root = self._klipper_path()
        uname = os.uname()
        return {"state": self.state, "state_message": self.state_message, "hostname": uname.nodename,
                "klipper_path": str(root), "python_path": sys.executable, "process_id": os.getpid(),
                "user_id": os.getuid(), "group_id": os.getgid(),
                "log_file": None if self.host.log_path is None else str(self.host.log_path),
                "config_file": self.config_file, "software_version": f"cdpr-printer-{__version__}",
                "cpu_info": f"{os.cpu_count()} core {uname.machine}", "app": "cdpr-printer"}

    def _klipper_path(self) -> Path:
        """Moonraker registers `<klipper_path>/config` (example configurations) and `<klipper_path>/docs`:
        the source tree when it has both, else a directory made for it under the state directory."""
        root = Path(__file__).resolve().parent.parent.parent
        if klipper_path_dirs(root):
            return root
        alt = self.host.state_dir / "klipper_path"
        for d in ("config", "docs"):
            (alt / d).mkdir(parents=True, exist_ok=True)
        return alt

    def _list_endpoints(self, conn, params) -> dict:
        return {"endpoints": list(ENDPOINTS)}

    def _objects_list(self, conn, params) -> dict:
        return {"objects": self.objects.names()}

    @staticmethod
    def _object_request(params) -> dict:
        objects = params.get("objects")
        if not isinstance(objects, dict):
            raise RequestError("Invalid argument")
        for name, fields in objects.items():
            if not isinstance(name, str):
                raise RequestError("Invalid argument")
            if fields is not None and (not isinstance(fields, list) or not all(isinstance(f, str) for f in fields)):
                raise RequestError("Invalid argument")
        return objects

    def _objects_query(self, conn, params) -> dict:
        request = self._object_request(params)
        return {"eventtime": time.monotonic(), "status": self.objects.query(request)}

    def _objects_subscribe(self, conn, params) -> dict:
        request = self._object_request(params)
        template = params.get("response_template")
        status = self.objects.query(request)
        conn.subscription = dict(request)  # replaces the previous one: Moonraker always sends the union
        conn.status_template = template if isinstance(template, dict) else None
        conn.last_sent = jsonable(status)
        return {"eventtime": time.monotonic(), "status": status}

    def _subscribe_output(self, conn, params) -> dict:
        template = params.get("response_template")
        if not isinstance(template, dict):
            raise RequestError("Invalid argument: response_template must be an object")
        conn.gcode_template = template
        return {}

    def _register_remote_method(self, conn, params) -> dict:
        template, name = params.get("response_template"), params.get("remote_method")
        if not isinstance(template, dict) or not isinstance(name, str):
            raise RequestError("Invalid argument")
        conn.remote_methods[name] = template
        return {}

    def _gcode_help(self, conn, params) -> dict:
        return {name: c.help for name, c in self.host.gcode.commands.items()}

    def _emergency_stop(self, conn, params) -> dict:
        reason = "emergency stop from the API (Moonraker)"
        self.host.request_stop(reason)  # a running stream stops at its next chunk, a threaded bus at once
        self._set_state("shutdown", f"{reason}\n{SHUTDOWN_HELP}")
        self._enqueue((None, None, "emergency_stop", {"reason": reason}))
        return {}

    def _enqueue(self, item) -> None:
        with self._conn_lock:
            self._pending += 1
        self._work.put(item)

    _quick = {"info": _info, "list_endpoints": _list_endpoints, "objects/list": _objects_list,
              "objects/query": _objects_query, "objects/subscribe": _objects_subscribe,
              "gcode/subscribe_output": _subscribe_output, "register_remote_method": _register_remote_method,
              "gcode/help": _gcode_help, "emergency_stop": _emergency_stop}
    _gcode_methods = frozenset(("gcode/script", "gcode/restart", "gcode/firmware_restart", "pause_resume/pause",
                                "pause_resume/resume", "pause_resume/cancel"))

    # --- G-code output ------------------------------------------------------------------------------

    def _respond(self, message: str) -> None:
        self._respond_before(message)
        for line in str(message).splitlines():
            self.respond_raw(line if line.startswith(_RAW_PREFIXES) else "// " + line)

    def respond_raw(self, line: str) -> None:
        for c in self._snapshot_connections():
            if c.gcode_template is not None:
                c.notify(c.gcode_template, {"response": line})

    # --- the G-code worker --------------------------------------------------------------------------

    def _worker(self) -> None:
        session = Session(self.host, _ScriptReplies(), "api")
        while True:
            item = None
            if self.job.active and self.state == "ready":
                try:
                    item = self._work.get_nowait()
                except queue.Empty:
                    self._print_step(session)
                    continue
            else:
                try:
                    item = self._work.get(timeout=SUBSCRIPTION_REFRESH_S)
                except queue.Empty:
                    continue
            if item is None:
                return
            conn, req_id, method, params = item
            try:
                with self.gcode_lock:
                    result, error = self._run_request(session, method, params)
            except Exception as e:
                LOG.exception("api: %s", method)
                result, error = None, f"internal error: {type(e).__name__}: {e}"
            finally:
                with self._conn_lock:
                    self._pending -= 1
            if conn is not None:
                conn.reply(req_id, result, error)

    def _print_step(self, session: Session) -> None:
        replies = _ScriptReplies()
        session.replies = replies
        with self.gcode_lock:
            ok = session.guarded(self.job.step, "print")
            if not ok:
                self._after_failure(replies)
                if self.state == "ready":
                    self.job.fail(replies.error or "print failed")
                    self.respond_raw(f"!! {replies.error}")

    def _after_failure(self, replies: _ScriptReplies) -> None:
        """A stop or fault leaves the machine stopped: Klipper's shutdown state."""
        host = self.host
        if replies.halted or (host.bus is not None and host.bus.stopped):
            reason = replies.error or (str(host.bus.fault) if host.bus is not None else "stopped")
            self.job.shutdown(reason)
            if self.state != "shutdown":
                self._set_state("shutdown", f"{reason}\n{SHUTDOWN_HELP}")

    def _run_request(self, session: Session, method: str, params: dict):
        if method == "emergency_stop":
            session.replies = _ScriptReplies()
            session.stop(params["reason"])
            self.job.shutdown(params["reason"])
            return {}, None
        if method == "gcode/script":
            script = params.get("script")
            if not isinstance(script, str):
                return None, "Invalid argument: script must be a string"
            return self._run_script(session, script)
        if method in ("gcode/restart", "gcode/firmware_restart"):
            return self._run_script(session, "FIRMWARE_RESTART" if method.endswith("firmware_restart") else "RESTART")
        command = {"pause_resume/pause": "PAUSE", "pause_resume/resume": "RESUME",
                   "pause_resume/cancel": "CANCEL_PRINT"}[method]
        return self._run_script(session, command)

    def _run_script(self, session: Session, script: str):
        """Run a script's lines in order; the first error ends it. Returns (result, error)."""
        host = self.host
        for n, text in enumerate(script.split("\n"), start=1):
            word = command_word(text.strip()) if text.strip() else ""
            if not word:
                continue
            if word in RESTARTS:
                self._restart(word)
                return {}, None
            if self.state != "ready":
                # one line: Moonraker turns it into an HTTP reason, which cannot hold a newline
                return None, self._not_ready_error()
            if word == "M105":
                self.respond_raw("ok " + host.heaters.report())  # Klipper acks M105 with the temperatures
                continue
            replies = _ScriptReplies()
            session.replies = replies
            if word == "SDCARD_PRINT_FILE":
                # Moonraker escapes a quote in the name as \" : the argument is read shell-style, not as words
                rest = text.strip().partition(" ")[2]
                line = GCodeLine(n, 0, "SDCARD_PRINT_FILE", {}, rest)
                ok = session.guarded(lambda line=line: host.execute(line), text)
            else:
                ok = session.guarded(lambda text=text, n=n: self._run_line(text, n), text)
            if replies.unknown is not None:
                self.respond_raw(f'// Unknown command:"{replies.unknown}"')  # Klipper: info, and success
                continue
            if not ok:
                self._after_failure(replies)
                self.respond_raw(f"!! {replies.error}")
                return None, replies.error
            if host.bus is not None and host.bus.stopped:  # ESTOP: the stop was the command
                self._after_failure(replies)
        return {}, None

    def _not_ready_error(self) -> str:
        first = self.state_message.splitlines()[0] if self.state_message else self.state
        if self.state == "shutdown":
            return f"Printer is shutdown: {first}; FIRMWARE_RESTART restarts the drives"
        return f"Printer is not ready ({self.state}): {first}"

    def _run_line(self, text: str, n: int) -> None:
        line = parse_line(text, n, 0, None)
        if line is None:
            return
        self.host.execute(line)
        if not self.job.active:
            # a client's command runs to its end before the reply (the console does too); during a print its
            # moves join the file's in the look-ahead
            self.host.flush()

    def _restart(self, word: str) -> None:
        """RESTART / FIRMWARE_RESTART: drop every connection (Moonraker reconnects), restart the drives
        after a stop (ENABLE), forget the print, then `ready` (or `error` with the reason)."""
        host = self.host
        self._set_state("startup", f"cdpr-printer is restarting ({word})")
        self.drop_connections()
        if self.job._file is not None:
            self.job.shutdown(f"{word} during the print")
        self.job.reset_file()
        host.heaters.all_off()
        try:
            if host.bus is None or host.bus.stopped or not host.enabled:
                host_commands.enable(host)
            else:
                host.flush()
                host.reset_motion()
        except CdprError as e:
            if host.bus is None or host.bus.stopped:
                self._set_state("error", f"{word}: the drives did not restart: {e}")
                return
            LOG.warning("api: %s: motion stays refused: %s", word, e)  # ready, the state message says why
        self._set_ready()

    # --- subscriptions ------------------------------------------------------------------------------

    def _status_loop(self) -> None:
        while not self._closing.wait(SUBSCRIPTION_REFRESH_S):
            conns = [c for c in self._snapshot_connections() if c.subscription and c.status_template is not None]
            if not conns:
                continue
            cache: dict[str, dict] = {}
            now = time.monotonic()
            for c in conns:
                try:
                    diff = self._changes(c, cache)
                except Exception:  # a bug in one object must not stop the updates
                    LOG.exception("api: status update")
                    continue
                if diff:
                    c.notify(c.status_template, {"eventtime": now, "status": diff})

    def _changes(self, conn: Connection, cache: dict) -> dict:
        diff = {}
        for name, fields in list(conn.subscription.items()):
            if name not in cache:
                cache[name] = jsonable(self.objects.status(name))
            full = cache[name]
            wanted = full.keys() if fields is None else fields
            last = conn.last_sent.setdefault(name, {})
            changed = {f: full.get(f) for f in wanted if f not in last or last[f] != full.get(f)}
            if changed:
                last.update(changed)
                diff[name] = changed
        return diff


def add_api_args(p) -> None:
    """The options of `serve` for the API socket."""
    p.add_argument("--api-socket", type=Path, default=None, metavar="PATH",
                   help="also serve the Klippy API on this Unix socket, for Moonraker (Mainsail, Fluidd); "
                        "e.g. ~/printer_data/comms/klippy.sock")
    p.add_argument("--gcode-dir", type=Path, default=None, metavar="DIR",
                   help="where SDCARD_PRINT_FILE finds print files (Moonraker's <data>/gcodes; "
                        "default: machine.cfg gcode_dir)")


def gcode_dir_of(args, machine) -> Path | None:
    """--gcode-dir, else machine.cfg's gcode_dir (relative to the machine.cfg's directory)."""
    if args.gcode_dir is not None:
        return Path(args.gcode_dir).expanduser()
    if machine.gcode_dir is None:
        return None
    d = Path(machine.gcode_dir).expanduser()
    return d if d.is_absolute() else Path(args.config).resolve().parent / d
