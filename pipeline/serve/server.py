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
  ``tcp_targets`` (n_action_steps, 4, 4) and ``gripper_closed`` (n_action_steps,) bool, ``noise_seed``,
  ``replan``, and ``timing_ms`` (server-side milliseconds per phase: decode, validate, perception,
  policy, total). Bad input: ``error`` {``field``, ``message``}; the session's state is unchanged.

Each connection is one session with its own perception state and observation history, built by
`pipeline.eval.rollout.PolicyObserver` (segmentation, triangulated object state, the state row)
exactly as in simulated rollouts. Requests are served one at a time (one lock), so replies do
not depend on how many clients are connected.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Optional

import msgpack
import numpy as np

from pipeline.errors import DataError

log = logging.getLogger(__name__)

PROTOCOL = 1
MAX_MESSAGE_BYTES = 256 * 1024 * 1024

# --- msgpack-numpy ------------------------------------------------------------------------------------

_ARRAY_KEY, _SCALAR_KEY = "__ndarray__", "__npgeneric__"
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


def _decode(obj: dict) -> Any:
    if obj.get(_ARRAY_KEY) is True or obj.get(_SCALAR_KEY) is True:
        try:
            dtype = np.dtype(obj["dtype"])
            if dtype.name not in _DTYPES:
                raise ValueError(f"dtype {dtype} not allowed")
            data = obj["data"]
            if not isinstance(data, bytes):
                raise ValueError("data is not bytes")
            if obj.get(_SCALAR_KEY) is True:
                if len(data) != dtype.itemsize:
                    raise ValueError(f"{len(data)} bytes for a {dtype} scalar")
                return np.frombuffer(data, dtype=dtype)[0]
            shape = tuple(int(s) for s in obj["shape"])
            if any(s < 0 for s in shape) or int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
                raise ValueError(f"{len(data)} bytes do not fill shape {shape} of {dtype}")
            return np.frombuffer(data, dtype=dtype).reshape(shape)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"malformed numpy array in the message: {exc}", field="message") from exc
    return obj


def pack(obj: Any) -> bytes:
    """msgpack bytes; numpy arrays and scalars as {"__ndarray__"/"__npgeneric__", dtype, shape, data}."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Inverse of `pack` (arrays come back read-only, sharing the message buffer)."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except DataError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        raise DataError(f"not a msgpack message: {exc}", field="message") from exc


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
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"not a numeric array ({exc})", field=name) from exc
    if arr.shape != shape:
        raise DataError(f"expected shape {shape}, got {arr.shape}", field=name)
    if not np.isfinite(arr).all():
        raise DataError("contains NaN or infinite values", field=name)
    return arr


def _int(value: Any, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or int(value) < 0:
        raise DataError(f"expected a non-negative integer, got {value!r}", field=name)
    return int(value)


def _bool(value: Any, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise DataError(f"expected true or false, got {value!r}", field=name)
    return bool(value)


def _tcp_pose(state: dict) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    if "tcp_pose" in state:
        if "tcp_position" in state or "tcp_quat_wxyz" in state:
            raise DataError("give tcp_pose or tcp_position + tcp_quat_wxyz, not both", field="state.tcp_pose")
        T = _finite_array(state["tcp_pose"], (4, 4), "state.tcp_pose")
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            raise DataError(f"last row is {T[3].tolist()}, not [0, 0, 0, 1]", field="state.tcp_pose")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise DataError("rotation block is not a rotation matrix", field="state.tcp_pose")
        return np.array(T)
    for name in ("tcp_position", "tcp_quat_wxyz"):
        if name not in state:
            raise DataError("missing (give tcp_pose, or tcp_position + tcp_quat_wxyz)", field=f"state.{name}")
    p = _finite_array(state["tcp_position"], (3,), "state.tcp_position")
    q = _finite_array(state["tcp_quat_wxyz"], (4,), "state.tcp_quat_wxyz")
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
            raise DataError(f"unknown key (expected some of {sorted(REQUEST_KEYS)})", field=str(key))
    reset = _bool(msg.get("reset", False), "reset")
    plan = _bool(msg.get("plan", True), "plan")
    seed = _int(msg.get("seed", 0), "seed")
    replan = _int(msg["replan"], "replan") if "replan" in msg else None
    episode = msg.get("episode")
    if episode is not None and not isinstance(episode, (str, int)):
        raise DataError(f"expected a string or integer id, got {type(episode).__name__}", field="episode")
    if "images" not in msg and "state" not in msg and reset:
        return Request(None, None, False, 0.0, episode, True, False, seed, replan)
    images, state = msg.get("images"), msg.get("state")
    if not isinstance(images, dict):
        raise DataError("missing or not a map {camera: HxWx3 uint8}", field="images")
    for name in images:
        if name not in cameras:
            raise DataError(f"unknown camera (this rig has {sorted(cameras)})", field=f"images.{name}")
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
            raise DataError(f"unknown key (expected some of {sorted(STATE_KEYS)})", field=f"state.{key}")
    pose = _tcp_pose(state)
    if "gripper_closed" not in state:
        raise DataError("missing (the last binary gripper command)", field="state.gripper_closed")
    closed = _bool(state["gripper_closed"], "state.gripper_closed")
    if "gripper_width" not in state:
        raise DataError("missing (measured finger opening, m)", field="state.gripper_width")
    width = float(_finite_array(state["gripper_width"], (), "state.gripper_width"))
    if width < 0:
        raise DataError(f"negative width {width}", field="state.gripper_width")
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
    from pipeline.sim.tasks import TASK_NAMES, get_task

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
        from pipeline.eval.rollout import PolicyObserver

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
        from pipeline.eval.rollout import noise_seed, plan_targets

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
        from pipeline.eval.rollout import plan_actions

        actions = np.asarray(plan_actions(policy, np.stack(self.history), seed), dtype=np.float32)
        t2 = time.perf_counter()
        self.plans = replan + 1
        poses = plan_targets(actions, policy.action_columns, self.service.rig,
                             self.service.cfg.track_smooth_window)
        return {"actions": actions, "action_columns": list(policy.action_columns),
                "tcp_targets": np.stack([T for T, _ in poses]),
                "gripper_closed": np.array([c for _, c in poses], dtype=bool),
                "noise_seed": seed, "replan": replan, "episode": self.episode,
                "timing_ms": {"perception": (t1 - t0) * 1e3, "policy": (t2 - t1) * 1e3}}


class PolicyService:
    """A loaded policy + rig + task, shared by every session."""

    def __init__(self, policy, rig, task: Optional[str] = None, *, image_size: Optional[int] = None) -> None:
        from pipeline.eval.rollout import make_segmenter_for, rollout_config_for
        from pipeline.learning.methods import METHOD_TABLE
        from pipeline.sim.tasks import TASK_NAMES, get_task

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
        from pipeline.geometry.rig import load_rig
        from pipeline.learning.policy import DiffusionPolicy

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


class PolicyServer:
    """Serves a PolicyService over websockets (one session per connection).

    `start()` runs it in a background thread (tests, benches); `serve_forever()` blocks (the CLI).
    port 0 picks a free port; `port` is the bound one.
    """

    def __init__(self, service: PolicyService, host: str = "127.0.0.1", port: int = 8000) -> None:
        from websockets.sync.server import serve

        self.service = service
        self._server = serve(self._handler, host, int(port), max_size=MAX_MESSAGE_BYTES, compression=None)
        self.host = host
        self.port = int(self._server.socket.getsockname()[1])
        self._thread: Optional[threading.Thread] = None

    def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        session = self.service.session()
        try:
            ws.send(pack(self.service.metadata()))
            for raw in ws:
                if isinstance(raw, str):
                    ws.send(pack({"error": {"field": "message", "message": "send binary msgpack, not text"}}))
                    continue
                ws.send(pack(session.handle(raw)))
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
