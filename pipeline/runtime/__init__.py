"""The closed-loop runtime: a policy (or any planner) driving the simulated robot, one frame at a time.

- `config`: how an episode is observed and executed (`RolloutConfig`, `rollout_config_for`).
- `observer`: policy observations from rendered frames, built as the training tables were (`PolicyObserver`,
  `Perceiver`, `robot_q`, ...).
- `executor`: a plan's actions -> TCP targets and gripper commands, interpolated over the control steps and reached
  through ArmController and MuJoCo (`ChunkExecutor`, `gripper_commands`, `plan_targets`).
- `sampling`: the policy's noise seeds and calls, alone or batched, equal bit for bit (`plan_actions`,
  `sample_actions_batched`).
- `episode`: the per-episode state machine (`Episode`) and the one episode loop (`run_episodes`) with its hooks;
  `run_rollout` and `run_rollouts_batched` roll a policy out through it.

Every closed-loop caller runs through `episode.run_episodes`: the bench's rollouts, SDEdit (pipeline.eval.sdedit),
the expert replay (pipeline.eval.expert_replay), the policy server's client (pipeline.serve.client) and the Rerun
rollout view (pipeline.interop.rerun_view). The runtime sits above pipeline.learning and below pipeline.eval: it
never imports pipeline.eval, which keeps the evaluation itself (starts, predicates, statistics, report).
"""
