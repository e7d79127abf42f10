"""Hardware components with a lifecycle, in the manner of ros2_control.

A component is configured (resources opened), activated (starts exchanging data),
then read() and write() are called once per control tick by the loop manager, and
finally deactivated and cleaned up. read()/write() must never block longer than the
component's configured I/O timeout and must never raise into the loop: a component
reports trouble through its ``health`` attribute and its counters instead.

Implementations are chosen by name from the config, as python-can chooses its
interfaces: ``create("plc", "s7", **params)``.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any


class DeviceError(RuntimeError):
    """A device could not be configured or is unusable; the message says why."""


class Health(enum.IntEnum):
    """What the loop knows about a component after its last read()/write()."""

    OK = 0
    DEGRADED = 1  # data usable but stale or of lower quality
    LOST = 2  # link down; the component is reconnecting on its own


class HardwareComponent(ABC):
    """One device behind the control loop (ros2_control's hardware interface)."""

    name: str = "component"

    def __init__(self) -> None:
        self.health = Health.LOST

    def configure(self) -> None:  # noqa: B027 - optional hook
        """Open resources (sockets, ports). May raise DeviceError."""

    def activate(self) -> None:  # noqa: B027 - optional hook
        """Start exchanging data."""

    def deactivate(self) -> None:  # noqa: B027 - optional hook
        """Stop exchanging data; leave the device safe."""

    def cleanup(self) -> None:  # noqa: B027 - optional hook
        """Release every resource. Safe to call more than once."""

    @abstractmethod
    def read(self, now: float) -> None:
        """Take the newest data from the device (non-blocking beyond its timeout)."""

    @abstractmethod
    def write(self, now: float) -> None:
        """Send the newest command to the device (non-blocking beyond its timeout)."""


_REGISTRY: dict[tuple[str, str], type] = {}

# Built-in implementations, imported on first use (as python-can loads its interfaces)
BUILTIN: dict[tuple[str, str], str] = {
    ("plc", "s7"): "tmrctl.firmware.devices.plc.s7",
    ("plc", "modbus"): "tmrctl.firmware.devices.plc.modbus",
    ("encoder", "can_card"): "tmrctl.firmware.devices.encoder.can_card",
    ("gnss", "nmea_serial"): "tmrctl.firmware.devices.gnss.receiver",
}


def register(kind: str, name: str) -> Callable[[type], type]:
    """Class decorator: make an implementation selectable as ``name`` for ``kind``."""

    def deco(cls: type) -> type:
        _REGISTRY[(kind, name)] = cls
        return cls

    return deco


def available(kind: str) -> list[str]:
    """Names registered (or built in) for a kind of device, sorted."""
    return sorted({n for k, n in _REGISTRY if k == kind} | {n for k, n in BUILTIN if k == kind})


def _lookup(kind: str, name: str) -> type:
    if (kind, name) not in _REGISTRY and (kind, name) in BUILTIN:
        importlib.import_module(BUILTIN[(kind, name)])
    try:
        return _REGISTRY[(kind, name)]
    except KeyError:
        raise DeviceError(
            f"unknown {kind} interface {name!r}; available: {', '.join(available(kind)) or 'none'}"
        ) from None


def create(kind: str, name: str, **params: Any) -> Any:
    """Instantiate the implementation registered as ``name`` for ``kind``."""
    return _lookup(kind, name)(**params)


def create_from_config(kind: str, name: str, section: Any, **shared: Any) -> Any:
    """The implementation ``name`` for ``kind`` built from its config section, as
    python-can's ``Bus(channel, interface, **kwargs)``: the section's keys go to the
    backend's ``from_config`` untouched as keyword arguments (with ``shared``, what the
    backend needs from elsewhere: the robot's encoder resolution, the loop's clock), so
    the loop never learns a backend's options. ``section`` is the section's config record
    (``cfg.plc``)."""
    params = {f.name: getattr(section, f.name) for f in dataclasses.fields(section)}
    return _lookup(kind, name).from_config(**params, **shared)  # type: ignore[attr-defined]
