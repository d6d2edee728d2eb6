"""SerialLink: a serial port to the flight controller that outlives its cable.

A USB flight controller that is unplugged, reset or browned out takes its device with it: every read and
write then fails (EIO; pyserial's "device reports readiness to read but returned no data"). Before, the first
failed read killed the reader thread with a traceback and every later write raised into the event loop,
one traceback a frame, while the vehicle, back a second later, was never heard again.

Here a failed read or write closes the port, `on_notice` says so once, and the reader thread opens the device
again every REOPEN_S until it is back (a USB device comes back under the same name once its old file is
closed; /dev/serial/by-id/... names it whatever the order). Meanwhile writes are dropped (`dropped_writes`).
To the flight it is a silence: its link timeout decides, as for a radio that fades, and a controller back
within it is flown on.

Threads: pyserial blocks, so reads run in a daemon thread; `on_bytes` and `on_notice` are called from it (the
relay hands them to its event loop). `write` and `close` are called from the loop.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from typing import Any

REOPEN_S = 0.2  # between two tries to open a device that went away
READ_BYTES = 4096


class SerialLink:
    def __init__(self, open_port: Callable[[], Any], on_bytes: Callable[[bytes], None],
                 on_notice: Callable[[str], None], errors: tuple[type[BaseException], ...] = (OSError,)):
        """`open_port()` opens the device (pyserial's Serial: read, write, close) or raises one of `errors`; the
        first open is the caller's (its error is the caller's to report), the later ones this link's."""
        self._open, self._on_bytes, self._on_notice, self._errors = open_port, on_bytes, on_notice, errors
        self._port: Any | None = open_port()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.dropped_writes = 0  # frames not sent: the device was away
        self.reopened = 0  # times the device came back
        self._thread = threading.Thread(target=self._read_loop, name="serial-reader", daemon=True)
        self._thread.start()

    @property
    def up(self) -> bool:
        return self._port is not None

    def write(self, data: bytes) -> None:
        port = self._port
        if port is None:
            self.dropped_writes += 1
            return
        try:
            port.write(data)
        except self._errors as err:
            self.dropped_writes += 1
            self._lost(port, err)

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()

    def _lost(self, port: Any, err: BaseException) -> None:
        """The device failed under `port`: close it (once, whichever thread saw it first) and say so."""
        with self._lock:
            if self._port is not port:
                return
            self._port = None
        with contextlib.suppress(Exception):
            port.close()
        if not self._stop.is_set():
            self._on_notice(f"serial link lost ({err}): opening it again every {REOPEN_S:g} s")

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            port = self._port
            if port is None:
                try:
                    port = self._open()
                except self._errors:
                    self._stop.wait(REOPEN_S)
                    continue
                with self._lock:
                    if self._stop.is_set():
                        port.close()
                        return
                    self._port = port
                self.reopened += 1
                self._on_notice(f"serial link back after {self.dropped_writes} dropped frame(s) so far")
                continue
            try:
                data = port.read(READ_BYTES)
            except (*self._errors, TypeError, AttributeError) as err:  # pyserial on a port closed under it
                if self._stop.is_set():
                    return
                self._lost(port, err)
                continue
            if data and not self._stop.is_set():
                self._on_bytes(data)
