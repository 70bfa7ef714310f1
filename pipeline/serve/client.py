"""The policy server's client, and a simulated rollout driven through it.

`PolicyClient(host, port)`: `infer(obs)` sends one request (see pipeline/serve/server.py for the
fields) and returns the reply; an error reply raises `ServerError` naming the field (a server at its
connection limit raises it from the constructor, field "connection"). `reset()` starts a new episode
on the server.

`run_rollout_via_server`: the simulator renders, the client sends, the server observes and plans.
It runs the closed-loop runtime's one episode loop (`pipeline.runtime.episode.run_episodes`, as
`run_rollout`: control, physics, success and failure modes) with the server as its planner, sends
every frame `run_rollout` observes (the frame of each re-plan with plan=True, the frame before it
with plan=False) and seeds each re-plan with (seed, replan index), so it gives the same actions as
`run_rollout` with the same seed.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from typing import Any, Optional

import numpy as np
from websockets.sync.client import connect

from pipeline.errors import DataError
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.episode import Episode, run_episode
from pipeline.serve.server import MAX_MESSAGE_BYTES, pack, unpack


class ServerError(DataError):
    """An error reply from the policy server (`field` names the request field it rejected)."""


class PolicyClient:
    """A websocket connection to `xdiff serve`; `metadata` is what the server sent on connect."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, *, connect_timeout: float = 30.0) -> None:
        self._stack = ExitStack()
        deadline = time.monotonic() + connect_timeout
        while True:  # the server may still be loading its policy
            try:
                self._ws = self._stack.enter_context(connect(
                    f"ws://{host}:{int(port)}", max_size=MAX_MESSAGE_BYTES, compression=None,
                    open_timeout=connect_timeout))
                break
            except (ConnectionRefusedError, OSError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.metadata: dict = unpack(self._ws.recv())
        if "error" in self.metadata:  # refused on connect (field "connection": the server is at its limit)
            err = self.metadata["error"]
            self.close()
            raise ServerError(f"policy server refused the connection: {err.get('message')}", field=err.get("field"))
        self.max_message_bytes = int((self.metadata.get("limits") or {}).get("max_message_bytes") or MAX_MESSAGE_BYTES)

    def request(self, obs: dict) -> dict:
        """One request; the reply as the server sent it (error replies included).

        A request over the server's message limit raises ServerError(field="message") unsent (the
        server would close the connection with code 1009)."""
        data = pack(obs)
        if len(data) > self.max_message_bytes:
            raise ServerError(f"request of {len(data)} bytes is over the server's limit of {self.max_message_bytes}",
                              field="message")
        self._ws.send(data)
        return unpack(self._ws.recv())

    def infer(self, obs: dict) -> dict:
        """The reply to `obs`; an error reply raises ServerError(message, field=...)."""
        reply = self.request(obs)
        if "error" in reply:
            err = reply["error"]
            raise ServerError(f"policy server rejected the request: {err.get('message')}", field=err.get("field"))
        return reply

    def reset(self, episode: Any = None) -> dict:
        """Start a new episode (perception state and observation history cleared)."""
        msg: dict = {"reset": True}
        if episode is not None:
            msg["episode"] = episode
        return self.infer(msg)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def robot_state(world, gripper_closed: bool) -> dict:
    """The request's `state` from a SimWorld (what a robot's control process would read)."""
    return {"tcp_pose": world.tcp_pose(), "gripper_closed": bool(gripper_closed),
            "gripper_width": float(world.gripper_width())}


class _PolicySpec:
    """The two policy attributes an `Episode` reads, from the server's metadata."""

    def __init__(self, metadata: dict) -> None:
        self.n_obs_steps = int(metadata["n_obs_steps"])
        self.action_columns = list(metadata["action_columns"])


class _RemoteObserver:
    """Stands in for PolicyObserver in an `Episode`: frames are observed on the server."""

    def __init__(self, client: PolicyClient, world, renderer, episode: Any) -> None:
        self.client, self.world, self.renderer, self.episode = client, world, renderer, episode
        self.cameras = tuple(sorted(client.metadata["cameras"]))
        self._reset = True

    def reset(self) -> None:
        self._reset = True

    def render(self) -> dict[str, np.ndarray]:
        return {c: self.renderer.rgb(c, self.world.data) for c in self.cameras}

    def send(self, frames: dict, gripper_closed: bool, *, plan: bool, seed: int = 0, replan: int = 0) -> dict:
        msg = {"images": frames, "state": robot_state(self.world, gripper_closed), "episode": self.episode,
               "reset": self._reset, "plan": bool(plan)}
        if plan:
            msg.update(seed=int(seed), replan=int(replan))
        self._reset = False
        return self.client.infer(msg)

    def from_frames(self, frames: dict, gripper_closed: bool) -> tuple[None, np.ndarray]:
        self.send(frames, gripper_closed, plan=False)
        return None, frames[self.cameras[0]]


def run_rollout_via_server(client: PolicyClient, world, renderer, state: dict, *, rollout: int = 0, seed: int = 0,
                           cfg=None, record: bool = False, episode: Any = None,
                           plans: Optional[list] = None):
    """One closed-loop episode, planned by the server: the same RolloutResult as `run_rollout`.

    plans: if a list, each plan reply (actions, tcp_targets, timing_ms, ...) is appended to it.
    """
    cfg = cfg or RolloutConfig()
    if world.task.name != client.metadata["task"]:
        raise DataError(f"the server plans for {client.metadata['task']}, the world is {world.task.name}",
                        field="task")
    observer = _RemoteObserver(client, world, renderer, f"rollout-{rollout}" if episode is None else episode)
    ep = Episode(_PolicySpec(client.metadata), world, observer, state, rollout=rollout, seed=seed, cfg=cfg,
                 record=record)

    def plan(episodes) -> list[np.ndarray]:
        """The re-plan frame goes to the server with plan=True; its reply carries the actions."""
        out = []
        for e in episodes:
            frames = observer.render()
            reply = observer.send(frames, e.gripper_closed, plan=True, seed=e.seed, replan=e.replan)
            if e.record:
                e.video.append(frames[observer.cameras[0]])
            if plans is not None:
                plans.append(reply)
            out.append(np.asarray(reply["actions"]))
        return out

    return run_episode(ep, plan, observe_plan_frame=False)
