"""Column names of the tables that cross stage boundaries.

The unified trajectory is the one schema both embodiments share after the geometry stage
(human: triangulate + retarget; robot: Pinocchio FK or logged EE poses):
    q_t = [ee_pos (3), ee_rotvec (3, axis-angle), gripper (1)],   a_t = q_{t+1}.
"""

EE_POS = ["ee_pos_x", "ee_pos_y", "ee_pos_z"]
EE_QUAT = ["ee_quat_w", "ee_quat_x", "ee_quat_y", "ee_quat_z"]
EE_ROTVEC = ["ee_rotvec_x", "ee_rotvec_y", "ee_rotvec_z"]
EE_ROT6D = [f"ee_rot6d_{i}" for i in range(6)]  # first two columns of R, column-major
GRIPPER = "gripper"  # binary closed state, 1.0 = closed
GRIPPER_WIDTH = "gripper_width"  # metres
Q_COLUMNS = [*EE_POS, *EE_ROTVEC, GRIPPER]  # q_t in R^7

UNIFIED_TRAJECTORY_COLUMNS = [
    "demo", "embodiment", "task", "frame", "timestamp",
    *EE_POS, *EE_ROTVEC, *EE_ROT6D, *EE_QUAT, GRIPPER, GRIPPER_WIDTH,
]

# Long keypoint table after ingestion (one row per demo x camera x frame x joint).
KEYPOINT_COLUMNS = ["demo", "camera", "frame", "timestamp", "joint", "u", "v", "confidence"]

NUM_HAND_JOINTS = 21
THUMB_TIP, INDEX_TIP = 4, 8
WRIST, INDEX_MCP, MIDDLE_MCP, RING_MCP, PINKY_MCP = 0, 5, 9, 13, 17

# Ground-truth trajectory (data/truth/<embodiment>/<demo>/trajectory.parquet) has
# frame, timestamp, EE_POS, EE_QUAT, GRIPPER, GRIPPER_WIDTH, and for humans the wrist pose
# hand_pos_*, hand_quat_*, plus obj_<object>_{x,y,z,qw,qx,qy,qz} for each task object.
HAND_POS = ["hand_pos_x", "hand_pos_y", "hand_pos_z"]
HAND_QUAT = ["hand_quat_w", "hand_quat_x", "hand_quat_y", "hand_quat_z"]
