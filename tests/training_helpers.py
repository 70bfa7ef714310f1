"""Shared by the resume tests: a training cut off right after it saved a given checkpoint, as a session's end
would cut it off (test_train_step, test_eval_bench)."""

from contextlib import contextmanager

from pipeline.learning import training


class TrainingStopped(Exception):
    """Raised in place of the killed process."""


@contextmanager
def stopping_after_checkpoint(monkeypatch, step: int):
    """Within the block, training raises TrainingStopped right after saving its checkpoint at `step`."""
    real_save = training.save_checkpoint

    def save_then_stop(path, payload):
        real_save(path, payload)
        if payload["step"] == step:
            raise TrainingStopped()

    monkeypatch.setattr(training, "save_checkpoint", save_then_stop)
    try:
        yield
    finally:
        monkeypatch.setattr(training, "save_checkpoint", real_save)
