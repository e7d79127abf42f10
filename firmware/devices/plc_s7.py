"""Siemens S7-1200 over S7 (ISO-on-TCP, port 102) with python-snap7.

Per tick: ``write(now)`` writes the whole COMMAND DB (one db_write), ``read(now)``
reads the whole STATUS DB (one db_read). Each is one request/response with the
socket timeout set to ``timeout_s`` (snap7's Parameter timeouts are not used by
the pure-Python client: the effective timeout is ``client.connection.timeout`` plus
the socket's own timeout, both set here).

On any error or timeout the link is dropped at once (Health.LOST, ``errors`` +1):
after a timeout snap7 keeps ``client.connected`` True while every call fails, so
the adapter never reuses a client that failed. Reconnection (``disconnect()`` of the
old client + ``connect()`` of a new one) runs in the connector thread of
:class:`~tmrctl.firmware.devices.plc_blocks.PlcAdapterBase`; snap7's connect has
a fixed internal 5 s timeout, which then only delays the reconnect, never the loop.
"""

from __future__ import annotations

from typing import Any

import snap7

from tmrctl.firmware.devices.base import DeviceError, register
from tmrctl.firmware.devices.plc_blocks import (
    COMMAND_SIZE,
    DB_COMMAND_DEFAULT,
    DB_STATUS_DEFAULT,
    STATUS_SIZE,
    PlcAdapterBase,
    check_host_port,
)


def _check_int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise DeviceError(f"{name}={value!r}: must be an int in {lo}..{hi}")
    return value


@register("plc", "s7")
class S7Plc(PlcAdapterBase):
    """The PLC over S7 (python-snap7 client).

    Args:
        host: PLC address.
        port: ISO-on-TCP port (102 on a real CPU).
        rack, slot: CPU position (S7-1200: 0, 1).
        db_command, db_status: DB numbers of the COMMAND and STATUS blocks.
        timeout_s: I/O timeout of one request (a few ms).
        backoff_initial_s, backoff_max_s: reconnect backoff.
        connect_timeout_s: kept for symmetry with Modbus; snap7's connect uses its
            own fixed 5 s in the connector thread.
        plc_stale_s: PLC life counter must move within this (else DEGRADED).
        max_seq_lag: allowed lag of the PLC's seq echo, in writes (else DEGRADED).
    """

    name = "plc_s7"
    protocol = "s7"

    def __init__(self, host: str, port: int = 102, rack: int = 0, slot: int = 1,
                 db_command: int = DB_COMMAND_DEFAULT, db_status: int = DB_STATUS_DEFAULT,
                 timeout_s: float = 0.004, backoff_initial_s: float = 0.05,
                 backoff_max_s: float = 2.0, connect_timeout_s: float = 1.0,
                 plc_stale_s: float = 0.05, max_seq_lag: int = 10) -> None:
        super().__init__(timeout_s=timeout_s, backoff_initial_s=backoff_initial_s,
                         backoff_max_s=backoff_max_s, connect_timeout_s=connect_timeout_s,
                         plc_stale_s=plc_stale_s, max_seq_lag=max_seq_lag)
        check_host_port(host, port)
        self.host = host
        self.port = port
        self.rack = _check_int("rack", rack, 0, 7)
        self.slot = _check_int("slot", slot, 0, 31)
        self.db_command = _check_int("db_command", db_command, 1, 65535)
        self.db_status = _check_int("db_status", db_status, 1, 65535)
        if db_command == db_status:
            raise DeviceError(f"db_command and db_status are both DB{db_command}")

    def _describe(self) -> str:
        return f"s7://{self.host}:{self.port}"

    # ----------------------------------------------------------------- connector thread
    def _open(self) -> Any:
        client = snap7.Client()
        try:
            client.connect(self.host, self.rack, self.slot, self.port)
            conn = client.connection
            if conn is None or conn.socket is None:
                raise ConnectionError("snap7 connected without a socket")
            # check both DBs exist with the right size before the loop uses the link
            conn.timeout = self.connect_timeout_s
            conn.socket.settimeout(self.connect_timeout_s)
            data = client.db_read(self.db_status, 0, STATUS_SIZE)
            if len(data) != STATUS_SIZE:
                raise DeviceError(f"DB{self.db_status}: read {len(data)} bytes, want "
                                  f"{STATUS_SIZE}")
            client.db_read(self.db_command, 0, COMMAND_SIZE)
            conn.timeout = self.timeout_s
            conn.socket.settimeout(self.timeout_s)
        except BaseException:
            self._close(client)
            raise
        return client

    def _close(self, client: Any) -> None:
        try:
            conn = client.connection
            if conn is not None and conn.socket is not None:
                conn.socket.settimeout(0.05)
            client.disconnect()
        except Exception:  # noqa: BLE001, S110 - closing a dead client
            pass

    # ----------------------------------------------------------------- loop thread
    def _send_command(self, client: Any, buf: bytearray) -> None:
        client.db_write(self.db_command, 0, buf)

    def _fetch_status(self, client: Any) -> bytes | bytearray:
        return client.db_read(self.db_status, 0, STATUS_SIZE)
