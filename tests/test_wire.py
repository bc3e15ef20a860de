"""The wire contract: keys, message round trips, strict decoders, zenoh configuration."""
from __future__ import annotations

import json
import math
import random
import re
import socket
import threading

import msgpack
import numpy as np
import pytest
import zenoh

from ffva_service import wire
from ffva_service.rig import FAULT_COMMAND_TIMEOUT, FAULT_LVDT_OFFSET, Horizon, PlantSample
from ffva_service.transients import REQUEST_FIELDS
from ffva_service.wire import WireError

pytestmark = pytest.mark.timeout(60)

SAMPLE = PlantSample(seq=1234, time_s=0.1234, crank_deg=443.2, encoder_count=-17,
                     lvdt_mm=(0.00244140625, 3.5, -1.0, 9.999), supply_bar=206.8,
                     fault_flags=FAULT_COMMAND_TIMEOUT | FAULT_LVDT_OFFSET)


def packb(message) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def sample_map(**changes) -> dict:
    m = msgpack.unpackb(wire.encode_sample(SAMPLE))
    m.update(changes)
    return m


def command_map(**changes) -> dict:
    m = {"v": 1, "seq": 5, "servo_v": [0.0, 1.0, -2.5, 10.0]}
    m.update(changes)
    return m


def a_status() -> dict:
    values = {"str": "x", "bool": True, "number": 1.5, "count": 3, "str_list": ["a"], "map": {"k": 1}}
    return {name: values[kind] for name, kind in wire.PLANT_STATUS_FIELDS.items()}


# ------------------------------------------------------------------------------------ keys
def test_keys_are_rooted_at_the_rig():
    keys = wire.Keys("cell-3_b")
    assert keys.sample == "ffva/cell-3_b/plant/sample"
    assert keys.command == "ffva/cell-3_b/plant/command"
    assert keys.plant_status == "ffva/cell-3_b/plant/status"
    assert keys.plant_control == "ffva/cell-3_b/plant/control"
    assert wire.Keys().rig == wire.DEFAULT_RIG == "rig0"


@pytest.mark.parametrize("rig", ["", "a/b", "a b", "*", "**", "rig$", "ü", "a\n", 7, None])
def test_keys_reject_bad_rig_names(rig):
    with pytest.raises(ValueError, match=r"rig name must match \[A-Za-z0-9_-\]\+"):
        wire.Keys(rig)


# ------------------------------------------------------------------------------------ round trips
def test_sample_round_trip_is_exact():
    decoded = wire.decode_sample(wire.encode_sample(SAMPLE))
    assert decoded == SAMPLE
    assert [x.hex() for x in decoded.lvdt_mm] == [x.hex() for x in SAMPLE.lvdt_mm]
    assert msgpack.unpackb(wire.encode_sample(SAMPLE)).keys() == {
        "v", "seq", "t", "crank_deg", "enc", "lvdt_mm", "supply_bar", "faults"}


def test_sample_with_numpy_values_encodes_like_plain_floats():
    numpy_sample = PlantSample(SAMPLE.seq, np.float64(SAMPLE.time_s), np.float64(SAMPLE.crank_deg),
                               np.int64(SAMPLE.encoder_count), tuple(np.array(SAMPLE.lvdt_mm)),
                               np.float64(SAMPLE.supply_bar), np.int64(SAMPLE.fault_flags))
    assert wire.encode_sample(numpy_sample) == wire.encode_sample(SAMPLE)


def test_command_round_trip():
    payload = wire.encode_command(42, np.array([0.1, -0.2, 3.0, -10.0]))
    assert wire.decode_command(payload) == (42, (0.1, -0.2, 3.0, -10.0))
    assert msgpack.unpackb(payload) == {"v": 1, "seq": 42, "servo_v": [0.1, -0.2, 3.0, -10.0]}
    with pytest.raises(ValueError):
        wire.encode_command(1, [0.0, 0.0, 0.0])


def test_command_horizon_round_trip_is_float32_exact():
    setpoints = np.array([[0.1, -0.2, 3.0, -10.0], [1.0 / 3.0, 2.0, 9.5, -9.5], [0.0, 0.0, 0.0, 1e-7]])
    payload = wire.encode_command(42, (0.5, 0.25, -1.0, 2.0), Horizon(setpoints, (1.0, 1.0, 0.5, 0.0), 10.0))
    seq, servo_v, decoded = wire.decode_command_horizon(payload)
    assert (seq, servo_v) == (42, (0.5, 0.25, -1.0, 2.0))
    assert decoded.setpoints.shape == (3, 4) and decoded.setpoints.dtype == np.dtype("<f4")
    assert np.array_equal(decoded.setpoints, setpoints.astype(np.float32))
    assert (decoded.gain_v_per_mm, decoded.limit_v) == ((1.0, 1.0, 0.5, 0.0), 10.0)
    assert wire.decode_command(payload) == (42, (0.5, 0.25, -1.0, 2.0))  # a horizon is checked, not returned
    # the setpoints' key (8 bytes) and bin header (2), the gains' (13 + 1 + 4 x 9) and the limit's (16 + 9)
    assert len(payload) - len(wire.encode_command(42, (0.5, 0.25, -1.0, 2.0))) == 3 * 16 + 10 + 50 + 25
    # a single command (no horizon) stays the message of schema 1 it always was
    assert wire.decode_command_horizon(wire.encode_command(7, (0.0, 1.0, 2.0, 3.0))) == (7, (0.0, 1.0, 2.0, 3.0), None)


def test_command_horizon_encoder_bounds_its_length():
    def volts(n):
        return Horizon(np.zeros((n, 4)), (0.0,) * 4, 10.0)

    with pytest.raises(ValueError, match=f"^horizon: 1..{wire.MAX_HORIZON_TICKS} ticks, got 0$"):
        wire.encode_command(1, (0.0,) * 4, volts(0))
    with pytest.raises(ValueError, match=f"got {wire.MAX_HORIZON_TICKS + 1}$"):
        wire.encode_command(1, (0.0,) * 4, volts(wire.MAX_HORIZON_TICKS + 1))
    longest = wire.encode_command(1, (0.0,) * 4, volts(wire.MAX_HORIZON_TICKS))
    assert len(longest) < wire.MAX_MESSAGE_BYTES  # the low-latency transport carries it


@pytest.mark.parametrize("horizon, message", [
    (b"", "command: horizon must be 1..2000 ticks of 4 float32 values"),
    (b"\x00" * 15, "command: horizon must be 1..2000 ticks of 4 float32 values"),
    (b"\x00" * 16 * 2001, "command: horizon must be 1..2000 ticks of 4 float32 values"),
    ([0.0, 0.0, 0.0, 0.0], "command: horizon must be 1..2000 ticks of 4 float32 values"),
    ("0000000000000000", "command: horizon must be 1..2000 ticks of 4 float32 values"),
    (np.array([[0.0, np.nan, 0.0, 0.0]], "<f4").tobytes(), "command: horizon values must be finite"),
    (np.array([[0.0, 0.0, 0.0, 0.0], [np.inf, 0.0, 0.0, 0.0]], "<f4").tobytes(), "command: horizon values must be finite"),
])
def test_command_decoder_rejects_a_bad_horizon(horizon, message):
    payload = packb({**command_map(), "horizon": horizon, "horizon_gain": [1.0] * 4, "horizon_limit_v": 10.0})
    with pytest.raises(WireError, match=f"^{re.escape(message)}$"):
        wire.decode_command_horizon(payload)
    with pytest.raises(WireError, match=f"^{re.escape(message)}$"):
        wire.decode_command(payload)


@pytest.mark.parametrize("fields, message", [
    ({"horizon_gain": [1.0, 1.0, 1.0, -0.5]}, "command: horizon_gain must be at least 0, got [1.0, 1.0, 1.0, -0.5]"),
    ({"horizon_gain": [1.0, 1.0, 1.0]}, "command: horizon_gain must be 4 finite numbers"),
    ({"horizon_gain": [1.0, 1.0, 1.0, math.nan]}, "command: horizon_gain must be 4 finite numbers"),
    ({"horizon_limit_v": 0.0}, "command: horizon_limit_v must be positive, got 0.0"),
    ({"horizon_limit_v": -1}, "command: horizon_limit_v must be positive, got -1.0"),
    ({"horizon_limit_v": math.inf}, "command: horizon_limit_v must be a finite number"),
    ({"horizon_limit_v": None}, "command: missing field(s) horizon_limit_v"),
])
def test_command_decoder_rejects_a_horizon_whose_loop_is_not_one(fields, message):
    """The gains and the limit go with the setpoints; a gain below 0 would be positive feedback."""
    m = {**command_map(), "horizon": b"\0" * 16, "horizon_gain": [1.0] * 4, "horizon_limit_v": 10.0, **fields}
    m = {k: v for k, v in m.items() if v is not None}
    with pytest.raises(WireError, match=f"^{re.escape(message)}$"):
        wire.decode_command_horizon(packb(m))


@pytest.mark.parametrize("kwargs, message", [
    ({"ticks": -1}, "horizon ticks must be a non-negative integer, got -1"),
    ({"ticks": 2.0}, "horizon ticks must be a non-negative integer, got 2.0"),
    ({"long_ticks": 2001}, "horizon long_ticks must be at most 2000, got 2001"),
    ({"ticks": 50, "long_ticks": 40}, "horizon long_ticks (40) must be 0 or at least ticks (50)"),
    ({"long_every": 0}, "horizon long_every must be at least 1"),
])
def test_command_horizon_settings_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        wire.CommandHorizon(**kwargs)


def test_command_horizon_sends_the_long_one_every_kth_seq():
    h = wire.CommandHorizon(ticks=20, long_ticks=300, long_every=25)
    assert [h.ticks_for(s) for s in (0, 1, 24, 25, 26, 50)] == [300, 20, 20, 300, 20, 300]
    assert wire.CommandHorizon(ticks=0, long_ticks=0).ticks_for(0) == 0  # single commands
    assert wire.CommandHorizon(ticks=5, long_ticks=0).ticks_for(25) == 5


def test_command_horizon_is_long_when_a_long_one_fell_due_since_the_last_answer():
    """Samples answered only now and then (the controller behind): a multiple of long_every in (answered,
    seq] makes the command long, whether or not seq is one; a source that restarted (answered >= seq)
    goes by seq alone."""
    h = wire.CommandHorizon(ticks=20, long_ticks=300, long_every=25)
    assert [h.ticks_for(seq, answered) for seq, answered in
            ((27, 23), (27, 24), (27, 25), (50, 49), (74, 51), (76, 51), (30, 90), (50, 90))] == \
        [300, 300, 20, 300, 20, 300, 20, 300]
    assert wire.CommandHorizon(ticks=5, long_ticks=0).ticks_for(27, 23) == 5


def test_encoders_are_safe_across_threads():
    errors = []

    def work(offset):
        for i in range(2000):
            seq = offset + i
            if wire.decode_command(wire.encode_command(seq, (seq, 0.0, 0.0, 1.0)))[0] != seq:
                errors.append(seq)

    threads = [threading.Thread(target=work, args=(n * 10_000,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_plant_status_round_trip():
    status = a_status()
    assert wire.decode_plant_status(wire.encode_plant_status(status)) == status


def test_control_request_round_trips():
    assert wire.decode_control_request(wire.encode_control_request("get")) == wire.ControlRequest("get")
    faults = {"lvdt_offset_mm": [0.5, 0.0, 0.0, 0.0], "supply_sag_bar": 20.0}
    assert wire.decode_control_request(wire.encode_control_request("set_faults", faults=faults)) == \
        wire.ControlRequest("set_faults", faults=faults)
    speed = {"breakpoints": [[1.0, 1000.0], [10.0, 2000.0]]}
    assert wire.decode_control_request(wire.encode_control_request("set_speed", speed=speed)) == \
        wire.ControlRequest("set_speed", speed=speed)


def test_both_queryables_reply_alike():
    state = {"ticks": 3, "fault_settings": {"supply_sag_bar": 0.0}}
    for decode in (wire.decode_control_reply, wire.decode_rpc_reply):
        assert decode(wire.encode_rpc_reply(state)) == {"ok": True, "result": state, "error": None}
        assert decode(wire.encode_rpc_reply(code="invalid", message="supply_sag_bar bad")) == \
            {"ok": False, "result": None, "error": {"code": "invalid", "message": "supply_sag_bar bad", "violations": []}}
        assert decode(wire.encode_rpc_reply(code="unavailable"))["error"]["message"] == "unavailable"
    with pytest.raises(ValueError, match="^unknown rpc error code 'stopped'$"):
        wire.encode_rpc_reply(code="stopped", message="emulator stopped")


def test_rpc_request_round_trips_and_refuses_arguments_the_op_does_not_take():
    assert wire.decode_rpc_request(wire.encode_rpc_request("history", last=5)) == ("history", {"last": 5})
    assert wire.decode_rpc_request(wire.encode_rpc_request("get_state")) == ("get_state", {})
    assert wire.CONTROLLER_OPS == tuple(wire.RPC_ARGUMENTS) and len(wire.CONTROLLER_OPS) == 13
    assert set(wire.RPC_ARGUMENTS["transient"]) == REQUEST_FIELDS  # the planner's own check agrees
    with pytest.raises(WireError, match="^get_state: unknown field\\(s\\) 'last'; get_state takes none$"):
        wire.decode_rpc_request(wire.encode_rpc_request("get_state", last=5))
    with pytest.raises(WireError, match="^history: unknown field\\(s\\) 'first', 'x'; fields are last$"):
        wire.decode_rpc_request(wire.encode_rpc_request("history", first=1, x=2))
    with pytest.raises(WireError, match="^set_strategy: unknown field\\(s\\) 'cycle'; fields are at_cycle, dry_run,"
                                        " strategy, valves$"):
        wire.decode_rpc_request(wire.encode_rpc_request("set_strategy", strategy="si-eivc", cycle=3))
    with pytest.raises(WireError, match="^controller rpc: op must be one of get_state, "):
        wire.decode_rpc_request(wire.encode_rpc_request("explode"))


# ------------------------------------------------------------------------------------ strict decoding
@pytest.mark.parametrize("version, message", [
    (2, "schema version must be 1, got 2"),
    (0, "schema version must be 1, got 0"),
    ("1", "schema version must be 1, got '1'"),
    (1.0, "schema version must be 1, got 1.0"),
    (True, "schema version must be 1, got True"),
])
def test_decoders_reject_other_schema_versions(version, message):
    with pytest.raises(WireError, match=f"^sample: {message}$"):
        wire.decode_sample(packb(sample_map(v=version)))
    with pytest.raises(WireError, match=f"^command: {message}$"):
        wire.decode_command(packb(command_map(v=version)))
    with pytest.raises(WireError, match=f"^plant status: {message}$"):
        wire.decode_plant_status(packb({**a_status(), "v": version}))
    with pytest.raises(WireError, match=f"^plant control: {message}$"):
        wire.decode_control_request(packb({"v": version, "op": "get"}))
    with pytest.raises(WireError, match=f"^plant control reply: {message}$"):
        wire.decode_control_reply(packb({"v": version, "ok": True, "result": {}, "error": None}))


def test_decoders_reject_a_missing_version():
    m = command_map()
    del m["v"]
    with pytest.raises(WireError, match="^command: missing schema version 'v'$"):
        wire.decode_command(packb(m))


@pytest.mark.parametrize("changes, message", [
    ({"seq": -1}, "sample: seq must be a non-negative integer"),
    ({"seq": 1.0}, "sample: seq must be a non-negative integer"),
    ({"seq": True}, "sample: seq must be a non-negative integer"),
    ({"t": "0.1"}, "sample: t must be a finite number"),
    ({"t": math.inf}, "sample: t must be a finite number"),
    ({"crank_deg": None}, "sample: crank_deg must be a finite number"),
    ({"crank_deg": math.nan}, "sample: crank_deg must be a finite number"),
    ({"enc": 1.5}, "sample: enc must be an integer"),
    ({"enc": False}, "sample: enc must be an integer"),
    ({"faults": -1}, "sample: faults must be a non-negative integer"),
    ({"faults": 1.0}, "sample: faults must be a non-negative integer"),
    ({"supply_bar": [206.8]}, "sample: supply_bar must be a finite number"),
    ({"lvdt_mm": [0.0, 0.0, 0.0]}, "sample: lvdt_mm must be 4 finite numbers"),
    ({"lvdt_mm": [0.0, 0.0, 0.0, 0.0, 0.0]}, "sample: lvdt_mm must be 4 finite numbers"),
    ({"lvdt_mm": [0.0, 0.0, math.nan, 0.0]}, "sample: lvdt_mm must be 4 finite numbers"),
    ({"lvdt_mm": [0.0, -math.inf, 0.0, 0.0]}, "sample: lvdt_mm must be 4 finite numbers"),
    ({"lvdt_mm": [0.0, "0", 0.0, 0.0]}, "sample: lvdt_mm must be 4 finite numbers"),
    ({"lvdt_mm": [0.0, True, 0.0, 0.0]}, "sample: lvdt_mm must be 4 finite numbers"),
    ({"lvdt_mm": {"a": 1}}, "sample: lvdt_mm must be 4 finite numbers"),
    ({"extra": 1}, "sample: unexpected field(s) 'extra'"),
])
def test_sample_decoder_rejects_bad_fields(changes, message):
    with pytest.raises(WireError, match=f"^{re.escape(message)}$"):
        wire.decode_sample(packb(sample_map(**changes)))


def test_sample_decoder_names_missing_fields():
    m = sample_map()
    del m["lvdt_mm"], m["enc"]
    with pytest.raises(WireError, match=r"^sample: missing field\(s\) enc, lvdt_mm$"):
        wire.decode_sample(packb(m))


@pytest.mark.parametrize("changes, message", [
    ({"servo_v": [0.0, 0.0, 0.0]}, "command: servo_v must be 4 finite numbers"),
    ({"servo_v": [0.0] * 5}, "command: servo_v must be 4 finite numbers"),
    ({"servo_v": [0.0, math.nan, 0.0, 0.0]}, "command: servo_v must be 4 finite numbers"),
    ({"servo_v": [math.inf, 0.0, 0.0, 0.0]}, "command: servo_v must be 4 finite numbers"),
    ({"servo_v": [0.0, None, 0.0, 0.0]}, "command: servo_v must be 4 finite numbers"),
    ({"servo_v": b"\x00" * 32}, "command: servo_v must be 4 finite numbers"),
    ({"seq": -3}, "command: seq must be a non-negative integer"),
    ({"seq": "5"}, "command: seq must be a non-negative integer"),
    ({"seq": 5.0}, "command: seq must be a non-negative integer"),
    ({"lift_mm": 1.0}, "command: unexpected field(s) 'lift_mm'"),
])
def test_command_decoder_rejects_bad_fields(changes, message):
    with pytest.raises(WireError, match=f"^{re.escape(message)}$"):
        wire.decode_command(packb(command_map(**changes)))


def test_command_decoder_accepts_integer_volts():
    assert wire.decode_command(packb(command_map(servo_v=[0, 1, -2, 10]))) == (5, (0.0, 1.0, -2.0, 10.0))


@pytest.mark.parametrize("payload, message", [
    (b"", "not a msgpack message"),
    (wire.encode_command(5, (1.0, 2.0, 3.0, 4.0))[:-1], "not a msgpack message"),
    (wire.encode_command(5, (1.0, 2.0, 3.0, 4.0))[:7], "not a msgpack message"),
    (wire.encode_command(5, (1.0, 2.0, 3.0, 4.0)) + b"\x00", "not a msgpack message"),
    (b"\xc1", "not a msgpack message"),
    (b"\x91" * 5000 + b"\x00", "not a msgpack message"),  # nesting deeper than msgpack allows
    (packb({1: 2}), "not a msgpack message"),  # non-string map key
    (b"\x81\xa1v\xc4\x01\xff", "schema version must be 1, got b'\\xff'"),
    (packb([1, 5, [0.0, 0.0, 0.0, 0.0]]), "not a msgpack map"),
    (packb(None), "not a msgpack map"),
    (packb("v"), "not a msgpack map"),
    ("a string", "payload must be bytes"),
    (None, "payload must be bytes"),
])
def test_command_decoder_rejects_bad_payloads(payload, message):
    with pytest.raises(WireError, match=f"^command: {re.escape(message)}$"):
        wire.decode_command(payload)


def test_decoders_reject_oversize_payloads():
    big = packb({"v": 1, "seq": 0, "servo_v": [0.0] * 4, "pad": b"x" * wire.MAX_PAYLOAD_BYTES})
    for decode, what in [(wire.decode_sample, "sample"), (wire.decode_command, "command"),
                         (wire.decode_plant_status, "plant status"), (wire.decode_control_request, "plant control"),
                         (wire.decode_control_reply, "plant control reply")]:
        with pytest.raises(WireError, match=f"^{what}: payload over {wire.MAX_PAYLOAD_BYTES} bytes$"):
            decode(big)
        with pytest.raises(WireError, match=f"^{what}: payload over"):
            decode(b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1))


def test_decoders_raise_only_wire_errors_on_random_bytes():
    rng = random.Random(20240601)
    decoders = [wire.decode_sample, wire.decode_command, wire.decode_plant_status,
                wire.decode_control_request, wire.decode_control_reply]
    valid = [wire.encode_sample(SAMPLE), wire.encode_command(7, (1.0, 2.0, 3.0, 4.0)),
             wire.encode_plant_status(a_status()),
             wire.encode_control_request("set_speed", speed={"breakpoints": [[1, 900]]}),
             wire.encode_rpc_reply({"a": [1, 2]}), wire.encode_rpc_reply(code="invalid", message="no")]
    payloads = [bytes(rng.randrange(256) for _ in range(rng.randrange(64))) for _ in range(300)]
    for _ in range(300):  # valid messages with a few bytes flipped or cut: deeper into the decoders
        damaged = bytearray(rng.choice(valid))
        for _ in range(rng.randrange(1, 4)):
            damaged[rng.randrange(len(damaged))] = rng.randrange(256)
        payloads.append(bytes(damaged[: rng.randrange(1, len(damaged) + 1)]))
    accepted = 0
    for payload in payloads:
        for decode in decoders:
            try:
                decode(payload)
                accepted += 1
            except WireError:
                pass
    assert accepted < len(payloads)  # most are rejected; none raised anything but WireError


@pytest.mark.parametrize("message, error", [
    ({"v": 1, "op": "explode"}, "plant control: op must be one of get, set_faults, set_speed"),
    ({"v": 1}, "plant control: op must be one of get, set_faults, set_speed"),
    ({"v": 1, "op": ["get"]}, "plant control: op must be one of get, set_faults, set_speed"),
    ({"v": 1, "op": "get", "faults": {}}, "plant control: unexpected field(s) 'faults'"),
    ({"v": 1, "op": "set_faults"}, "plant control: missing field(s) faults"),
    ({"v": 1, "op": "set_faults", "faults": {}}, "plant control: faults must be a non-empty map"),
    ({"v": 1, "op": "set_faults", "faults": [1, 2]}, "plant control: faults must be a non-empty map"),
    ({"v": 1, "op": "set_speed", "speed": 1000}, "plant control: speed must be a map"),
])
def test_control_request_decoder_rejects_bad_requests(message, error):
    with pytest.raises(WireError, match=f"^{re.escape(error)}$"):
        wire.decode_control_request(packb(message))


_AN_ERROR = {"code": "invalid", "message": "no", "violations": []}
_ERROR_REPLY = "an error reply has no result and an error map with code, message and violations"


@pytest.mark.parametrize("message, error", [
    ({"v": 1, "ok": 1, "result": {}, "error": None}, "ok must be a boolean"),
    ({"v": 1, "ok": True, "result": {}, "error": _AN_ERROR}, "an ok reply has a result map and no error"),
    ({"v": 1, "ok": True, "result": [], "error": None}, "an ok reply has a result map and no error"),
    ({"v": 1, "ok": True, "result": None, "error": None}, "an ok reply has a result map and no error"),
    ({"v": 1, "ok": False, "result": None, "error": "emulator stopped"}, _ERROR_REPLY),
    ({"v": 1, "ok": False, "result": {}, "error": _AN_ERROR}, _ERROR_REPLY),
    ({"v": 1, "ok": False, "result": None, "error": {"code": "invalid", "message": "no"}}, _ERROR_REPLY),
    ({"v": 1, "ok": False, "result": None, "error": {**_AN_ERROR, "code": 3}}, _ERROR_REPLY),
    ({"v": 1, "ok": False, "result": None, "error": {**_AN_ERROR, "violations": None}}, _ERROR_REPLY),
    ({"v": 1, "ok": True, "error": None, "state": {}}, "missing field(s) result"),
])
def test_reply_decoders_reject_bad_replies(message, error):
    with pytest.raises(WireError, match=f"^plant control reply: {re.escape(error)}"):
        wire.decode_control_reply(packb(message))
    with pytest.raises(WireError, match=f"^controller rpc reply: {re.escape(error)}"):
        wire.decode_rpc_reply(packb(message))


def test_plant_status_decoder_checks_each_field():
    status = a_status()
    status["ticks"] = -1
    with pytest.raises(WireError, match="^plant status: ticks must be a count$"):
        wire.decode_plant_status(wire.encode_plant_status(status))
    status = a_status()
    status["faults"] = ["ok", 3]
    with pytest.raises(WireError, match="^plant status: faults must be a str list$"):
        wire.decode_plant_status(wire.encode_plant_status(status))


# ------------------------------------------------------------------------------------ zenoh configuration
def endpoints(conf, section):
    return json.loads(conf.get_json(f"{section}/endpoints"))


@pytest.mark.parametrize("role, listen, connect", [
    ("emulator", [7000], [7001, 7002]),
    ("controller", [7001], [7000, 7002]),
    ("api", [7002], [7000, 7001]),
    ("tool", [0], [7000, 7001, 7002]),
])
def test_config_is_loopback_peer_lowlatency(role, listen, connect):
    conf = wire.zenoh_config(role, port_base=7000)
    assert json.loads(conf.get_json("mode")) == "peer"
    assert endpoints(conf, "listen") == [f"tcp/127.0.0.1:{p}" for p in listen]
    assert endpoints(conf, "connect") == [f"tcp/127.0.0.1:{p}" for p in connect]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(conf.get_json("transport/unicast/qos/enabled")) is False
    for section in ("listen", "connect"):
        assert all(e.startswith("tcp/127.0.0.1:") for e in wire.config_endpoints(conf, section))
    [telemetry] = json.loads(conf.get_json("qos/publication"))
    assert telemetry["key_exprs"] == ["ffva/*/controller/summary", "ffva/*/controller/trace/*",
                                      "ffva/*/controller/status", "ffva/*/plant/status"]
    assert telemetry["config"]["congestion_control"] == "block"


def test_telemetry_publishers_block_and_the_tick_keeps_its_own(port_base, keys):
    with wire.open_session(wire.zenoh_config("tool", port_base=port_base)) as session:
        def congestion(key, **options):
            return session.declare_publisher(key, **options).congestion_control

        drop = zenoh.CongestionControl.DROP
        for key in (keys.controller_summary, keys.controller_trace("intake_front"), keys.controller_status,
                    keys.plant_status):
            assert congestion(key) == zenoh.CongestionControl.BLOCK, key  # zenoh's default for a publisher: drop
        assert congestion(keys.sample, express=True, congestion_control=drop) == drop
        assert congestion(keys.command) == drop
        assert congestion(keys.bench_ping) == drop


def test_config_rejects_unknown_roles_and_ports():
    with pytest.raises(ValueError, match="unknown zenoh role 'router'"):
        wire.zenoh_config("router")
    with pytest.raises(ValueError, match="zenoh port base must be an integer in 1..65533"):
        wire.zenoh_config("tool", port_base=65534)


def test_config_file_replaces_the_defaults(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7999"] }, // a comment\n }')
    conf = wire.zenoh_config("emulator", port_base=7000, config_file=str(path))
    assert wire.config_endpoints(conf, "listen") == ["tcp/127.0.0.1:7999"]
    assert wire.config_endpoints(conf, "connect") == []
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is False  # zenoh's default, not ours
    path.write_text("{ mode: ")
    with pytest.raises(ValueError, match="^zenoh config .*zenoh.json5: "):
        wire.zenoh_config("emulator", config_file=str(path))


def test_busy_port_is_a_runtime_error_naming_the_endpoint(port_base):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as blocker:
        blocker.bind(("127.0.0.1", port_base))
        blocker.listen()
        with pytest.raises(RuntimeError, match=f"cannot open a session listening on tcp/127.0.0.1:{port_base} "):
            wire.open_session(wire.zenoh_config("emulator", port_base=port_base))


def test_roles_link_up_in_any_order_and_exchange_messages(port_base, open_session, keys):
    got = {"command": threading.Event(), "sample": threading.Event()}
    controller = open_session("controller")  # first: its connect to the emulator port is retried
    emulator = open_session("emulator")
    controller.declare_subscriber(keys.sample, lambda s: got["sample"].set()
                                  if wire.decode_sample(s.payload.to_bytes()) == SAMPLE else None)
    emulator.declare_subscriber(keys.command, lambda s: got["command"].set()
                                if wire.decode_command(s.payload.to_bytes())[0] == 9 else None)
    tool = open_session("tool")  # late joiner on an ephemeral port
    tool_got = threading.Event()
    tool.declare_subscriber(keys.sample, lambda s: tool_got.set())
    sample_pub = emulator.declare_publisher(keys.sample, express=True)
    command_pub = controller.declare_publisher(keys.command, express=True)
    for _ in range(200):
        sample_pub.put(wire.encode_sample(SAMPLE))
        command_pub.put(wire.encode_command(9, (0.0, 0.0, 0.0, 0.0)))
        if got["sample"].wait(0.05) and got["command"].is_set() and tool_got.is_set():
            break
    assert got["sample"].is_set() and got["command"].is_set() and tool_got.is_set()
