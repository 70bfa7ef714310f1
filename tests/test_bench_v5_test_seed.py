"""The bench v5 test seed (docs/evaluation.md, "Bench v5", section 4) gives starts that differ by value from every
start of the dev seed and of the v4 test seed 1007."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from pipeline.eval.rollout import initial_state
from pipeline.sim.tasks import TASK_NAMES, get_task

TEST_SEED_V5 = zlib.crc32(b"xdiff bench v5 test starts")
DEV_SEED, V4_TEST_SEED = 7, 1007
STARTS = 500


def _starts(task: str, seed: int) -> np.ndarray:
    t = get_task(task)
    rows = []
    for r in range(STARTS):
        s = initial_state(task, r, seed, t)
        rows.append(np.concatenate([np.ravel(s[k]) for k in sorted(s)]).astype(float))
    return np.stack(rows)


def test_the_v5_test_seed_is_the_specified_value():
    assert TEST_SEED_V5 == 300506280
    assert TEST_SEED_V5 not in (DEV_SEED, V4_TEST_SEED)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_v5_test_starts_share_no_value_with_dev_or_v4_test_starts(task):
    new = _starts(task, TEST_SEED_V5)
    old = np.concatenate([_starts(task, DEV_SEED), _starts(task, V4_TEST_SEED)])
    diff = np.abs(new[:, None, :] - old[None, :, :])
    assert not (diff == 0).any()  # no field of any new start equals that field of any old start
    assert diff.max(axis=2).min() > 1e-4  # and no new start is within 0.1 mm (or 1e-4 rad) of an old one
