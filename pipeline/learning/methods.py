"""The method table: one row per policy-training method. Training, the bench, the policy assets (`MethodSpec.asset`)
and the report all read it, so a method exists everywhere or nowhere.

state_kind  the observation the policy sees, and with it the action space: "lowdim" (q_t + object points; TCP pose
            actions), "keypoints" (end-effector and object points; future gripper-point actions), "image" (masked
            images of every camera + the gripper points in 2D; pixel-track actions in every camera).
data        which chunks train it: "robot", "robot+human" or "robot+feasible_human" (the feasibility replay's D_H+).
needs_kstar X-Diffusion's per-chunk k* from the embodiment classifier.
kstar_prior "" (k* as the classifier gives it) or "replay": human chunks of the demos the pipeline's own IK replay
            marked feasible (the feasibility_replay verdicts) get k* = 0, every other human chunk keeps the classifier's.
stages      the denoiser nets; DemoDiffusion runs "human" for the first part of the reverse steps, then "robot".

DERIVED_METHODS: evaluation-time methods that run another row's trained policy (demodiffusion_sdedit runs
robot_only's); REPORT_METHODS lists both, in report order.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MethodSpec:
    name: str
    description: str
    state_kind: str = "lowdim"
    data: str = "robot+human"
    needs_kstar: bool = False
    stages: tuple[str, ...] = ("policy",)
    asset_suffix: str = ""  # the policy asset's name after "policy_" when the method name is too long for the UI
    kstar_prior: str = ""  # "" or "replay" (see the module docstring)

    @property
    def asset(self) -> str:
        """The Dagster asset (and output-store folder) of its trained policy: policy_<method>, short enough for a
        lineage-graph node (18 characters)."""
        return f"policy_{self.asset_suffix or self.name}"

    @property
    def needs_feasible(self) -> bool:
        """Does training read the feasibility replay's verdicts (its data filter or its k* prior)?"""
        return self.data == "robot+feasible_human" or self.kstar_prior == "replay"

    @property
    def chunk_table(self) -> str:
        """The fan-in table it trains from (the image method swaps the low-dim state for stored images)."""
        return "keypoint_chunks" if self.state_kind == "keypoints" else "training_chunks"


METHOD_TABLE: dict[str, MethodSpec] = {m.name: m for m in (
    MethodSpec("robot_only", "Diffusion Policy (Chi et al.) on the robot demos only; differences: a 1D U-Net on "
               "a low-dim state (TCP pose + triangulated object points) instead of images", data="robot"),
    MethodSpec("naive", "co-training on robot and every retargeted human chunk, at every k"),
    MethodSpec("filtered", "co-training on robot chunks and the human demos whose IK replay succeeded",
               data="robot+feasible_human"),
    MethodSpec("xdiffusion", "X-Diffusion: human chunks train only at diffusion steps k >= k*", needs_kstar=True),
    MethodSpec("xdiffusion_replay", "X-Diffusion with the automated feasibility replay as a prior: human chunks of "
               "demos that pass this pipeline's IK replay train at every k (k* = 0), every other human chunk only at "
               "k >= the classifier's k*; the paper filtered its human demos by hand, while this pipeline replays "
               "every demo automatically, so both signals are at hand",
               needs_kstar=True, kstar_prior="replay", asset_suffix="xd_replay"),
    MethodSpec("demodiffusion", "DemoDiffusion as the X-Diffusion paper describes it: a human-data denoiser for "
               "the first 60 % of the reverse steps, then a robot one; differs from the DemoDiffusion paper, which "
               "noises one retargeted human demo of the test scene (demodiffusion_sdedit)",
               stages=("human", "robot"), asset_suffix="demodiff"),
    MethodSpec("pointpolicy", "Point Policy (Haldar et al.): state = gripper points + gripper + perception object "
               "points, actions = future gripper points (Kabsch-fit to the TCP pose), naive co-training; "
               "differences: a diffusion 1D U-Net, not its transformer with a regression head; object points are "
               "mask centroids (+ a part point for pan, mug and bottle; one point for the other objects), not "
               "DIFT/Co-Tracker tracks; the gripper is its own action dimension",
               state_kind="keypoints"),
    MethodSpec("motiontracks", "Motion Tracks (Ren et al.): actions = the gripper points' pixel tracks in each "
               "calibrated camera, triangulated to 3D and Kabsch-fit at execution; masked images + 2D-point "
               "proprioception; co-training on human and robot tracks; differences: a small GroupNorm CNN, not "
               "ResNet-18; the human tracks are projected from the retargeted pose, not detected hand keypoints",
               state_kind="image", asset_suffix="tracks"),
)}
METHODS = tuple(METHOD_TABLE)


@dataclass(frozen=True)
class DerivedMethod:
    """An evaluation-time method that trains nothing of its own: it runs another method's policy differently."""
    name: str
    description: str
    policy_of: str  # whose trained policy (same task and seed) it runs


# DemoDiffusion in the form of its own paper (pipeline.eval.sdedit). It reuses robot_only's policy, so it has no
# policy_<method> asset and no row in METHOD_TABLE (whose rows are trained by train_method).
DERIVED_METHODS: dict[str, DerivedMethod] = {m.name: m for m in (
    DerivedMethod("demodiffusion_sdedit", "DemoDiffusion (Park et al.): per test start the simulated human performs "
                  "the task once, keypoints -> 3D -> retarget, the retargeted chunk is noised to s* = 0.6 K and the "
                  "robot-only policy denoises it (DDIM), re-planned every chunk; differences: the robot policy is "
                  "this bench's low-dim Diffusion Policy, and the human demo is simulated",
                  policy_of="robot_only"),
)}
REPORT_METHODS = (*METHODS, *DERIVED_METHODS)


def method_descriptions() -> dict[str, str]:
    """method -> its one-line description (what it is, and what still differs from its paper), in report order."""
    return {**{m: s.description for m, s in METHOD_TABLE.items()},
            **{m: d.description for m, d in DERIVED_METHODS.items()}}
