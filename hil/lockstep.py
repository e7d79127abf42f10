"""The bench's side of the lockstep with the service (wire format and the service's
clock: :mod:`tmrctl.firmware.runtime.lockstep`)."""

from __future__ import annotations

import os
import socket
import time

from tmrctl.firmware.runtime.lockstep import (
    T_ACK,
    LockstepError,
    pack_stop,
    pack_tick,
    parse,
    remove_stale_socket,
)


class BenchLockstep:
    """The bench's side: send TICK k and wait for ACK k."""

    def __init__(self, service_path: str, own_path: str, timeout_s: float = 10.0) -> None:
        remove_stale_socket(own_path, "bench lockstep socket")
        self.own_path = own_path
        self.service_path = service_path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(own_path)
        self.sock.settimeout(timeout_s)

    def wait_for_service(self, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if os.path.exists(self.service_path):
                return True
            time.sleep(0.02)
        return False

    def step(self, k: int, t: float, enc_samples: int, gnss_epochs: int) -> bool:
        """Run tick k on the service; False when it did not answer in time."""
        try:
            self.sock.sendto(pack_tick(k, t, enc_samples, gnss_epochs), self.service_path)
        except OSError:
            return False
        while True:
            try:
                data = self.sock.recv(64)
            except (TimeoutError, OSError):
                return False
            try:
                kind, f = parse(data)
            except LockstepError:
                continue
            if kind == T_ACK and f[0] == k:
                return True

    def stop(self) -> None:
        try:
            self.sock.sendto(pack_stop(), self.service_path)
        except OSError:
            pass

    def close(self) -> None:
        self.sock.close()
        try:
            os.unlink(self.own_path)
        except OSError:
            pass
