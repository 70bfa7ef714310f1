"""The method table: one row per policy-training method. Training, the bench, the `policy_<method>` assets
and the report all read it, so a method exists everywhere or nowhere.

state_kind  the observation the policy sees: "lowdim" (q_t + object points), "keypoints" (end-effector and
            object points), "image" (masked images of every camera).
data        which chunks train it: "robot", "robot+human" or "robot+feasible_human" (the feasibility replay's D_H+).
needs_kstar X-Diffusion's per-chunk k* from the embodiment classifier.
stages      the denoiser nets; DemoDiffusion runs "human" for the first part of the reverse steps, then "robot".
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

    @property
    def needs_feasible(self) -> bool:
        return self.data == "robot+feasible_human"

    @property
    def chunk_table(self) -> str:
        """The fan-in table it trains from (the image method swaps the low-dim state for stored images)."""
        return "training_chunks_keypoints" if self.state_kind == "keypoints" else "training_chunks"


METHOD_TABLE: dict[str, MethodSpec] = {m.name: m for m in (
    MethodSpec("robot_only", "Diffusion Policy on the robot demos only", data="robot"),
    MethodSpec("naive", "co-training on robot and every retargeted human chunk, at every k"),
    MethodSpec("filtered", "co-training on robot chunks and the human demos whose IK replay succeeded",
               data="robot+feasible_human"),
    MethodSpec("xdiffusion", "X-Diffusion: human chunks train only at diffusion steps k >= k*", needs_kstar=True),
    MethodSpec("demodiffusion", "a human-data denoiser for the first 60 % of the reverse steps, then a robot one",
               stages=("human", "robot")),
    MethodSpec("pointpolicy", "naive co-training on a keypoint state (Point Policy-style state)",
               state_kind="keypoints"),
    MethodSpec("motiontracks", "naive co-training on masked images of every camera (Motion Tracks-style state)",
               state_kind="image"),
)}
METHODS = tuple(METHOD_TABLE)
