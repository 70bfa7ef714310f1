"""Keep the console for what a user must read: MuJoCo's known-harmless warning is dropped where it is raised.

`pipeline.sim.scene` attaches the Panda spec with an empty prefix on purpose (joint names stay the URDF's), and
MuJoCo prints "WARNING: Attaching a spec with an empty prefix may prevent the model from being saved correctly."
from C on every world it builds (dozens per main job). `warnings.catch_warnings` does not reach a C-level print;
MuJoCo's user warning callback does. Every other MuJoCo warning goes on to Python's `warnings`.
"""

from __future__ import annotations

import warnings

KNOWN_HARMLESS = ("Attaching a spec with an empty prefix",)


def _mujoco_warning(message: str) -> None:
    if any(text in message for text in KNOWN_HARMLESS):
        return
    warnings.warn(f"MuJoCo: {message.strip()}", RuntimeWarning, stacklevel=2)


def silence_known_mujoco_warnings() -> None:
    """Install the filter as MuJoCo's warning callback in this process (idempotent; no-op without MuJoCo)."""
    try:
        import mujoco
    except ImportError:
        return
    mujoco.set_mju_user_warning(_mujoco_warning)
