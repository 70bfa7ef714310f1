import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402
from dagster._core.storage.defs_state.base import _current_storage  # noqa: E402


@pytest.fixture(autouse=True)
def no_leaked_dagster_state_storage():
    """Dagster 1.13 leaves the definitions-state storage of the last instance entered in a context variable and
    never resets it; once that instance is collected, the next definitions load fails ("undefined DagsterInstance
    weakref"), depending on the garbage collector's timing. Each test starts and ends without one; the main job's
    own runs are wrapped in assets_defs.run.live_state_storage."""
    token = _current_storage.set(None)
    yield
    _current_storage.reset(token)
