"""A websocket policy server (openpi-style, msgpack-numpy messages) and its client.

`PolicyServer` (server.py) serves a `DiffusionPolicy` artifact: requests carry camera images and the
robot state; perception and the observation history run on the server with the rollout code
(`pipeline.runtime.observer.PolicyObserver`); replies carry the action chunk and server-side timing.
`PolicyClient` (client.py) is the robot-side client; `run_rollout_via_server` drives one simulated
rollout through it.
"""

from pipeline.serve.client import PolicyClient, ServerError, run_rollout_via_server
from pipeline.serve.server import PolicyServer, pack, unpack

__all__ = ["PolicyClient", "PolicyServer", "ServerError", "pack", "run_rollout_via_server", "unpack"]
