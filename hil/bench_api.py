"""What the bench's callers need without starting one: its faults, its errors, and the
service settings that point a service at its endpoints (``tmrctl demo`` imports this
before the bench's emulators, which it never runs itself)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

FAULTS = ("gnss-silence", "gnss-garbage", "gnss-float", "gnss-single", "gnss-jump",
          "plc-kill", "plc-slow", "can-silence", "encoder-loss", "encoder-dup",
          "counter-wrap", "estop", "ntrip-down", "rtcm-garbage")
NTRIP_FAULTS = ("ntrip-down", "rtcm-garbage")  # need sim.gnss_corrections = "ntrip"
CAN_GROUP = "239.74.163.1"


class BenchError(ValueError):
    """The bench cannot start; the message names the problem."""


@dataclass
class Fault:
    """One injected fault: NAME@T[:DURATION] (seconds of bench time; DURATION default 1).

    While active: ``encoder-loss`` loses every other encoder cycle on the wire,
    ``encoder-dup`` sends each cycle twice, ``can-silence`` sends nothing, ``plc-slow``
    answers each S7 request 30 ms late, ``plc-kill`` kills the PLC (outputs off, listener
    and connections closed) and restarts it, in its power-up state, at the end.
    ``counter-wrap`` ignores T and DURATION: the card's counters start 2000 counts below
    the signed 32-bit wrap, which both tracks cross in the first metres of a run.
    ``ntrip-down`` stops the bench's NTRIP caster (listener and streams closed, connects
    refused) and restarts it at the end; ``rtcm-garbage`` makes it send every frame but
    1005 with a corrupted payload byte (bad CRC). Both need sim.gnss_corrections="ntrip".
    """

    name: str
    t: float
    duration: float

    @classmethod
    def parse(cls, text: str) -> Fault:
        name, _, when = text.partition("@")
        if name not in FAULTS:
            raise BenchError(f"--fault {text!r}: unknown fault {name!r}; known: "
                             + ", ".join(FAULTS))
        t_text, _, d_text = when.partition(":")
        try:
            t = float(t_text)
            d = float(d_text) if d_text else 1.0
        except ValueError:
            raise BenchError(f"--fault {text!r}: expected NAME@T[:DURATION] in seconds") from None
        if not (math.isfinite(t) and t >= 0 and math.isfinite(d) and d > 0):
            raise BenchError(f"--fault {text!r}: T must be >= 0 and DURATION > 0")
        return cls(name, t, d)

    def active(self, t: float) -> bool:
        return self.t <= t < self.t + self.duration


# faults that cannot act in lockstep, and why: such a run would test nothing
LOCKSTEP_INERT = {"plc-slow": "in lockstep the service's PLC timeout is raised to 0.5 s, "
                  "so a 30 ms late answer trips nothing; run it in real time"}


def check_faults(faults: list[Fault], lockstep: bool) -> None:
    """Refuse a fault that cannot act in the chosen mode (BenchError)."""
    for f in faults:
        if lockstep and f.name in LOCKSTEP_INERT:
            raise BenchError(f"--fault {f.name}: {LOCKSTEP_INERT[f.name]}")


def service_overrides(ep: dict[str, Any]) -> list[str]:
    """--set lines that point a service config at a bench's endpoints."""
    sets = [f'plc.interface="{ep["plc"]["interface"]}"', f'plc.host="{ep["plc"]["host"]}"',
            f'plc.port={ep["plc"]["port"]}', 'encoder.interface="udp_multicast"',
            f'encoder.channel="{ep["encoder"]["channel"]}"',
            f'encoder.port={ep["encoder"]["port"]}',
            f'gnss.port="{ep["gnss"]["port"]}"']
    if ep.get("ntrip"):
        n = ep["ntrip"]
        # reconnect quickly: the bench's caster comes back within the lap
        sets += ["gnss.ntrip.enabled=true", f'gnss.ntrip.host="{n["host"]}"',
                 f'gnss.ntrip.port={n["port"]}', f'gnss.ntrip.mountpoint="{n["mountpoint"]}"',
                 "gnss.ntrip.backoff_min=0.2", "gnss.ntrip.backoff_max=0.5",
                 "gnss.ntrip.timeout=2.0"]
    if ep.get("lockstep"):
        sets.append(f'service.lockstep_socket="{Path(ep["lockstep"]).with_name("svc.sock")}"')
    return sets
