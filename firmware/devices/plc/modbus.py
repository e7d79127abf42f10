"""The PLC over Modbus TCP (pymodbus sync client), same contract as S7.

The COMMAND block is written as 8 holding registers at ``hr_command`` (FC16) and
the STATUS block read as 16 holding registers at ``hr_status`` (FC3); the register
bytes are the S7 block bytes (big-endian, big word order), see
:func:`~tmrctl.firmware.devices.plc.blocks.modbus_register_map`.

With ``fc23=True`` write() does one FC23 read/write transaction (write the command,
read the status back) and the following read() decodes that reply without another
request: one round trip per tick instead of two, but the status is the one the PLC
had *before* it scanned this command, i.e. one tick old. The S7-1200's MB_SERVER
does not list FC23, so the default is FC16 + FC3.

The client is made with ``retries=0`` and its timeout (pymodbus uses one value for
connect and receive) is set to ``connect_timeout_s`` for the connect in the
connector thread and then lowered to ``timeout_s`` for the per-tick requests. Any
error, timeout or Modbus exception response drops the link (Health.LOST) and the
connector thread reconnects with backoff; the loop never calls a client that has
failed (pymodbus would otherwise connect synchronously inside the call).
"""

from __future__ import annotations

from typing import Any

from pymodbus.client import ModbusTcpClient

from tmrctl.firmware.devices.base import DeviceError, register
from tmrctl.firmware.devices.plc.blocks import (
    COMMAND_REGS_STRUCT,
    HR_COMMAND_DEFAULT,
    HR_STATUS_DEFAULT,
    STATUS_REGISTERS,
    STATUS_REGS_STRUCT,
    STATUS_SIZE,
    PlcAdapterBase,
    check_host_port,
    check_register_bases,
)


class ModbusReplyError(DeviceError):
    """The device answered with a Modbus exception or a malformed reply."""


@register("plc", "modbus")
class ModbusPlc(PlcAdapterBase):
    """The PLC over Modbus TCP.

    Args:
        host, port: the Modbus server (502 on a real CPU).
        device_id: Modbus unit id.
        hr_command, hr_status: 0-based holding register addresses of the blocks.
        fc23: use one FC23 read/write per tick (see module doc).
        timeout_s, backoff_initial_s, backoff_max_s, connect_timeout_s,
        plc_stale_s, max_seq_lag: as for S7Plc.
    """

    name = "plc_modbus"
    protocol = "modbus"

    @classmethod
    def from_config(cls, *, host: str, port: int, unit: int, timeout: float,
                    one_exchange: bool, **_other: Any) -> ModbusPlc:
        """From the ``[plc]`` section as keyword arguments (the other backends' and the
        loop's keys are not this adapter's)."""
        return cls(host=host, port=port, device_id=unit, timeout_s=timeout, fc23=one_exchange)

    def __init__(self, host: str, port: int = 502, device_id: int = 1,
                 hr_command: int = HR_COMMAND_DEFAULT, hr_status: int = HR_STATUS_DEFAULT,
                 fc23: bool = False, timeout_s: float = 0.004,
                 backoff_initial_s: float = 0.05, backoff_max_s: float = 2.0,
                 connect_timeout_s: float = 1.0, plc_stale_s: float = 0.05,
                 max_seq_lag: int = 10) -> None:
        super().__init__(timeout_s=timeout_s, backoff_initial_s=backoff_initial_s,
                         backoff_max_s=backoff_max_s, connect_timeout_s=connect_timeout_s,
                         plc_stale_s=plc_stale_s, max_seq_lag=max_seq_lag)
        check_host_port(host, port)
        if isinstance(device_id, bool) or not isinstance(device_id, int) or not (
                0 <= device_id <= 255):
            raise DeviceError(f"device_id={device_id!r}: must be an int in 0..255")
        check_register_bases(hr_command, hr_status)
        if not isinstance(fc23, bool):
            raise DeviceError(f"fc23={fc23!r}: must be a bool")
        self.host = host
        self.port = port
        self.device_id = device_id
        self.hr_command = hr_command
        self.hr_status = hr_status
        self.fc23 = fc23
        self._status_raw = bytearray(STATUS_SIZE)

    def _describe(self) -> str:
        return f"modbus://{self.host}:{self.port}"

    # ----------------------------------------------------------------- connector thread
    def _open(self) -> Any:
        client = ModbusTcpClient(self.host, port=self.port, timeout=self.connect_timeout_s,
                                 retries=0)
        try:
            if not client.connect():
                raise ConnectionError(f"cannot connect to {self._describe()}")
            rr = client.read_holding_registers(self.hr_status, count=STATUS_REGISTERS,
                                               device_id=self.device_id)
            self._check(rr, STATUS_REGISTERS)
            client.comm_params.timeout_connect = self.timeout_s
        except BaseException:
            client.close()
            raise
        return client

    def _close(self, client: Any) -> None:
        try:
            client.close()
        except Exception:  # noqa: BLE001, S110 - closing a dead client
            pass

    # ----------------------------------------------------------------- loop thread
    @staticmethod
    def _check(rr: Any, n: int | None) -> None:
        if rr is None or rr.isError():
            raise ModbusReplyError(f"Modbus error reply: {rr}")
        if n is not None and len(rr.registers) != n:
            raise ModbusReplyError(f"{len(rr.registers)} registers in reply, want {n}")

    def _send_command(self, client: Any, buf: bytearray) -> bytearray | None:
        regs = COMMAND_REGS_STRUCT.unpack(buf)
        if self.fc23:
            rr = client.readwrite_registers(
                read_address=self.hr_status, read_count=STATUS_REGISTERS,
                write_address=self.hr_command, values=regs, device_id=self.device_id)
            self._check(rr, STATUS_REGISTERS)
            STATUS_REGS_STRUCT.pack_into(self._status_raw, 0, *rr.registers)
            return self._status_raw
        rr = client.write_registers(self.hr_command, regs, device_id=self.device_id)
        self._check(rr, None)
        return None

    def _fetch_status(self, client: Any) -> bytes | bytearray:
        rr = client.read_holding_registers(self.hr_status, count=STATUS_REGISTERS,
                                           device_id=self.device_id)
        self._check(rr, STATUS_REGISTERS)
        STATUS_REGS_STRUCT.pack_into(self._status_raw, 0, *rr.registers)
        return self._status_raw
