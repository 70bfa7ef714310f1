"""Symmetric copies of chunks: where a task's physics is mirror-symmetric, the mirror image of a robot chunk is a
motion the robot could have made from the mirrored start (issue 31, item 3).

A `Mirror` reflects the scene in a vertical plane of the robot's base frame through the base (the Panda and the
table are symmetric about it, so the mirrored scene is the same robot on the same table): every point's
coordinate along `normal` changes sign. A rotation R becomes M R S, with M the reflection in the base frame and S the
flip of one tool axis (`tool_flip`, a symmetry of the parallel gripper: its fingers are symmetric about both of its
tool planes), so the result is again a rotation (det +1) and a turn of the wrist changes direction.

bottle_upright: the scene mirrored in the robot's x-z plane maps a bottle at (x, y) with its neck at yaw theta to
one at (x, -y) with its neck at -theta, and the expert's pinch and turn (`bottle_upright._grasp_frames`) at theta
to exactly its pinch and turn at -theta (a +90 degree wrist turn becomes -90; tested). The 5 narrow robot demos only
ever see a positive neck yaw; their copies show the robot turning the other way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional, Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from pipeline.errors import DataError
from pipeline.learning.data import ChunkSet
from pipeline.schema import EE_ROT6D

AXES = {"x": 0, "y": 1, "z": 2}
INVARIANT_COLUMNS = {"gripper", "gripper_width"}  # scalars a reflection leaves as they are
POINT_PREFIXES = ("ee_pos_", "obj_", "kp_")  # <prefix>..._<x|y|z>: a point's coordinate in the base frame
ROTVEC_COLUMNS = ["ee_rotvec_x", "ee_rotvec_y", "ee_rotvec_z"]
QUAT_COLUMNS = ["ee_quat_x", "ee_quat_y", "ee_quat_z", "ee_quat_w"]
MIRROR_TAG = "~mirror"  # appended to a copy's demo id


@dataclass(frozen=True)
class Mirror:
    """Reflection in the vertical base-frame plane through the base whose normal is the `normal` axis."""
    normal: str  # "x" or "y": the base-frame axis whose coordinate changes sign
    tool_flip: str  # "x", "y" or "z": the tool axis flipped so the mirrored pose stays a rotation
    description: str = ""

    def __post_init__(self) -> None:
        if self.normal not in ("x", "y") or self.tool_flip not in AXES:
            raise ValueError(f"bad mirror {self}: normal must be 'x' or 'y' (a vertical plane), tool_flip an axis")

    @property
    def name(self) -> str:
        return f"mirror_{self.normal}(tool_{self.tool_flip})"

    def matrix(self) -> np.ndarray:
        m = np.eye(3)
        m[AXES[self.normal], AXES[self.normal]] = -1.0
        return m

    def tool_matrix(self) -> np.ndarray:
        s = np.eye(3)
        s[AXES[self.tool_flip], AXES[self.tool_flip]] = -1.0
        return s

    def rotation(self, rotations: np.ndarray) -> np.ndarray:
        """(..., 3, 3) rotations -> M R S."""
        return self.matrix() @ rotations @ self.tool_matrix()


# Tasks whose scene is symmetric about the robot's own x-z plane, with the transformation that says so. The other
# tasks' objects are not (the plate's cutlery slot, the pan's and the mug's handles point one way, the cabinet
# stands off-centre), so a mirrored robot chunk there would be a motion for a scene that does not exist.
TASK_SYMMETRIES: dict[str, Mirror] = {
    "bottle_upright": Mirror("y", "x", "the lying bottle mirrored in the robot's x-z plane: neck yaw theta -> -theta, "
                                       "the wrist turn +90 -> -90 degrees"),
}


def task_of_demos(demo_ids: Iterable[str]) -> Optional[str]:
    """The task every demo id `<task>-<robot|human>-NNNN` names, or None when they do not all name one."""
    tasks = set()
    for demo in demo_ids:
        for kind in ("-robot-", "-human-"):
            if kind in str(demo):
                tasks.add(str(demo).rsplit(kind, 1)[0])
                break
        else:
            return None
    return tasks.pop() if len(tasks) == 1 else None


def _axis_of(column: str) -> Optional[str]:
    tail = column.rsplit("_", 1)[-1]
    return tail if tail in AXES else None


def mirror_columns(values: np.ndarray, columns: Sequence[str], mirror: Mirror, *, where: str = "chunk") -> np.ndarray:
    """(..., C) rows whose last axis follows `columns` -> the mirrored rows (a new array).

    Points (ee_pos_*, obj_*_<x|y|z>, kp_*_<x|y|z>) are reflected, the TCP rotation (6D, axis-angle or quaternion
    columns) becomes M R S, the gripper stays. Any other column has no known mirror image: DataError naming it."""
    columns = list(columns)
    out = np.array(values, dtype=np.float64, copy=True)
    done: set[str] = set(INVARIANT_COLUMNS)
    for i, name in enumerate(columns):
        if name.startswith(POINT_PREFIXES) and _axis_of(name) is not None:
            done.add(name)
            if _axis_of(name) == mirror.normal:
                out[..., i] = -out[..., i]
    if all(c in columns for c in EE_ROT6D):
        idx = [columns.index(c) for c in EE_ROT6D]
        x_axis, y_axis = out[..., idx[:3]], out[..., idx[3:]]
        m, s = mirror.matrix(), np.diag(mirror.tool_matrix())
        # Columns of M R S: M R e_i s_i. The 6D form holds R's first two columns (the tool x and y axes).
        out[..., idx[:3]] = s[0] * (x_axis @ m.T)
        out[..., idx[3:]] = s[1] * (y_axis @ m.T)
        done.update(EE_ROT6D)
    for group, to_matrix, from_matrix in (
            (ROTVEC_COLUMNS, Rotation.from_rotvec, lambda r: r.as_rotvec()),
            (QUAT_COLUMNS, Rotation.from_quat, lambda r: r.as_quat())):
        if all(c in columns for c in group):
            idx = [columns.index(c) for c in group]
            flat = out[..., idx].reshape(-1, len(group))
            mats = mirror.rotation(to_matrix(flat).as_matrix())
            out[..., idx] = from_matrix(Rotation.from_matrix(mats)).reshape(out[..., idx].shape)
            done.update(group)
    unknown = [c for c in columns if c not in done]
    if unknown:
        raise DataError(f"{mirror.name} has no mirror image for column {unknown[0]!r} of the {where} "
                        f"(points, the TCP rotation and the gripper only)", field=unknown[0])
    return out


def symmetric_copy(chunks: ChunkSet, mirror: Mirror) -> ChunkSet:
    """Every chunk mirrored: states and actions both (a low-dim state; an image state has no column names to read).
    The copies keep their frames and embodiment; their demo ids end in MIRROR_TAG."""
    if len(chunks.obs_shape) != 1:
        raise DataError(f"symmetric copies need a low-dim state; these chunks hold {chunks.obs_shape} observations",
                        field="obs")
    obs = mirror_columns(chunks.obs.numpy(), chunks.state_columns, mirror, where="state")
    actions = mirror_columns(chunks.actions.numpy(), chunks.action_columns, mirror, where="actions")
    return ChunkSet(torch.as_tensor(obs, dtype=chunks.obs.dtype), torch.as_tensor(actions, dtype=chunks.actions.dtype),
                    chunks.is_robot.clone(), np.array([f"{d}{MIRROR_TAG}" for d in chunks.demo], dtype=object),
                    chunks.frame.copy(), list(chunks.state_columns), list(chunks.action_columns))


def task_symmetry(task: Optional[str]) -> Optional[Mirror]:
    return TASK_SYMMETRIES.get(task) if task else None
