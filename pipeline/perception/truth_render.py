"""Evaluation only: rebuild a simulated demo's scene per frame and render object masks with MuJoCo.

Two things the stored truth masks do not give:
- the masks with the robot and the hand removed, so a frame's visible fraction of an object is
  visible pixels / pixels it shows with no embodiment in the scene ("at least half visible" in the
  accuracy target measures occlusion by the hand or the arm; an object's own scene, such as the
  drawer inside its cabinet or the plate under the pan, is its normal appearance);
- exact per-body labels: the simulator's stored masks map a geom to an object when its body name
  *starts with* the object name, so for pan_on_plate every `panda_*` robot link is labelled `pan`.
  Here a geom belongs to an object only if its body is exactly that object's body.
The scene is rebuilt from the truth trajectory (object poses, human hand pose) and, for robot demos,
from the logged joint positions and gripper width in episode.parquet.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pandas as pd

from pipeline.errors import DataError
from pipeline.sim.scene import HAND_PARK, ROBOT_PARK_Q, SimWorld
from pipeline.sim.tasks import get_task


class TruthRenderer:
    def __init__(self, task_name: str) -> None:
        self.task = get_task(task_name)
        self.world = SimWorld(self.task)
        m = self.world.model
        cam = self.world.cameras[0]
        self.renderer = mujoco.Renderer(m, cam.height, cam.width)
        self.body_ids = [m.body(name).id for name in self.task.objects]
        self.geom_object = np.zeros(m.ngeom + 1, dtype=np.uint8)
        for idx, bid in enumerate(self.body_ids, start=1):
            self.geom_object[np.nonzero(m.geom_bodyid == bid)[0]] = idx
        self._group0 = m.geom_group.copy()

    def set_frame(self, row: pd.Series, robot_q: np.ndarray | None, gripper_width: float | None) -> None:
        w, m, d = self.world, self.world.model, self.world.data
        if robot_q is not None:
            w.set_robot(robot_q, gripper_width)
            d.mocap_pos[w.hand_mocap] = HAND_PARK
        else:
            w.set_robot(ROBOT_PARK_Q, 0.08)
            pose = np.eye(4)
            pose[:3, 3] = [row["hand_pos_x"], row["hand_pos_y"], row["hand_pos_z"]]
            q = np.array([row["hand_quat_w"], row["hand_quat_x"], row["hand_quat_y"], row["hand_quat_z"]])
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, q)
            pose[:3, :3] = mat.reshape(3, 3)
            w.set_hand(pose)
        for name, bid in zip(self.task.objects, self.body_ids):
            pos = np.array([row[f"obj_{name}_{a}"] for a in "xyz"])
            quat = np.array([row[f"obj_{name}_{a}"] for a in ("qw", "qx", "qy", "qz")])
            mocap = m.body_mocapid[bid]
            jnt = m.body_jntadr[bid]
            if mocap >= 0:
                d.mocap_pos[mocap], d.mocap_quat[mocap] = pos, quat
            elif jnt >= 0 and m.jnt_type[jnt] == mujoco.mjtJoint.mjJNT_FREE:
                adr = m.jnt_qposadr[jnt]
                d.qpos[adr:adr + 3], d.qpos[adr + 3:adr + 7] = pos, quat
            elif jnt >= 0 and m.jnt_type[jnt] == mujoco.mjtJoint.mjJNT_SLIDE:
                parent = m.body_parentid[bid]
                mujoco.mj_kinematics(m, d)
                axis_world = d.xmat[parent].reshape(3, 3) @ m.jnt_axis[jnt]
                rest = d.xpos[parent] + d.xmat[parent].reshape(3, 3) @ m.body_pos[bid]
                d.qpos[m.jnt_qposadr[jnt]] = float(axis_world @ (pos - rest))
        mujoco.mj_kinematics(m, d)

    def _render_seg(self, camera: str, hide_embodiment: bool = False) -> np.ndarray:
        m = self.world.model
        opt = mujoco.MjvOption()
        if hide_embodiment:
            m.geom_group[self.world.robot_geoms] = 5
            m.geom_group[self.world.hand_geoms] = 5
            opt.geomgroup[:] = [1, 1, 1, 1, 1, 0]
        self.renderer.enable_segmentation_rendering()
        self.renderer.update_scene(self.world.data, camera=camera, scene_option=opt)
        seg = self.renderer.render()
        m.geom_group[:] = self._group0
        ids, types = seg[..., 0], seg[..., 1]
        ok = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        out = np.zeros(ids.shape, dtype=np.uint8)
        out[ok] = self.geom_object[ids[ok]]
        return out

    def labels(self, camera: str) -> np.ndarray:
        """(H, W) uint8 object ids with exact body matching."""
        return self._render_seg(camera)

    def without_embodiment(self, camera: str) -> np.ndarray:
        """(H, W) uint8 object ids with the robot and the hand hidden."""
        return self._render_seg(camera, hide_embodiment=True)

    def close(self) -> None:
        self.renderer.close()


def robot_joints(episode: pd.DataFrame, frame: int, demo: str) -> tuple[np.ndarray, float]:
    rows = episode.index[episode["frame"] == frame]
    if len(rows) == 0:
        raise DataError(f"frame {frame} is not in episode.parquet", demo=demo, field="frame")
    row = episode.loc[rows[0]]
    return np.array([row[f"joint_pos_{i}"] for i in range(7)], dtype=float), float(row["gripper_width"])
