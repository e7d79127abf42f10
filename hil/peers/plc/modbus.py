"""A Modbus TCP PLC emulator: a real pymodbus server running :class:`PlcProgram`.

pymodbus 3.16's simulator datastore (SimDevice/SimData) is served by
ModbusTcpServer inside an asyncio loop that runs in a background thread. The PLC
cycle is a task in that same loop, so register accesses of the cycle and of the
clients' requests never interleave: each cycle reads the COMMAND registers
(``async_getValues``), scans, and writes the STATUS registers (``async_setValues``).
The cycle period has the loop's timer resolution (about 1 ms).

Fault hooks as for S7Peer: ``slow_s`` (every client request is answered ``slow_s``
late, via the SimDevice action callback), ``estop`` and ``frozen``. To emulate a
PLC restart run it as a process (``python -m tmrctl.hil.peers.plc.modbus --port 0
--portfile F``) and kill it; in-process ``stop()`` also closes open connections.
"""

from __future__ import annotations

import asyncio
import threading
import time
from types import TracebackType

from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from tmrctl.firmware.devices.plc.blocks import (
    COMMAND_REGISTERS,
    COMMAND_REGS_STRUCT,
    HR_COMMAND_DEFAULT,
    HR_STATUS_DEFAULT,
    STATUS_REGISTERS,
    STATUS_REGS_STRUCT,
    check_register_bases,
)
from tmrctl.hil.peers.plc.program import PlcProgram
from tmrctl.hil.peers.plc.s7 import (
    DriveModel,
    PeerHooks,
    PlcCycle,
    ideal_drive,
    run_peer_process,
)

FC_READ_HOLDING = 3
FC_WRITE_MULTIPLE = 16


class ModbusPeer(PeerHooks):
    """A PLC on 127.0.0.1 speaking Modbus TCP, running ``program`` every ``cycle_s``.

    Args:
        program: the PLC program (a default PlcProgram() if None).
        host, port: where to listen (port 0: ephemeral; read ``.port`` after start()).
        device_id: Modbus unit id served.
        hr_command, hr_status: 0-based holding register addresses of the blocks.
        cycle_s: scan period (s).
        drive: drive model called before each scan (default: ideal_drive).
    """

    def __init__(self, program: PlcProgram | None = None, host: str = "127.0.0.1",
                 port: int = 0, device_id: int = 1, hr_command: int = HR_COMMAND_DEFAULT,
                 hr_status: int = HR_STATUS_DEFAULT, cycle_s: float = 0.001,
                 drive: DriveModel | None = ideal_drive) -> None:
        check_register_bases(hr_command, hr_status)
        self.program = program if program is not None else PlcProgram()
        self.host = host
        self.port = port
        self.device_id = device_id
        self.hr_command = hr_command
        self.hr_status = hr_status
        self.cycle_s = cycle_s
        self.slow_s = 0.0
        self.requests = 0
        self._cmd_in = bytearray(COMMAND_REGISTERS * 2)
        self._st_out = bytearray(STATUS_REGISTERS * 2)
        self._cycle = PlcCycle(self.program, cycle_s, drive, self._io_in, self._io_out,
                               "modbuspeer-cycle")  # its thread is not used here
        self._internal = False
        self._running = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: ModbusTcpServer | None = None
        self._task: asyncio.Task | None = None

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> ModbusPeer:
        """Start the loop thread, the server and the cycle; ``.port`` is then real."""
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever,
                                        name="modbuspeer-loop", daemon=True)
        self._thread.start()
        try:
            asyncio.run_coroutine_threadsafe(self._astart(), self._loop).result(timeout=5.0)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the cycle and the server (closing its connections) and the loop."""
        loop = self._loop
        if loop is None:
            return
        if loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(self._astop(), loop).result(timeout=5.0)
            except Exception:  # noqa: BLE001, S110 - best effort at shutdown
                pass
            loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        loop.close()
        self._loop = None
        self._thread = None

    def scan(self, t: float) -> None:
        """One PLC scan at time t, run in the server's loop (its datastore lives there)."""
        if self._loop is None:
            return
        asyncio.run_coroutine_threadsafe(self._scan(t), self._loop).result(timeout=5.0)

    def __enter__(self) -> ModbusPeer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # ----------------------------------------------------------------- loop side
    async def _astart(self) -> None:
        end = max(self.hr_command + COMMAND_REGISTERS, self.hr_status + STATUS_REGISTERS)
        device = SimDevice(
            id=self.device_id,
            simdata=[SimData(address=0, count=end, values=0, datatype=DataType.REGISTERS)],
            action=self._action,
        )
        srv = ModbusTcpServer(device, address=(self.host, self.port))
        await srv.serve_forever(background=True)
        sockets = getattr(srv.transport, "sockets", None)
        if not sockets:
            await srv.shutdown()
            raise RuntimeError(f"Modbus server could not listen on {self.host}:{self.port}")
        self.port = sockets[0].getsockname()[1]
        self._server = srv
        self._running = True
        await self._scan(time.monotonic())  # a valid STATUS before the first client
        self._task = asyncio.get_running_loop().create_task(self._run_cycle())

    async def _astop(self) -> None:
        self._running = False
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    async def _action(self, function_code: int, start_address: int, address: int,
                      count: int, registers: list[int], set_values: object) -> None:
        """SimDevice hook on every access: delay client requests by ``slow_s``."""
        if self._internal:
            return None
        self.requests += 1
        if self.slow_s > 0:
            await asyncio.sleep(self.slow_s)
        return None

    async def _scan(self, t: float) -> None:
        srv = self._server
        if srv is None:
            return
        self._internal = True
        try:
            regs = await srv.async_getValues(self.device_id, FC_READ_HOLDING,
                                             self.hr_command, COMMAND_REGISTERS)
        finally:
            self._internal = False
        COMMAND_REGS_STRUCT.pack_into(self._cmd_in, 0, *regs)
        self._cycle.scan_once(t)
        values = list(STATUS_REGS_STRUCT.unpack(self._st_out))
        self._internal = True
        try:
            await srv.async_setValues(self.device_id, FC_WRITE_MULTIPLE, self.hr_status,
                                      values)
        finally:
            self._internal = False

    async def _run_cycle(self) -> None:
        next_t = time.monotonic()
        while self._running:
            if self._cycle.frozen:  # look again in 20 ms: no 1 kHz polling while frozen
                await asyncio.sleep(0.02)
                next_t = time.monotonic()
                continue
            await self._scan(time.monotonic())
            next_t += self.cycle_s
            delay = next_t - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                self._cycle.overruns += 1
                next_t = time.monotonic()
                await asyncio.sleep(0)

    def _io_in(self, buf: bytearray) -> None:
        buf[:] = self._cmd_in

    def _io_out(self, buf: bytearray) -> None:
        self._st_out[:] = buf


def main(argv: list[str] | None = None) -> None:
    """``python -m tmrctl.hil.peers.plc.modbus --port 0 --portfile F``."""
    run_peer_process(ModbusPeer, "Modbus TCP PLC emulator running the tmrctl PLC program",
                     argv)


if __name__ == "__main__":
    main()
