"""A websocket client for the Moonraker tests, run by the Python of Moonraker's own venv (its tornado).

    python moonraker_ws.py ws://127.0.0.1:PORT/websocket
stdin: one JSON-RPC request per line, sent as it is; stdout: every message received, one JSON per line,
then `{"closed": true}` when the server closes the socket.
"""

import json
import sys

from tornado import ioloop, iostream
from tornado.websocket import websocket_connect


async def main(url: str) -> None:
    ws = await websocket_connect(url)
    loop = ioloop.IOLoop.current()
    stdin = iostream.PipeIOStream(sys.stdin.fileno())

    async def pump_stdin():
        while True:
            try:
                line = await stdin.read_until(b"\n")
            except iostream.StreamClosedError:
                return
            if line.strip():
                await ws.write_message(line.decode().strip())

    loop.spawn_callback(pump_stdin)
    print(json.dumps({"connected": True}), flush=True)
    while True:
        msg = await ws.read_message()
        if msg is None:
            print(json.dumps({"closed": True}), flush=True)
            return
        print(msg if isinstance(msg, str) else msg.decode(), flush=True)


if __name__ == "__main__":
    ioloop.IOLoop.current().run_sync(lambda: main(sys.argv[1]))
