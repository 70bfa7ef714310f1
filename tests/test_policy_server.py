"""The websocket policy server: same actions as the in-process rollout, clear errors for bad input."""

import numpy as np
import pytest
import torch

from pipeline.errors import DataError
from pipeline.runtime.observer import quat_wxyz
from pipeline.eval.starts import initial_state
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.episode import run_rollout
from builders.synthetic_policy import few_step_policy
from pipeline.geometry.rig import rig_from_json, write_rig
from pipeline.learning.policy import DiffusionPolicy
from pipeline.serve import PolicyClient, PolicyServer, ServerError, pack, run_rollout_via_server, unpack
from pipeline.serve.client import robot_state
from pipeline.serve.server import PolicyService
from pipeline.sim.generate import rig_truth
from pipeline.sim.render import CameraRenderer
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

TASK = "push_plate"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A 2-step policy saved as an artifact, the true rig, and a server on a free port (own policy copy)."""
    folder = tmp_path_factory.mktemp("policy_server")
    world = SimWorld(get_task(TASK))
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    few_step_policy(TASK).save(folder / "policy")
    write_rig(folder / "rig.json", rig)
    service = PolicyService.from_paths(folder / "policy", folder / "rig.json")  # task from the state columns
    renderer = CameraRenderer(world)
    with PolicyServer(service, "127.0.0.1", 0) as server:
        yield world, renderer, rig, folder, server
    renderer.close()


class _Recording:
    """The policy, with every predict_action result kept."""

    def __init__(self, policy):
        self.policy, self.actions = policy, []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def predict_action(self, obs, **kwargs):
        out = self.policy.predict_action(obs, **kwargs)
        self.actions.append(out)
        return out


def test_rollout_through_the_server_equals_the_in_process_rollout(setup):
    world, renderer, rig, folder, server = setup
    state = initial_state(TASK, 1, 7)
    cfg = RolloutConfig(timeout_factor=0.2)
    local = _Recording(DiffusionPolicy.load(folder / "policy"))
    expected = run_rollout(local, world, renderer, rig, state, rollout=1, seed=5, cfg=cfg)
    tcp_expected = world.tcp_pose().copy()
    plans = []
    with PolicyClient("127.0.0.1", server.port) as client:
        assert client.metadata["task"] == TASK and client.metadata["n_action_steps"] == 8
        got = run_rollout_via_server(client, world, renderer, state, rollout=1, seed=5, cfg=cfg, plans=plans)
    assert got.to_dict() == expected.to_dict()
    assert np.array_equal(world.tcp_pose(), tcp_expected)
    assert len(plans) == len(local.actions) >= 3
    for reply, actions in zip(plans, local.actions):
        assert reply["actions"].shape == (8, 10) and reply["actions"].dtype == np.float32
        assert np.array_equal(reply["actions"], actions)
        assert reply["tcp_targets"].shape == (8, 4, 4) and reply["gripper_closed"].shape == (8,)
        assert set(reply["timing_ms"]) >= {"decode", "validate", "perception", "policy", "total"}
    # A different seed plans differently (the seed really reaches the sampler).
    with PolicyClient("127.0.0.1", server.port) as client:
        other = []
        run_rollout_via_server(client, world, renderer, state, rollout=1, seed=6, cfg=cfg, plans=other)
    assert not np.array_equal(other[0]["actions"], plans[0]["actions"])


def _good_request(world, renderer, rig):
    frames = {c: renderer.rgb(c, world.data) for c in sorted(rig.cameras)}
    return {"images": frames, "state": robot_state(world, False), "episode": "e0", "seed": 2, "replan": 0}


def test_bad_requests_name_the_field_and_the_server_stays_up(setup):
    world, renderer, rig, folder, server = setup
    world.reset(HOME_Q, 0.08)
    good = _good_request(world, renderer, rig)
    cams = sorted(rig.cameras)
    nan_pose = good["state"]["tcp_pose"].copy()
    nan_pose[0, 3] = np.nan
    bad = [
        ({**good, "images": {**good["images"], cams[0]: good["images"][cams[0]][::2]}}, f"images.{cams[0]}"),
        ({**good, "images": {**good["images"], cams[0]: good["images"][cams[0]].astype(np.float32)}},
         f"images.{cams[0]}"),
        ({**good, "images": {cams[0]: good["images"][cams[0]]}}, f"images.{cams[1]}"),
        ({**good, "images": {**good["images"], "wrist": good["images"][cams[0]]}}, "images.wrist"),
        ({**good, "state": {**good["state"], "tcp_pose": nan_pose}}, "state.tcp_pose"),
        ({**good, "state": {**good["state"], "gripper_width": float("nan")}}, "state.gripper_width"),
        ({**good, "state": {k: v for k, v in good["state"].items() if k != "gripper_closed"}},
         "state.gripper_closed"),
        ({**good, "state": {**good["state"], "joint_q": np.zeros(7)}}, "state.joint_q"),
        ({**good, "action_horizon": 4}, "action_horizon"),
        ({**good, "seed": -1}, "seed"),
    ]
    with PolicyClient("127.0.0.1", server.port) as client:
        for request, field in bad:
            reply = client.request(request)
            assert "actions" not in reply and reply["error"]["field"] == field, (field, reply)
            assert reply["error"]["message"]
        client._ws.send(b"\xc1 not msgpack")
        assert unpack(client._ws.recv())["error"]["field"] == "message"
        with pytest.raises(ServerError) as info:
            client.infer(bad[4][0])
        assert info.value.field == "state.tcp_pose"
        after_errors = client.infer(good)
    with PolicyClient("127.0.0.1", server.port) as fresh:  # bad requests left the session untouched
        expected = fresh.infer(good)
    assert after_errors["actions"].shape == (8, 10)
    assert np.array_equal(after_errors["actions"], expected["actions"])


def test_pose_as_position_and_quaternion_and_reset(setup):
    world, renderer, rig, folder, server = setup
    world.reset(HOME_Q, 0.08)
    good = _good_request(world, renderer, rig)
    T = good["state"]["tcp_pose"]
    with PolicyClient("127.0.0.1", server.port) as client:
        a = client.infer(good)
        observed = client.infer({**good, "plan": False})
        assert observed["observed"] and observed["history"] == 2
        client.reset()
        quat_state = {"tcp_position": T[:3, 3], "tcp_quat_wxyz": quat_wxyz(T[:3, :3]),
                      "gripper_closed": False, "gripper_width": good["state"]["gripper_width"]}
        b = client.infer({**good, "state": quat_state})
        bad_quat = client.request({**good, "state": {**quat_state, "tcp_quat_wxyz": np.array([2.0, 0, 0, 0])}})
    assert bad_quat["error"]["field"] == "state.tcp_quat_wxyz"
    np.testing.assert_allclose(b["actions"], a["actions"], atol=1e-4)
    np.testing.assert_allclose(b["tcp_targets"][:, 3], np.tile([0, 0, 0, 1.0], (8, 1)))


def test_msgpack_numpy_round_trip_is_bit_exact():
    rng = np.random.default_rng(0)
    msg = {"a": rng.normal(size=(3, 4)), "b": rng.integers(0, 255, (5, 6, 3), dtype=np.uint8),
           "c": {"d": np.array([True, False]), "e": np.float32(1.5), "f": [1, "x", None]},
           "g": np.asfortranarray(rng.normal(size=(4, 3)).astype(np.float32)), "h": np.zeros((0, 7))}
    back = unpack(pack(msg))
    for k in ("a", "b", "g", "h"):
        assert back[k].dtype == msg[k].dtype and np.array_equal(back[k], msg[k])
    assert np.array_equal(back["c"]["d"], msg["c"]["d"]) and back["c"]["e"] == np.float32(1.5)
    assert back["c"]["f"] == [1, "x", None]
    import msgpack

    short = msgpack.packb({"__ndarray__": True, "dtype": "<f8", "shape": [3], "data": b"\0" * 16})
    with pytest.raises(DataError) as info:
        unpack(short)
    assert info.value.field == "message"
    objects = msgpack.packb({"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"\0" * 8})
    with pytest.raises(DataError):
        unpack(objects)
    with pytest.raises(TypeError):
        pack({"x": np.array([object()])})


def test_serve_command_reports_a_bad_policy_folder_without_a_traceback(setup, tmp_path):
    from click.testing import CliRunner

    from pipeline.cli.serve_commands import serve_command

    world, renderer, rig, folder, server = setup
    result = CliRunner().invoke(serve_command, ["--policy", str(tmp_path / "missing"), "--rig",
                                                str(folder / "rig.json"), "--port", "0"])
    assert result.exit_code == 1 and "Error:" in result.output and "Traceback" not in result.output


def test_serve_command_serves_a_request_from_a_subprocess(setup):
    """`xdiff serve` as its own process: bit-equal actions to the in-thread server for one request."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    world, renderer, rig, folder, server = setup
    world.reset(HOME_Q, 0.08)
    good = _good_request(world, renderer, rig)
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, str(root / "pipeline" / "cli" / "serve_commands.py"), "--policy",
                             str(folder / "policy"), "--rig", str(folder / "rig.json"), "--port", "0",
                             "--threads", str(torch.get_num_threads())],  # as the in-thread server computes
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(root)})
    try:
        port = None
        for line in proc.stderr:
            m = re.search(r"on ws://127\.0\.0\.1:(\d+)", line)
            if m:
                port = int(m.group(1))
                break
        assert port is not None, "server did not start"
        import threading

        # Keep reading the server's log so a full pipe never blocks it (it would then not see SIGTERM either).
        threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
        with PolicyClient("127.0.0.1", port) as client:
            got = client.infer(good)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:  # a loaded machine: never leave the server running
            proc.kill()
            proc.wait()
    with PolicyClient("127.0.0.1", server.port) as client:
        expected = client.infer(good)
    assert np.array_equal(got["actions"], expected["actions"])
