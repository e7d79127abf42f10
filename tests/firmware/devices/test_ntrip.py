"""NTRIP: the service's own client against the bench caster and hostile casters."""

from __future__ import annotations

import os
import socket
import threading
import time
import tracemalloc

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyrtcm import calc_crc24q

from tmrctl.firmware.devices.gnss.ntrip import NtripClient, NtripError, NtripSettings, read_password
from tmrctl.hil.peers.gnss.ntrip_caster import BenchCaster
from tmrctl.hil.peers.gnss.rtcm_base import BaseStation


class Ticker:
    """Drives a BenchCaster's clock at `speed` x real time in a thread."""

    def __init__(self, caster: BenchCaster, speed: float = 10.0) -> None:
        self.caster, self.speed, self.stop = caster, speed, False
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self.stop:
            self.caster.tick((time.monotonic() - t0) * self.speed)
            time.sleep(0.01)

    def close(self) -> None:
        self.stop = True
        self.th.join(1)
        self.caster.close()


@pytest.fixture
def caster():
    c = BenchCaster(BaseStation(48.0, 11.0, 500.0), user="robot", password="s3cret!")
    tk = Ticker(c)
    yield c
    tk.close()


def _settings(c: BenchCaster, **kw) -> NtripSettings:
    base = dict(host="127.0.0.1", port=c.port, mountpoint="BENCH", user="robot",
                password="s3cret!", timeout=2.0)
    base.update(kw)
    return NtripSettings(**base)


@pytest.mark.parametrize("version", [1, 2])
def test_sourcetable_and_stream(caster, version):
    cl = NtripClient(_settings(caster, version=version, mountpoint=""))
    table = cl.sourcetable()
    assert any(ln.startswith("STR;BENCH;") for ln in table)
    cl = NtripClient(_settings(caster, version=version))
    got: list[bytes] = []
    cl.stream_once(got.extend, duration=0.8)
    kinds = {(f[3] << 4) | (f[4] >> 4) for f in got}
    assert {1005, 1077, 1097, 1127, 1230} <= kinds
    assert all(calc_crc24q(f) == 0 for f in got) and cl.framer.corrupt == 0


@pytest.mark.parametrize("case,want", [
    ("password", "credentials refused (401)"),
    ("mountpoint", "no such mountpoint"),
    ("mountpoint-v1", "no such mountpoint"),
    ("unreachable", "unreachable"),
])
def test_refusals_are_one_clear_line_without_credentials(caster, case, want):
    kw: dict = {}
    if case == "password":
        kw = {"password": "wrong-pass"}
    elif case == "mountpoint":
        kw = {"mountpoint": "NOPE"}
    elif case == "mountpoint-v1":
        kw = {"mountpoint": "NOPE", "version": 1}
    else:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            kw = {"port": s.getsockname()[1]}  # closed again: nobody listens there
    cl = NtripClient(_settings(caster, **kw))
    with pytest.raises(NtripError) as ei:
        cl.stream_once(lambda f: None, duration=1.0)
    msg = str(ei.value)
    assert want in msg and "\n" not in msg
    for secret in ("robot", "s3cret", "wrong-pass", "Basic"):
        assert secret not in msg


def test_retries_with_back_off(caster):
    events: list[tuple[float, dict]] = []
    cl = NtripClient(_settings(caster, password="bad", backoff_min=0.1, backoff_max=0.4),
                     report=lambda ev: events.append((time.monotonic(), ev)))
    th = threading.Thread(target=cl.run, args=(lambda f: None,), daemon=True)
    th.start()
    time.sleep(1.6)
    cl.stop()
    th.join(3)
    assert not th.is_alive()
    errs = [t for t, ev in events if ev["state"] == "error"]
    assert len(errs) >= 4
    gaps = [b - a for a, b in zip(errs, errs[1:], strict=False)]
    assert gaps[0] < gaps[2] and max(gaps) < 0.7  # doubling, capped at backoff_max
    assert all("credentials refused" in ev["msg"] and "retrying in" in ev["msg"]
               for _t, ev in events)


def test_corrupt_frames_are_counted_and_never_passed_on(caster):
    caster.garbage = True
    cl = NtripClient(_settings(caster))
    got: list[bytes] = []
    sent0 = caster.corrupted
    cl.stream_once(got.extend, duration=1.0)
    sent = caster.corrupted - sent0
    assert cl.framer.corrupt >= 4
    # every corrupt frame the caster sent while we listened was counted (the last epoch
    # may be in flight when we hang up, the first before we were connected)
    assert sent - 5 <= cl.framer.corrupt <= sent
    assert got and all(calc_crc24q(f) == 0 for f in got)
    assert {(f[3] << 4) | (f[4] >> 4) for f in got} == {1005}


# ------------------------------------------------------------------ hostile casters
class Hostile:
    """A caster as an attacker writes it: answers every request with `behaviour`."""

    def __init__(self, behaviour: str) -> None:
        self.behaviour = behaviour
        self.ls = socket.socket()
        self.ls.bind(("127.0.0.1", 0))
        self.ls.listen(4)
        self.port = self.ls.getsockname()[1]
        self.sent = 0
        self.stop = False
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        try:
            conn, _ = self.ls.accept()
        except OSError:
            return
        conn.recv(4096)
        try:
            if self.behaviour == "huge-table":
                conn.sendall(b"SOURCETABLE 200 OK\r\n\r\n")
                row = b"STR;" + b"X" * 200 + b"\r\n"
                block = row * 500
                while not self.stop and self.sent < 100 * 2**20:
                    conn.sendall(block)
                    self.sent += len(block)
            elif self.behaviour == "endless-header":
                conn.sendall(b"HTTP/1.1 200 OK\r\n")
                while not self.stop and self.sent < 100 * 2**20:
                    conn.sendall(b"X-Pad: " + b"a" * 1000 + b"\r\n")
                    self.sent += 1009
            elif self.behaviour == "flood":  # a stream of junk as fast as loopback goes
                conn.sendall(b"ICY 200 OK\r\n\r\n")
                block = os.urandom(65536)
                while not self.stop and self.sent < 100 * 2**20:
                    conn.sendall(block)
                    self.sent += len(block)
            elif self.behaviour == "drip":
                for b in b"HTTP/1.1 200 OK\r\nContent-Type: gnss/data\r\n\r\n":
                    if self.stop:
                        break
                    conn.sendall(bytes([b]))
                    time.sleep(0.2)
        except OSError:
            pass
        finally:
            conn.close()

    def close(self) -> None:
        self.stop = True
        self.ls.close()


@pytest.mark.parametrize("behaviour,call,want", [
    ("huge-table", "sourcetable", "source table longer than"),
    ("endless-header", "stream", "response header longer than"),
    ("drip", "stream", "no complete response header within"),
])
def test_hostile_caster_is_cut_off_with_bounded_memory(behaviour, call, want):
    h = Hostile(behaviour)
    cl = NtripClient(NtripSettings("127.0.0.1", h.port, "" if call == "sourcetable"
                                   else "M", timeout=1.0))
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(NtripError, match=want):
            if call == "sourcetable":
                cl.sourcetable()
            else:
                cl.stream_once(lambda f: None, duration=5.0)
        elapsed = time.monotonic() - t0
        _cur, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        h.close()
    assert elapsed < 3.0
    assert peak < 8 * 2**20  # the 100 MB table was never held


def test_password_file_must_be_private(tmp_path):
    p = tmp_path / "pw"
    p.write_text("s3cret!\n")
    for mode in (0o600, 0o640):
        os.chmod(p, mode)
        assert read_password(str(p)) == "s3cret!"
    for mode in (0o644, 0o666, 0o604):
        os.chmod(p, mode)
        with pytest.raises(NtripError, match="too open") as ei:
            read_password(str(p))
        assert "s3cret" not in str(ei.value)


def test_config_check_refuses_a_loose_password_file(tmp_path):
    import subprocess
    import sys

    pw = tmp_path / "pw"
    pw.write_text("s3cret!\n")
    os.chmod(pw, 0o644)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[gnss.ntrip]\nenabled = true\nhost = "h"\nmountpoint = "M"\n'
                   f'password_file = "{pw}"\n')
    r = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "config", "check",
                        str(cfg)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "too open" in r.stderr and "s3cret" not in r.stderr


def test_chunked_transfer_is_undone_in_any_split():
    from tmrctl.firmware.devices.gnss.ntrip import _Dechunker

    body = bytes(range(256)) * 3
    wire = b"".join(b"%x\r\n" % len(c) + c + b"\r\n" for c in (body[:100], body[100:]))
    for step in (1, 7, 64, len(wire)):
        d = _Dechunker()
        out = b"".join(d.feed(wire[i:i + step]) for i in range(0, len(wire), step))
        assert out == body
    with pytest.raises(NtripError):
        _Dechunker().feed(b"zz\r\n")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from(["frame", "junk", "bad"]), max_size=12),
       st.integers(1, 400), st.binary(max_size=64))
def test_rtcm3_framer_finds_every_good_frame_in_any_chunking(kinds, step, junk):
    from tmrctl.firmware.devices.gnss.rtcm3 import Rtcm3Framer

    base = BaseStation(48.0, 11.0, 500.0)
    frames = base.epoch(1000)
    stream, want, bad = b"", [], 0
    for k, kind in enumerate(kinds):
        f = frames[k % len(frames)]
        if kind == "frame":
            stream += f
            want.append(f)
        elif kind == "bad":
            g = bytearray(f)
            g[-4] ^= 0x01
            stream += bytes(g)
            bad += 1
        else:
            stream += junk.replace(b"\xd3", b"")
    fr = Rtcm3Framer()
    got = []
    for i in range(0, len(stream), step):
        got += fr.feed(stream[i:i + step])
    assert got == want and fr.corrupt == bad


def test_position_is_uploaded_as_gga_for_vrs(caster):
    from tmrctl.firmware.devices.gnss.ntrip import gga_sentence

    gga = gga_sentence(48.0, 11.0, 500.0)
    assert gga.startswith(b"$GPGGA,") and gga.endswith(b"\r\n")
    cl = NtripClient(_settings(caster, gga_interval=0.2), gga=gga)
    cl.stream_once(lambda f: None, duration=1.5)
    time.sleep(0.2)
    assert 4 <= caster.gga_received <= 9
