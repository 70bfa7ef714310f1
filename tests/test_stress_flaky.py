"""bench/stress_flaky.py: a run past its timeout is interrupted so the test's fixtures tear down what they started,
and its output so far is kept."""

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _stress_module():
    spec = importlib.util.spec_from_file_location("stress_flaky", REPO / "bench" / "stress_flaky.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_timed_out_run_tears_its_fixtures_down_and_keeps_its_output(tmp_path, monkeypatch):
    marker = tmp_path / "torn_down"
    test_file = tmp_path / "test_hangs.py"
    test_file.write_text(f'''
import time
import pytest

@pytest.fixture
def server():
    print("SERVER STARTED", flush=True)
    yield
    open({str(marker)!r}, "w").write("stopped")

def test_hangs(server):
    time.sleep(600)
''')
    # The run must reach its fixture before the timeout: without plugin autoload pytest starts in about a second
    # (with this venv's plugins it took over 8 s once, on a loaded host with an uncompiled venv, and the SIGINT
    # came before the fixture was set up).
    monkeypatch.setenv("PYTEST_DISABLE_PLUGIN_AUTOLOAD", "1")
    result = _stress_module().run_once(str(test_file), load=0, max_load_seconds=1, timeout=20)
    assert result["returncode"] == "timeout" and not result["passed"]
    assert marker.read_text() == "stopped"  # the fixture's teardown ran
    assert result["seconds"] < 120 and "load_average_5min" in result
    assert "KeyboardInterrupt" in result["tail"] or "Interrupted" in result["tail"]
