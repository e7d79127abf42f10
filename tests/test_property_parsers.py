"""Property-based tests (issue 11): the control-socket request parser and PLC block
unpacking take any input without an unexpected exception, and keep their contracts.
Bounded in examples (a few seconds in all)."""

from __future__ import annotations

import json
import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from tmrctl.firmware.devices.plc.blocks import (
    COMMAND_SIZE,
    STATUS_SIZE,
    PlcCommand,
    PlcStatus,
    pack_command,
    pack_status,
    unpack_command_into,
    unpack_status_into,
)
from tmrctl.firmware.io.control_socket import COMMANDS, RequestError, encode_reply, parse_request

_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats()
    | st.text(max_size=30),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner,
                                                                 max_size=4),
    max_leaves=12)
_requests = st.dictionaries(
    st.sampled_from(["cmd", "id", "v", "trajectory", "x", "CMD"]),
    st.sampled_from([*COMMANDS, "figure8", "/a/b.csv", "rel/x.csv", "", 1, 1.0, True]) | _json,
    max_size=5)


def _check(line: bytes) -> None:
    try:
        cmd, args, _req_id = parse_request(line)
    except RequestError as exc:
        assert str(exc) and len(str(exc)) < 400  # one line naming the problem
        assert "\n" not in str(exc)
        return
    assert cmd in COMMANDS
    assert set(args) <= {"trajectory"} and (cmd == "start") == ("trajectory" in args)
    if cmd == "start":
        traj = args["trajectory"]
        assert isinstance(traj, str) and 0 < len(traj) <= 1024 and "\x00" not in traj
        assert "/" not in traj or traj.startswith("/")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_request_parser_takes_any_bytes(line):
    _check(line)


@settings(max_examples=120, deadline=None)
@given(_requests)
def test_request_parser_takes_any_json_object(req):
    line = json.dumps(req).encode()
    _check(line)
    if req.get("cmd") in COMMANDS and set(req) <= {"cmd", "id", "v"} and req["cmd"] != "start" \
            and req.get("v", 1) == 1 and not isinstance(req.get("v"), bool):
        assert parse_request(line)[0] == req["cmd"]  # a valid request is not refused


@settings(max_examples=80, deadline=None)
@given(_json)
def test_reply_encoding_is_one_json_line(value):
    line = encode_reply({"ok": True, "id": None, "value": value})
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    json.loads(line)  # non-finite floats became null: still strict JSON


_f32 = st.floats(width=32, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(st.binary(min_size=STATUS_SIZE, max_size=STATUS_SIZE),
       st.binary(min_size=COMMAND_SIZE, max_size=COMMAND_SIZE))
def test_any_block_unpacks_to_in_range_fields(status_raw, command_raw):
    s = unpack_status_into(status_raw, PlcStatus())
    for v in (s.plc_life, s.flags, s.fault_code):
        assert 0 <= v <= 0xFFFF
    assert 0 <= s.seq_echo <= 0xFFFFFFFF
    floats = (s.torque_l, s.torque_r, s.speed_l, s.speed_r, s.dc_bus_v, s.torque_limit)
    for v in floats:
        assert isinstance(v, float)
    again = pack_status(s)  # re-packs to the same block (the spare word is zeroed)
    # a NaN re-packs as the quiet NaN (a signalling one's bits are not kept), so only
    # blocks of finite floats compare byte for byte
    if all(math.isfinite(v) for v in floats):
        assert again[:6] + again[8:] == status_raw[:6] + status_raw[8:]
    c = unpack_command_into(command_raw, PlcCommand())
    assert 0 <= c.pc_life <= 0xFFFF and 0 <= c.seq <= 0xFFFFFFFF
    flags = struct.unpack_from(">H", command_raw)[0]
    assert c.enable == bool(flags & 1) and c.brake_release == bool(flags & 2)


@settings(max_examples=150, deadline=None)
@given(st.booleans(), st.booleans(), st.booleans(), _f32, _f32, st.integers(0, 2**40),
       st.integers(0, 2**40))
def test_command_round_trip(en, br, rf, tl, tr, life, seq):
    cmd = PlcCommand(enable=en, brake_release=br, reset_faults=rf, torque_l=tl,
                     torque_r=tr, pc_life=life, seq=seq)
    back = unpack_command_into(pack_command(cmd), PlcCommand())
    assert (back.enable, back.brake_release, back.reset_faults) == (en, br, rf)
    assert back.torque_l == tl and back.torque_r == tr
    assert back.pc_life == life & 0xFFFF and back.seq == seq & 0xFFFFFFFF


@settings(max_examples=100, deadline=None)
@given(st.floats(), st.floats())
def test_status_packs_any_float(a, b):
    """Out of REAL range becomes +-inf, NaN stays NaN: packing never raises."""
    s = unpack_status_into(pack_status(PlcStatus(torque_l=a, speed_r=b)), PlcStatus())
    for got, want in ((s.torque_l, a), (s.speed_r, b)):
        if math.isnan(want):
            assert math.isnan(got)
        elif abs(want) > 3.4028234663852886e38:
            assert got == math.copysign(math.inf, want)
        else:
            assert got == struct.unpack(">f", struct.pack(">f", want))[0]
