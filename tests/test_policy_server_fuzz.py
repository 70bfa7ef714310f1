"""The policy server under fuzzing and abuse: every bad message gets an error reply naming the field,
the server stays up (a valid request afterwards gets the same actions as on a fresh connection), its
memory stays bounded, and the connection and message-rate limits answer with a clear error.

The property test is bounded and deterministic: Hypothesis with derandomize=True (a fixed seed),
no example database, no deadline, FUZZ_CASES cases over one loopback connection; the server starts
and stops inside the test.
"""

import os
import re
import socket
import time

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from pipeline.errors import DataError
from builders.synthetic_policy import few_step_policy
from pipeline.geometry.rig import rig_from_json
from pipeline.serve import PolicyClient, PolicyServer, ServerError, pack, unpack
from pipeline.serve.client import robot_state
from pipeline.serve.server import (MAX_DEPTH, MAX_SEED, REQUEST_KEYS, STATE_KEYS, PolicyService, RateLimit,
                                   check_request, default_max_message_bytes)
from pipeline.sim.generate import rig_truth
from pipeline.sim.render import CameraRenderer
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

TASK = "push_plate"
FUZZ_CASES = 300
RSS_GROWTH_LIMIT_MB = 150  # the fuzz sends ~300 messages of up to ~5 MB; a leak of one buffer each would pass it


@pytest.fixture(scope="module")
def setup():
    """The service (a 2-step policy and the true rig) and one valid request's parts."""
    world = SimWorld(get_task(TASK))
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    service = PolicyService(few_step_policy(TASK), rig)
    renderer = CameraRenderer(world)
    frames = {c: renderer.rgb(c, world.data) for c in sorted(rig.cameras)}
    renderer.close()
    good = {"images": frames, "state": robot_state(world, False), "episode": "e0", "seed": 2, "replan": 0}
    return service, good


def _rss_mb() -> float:
    with open(f"/proc/{os.getpid()}/status") as f:
        return int(re.search(r"VmRSS:\s+(\d+) kB", f.read()).group(1)) / 1024


def _raw(dtype, shape, data, **extra) -> dict:
    """A msgpack-numpy array map as a client could send it, unchecked (pack passes plain maps through)."""
    return {"__ndarray__": True, "dtype": dtype, "shape": shape, "data": data, **extra}


# --- strategies ---------------------------------------------------------------------------------------------

leaf = (st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=12)
        | st.binary(max_size=24))
msgpack_values = st.recursive(leaf, lambda inner: st.lists(inner, max_size=4)
                              | st.dictionaries(st.text(max_size=8) | st.integers(-5, 5), inner, max_size=4),
                              max_leaves=16)
not_bool = msgpack_values.filter(lambda v: not isinstance(v, bool))
huge_sizes = st.sampled_from([2**31, 2**32, 2**40, 2**62, 2**62 + 1, 2**63, 2**63 + 1, 2**64 - 1])
bad_dtypes = st.sampled_from(["|O", "O", "object", "<U4", "S3", "|V8", "<M8[s]", "<m8", "<c16", "f4,f4", "(2,)f4",
                              "[('a', '<f4')]", "float128", "xyz", "", "<f4)", "i" * 300])
bad_dtype_values = bad_dtypes | st.sampled_from([None, 5, 1.5, True, b"<f4", ["a", "<f4"], [["a", "<f4"]],
                                                 {"names": ["a"], "formats": ["<f4"]}])


@st.composite
def malformed_arrays(draw):
    """msgpack-numpy maps numpy must never be handed: object, structured, string dtypes; negative, huge,
    overflowing, non-integer or too many sizes; a byte count that does not fill the shape; wrong keys."""
    kind = draw(st.sampled_from(["dtype", "negative", "huge", "overflow", "not_int", "ndim", "bytes", "data",
                                 "keys", "scalar"]))
    if kind == "dtype":
        return _raw(draw(bad_dtype_values), [2], b"\0" * 8)
    if kind == "negative":
        return _raw("|u1", draw(st.lists(st.integers(-2**63, 3), min_size=1, max_size=4).filter(
            lambda s: min(s) < 0)), b"")
    if kind == "huge":  # a shape whose product wraps around in int64 to the byte count (0 or a few bytes)
        return _raw(draw(st.sampled_from(["|u1", "<f8"])), [draw(huge_sizes), draw(st.sampled_from([0, 4, 2**2]))],
                    b"\0" * draw(st.sampled_from([0, 4, 8])))
    if kind == "overflow":
        return _raw("|u1", [2**62 + 1, 4], b"\0" * 4)
    if kind == "not_int":
        return _raw("|u1", draw(st.sampled_from(["12", 12, None, [2.0], [True, 1], [[1]], {"a": 1}, [b"1"]])), b"\0\0")
    if kind == "ndim":
        return _raw("|u1", [1] * draw(st.integers(MAX_DEPTH + 1, 100)), b"\0")
    if kind == "bytes":
        shape = draw(st.lists(st.integers(0, 6), min_size=0, max_size=3))
        n = int(np.prod(shape)) * 4
        return _raw("<f4", shape, b"\0" * draw(st.integers(0, 40).filter(lambda k: k != n)))
    if kind == "data":
        return _raw("<f4", [1], draw(st.sampled_from(["abcd", None, 4, [0, 0, 0, 0], True])))
    if kind == "keys":
        extra = draw(st.sampled_from([{"order": "F"}, {"__npgeneric__": True}]))
        return _raw("|u1", [1], b"\0", **extra)
    return {"__npgeneric__": True, "dtype": draw(st.sampled_from(["<f8", "|O", "<U1"])),
            "data": b"\0" * draw(st.sampled_from([0, 3, 9]))}


def _nan_inf(shape) -> st.SearchStrategy:
    """A float array of `shape` with at least one NaN or +-inf."""
    n = int(np.prod(shape))

    def build(args):
        values, i, bad = args
        arr = np.asarray(values, dtype=np.float64)
        arr[i % n] = bad
        return arr.reshape(shape)

    return st.tuples(st.lists(st.floats(-1, 1), min_size=n, max_size=n), st.integers(0, n - 1),
                     st.sampled_from([np.nan, np.inf, -np.inf])).map(build)


def _not_shape(shape) -> st.SearchStrategy:
    return st.lists(st.integers(0, 5), min_size=0, max_size=3).filter(lambda s: tuple(s) != shape).map(
        lambda s: np.zeros(s))


def _wrong_numbers(shape) -> st.SearchStrategy:
    """Values that are not `shape` finite numbers: NaN/inf, wrong shapes, strings, bools, None, maps,
    malformed arrays."""
    return st.one_of(_nan_inf(shape), _not_shape(shape), malformed_arrays(),
                     st.sampled_from(["0.01", b"0.01", True, None, {}, {"x": 1}, [[None]], ["1"] * int(np.prod(shape)),
                                      np.ones(shape, dtype=bool), [[1, 2], [3]]]),
                     msgpack_values.filter(lambda v: not _numbers_of_shape(v, shape)))


def _numbers_of_shape(value, shape) -> bool:
    """Would the server take `value` as `shape` numbers? (a random list can be a valid 3-vector)"""
    try:
        arr = np.asarray(value)
    except Exception:
        return False
    return arr.dtype.kind in "iuf" and arr.shape == shape


class _Request:
    """The valid request and its packed bytes, for the strategies (a plain holder: Hypothesis reprs strategy
    arguments, and these hold megabytes of pixels)."""

    good: dict = {}
    cameras: dict = {}
    whole: bytes = b""

    @classmethod
    def set(cls, good: dict, cameras: dict) -> None:
        cls.good, cls.cameras, cls.whole = good, cameras, pack(good)


@st.composite
def bad_requests(draw):
    """(request, the field its error reply must name): one field of the valid request made bad."""
    good, cameras = _Request.good, _Request.cameras
    cams = sorted(cameras)
    cam = draw(st.sampled_from(cams))
    H, W, _ = cameras[cam]
    req = {**good, "state": dict(good["state"]), "images": dict(good["images"])}
    target = draw(st.sampled_from(["image", "images", "camera_missing", "camera_unknown", "state", "state_key",
                                   "tcp_pose", "tcp_pose_math", "tcp_position", "tcp_quat_wxyz", "both_poses",
                                   "gripper_width", "gripper_closed", "seed", "replan", "episode", "reset",
                                   "plan", "unknown_key", "nested"]))
    if target == "image":
        req["images"][cam] = draw(st.one_of(
            malformed_arrays(),
            st.sampled_from([np.float16, np.int8, np.bool_, np.uint16]).map(lambda t: np.zeros((H, W, 3), t)),
            st.sampled_from([(H, W), (H, W, 4), (W, H, 3), (0, W, 3), (H // 2, W // 2, 3), (1, 1, 1, 1)]).map(
                lambda s: np.zeros(s, np.uint8)),
            _nan_inf((2, 2, 3)),
            not_bool.filter(lambda v: not isinstance(v, np.ndarray))))
        return req, f"images.{cam}"
    if target == "images":
        req["images"] = draw(msgpack_values.filter(lambda v: not isinstance(v, dict)))
        return req, "images"
    if target == "camera_missing":
        del req["images"][cam]
        return req, f"images.{cam}"
    if target == "camera_unknown":
        name = draw(st.text(min_size=1, max_size=8).filter(lambda s: s not in cameras))
        req["images"] = {name: good["images"][cam], **req["images"]}
        return req, f"images.{name}"
    if target == "state":
        req["state"] = draw(msgpack_values.filter(lambda v: not isinstance(v, dict)))
        return req, "state"
    if target == "state_key":
        key = draw(st.text(max_size=10).filter(lambda s: s not in STATE_KEYS))
        req["state"] = {key: draw(msgpack_values), **req["state"]}
        return req, f"state.{key or repr(key)}"
    if target == "tcp_pose":
        req["state"]["tcp_pose"] = draw(_wrong_numbers((4, 4)))
        return req, "state.tcp_pose"
    if target == "tcp_pose_math":  # finite 4x4, but not a rigid transform in reach
        T = good["state"]["tcp_pose"].copy()
        how = draw(st.sampled_from(["last_row", "scale", "mirror", "far"]))
        if how == "last_row":
            T[3, draw(st.integers(0, 3))] += draw(st.sampled_from([0.5, -1.0, 1e300]))
        elif how == "scale":
            T[:3, :3] *= draw(st.sampled_from([0.0, 2.0, 1e200]))
        elif how == "mirror":
            T[:3, 0] *= -1
        else:
            T[draw(st.integers(0, 2)), 3] = draw(st.sampled_from([1e6, -1e300, 11.0, 1.7e308]))
        req["state"]["tcp_pose"] = T
        return req, "state.tcp_pose"
    T = good["state"]["tcp_pose"]
    quat_state = {"tcp_position": T[:3, 3].copy(), "tcp_quat_wxyz": np.array([1.0, 0, 0, 0]),
                  "gripper_closed": False, "gripper_width": good["state"]["gripper_width"]}
    if target == "tcp_position":
        quat_state["tcp_position"] = draw(_wrong_numbers((3,)) | st.sampled_from([np.array([0, 0, 1e9]),
                                                                                    np.array([-1e300, 0, 0])]))
        req["state"] = quat_state
        return req, "state.tcp_position"
    if target == "tcp_quat_wxyz":
        quat_state["tcp_quat_wxyz"] = draw(_wrong_numbers((4,)) | st.sampled_from(
            [np.zeros(4), np.array([2.0, 0, 0, 0]), np.array([1e308, 1e308, 0, 0])]))
        req["state"] = quat_state
        return req, "state.tcp_quat_wxyz"
    if target == "both_poses":
        req["state"] = {**quat_state, "tcp_pose": T}
        return req, "state.tcp_pose"
    if target == "gripper_width":
        req["state"]["gripper_width"] = draw(_wrong_numbers(()) | st.sampled_from(
            [-1e-9, -1.0, 1.5, 1e300, -np.inf]) | st.just(np.array([0.04])))
        return req, "state.gripper_width"
    if target == "gripper_closed":
        req["state"]["gripper_closed"] = draw(not_bool | st.sampled_from([0, 1, np.array([True]), "true"]))
        if draw(st.booleans()):
            del req["state"]["gripper_closed"]
        return req, "state.gripper_closed"
    if target in ("seed", "replan"):
        req[target] = draw(st.integers(-2**63, -1) | st.integers(MAX_SEED + 1, 2**64 - 1) | st.floats()
                           | st.sampled_from([True, False, None, "1", b"1", [1], {"a": 1}, np.float64(2.0)])
                           | malformed_arrays())
        return req, target
    if target == "episode":
        req["episode"] = draw(st.floats() | st.booleans() | st.binary(max_size=8) | st.lists(st.integers(), max_size=3)
                              | st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)
                              | st.just(np.int64(3)))
        return req, "episode"
    if target in ("reset", "plan"):
        req[target] = draw(not_bool.filter(lambda v: v is not None) | st.sampled_from([0, 1, "true", None]))
        return req, target
    if target == "unknown_key":
        key = draw(st.text(max_size=12).filter(lambda s: s not in REQUEST_KEYS))
        return {key: draw(msgpack_values), **req}, key or "''"
    # A value nested deeper than MAX_DEPTH under a state field.
    depth = draw(st.integers(MAX_DEPTH + 1, MAX_DEPTH + 40))
    value: object = 0.0
    for _ in range(depth):
        value = [value]
    req["state"]["gripper_width"] = value
    return req, "state.gripper_width"


class Case:
    """One frame to send and the field its error must name (None: any field; a valid reset reply allowed).

    Its repr (what Hypothesis prints for a failing case) says what the frame is in a line, not megabytes."""

    def __init__(self, frame, field, what: str) -> None:
        self.frame, self.field, self.what = frame, field, what

    def __iter__(self):
        return iter((self.frame, self.field))

    def __repr__(self) -> str:
        unit = "chars of text" if isinstance(self.frame, str) else "bytes"
        return f"Case({self.what}; expect field {self.field!r}; {len(self.frame)} {unit})"


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 300 else text[:300] + "..."


def _at(req: dict, field: str):
    """The value at a dotted field of a request ("<absent>" if missing)."""
    value = req
    for key in field.split("."):
        if not isinstance(value, dict) or key not in value:
            return "<absent>"
        value = value[key]
    return value


@st.composite
def frames(draw):
    """A Case: a bad request (most), a random msgpack value, random bytes, a text frame, the valid request
    truncated or with trailing bytes, or a whole-message malformed array."""
    whole = _Request.whole
    kind = draw(st.sampled_from(["request"] * 12 + ["value", "bytes", "text", "truncated", "extra", "array"]))
    if kind == "request":
        req, field = draw(bad_requests())
        return Case(pack(req), field, f"valid request but {field} = {_short(_at(req, field))}")
    if kind == "value":  # any msgpack value: a map is a request with (almost surely) unknown keys
        value = draw(msgpack_values)
        return Case(pack(value), None if isinstance(value, dict) else "message", f"value {_short(value)}")
    if kind == "bytes":
        data = draw(st.binary(max_size=64))
        try:
            msgpack.unpackb(data, strict_map_key=False)
        except Exception:
            return Case(data, "message", f"bytes {data!r}")
        return Case(data, None, f"bytes that are msgpack {data!r}")  # judged as a value
    if kind == "text":
        text = draw(st.text(max_size=64) | st.just(whole[:2048].hex()))
        return Case(text, "message", f"text frame {_short(text)}")
    if kind == "truncated":
        n = draw(st.integers(0, len(whole) - 1))
        return Case(whole[:n], "message", f"valid request truncated to {n} bytes")
    if kind == "extra":
        extra = draw(st.binary(min_size=1, max_size=16))
        return Case(whole + extra, "message", f"valid request + trailing {extra!r}")
    array = draw(malformed_arrays())
    return Case(pack(array), "message", f"whole-message array {_short(array)}")


def _check_error(reply: dict, field) -> None:
    if field is None and "error" not in reply:  # a random map that happens to be a valid reset
        assert reply.get("reset") is True and "actions" not in reply, reply
        return
    assert set(reply) == {"error"}, reply
    err = reply["error"]
    assert isinstance(err["field"], str) and err["field"], err
    assert isinstance(err["message"], str) and err["message"], err
    if field is not None:  # the field, or an element of it (a malformed array inside a list: "state.tcp_pose[0]")
        assert err["field"] == field or err["field"].startswith(field + "["), (field, err)


# --- the fuzz test --------------------------------------------------------------------------------------------


def _regressions(good: dict, cam: str) -> list[Case]:
    """The fuzz's explicit examples: each got a wrong reply before the fix (the plain tests below check the
    same at the unit level)."""
    def state(**kw):
        return {**good, "state": {**good["state"], **kw}}

    def image(array):
        return {**good, "images": {**good["images"], cam: array}}

    tcp = good["state"]["tcp_pose"]
    cases = [
        (pack({**good, "seed": 2**64 - 1}), "seed", "seed overflowed torch's seed: internal error, field null"),
        (pack({**good, "replan": 2**63}), "replan", "replan overflowed torch's seed"),
        (pack(state(tcp_pose=_far_pose(tcp))), "state.tcp_pose", "a 1e300 m position gave NaN actions"),
        (pack(state(tcp_pose=tcp.astype(str).tolist())), "state.tcp_pose", "a pose of strings was coerced"),
        (pack(state(gripper_width="0.04")), "state.gripper_width", "a string width was coerced"),
        (pack(state(gripper_width=True)), "state.gripper_width", "a boolean width was coerced"),
        (pack(state(gripper_width=1e300)), "state.gripper_width", "a 1e300 m width was accepted"),
        (pack({**good, "episode": True}), "episode", "a boolean episode id was accepted"),
        (pack(image(_raw("|u1", "12", b"\0\0"))), f"images.{cam}", "a string shape read as (1, 2)"),
        (pack(image(_raw("|u1", [2.5], b"\0\0"))), f"images.{cam}", "a float size truncated"),
        (pack(image(_raw(None, [1], b"\0" * 8))), f"images.{cam}", "dtype null read as float64"),
        (pack(image(_raw("|O", [1], b"\0" * 8))), f"images.{cam}", "a malformed array named field message"),
        (pack({**good, "": 1}), "''", "an empty key named field ''"),
        (b"\x91" * 5000 + b"\x00", "message", "nesting deeper than msgpack's stack"),
    ]
    return [Case(frame, field, f"regression: {what}") for frame, field, what in cases]


def test_fuzzed_messages_get_errors_naming_the_field_and_the_server_stays_up(setup):
    service, good = setup
    cameras = service.camera_shapes
    cam = sorted(cameras)[0]
    _Request.set(good, cameras)
    t0 = time.perf_counter()
    with PolicyServer(service, "127.0.0.1", 0, max_rate=None) as server:  # the rate limit has its own test
        with PolicyClient("127.0.0.1", server.port) as client:
            ws = client._ws
            for _ in range(3):  # warm up the session's buffers before the memory baseline
                client.infer({**good, "plan": False})
            rss_before = _rss_mb()
            counts = {"cases": 0}

            @settings(max_examples=FUZZ_CASES, derandomize=True, database=None, deadline=None,
                      suppress_health_check=list(HealthCheck), print_blob=False)
            @given(frames())
            def one_frame(case):
                frame, field = case
                counts["cases"] += 1
                ws.send(frame)
                _check_error(unpack(ws.recv(timeout=60)), field)

            for case in _regressions(good, cam):  # each was a defect before the fix
                one_frame = example(case)(one_frame)
            one_frame()
            rss_after = _rss_mb()
            after_fuzz = client.infer(good)  # the same connection, after every bad message
            assert server.open_connections == 1
        with PolicyClient("127.0.0.1", server.port) as fresh:
            expected = fresh.infer(good)
    wall = time.perf_counter() - t0
    assert counts["cases"] >= FUZZ_CASES
    assert after_fuzz["actions"].shape == (8, 10) and np.isfinite(after_fuzz["actions"]).all()
    assert np.array_equal(after_fuzz["actions"], expected["actions"])  # bad messages left the session untouched
    assert rss_after - rss_before < RSS_GROWTH_LIMIT_MB, (rss_before, rss_after)
    print(f"fuzz: {counts['cases']} cases in {wall:.1f} s; RSS {rss_before:.0f} -> {rss_after:.0f} MB")


# --- the regressions, at the unit level --------------------------------------------------------------------


def _far_pose(T, x=1e300):
    T = T.copy()
    T[0, 3] = x
    return T


def _with_state(good, **state):
    return {**good, "state": {**good["state"], **state}}


@pytest.mark.parametrize("mutate, field", [
    (lambda g: {**g, "seed": 2**64 - 1}, "seed"),
    (lambda g: {**g, "replan": MAX_SEED + 1}, "replan"),
    (lambda g: {**g, "episode": False}, "episode"),
    (lambda g: _with_state(g, gripper_width="0.04"), "state.gripper_width"),
    (lambda g: _with_state(g, gripper_width=b"0.04"), "state.gripper_width"),
    (lambda g: _with_state(g, gripper_width=True), "state.gripper_width"),
    (lambda g: _with_state(g, gripper_width=1e300), "state.gripper_width"),
    (lambda g: _with_state(g, tcp_pose=g["state"]["tcp_pose"].astype(str).tolist()), "state.tcp_pose"),
    (lambda g: _with_state(g, tcp_pose=_far_pose(g["state"]["tcp_pose"])), "state.tcp_pose"),  # NaN actions
])
def test_request_checks_refuse_what_they_used_to_pass(setup, mutate, field):
    service, good = setup
    with pytest.raises(DataError) as info:
        check_request(unpack(pack(mutate(good))), service.camera_shapes)
    assert info.value.field == field


@pytest.mark.parametrize("array, reason", [
    (_raw("|u1", "12", b"\0\0"), "got a str"),  # a string shape was read as its characters, (1, 2)
    (_raw("|u1", [2.5], b"\0\0"), "integers in"),  # a float size was truncated to 2
    (_raw(None, [1], b"\0" * 8), "not a string"),  # np.dtype(None) is float64
    (_raw("|u1", [2**63], b""), "integers in"),  # int64 overflow in np.prod
    (_raw("|u1", [2**63, 0], b""), "integers in"),  # an empty array numpy cannot shape (raw ValueError)
    (_raw("|u1", [2**62 + 1, 4], b"\0" * 4), "integers in"),  # its product wraps around to 4 in int64
    (_raw("|u1", [2**31 - 1, 2**31 - 1, 4, 4], b""), "do not fill"),  # 2**66 in Python integers, no wrap
    (_raw("|u1", [1] * 100, b"\0"), "at most"),
    (_raw("|V4", [1], b"\0" * 4), "not allowed"),
    (_raw("f4,f4", [1], b"\0" * 8), "not allowed"),
    (_raw("(2,)f4", [1], b"\0" * 8), "not allowed"),
    (_raw("|O", [1], b"\0" * 8), "not allowed"),
    (_raw("<f4", [1], b"\0" * 4, order="F"), "keys"),
])
def test_malformed_arrays_are_refused_naming_where_they_sit(setup, array, reason):
    service, good = setup
    cam = sorted(service.camera_shapes)[0]
    with pytest.raises(DataError) as info:
        unpack(pack({**good, "images": {**good["images"], cam: array}}))
    assert info.value.field == f"images.{cam}" and reason in info.value.message, info.value
    with pytest.raises(DataError) as info:  # the whole message: field "message"
        unpack(pack(array))
    assert info.value.field == "message"


def test_deep_nesting_is_refused():
    value: object = 1
    for _ in range(MAX_DEPTH + 5):
        value = [value]
    with pytest.raises(DataError) as info:
        unpack(pack({"state": {"gripper_width": value}}))
    assert info.value.field.startswith("state.gripper_width") and "deeper" in info.value.message
    with pytest.raises(DataError) as info:  # beyond msgpack's own stack limit
        unpack(b"\x91" * 5000 + b"\x00")
    assert info.value.field == "message" and "StackError" in info.value.message


# --- limits -----------------------------------------------------------------------------------------------------


def test_rate_limit_token_bucket():
    now = [0.0]
    bucket = RateLimit(2.0, 3, clock=lambda: now[0])
    assert [bucket.allow() for _ in range(4)] == [True, True, True, False]
    now[0] += 0.5  # one token back
    assert [bucket.allow() for _ in range(2)] == [True, False]
    now[0] += 100.0  # refills to the burst, no more
    assert sum(bucket.allow() for _ in range(10)) == 3
    with pytest.raises(ValueError):
        RateLimit(0.0, 1)


def test_messages_over_the_rate_limit_get_a_clear_error_and_are_not_served(setup):
    service, good = setup
    now = [0.0]
    with PolicyServer(service, "127.0.0.1", 0, max_rate=1.0, max_burst=3, clock=lambda: now[0]) as server:
        with PolicyClient("127.0.0.1", server.port) as client:
            assert client.metadata["limits"]["max_rate"] == 1.0
            replies = [client.request({"reset": True, "episode": f"e{i}"}) for i in range(5)]
            assert [r.get("episode") for r in replies[:3]] == ["e0", "e1", "e2"]
            for r in replies[3:]:
                assert set(r) == {"error"} and r["error"]["field"] == "rate", r
                assert "rate limit of 1 messages/s" in r["error"]["message"]
            with pytest.raises(ServerError) as info:
                client.infer(good)
            assert info.value.field == "rate"
            now[0] += 1.0  # one message per second: served again, on the same connection
            assert client.infer(good)["actions"].shape == (8, 10)


def test_connections_over_the_limit_are_refused_with_a_clear_error(setup):
    service, good = setup
    with PolicyServer(service, "127.0.0.1", 0, max_connections=2) as server:
        with PolicyClient("127.0.0.1", server.port) as a, PolicyClient("127.0.0.1", server.port) as b:
            with pytest.raises(ServerError) as info:
                PolicyClient("127.0.0.1", server.port)
            assert info.value.field == "connection" and "2 connections" in str(info.value)
            with connect(f"ws://127.0.0.1:{server.port}") as ws:  # what any websocket client sees
                assert unpack(ws.recv(timeout=30))["error"]["field"] == "connection"
                with pytest.raises(ConnectionClosed) as closed:
                    ws.recv(timeout=30)
                assert closed.value.rcvd.code == 1013  # try again later
            assert a.infer({"reset": True})["reset"] and b.infer({"reset": True})["reset"]
        deadline = time.monotonic() + 30
        while server.open_connections and time.monotonic() < deadline:  # handlers finish after the close
            time.sleep(0.05)
        assert server.open_connections == 0
        with PolicyClient("127.0.0.1", server.port) as c:  # a slot is free again
            assert c.infer(good)["actions"].shape == (8, 10)


def test_oversized_and_truncated_frames_are_refused_before_allocation(setup):
    service, good = setup
    limit = default_max_message_bytes(service.camera_shapes)
    assert len(pack(good)) < limit < 8 * len(pack(good))
    with PolicyServer(service, "127.0.0.1", 0) as server:
        assert server.max_message_bytes == limit
        with PolicyClient("127.0.0.1", server.port) as client:
            assert client.metadata["limits"]["max_message_bytes"] == limit
            with pytest.raises(ServerError) as info:  # the client refuses to send it
                client.request({"blob": b"\0" * limit})
            assert info.value.field == "message"
            assert client.infer({"reset": True})["reset"]
        for frame in (b"\0" * (limit + 1), "x" * (limit + 1)):  # binary and text frames one byte over
            with PolicyClient("127.0.0.1", server.port) as client:
                client._ws.send(frame)
                with pytest.raises(ConnectionClosed) as closed:
                    client._ws.recv(timeout=30)
                assert closed.value.rcvd.code == 1009  # message too big
        with PolicyClient("127.0.0.1", server.port) as client:
            # A frame header announcing 1 TiB, and no payload: closed from the header alone, nothing allocated.
            client._ws.socket.sendall(bytes([0x82, 0xFF]) + (2**40).to_bytes(8, "big") + b"\x01\x02\x03\x04")
            tic = time.monotonic()
            with pytest.raises(ConnectionClosed) as closed:
                client._ws.recv(timeout=30)
            assert closed.value.rcvd.code == 1009 and time.monotonic() - tic < 30
        with PolicyClient("127.0.0.1", server.port) as client:
            # A truncated frame (header for 100 bytes, 10 sent), then the TCP connection dropped.
            client._ws.socket.sendall(bytes([0x82, 0x80 | 100]) + b"\x01\x02\x03\x04" + b"\0" * 10)
            client._ws.socket.shutdown(socket.SHUT_RDWR)
        deadline = time.monotonic() + 30
        while server.open_connections and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.open_connections == 0
        with PolicyClient("127.0.0.1", server.port) as client:  # the server stayed up
            assert client.infer(good)["actions"].shape == (8, 10)
