"""Websocket policy server: camera images + robot state in, action chunk + timing out.

Protocol (msgpack maps; numpy arrays as msgpack-numpy maps, see `pack` / `unpack`):

- On connect the server sends its metadata: task, state kind, cameras with the image shape each
  must have, n_obs_steps, n_action_steps, action columns.
- Request: ``images`` {camera: HxWx3 uint8}, ``state`` {``tcp_pose`` 4x4 in the robot base frame, or
  ``tcp_position`` (3,) + ``tcp_quat_wxyz`` (4,); ``gripper_closed`` (the last binary gripper
  command); ``gripper_width`` (m, measured)}, and optionally ``episode`` (a new id starts a new
  episode), ``reset`` (true: start a new episode; alone, with no images/state, it only resets),
  ``plan`` (default true; false only adds the frame to the observation history), ``seed`` and
  ``replan`` (the sampling noise seed is `noise_seed(seed, replan)`, as `run_rollout` seeds each
  re-plan; defaults: seed 0, replan = plans made so far in the episode).
- Reply to a plan: ``actions`` (n_action_steps, action_dim) float32 in the policy's action columns,
  ``tcp_targets`` (n_action_steps, 4, 4) and ``gripper_closed`` (n_action_steps,) bool (from the request's last
  command, with the gripper hysteresis the policy's artifact records, as the bench executed it), ``noise_seed``,
  ``replan``, and ``timing_ms`` (server-side milliseconds per phase: decode, validate, perception,
  policy, total). Bad input: ``error`` {``field``, ``message``}; the session's state is unchanged.

Each connection is one session with its own perception state and observation history, built by
`pipeline.runtime.observer.PolicyObserver` (segmentation, triangulated object state, the state row)
exactly as in simulated rollouts. Requests are served one at a time (one lock), so replies do
not depend on how many clients are connected.

Limits (`PolicyServer`): connections open at once (one more gets ``error`` field ``connection`` as its
first message, then close code 1013), messages per second per connection (an excess message gets
``error`` field ``rate`` and is not served), bytes per message (close code 1009, decided from the
frame header), messages queued per connection, nesting depth (`MAX_DEPTH`), and value ranges
(positions within `MAX_POSITION_M`, gripper width within `MAX_GRIPPER_WIDTH_M`, seed and replan up
to `MAX_SEED`).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Optional

import msgpack
import numpy as np
from scipy.spatial.transform import Rotation
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.sync.server import serve

from pipeline.errors import DataError
from pipeline.geometry.rig import load_rig
from pipeline.learning.methods import METHOD_TABLE
from pipeline.learning.policy import DiffusionPolicy
from pipeline.runtime.config import rollout_config_for
from pipeline.runtime.executor import gripper_commands, gripper_values, plan_targets
from pipeline.runtime.observer import PolicyObserver, make_segmenter_for
from pipeline.runtime.sampling import noise_seed, plan_actions
from pipeline.sim.tasks import TASK_NAMES, get_task

log = logging.getLogger(__name__)

PROTOCOL = 1
# What a client accepts from the server (replies are small; the limit only guards the client's memory).
MAX_MESSAGE_BYTES = 256 * 1024 * 1024
# Nesting deeper than this is refused (a request is 4 levels deep: message > state > tcp_pose > row).
MAX_DEPTH = 32
# The largest size of one array dimension (numpy refuses sizes over 2**63 - 1 even in an empty array).
MAX_ARRAY_SIZE = 2**31 - 1
# Sanity ranges for the robot state (robot base frame, metres): far beyond any arm, far below float32 overflow.
MAX_POSITION_M = 10.0
MAX_GRIPPER_WIDTH_M = 1.0
# seed and replan: below 2**32, so noise_seed(seed, replan) fits torch's 64-bit generator seed.
MAX_SEED = 2**32 - 1

# --- msgpack-numpy ------------------------------------------------------------------------------------

_ARRAY_KEY, _SCALAR_KEY = "__ndarray__", "__npgeneric__"
_ARRAY_FIELDS = frozenset([_ARRAY_KEY, "dtype", "shape", "data"])
_SCALAR_FIELDS = frozenset([_SCALAR_KEY, "dtype", "data"])
_DTYPES = frozenset("bool uint8 int8 uint16 int16 uint32 int32 uint64 int64 float16 float32 float64".split())


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in _DTYPES:
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        return {_ARRAY_KEY: True, "dtype": obj.dtype.str, "shape": list(obj.shape),
                "data": np.ascontiguousarray(obj).tobytes()}
    if isinstance(obj, np.generic):
        if obj.dtype.name not in _DTYPES:
            raise TypeError(f"cannot send a scalar of dtype {obj.dtype}")
        return {_SCALAR_KEY: True, "dtype": obj.dtype.str, "data": obj.tobytes()}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _decode_array(obj: dict, field: str) -> Any:
    """One msgpack-numpy map -> an array or scalar; a DataError naming `field` for anything malformed.

    Checked before numpy sees it: the exact keys, dtype a string naming one of _DTYPES (no object,
    structured, sub-array or string dtypes), shape a list of non-negative integers whose product
    (in Python integers, so no overflow) times the item size is the byte count of `data`."""
    scalar = obj.get(_SCALAR_KEY) is True
    kind = "numpy scalar" if scalar else "numpy array"

    def bad(reason: str) -> DataError:
        return DataError(f"malformed {kind}: {reason}", field=field)

    expected = _SCALAR_FIELDS if scalar else _ARRAY_FIELDS
    if set(obj) != expected:
        raise bad(f"keys {sorted(map(str, obj))}, expected {sorted(expected)}")
    name, data = obj["dtype"], obj["data"]
    if not isinstance(name, str):
        raise bad(f"dtype is a {type(name).__name__}, not a string")
    try:
        dtype = np.dtype(name)
    except Exception as exc:  # numpy's dtype parser raises TypeError, ValueError, SyntaxError...
        raise bad(f"dtype {name[:40]!r} is not a numpy dtype ({type(exc).__name__})") from None
    if dtype.name not in _DTYPES or dtype.fields is not None or dtype.subdtype is not None:
        raise bad(f"dtype {dtype} not allowed (only {', '.join(sorted(_DTYPES))})")
    if not isinstance(data, bytes):
        raise bad(f"data is a {type(data).__name__}, not bytes")
    if scalar:
        if len(data) != dtype.itemsize:
            raise bad(f"{len(data)} bytes for a {dtype} scalar")
        return np.frombuffer(data, dtype=dtype)[0]
    shape = obj["shape"]
    if not isinstance(shape, list) or len(shape) > MAX_DEPTH:
        got = f"{len(shape)} sizes" if isinstance(shape, list) else f"a {type(shape).__name__}"
        raise bad(f"shape must be a list of at most {MAX_DEPTH} sizes, got {got}")
    if not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_ARRAY_SIZE for s in shape):
        raise bad(f"shape {shape[:8]} is not a list of integers in [0, {MAX_ARRAY_SIZE}]")
    count = 1
    for s in shape:
        count *= s
    if count * dtype.itemsize != len(data):
        raise bad(f"{len(data)} bytes do not fill shape {tuple(shape)} of {dtype}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _key_name(key: Any) -> str:
    """A map key as an error's field: the string itself, else its repr (so "" and b"x" are visible)."""
    return key if isinstance(key, str) and key else repr(key)


def _decode_tree(obj: Any, field: str, depth: int) -> Any:
    """Arrays decoded wherever they sit; `field` is the dotted path an error names ("" at the top)."""
    if depth > MAX_DEPTH:
        raise DataError(f"nested deeper than {MAX_DEPTH} levels", field=field or "message")
    if isinstance(obj, dict):
        if obj.get(_ARRAY_KEY) is True or obj.get(_SCALAR_KEY) is True:
            return _decode_array(obj, field or "message")
        return {k: _decode_tree(v, f"{field}.{_key_name(k)}" if field else _key_name(k), depth + 1)
                for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode_tree(v, f"{field}[{i}]", depth + 1) for i, v in enumerate(obj)]
    return obj


def pack(obj: Any) -> bytes:
    """msgpack bytes; numpy arrays and scalars as {"__ndarray__"/"__npgeneric__", dtype, shape, data}."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Inverse of `pack` (arrays come back read-only, sharing the message buffer).

    Bad bytes raise DataError(field="message"); a malformed array map, or nesting deeper than
    MAX_DEPTH, a DataError naming where it sits (e.g. ``images.cam0``)."""
    try:
        # msgpack >= 1.0 bounds every container's length by the buffer's, so no header can make it over-allocate.
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise DataError(f"not a msgpack message ({detail})", field="message") from exc
    return _decode_tree(obj, "", 0)


# --- request checking ------------------------------------------------------------------------------------

REQUEST_KEYS = frozenset(["images", "state", "episode", "reset", "plan", "seed", "replan"])
STATE_KEYS = frozenset(["tcp_pose", "tcp_position", "tcp_quat_wxyz", "gripper_closed", "gripper_width"])


@dataclass
class Request:
    frames: Optional[dict[str, np.ndarray]]
    tcp_pose: Optional[np.ndarray]
    gripper_closed: bool
    gripper_width: float
    episode: Any
    reset: bool
    plan: bool
    seed: int
    replan: Optional[int]


def _finite_array(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A finite float64 array of `shape` from numbers (a number, nested lists of numbers, or an int/uint/float
    array); booleans, strings, bytes, None and maps are refused, not coerced."""
    try:
        arr = value if isinstance(value, np.ndarray) else np.asarray(value)
    except Exception as exc:  # ragged lists, mixed types numpy cannot hold
        raise DataError(f"not a numeric array ({type(exc).__name__}: {exc})", field=name) from exc
    if arr.dtype.kind not in "iuf":
        raise DataError(f"expected numbers, got {type(value).__name__} of {arr.dtype}", field=name)
    if arr.shape != shape:
        raise DataError(f"expected shape {shape}, got {arr.shape}", field=name)
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise DataError("contains NaN or infinite values", field=name)
    return arr


def _int(value: Any, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise DataError(f"expected an integer in [0, {MAX_SEED}], got {type(value).__name__} {value!r:.60}",
                        field=name)
    if not 0 <= int(value) <= MAX_SEED:
        raise DataError(f"expected an integer in [0, {MAX_SEED}], got {int(value)}", field=name)
    return int(value)


def _bool(value: Any, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise DataError(f"expected true or false, got {type(value).__name__} {value!r:.60}", field=name)
    return bool(value)


def _check_position(p: np.ndarray, name: str) -> None:
    if np.abs(p).max() > MAX_POSITION_M:
        raise DataError(f"TCP position {p.tolist()} is over {MAX_POSITION_M:g} m from the robot base", field=name)


def _tcp_pose(state: dict) -> np.ndarray:
    if "tcp_pose" in state:
        if "tcp_position" in state or "tcp_quat_wxyz" in state:
            raise DataError("give tcp_pose or tcp_position + tcp_quat_wxyz, not both", field="state.tcp_pose")
        T = _finite_array(state["tcp_pose"], (4, 4), "state.tcp_pose")
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            raise DataError(f"last row is {T[3].tolist()}, not [0, 0, 0, 1]", field="state.tcp_pose")
        R = T[:3, :3]
        # (entries over 1 fail first: a rotation's are in [-1, 1], and R.T @ R could overflow)
        if np.abs(R).max() > 1.0 + 1e-4 or not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise DataError("rotation block is not a rotation matrix", field="state.tcp_pose")
        _check_position(T[:3, 3], "state.tcp_pose")
        return np.array(T)
    for name in ("tcp_position", "tcp_quat_wxyz"):
        if name not in state:
            raise DataError("missing (give tcp_pose, or tcp_position + tcp_quat_wxyz)", field=f"state.{name}")
    p = _finite_array(state["tcp_position"], (3,), "state.tcp_position")
    _check_position(p, "state.tcp_position")
    q = _finite_array(state["tcp_quat_wxyz"], (4,), "state.tcp_quat_wxyz")
    if np.abs(q).max() > 1.0 + 1e-3:  # (before the norm, which could overflow)
        raise DataError(f"quaternion {q.tolist()} has an entry over 1, so its norm is not 1",
                        field="state.tcp_quat_wxyz")
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise DataError(f"quaternion norm is {np.linalg.norm(q):.4f}, not 1", field="state.tcp_quat_wxyz")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    T[:3, 3] = p
    return T


def check_request(msg: Any, cameras: dict[str, tuple[int, int, int]]) -> Request:
    """The request's fields, checked: a DataError names the first bad field."""
    if not isinstance(msg, dict):
        raise DataError(f"a request is a map, got {type(msg).__name__}", field="message")
    for key in msg:
        if key not in REQUEST_KEYS:
            raise DataError(f"unknown key (expected some of {sorted(REQUEST_KEYS)})", field=_key_name(key))
    reset = _bool(msg.get("reset", False), "reset")
    plan = _bool(msg.get("plan", True), "plan")
    seed = _int(msg.get("seed", 0), "seed")
    replan = _int(msg["replan"], "replan") if "replan" in msg else None
    episode = msg.get("episode")
    if episode is not None and (isinstance(episode, bool) or not isinstance(episode, (str, int))):
        raise DataError(f"expected a string or integer id, got {type(episode).__name__}", field="episode")
    if "images" not in msg and "state" not in msg and reset:
        return Request(None, None, False, 0.0, episode, True, False, seed, replan)
    images, state = msg.get("images"), msg.get("state")
    if not isinstance(images, dict):
        raise DataError("missing or not a map {camera: HxWx3 uint8}", field="images")
    for name in images:
        if name not in cameras:
            raise DataError(f"unknown camera (this rig has {sorted(cameras)})", field=f"images.{_key_name(name)}")
    frames = {}
    for name, shape in cameras.items():
        if name not in images:
            raise DataError("camera image missing", field=f"images.{name}")
        img = images[name]
        if not isinstance(img, np.ndarray):
            raise DataError(f"expected a numpy array, got {type(img).__name__}", field=f"images.{name}")
        if img.dtype != np.uint8:
            raise DataError(f"expected uint8 RGB, got {img.dtype}", field=f"images.{name}")
        if img.shape != shape:
            raise DataError(f"expected shape {shape} (H, W, 3), got {img.shape}", field=f"images.{name}")
        frames[name] = img
    if not isinstance(state, dict):
        raise DataError("missing or not a map", field="state")
    for key in state:
        if key not in STATE_KEYS:
            raise DataError(f"unknown key (expected some of {sorted(STATE_KEYS)})", field=f"state.{_key_name(key)}")
    pose = _tcp_pose(state)
    if "gripper_closed" not in state:
        raise DataError("missing (the last binary gripper command)", field="state.gripper_closed")
    closed = _bool(state["gripper_closed"], "state.gripper_closed")
    if "gripper_width" not in state:
        raise DataError("missing (measured finger opening, m)", field="state.gripper_width")
    width = float(_finite_array(state["gripper_width"], (), "state.gripper_width"))
    if not 0 <= width <= MAX_GRIPPER_WIDTH_M:
        raise DataError(f"width {width} m is outside [0, {MAX_GRIPPER_WIDTH_M:g}] m", field="state.gripper_width")
    return Request(frames, pose, closed, width, episode, reset, plan, seed, replan)


# --- the service (no network) ------------------------------------------------------------------------------


class _RobotStateView:
    """What PolicyObserver reads from a SimWorld (task, TCP pose, gripper width), set from a request."""

    def __init__(self, task) -> None:
        self.task = task
        self.pose, self.width = np.eye(4), 0.0

    def tcp_pose(self) -> np.ndarray:
        return self.pose

    def gripper_width(self) -> float:
        return self.width


@dataclass
class _ImageSize:
    """Stands in for the renderer PolicyObserver rescales the rig to: the cameras' own size."""

    width: int
    height: int


def infer_task(policy) -> str:
    """The task a policy artifact was trained on: its config's "task", else the one task whose objects
    are exactly the policy's obj_<name>_* state columns."""
    config = getattr(policy, "artifact_config", {}) or {}
    if config.get("task"):
        return str(config["task"])
    names = {c.split("_")[1] for c in policy.state_columns if c.startswith("obj_") and c.count("_") >= 2}
    matches = [t for t in TASK_NAMES if names and set(get_task(t).objects) == names]
    if len(matches) != 1:
        raise DataError("cannot tell the policy's task from its state columns; pass --task", field="task")
    return matches[0]


class PolicySession:
    """One client's episode state: perception (hold-last object points) and the observation history."""

    def __init__(self, service: "PolicyService") -> None:
        s = self.service = service
        self.robot = _RobotStateView(s.task)
        first = s.rig.cameras[sorted(s.rig.cameras)[0]]
        self.observer = PolicyObserver(s.policy, self.robot, _ImageSize(first.width, first.height), s.rig, s.cfg,
                                       s.state_kind, segmenter=s.segmenter)
        if len({(c.width, c.height) for c in s.rig.cameras.values()}) > 1:
            self.observer.perceiver.rig = s.rig  # cameras of different sizes: images come at each one's own size
        self.episode: Any = None
        self.history: list[np.ndarray] = []
        self.plans = 0

    def reset(self, episode: Any = None) -> None:
        self.observer.reset()
        self.history, self.plans, self.episode = [], 0, episode

    def handle(self, raw: bytes) -> dict:
        """A reply map for one request message (an error reply for bad input; state unchanged then)."""
        t0 = time.perf_counter()
        try:
            msg = unpack(raw)
            t1 = time.perf_counter()
            req = check_request(msg, self.service.camera_shapes)
            t2 = time.perf_counter()
        except DataError as exc:
            return {"error": {"field": exc.field, "message": exc.message}}
        except Exception as exc:  # a bug in the checks, not bad input: log it, answer, keep serving
            log.exception("policy server: request check failed")
            return {"error": {"field": None, "message": f"internal error: {type(exc).__name__}: {exc}"}}
        with self.service.lock:
            try:
                reply = self._serve(req)
            except Exception as exc:  # a real failure: log it, answer, keep serving
                log.exception("policy server: request failed")
                return {"error": {"field": getattr(exc, "field", None), "message": f"{type(exc).__name__}: {exc}"}}
        t_end = time.perf_counter()
        timing = reply.setdefault("timing_ms", {})
        timing.update(decode=(t1 - t0) * 1e3, validate=(t2 - t1) * 1e3, total=(t_end - t0) * 1e3)
        return reply

    def _serve(self, req: Request) -> dict:
        if req.reset or (req.episode is not None and req.episode != self.episode):
            self.reset(req.episode)
        if req.frames is None:
            return {"reset": True, "episode": self.episode}
        policy = self.service.policy
        t0 = time.perf_counter()
        self.robot.pose, self.robot.width = req.tcp_pose, req.gripper_width
        obs, _ = self.observer.from_frames(req.frames, req.gripper_closed)
        self.history = (self.history + [obs])[-policy.n_obs_steps:]
        t1 = time.perf_counter()
        if not req.plan:
            return {"observed": True, "history": len(self.history), "episode": self.episode,
                    "timing_ms": {"perception": (t1 - t0) * 1e3, "policy": 0.0}}
        replan = self.plans if req.replan is None else req.replan
        seed = noise_seed(req.seed, replan)

        actions = np.asarray(plan_actions(policy, np.stack(self.history), seed), dtype=np.float32)
        if not np.isfinite(actions).all():  # never hand a robot a NaN target
            raise RuntimeError("the policy returned non-finite actions for this observation")
        t2 = time.perf_counter()
        self.plans = replan + 1
        cfg = self.service.cfg
        poses = plan_targets(actions, policy.action_columns, self.service.rig, cfg.track_smooth_window)
        # The gripper command as the bench's executor gives it (runtime.executor): from the robot's last command,
        # with the hysteresis the policy's artifact records (bench v5; v4 artifacts: value > 0.5).
        closed = gripper_commands(gripper_values(actions, policy.action_columns), req.gripper_closed,
                                  cfg.gripper_close_above, cfg.gripper_open_below)
        return {"actions": actions, "action_columns": list(policy.action_columns),
                "tcp_targets": np.stack([T for T, _ in poses]),
                "gripper_closed": np.array(closed, dtype=bool),
                "noise_seed": seed, "replan": replan, "episode": self.episode,
                "timing_ms": {"perception": (t1 - t0) * 1e3, "policy": (t2 - t1) * 1e3}}


class PolicyService:
    """A loaded policy + rig + task, shared by every session."""

    def __init__(self, policy, rig, task: Optional[str] = None, *, image_size: Optional[int] = None) -> None:
        self.policy, self.rig = policy, rig
        task = task or infer_task(policy)
        if task not in TASK_NAMES:
            raise DataError(f"unknown task {task!r} (known: {', '.join(TASK_NAMES)})", field="task")
        self.task = get_task(task)
        method = policy.cfg.method
        if method not in METHOD_TABLE:
            raise DataError(f"unknown method {method!r} in the policy's config", field="train.method")
        self.method, self.state_kind = method, METHOD_TABLE[method].state_kind
        # The masked-image sides the image policy was trained on (an explicit image_size overrides).
        self.cfg = rollout_config_for(policy, self.state_kind,
                                      **({} if image_size is None else {"image_size": int(image_size)}))
        self.segmenter = make_segmenter_for(task, self.cfg)
        self.camera_shapes = {name: (cam.height, cam.width, 3) for name, cam in sorted(rig.cameras.items())}
        self.lock = threading.Lock()

    @classmethod
    def from_paths(cls, policy_dir, rig_path, task: Optional[str] = None) -> "PolicyService":
        return cls(DiffusionPolicy.load(policy_dir), load_rig(rig_path), task)

    def metadata(self) -> dict:
        p = self.policy
        return {"server": "xdiff-policy-server", "protocol": PROTOCOL, "task": self.task.name, "method": self.method,
                "state_kind": self.state_kind, "cameras": {n: list(s) for n, s in self.camera_shapes.items()},
                "n_obs_steps": int(p.n_obs_steps), "n_action_steps": int(p.cfg.chunk.n_action_steps),
                "horizon": int(p.cfg.chunk.horizon), "action_columns": list(p.action_columns),
                "state_columns": list(p.state_columns)}

    def session(self) -> PolicySession:
        return PolicySession(self)


# --- the websocket server ----------------------------------------------------------------------------------

DEFAULT_MAX_CONNECTIONS = 8
DEFAULT_MAX_RATE = 100.0  # messages per second per connection (a 10 Hz robot sends about 20)
DEFAULT_MAX_BURST = 100
DEFAULT_MAX_QUEUE = 4  # received messages a connection may have waiting


def default_max_message_bytes(camera_shapes: dict[str, tuple[int, int, int]]) -> int:
    """Twice the pixels of one request (every camera's uint8 image) plus 1 MiB for the rest."""
    return 2 * sum(int(np.prod(s)) for s in camera_shapes.values()) + 2**20


class RateLimit:
    """A token bucket: `burst` messages at once, `rate` per second on average."""

    def __init__(self, rate: float, burst: int, clock=time.monotonic) -> None:
        if not rate > 0 or int(burst) < 1:
            raise ValueError(f"rate limit needs rate > 0 and burst >= 1, got {rate}, {burst}")
        self.rate, self.burst, self._clock = float(rate), int(burst), clock
        self._tokens, self._t = float(burst), clock()

    def allow(self) -> bool:
        now = self._clock()
        self._tokens = min(float(self.burst), self._tokens + (now - self._t) * self.rate)
        self._t = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


class PolicyServer:
    """Serves a PolicyService over websockets (one session per connection).

    `start()` runs it in a background thread (tests, benches); `serve_forever()` blocks (the CLI).
    port 0 picks a free port; `port` is the bound one.

    Limits (each answered with a clear error, see the module docstring): `max_connections` open at once
    (one more gets an error reply with field "connection" and close code 1013); `max_rate` messages per
    second per connection with bursts of `max_burst` (None: no rate limit; an excess message gets an error
    reply with field "rate" and is not served); `max_message_bytes` per message (default
    `default_max_message_bytes`; websockets closes with 1009 from the frame header, before reading the
    payload); `max_queue` received messages buffered per connection. So the server holds at most about
    max_connections * (max_queue + 2) * max_message_bytes of messages.
    """

    def __init__(self, service: PolicyService, host: str = "127.0.0.1", port: int = 8000, *,
                 max_connections: int = DEFAULT_MAX_CONNECTIONS, max_rate: Optional[float] = DEFAULT_MAX_RATE,
                 max_burst: int = DEFAULT_MAX_BURST, max_message_bytes: Optional[int] = None,
                 max_queue: int = DEFAULT_MAX_QUEUE, clock=time.monotonic) -> None:
        if int(max_connections) < 1 or int(max_queue) < 1:
            raise ValueError(f"max_connections and max_queue must be >= 1, got {max_connections}, {max_queue}")
        if max_rate is not None:
            RateLimit(max_rate, max_burst)  # the same check as each connection's
        self.service = service
        self.max_connections, self.max_rate, self.max_burst = int(max_connections), max_rate, int(max_burst)
        self.max_message_bytes = int(max_message_bytes or default_max_message_bytes(service.camera_shapes))
        self._clock = clock
        self._open = 0
        self._open_lock = threading.Lock()
        self._server = serve(self._handler, host, int(port), max_size=self.max_message_bytes,
                             max_queue=int(max_queue), compression=None)
        self.host = host
        self.port = int(self._server.socket.getsockname()[1])
        self._thread: Optional[threading.Thread] = None

    @property
    def open_connections(self) -> int:
        return self._open

    def limits(self) -> dict:
        return {"max_connections": self.max_connections, "max_rate": self.max_rate, "max_burst": self.max_burst,
                "max_message_bytes": self.max_message_bytes}

    def _handler(self, ws) -> None:
        with self._open_lock:
            busy = self._open >= self.max_connections
            if not busy:
                self._open += 1
        if busy:
            message = (f"server busy: {self.max_connections} connections are open, the limit "
                       f"(max_connections); close one or retry later")
            try:
                ws.send(pack({"error": {"field": "connection", "message": message}}))
                ws.close(CloseCode.TRY_AGAIN_LATER, "too many connections")
            except ConnectionClosed:
                pass
            return
        try:
            self._serve_connection(ws)
        finally:
            with self._open_lock:
                self._open -= 1

    def _serve_connection(self, ws) -> None:
        session = self.service.session()
        rate = None if self.max_rate is None else RateLimit(self.max_rate, self.max_burst, self._clock)
        try:
            ws.send(pack({**self.service.metadata(), "limits": self.limits()}))
            for raw in ws:
                if rate is not None and not rate.allow():
                    reply = {"error": {"field": "rate", "message": (
                        f"over the rate limit of {self.max_rate:g} messages/s (bursts of {self.max_burst}): "
                        "this message was not served; slow down")}}
                elif isinstance(raw, str):
                    reply = {"error": {"field": "message", "message": "send binary msgpack, not text"}}
                else:
                    reply = session.handle(raw)
                ws.send(pack(reply))
        except ConnectionClosed:
            pass

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def start(self) -> "PolicyServer":
        self._thread = threading.Thread(target=self._server.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None

    def __enter__(self) -> "PolicyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
