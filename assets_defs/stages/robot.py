"""Per robot demo: robot_trajectory (the unified trajectory from the logged episode)."""

import dagster as dg
import matplotlib.pyplot as plt

from assets_defs.plots import plot_metadata
from assets_defs.raw import robot_demos
from assets_defs.stages.common import check_result, data_errors_as_failures, raw_data_version
from assets_defs.stages.quality import MAX_EE_SPEED_M_S, trajectory_ok, trajectory_problems
from assets_defs.storage import OutputStore, RawData
from pipeline.geometry.retarget import RobotConfig, robot_trajectory as unify_robot_episode
from pipeline.io.layout import demo_dir, read_meta, read_robot_episode

MISSING: dict[str, str] = {}


def _trajectory_figure(traj):
    fig = plt.figure(figsize=(3.2, 3.2))
    ax = fig.add_subplot(projection="3d")
    ax.plot(traj["ee_pos_x"], traj["ee_pos_y"], traj["ee_pos_z"], lw=1)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    return fig


@dg.asset(
    partitions_def=robot_demos, deps=[dg.AssetKey("raw_robot_demo")], group_name="robot",
    code_version="robot-unify-v1", kinds={"pinocchio", "parquet"},
    check_specs=[dg.AssetCheckSpec("trajectory_jumps", asset="robot_trajectory", blocking=True,
                                   description=f"finite poses, TCP speed <= {MAX_EE_SPEED_M_S} m/s")],
)
def robot_trajectory(context: dg.AssetExecutionContext, raw: RawData, store: OutputStore):
    """Logged robot episode -> unified trajectory (logged TCP pose, or Pinocchio FK)."""
    demo = context.partition_key
    with data_errors_as_failures():
        meta = read_meta(raw.path(), "robot", demo)
        traj = unify_robot_episode(read_robot_episode(raw.path(), demo), meta, RobotConfig())
    problems = trajectory_problems(traj, meta.fps)
    version = raw_data_version(context, demo_dir(raw.path(), "robot", demo))
    yield dg.Output(traj, data_version=version, metadata={**problems, **plot_metadata(_trajectory_figure(traj),
                                                                f"robot_trajectory/{demo}", store)})
    yield check_result("trajectory_jumps", trajectory_ok(problems), **problems,
                       max_allowed_speed_m_s=MAX_EE_SPEED_M_S)


ASSETS = [robot_trajectory]
