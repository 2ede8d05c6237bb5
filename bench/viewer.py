"""A Foxglove viewer for the benches: a real WebSocket client (subprotocol ``foxglove.sdk.v1``) that
subscribes to every channel the live view advertises, as the Foxglove app does, and counts what
arrives. It runs on its own thread; ``websockets`` (a test dependency) must be installed."""
from __future__ import annotations

import json
import threading
import time
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # binary opcode of a message (then subscription id, log time, payload)


class Viewer:
    """Connects to ``ws://host:port``, subscribes to each channel once it is advertised, and counts
    the messages received until :meth:`close`."""

    def __init__(self, port: int, host: str = "127.0.0.1", open_timeout: float = 30.0) -> None:
        try:
            from websockets.sync.client import connect
        except ImportError as exc:  # a bench dependency, not the server's
            raise RuntimeError("the live-view bench needs the `websockets` package (pip install websockets)") from exc
        deadline = time.monotonic() + open_timeout
        while True:  # the server may still be starting its WebSocket server
            try:
                self._ws = connect(f"ws://{host}:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.messages = 0
        self.bytes = 0
        self.channels: dict[str, int] = {}  # topic -> channel id
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-viewer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        ws = self._ws
        next_sub = 1
        while not self._closing.is_set():
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # closed by close() or by the server
                return
            if isinstance(msg, bytes):
                if msg and msg[0] == MESSAGE_DATA:
                    self.messages += 1
                    self.bytes += len(msg)
                continue
            op = json.loads(msg)
            if op.get("op") != "advertise":
                continue
            subs = []
            for ch in op.get("channels", ()):
                if ch["topic"] not in self.channels:
                    self.channels[ch["topic"]] = ch["id"]
                    subs.append({"id": next_sub, "channelId": ch["id"]})
                    next_sub += 1
            if subs:
                ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def counts(self) -> dict[str, Any]:
        return {"messages": self.messages, "bytes": self.bytes, "channels": len(self.channels)}

    def close(self) -> None:
        self._closing.set()
        try:
            self._ws.close()
        finally:
            self._thread.join(5.0)

