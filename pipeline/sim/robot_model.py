"""The Franka Panda from example-robot-data: URDF loading, Pinocchio FK and damped least-squares IK.

The same URDF feeds MuJoCo (pipeline/sim/scene.py) and Pinocchio, so both share one kinematic model.
The end-effector frame is `panda_hand_tcp`: 10.34 cm past the hand flange, z along the fingers,
y along the finger opening axis.
"""

from __future__ import annotations

import functools
import sysconfig
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

EE_FRAME = "panda_hand_tcp"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
# A comfortable, collision-free home configuration (gripper pointing down over the table).
HOME_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
MAX_GRIPPER_WIDTH = 0.08


def example_robot_data_root() -> Path:
    """Folder holding example-robot-data's `robots/` tree, as installed by the pip package."""
    candidates = [Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix/share/example-robot-data"]
    try:  # the example_robot_data Python module, optional: conda/robotpkg builds have it, the pip wheel only the data
        import example_robot_data  # type: ignore

        candidates.insert(0, Path(example_robot_data.getModelPath("panda_description/urdf/panda.urdf")))
    except Exception:
        pass
    for root in candidates:
        if (root / "robots/panda_description/urdf/panda.urdf").is_file():
            return root
    raise FileNotFoundError("example-robot-data's Panda URDF not found; `pip install example-robot-data`")


def panda_urdf_path() -> Path:
    return example_robot_data_root() / "robots/panda_description/urdf/panda.urdf"


def panda_urdf_for_mujoco() -> str:
    """URDF text with `package://` mesh paths made absolute and MuJoCo compiler hints added."""
    root = example_robot_data_root()
    text = panda_urdf_path().read_text()
    text = text.replace("package://example-robot-data/", f"{root}/")
    hint = '<mujoco><compiler fusestatic="false" discardvisual="true" strippath="false"/></mujoco>'
    return text.replace('<robot name="panda">', f'<robot name="panda">{hint}', 1)


@functools.lru_cache(maxsize=1)
def _arm_model() -> tuple[pin.Model, int]:
    full = pin.buildModelFromUrdf(str(panda_urdf_path()))
    lock = [full.getJointId(name) for name in FINGER_JOINTS]
    arm = pin.buildReducedModel(full, lock, pin.neutral(full))
    return arm, arm.getFrameId(EE_FRAME)


@dataclass(frozen=True)
class ArmLimits:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray


def arm_limits() -> ArmLimits:
    model, _ = _arm_model()
    return ArmLimits(model.lowerPositionLimit.copy(), model.upperPositionLimit.copy(), model.velocityLimit.copy())


class PandaKinematics:
    """Pinocchio FK/IK for the 7 arm joints (fingers locked). One instance per thread."""

    def __init__(self) -> None:
        self.model, self.ee_frame_id = _arm_model()
        self.data = self.model.createData()
        self.limits = arm_limits()

    def fk(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of the TCP in the base frame."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.data.oMf[self.ee_frame_id].homogeneous.copy()

    def ik(self, target: np.ndarray, q_init: np.ndarray, *, iterations: int = 60, damping: float = 1e-3,
           rot_weight: float = 0.5, tol: float = 1e-4, posture_weight: float = 1e-3) -> tuple[np.ndarray, float, float]:
        """Damped least-squares IK to a 4x4 target, clamped to joint limits.

        Returns (q, position error m, rotation error rad). A small posture term pulls toward HOME_Q in
        the null space so the redundant joint stays well-conditioned.
        """
        model, data, fid = self.model, self.data, self.ee_frame_id
        target_se3 = pin.SE3(target[:3, :3], target[:3, 3])
        q = np.clip(np.asarray(q_init, dtype=float).copy(), self.limits.lower, self.limits.upper)
        weights = np.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
        for _ in range(iterations):
            pin.framesForwardKinematics(model, data, q)
            current = data.oMf[fid]
            # Error in the world-aligned frame at the TCP.
            err_local = pin.log6(current.actInv(target_se3)).vector
            err = np.concatenate([current.rotation @ err_local[:3], current.rotation @ err_local[3:]])
            if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < 10 * tol:
                break
            jac = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            jw = jac * weights[:, None]
            ew = err * weights
            jjt = jw @ jw.T + damping * np.eye(6)
            dq = jw.T @ np.linalg.solve(jjt, ew)
            null = np.eye(7) - np.linalg.pinv(jw) @ jw
            dq += null @ (posture_weight * (HOME_Q - q))
            q = np.clip(q + dq, self.limits.lower, self.limits.upper)
        pin.framesForwardKinematics(model, data, q)
        final = data.oMf[fid]
        pos_err = float(np.linalg.norm(final.translation - target_se3.translation))
        rot_err = float(np.linalg.norm(pin.log3(final.rotation.T @ target_se3.rotation)))
        return q, pos_err, rot_err
