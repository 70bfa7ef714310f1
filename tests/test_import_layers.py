"""The import graph of pipeline/ and assets_defs/, imports inside function bodies counted (bench/import_graph.py's
AST walk, imported here by path): no cycle between modules or between packages, no import up the layer order that
docs/pipeline.md ("Layers") writes down, and an import inside a function only of a heavy optional dependency, with a
comment naming it."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.io.layout import PANDA_JOINT_LOWER, PANDA_JOINT_UPPER
from pipeline.sim.robot_model import arm_limits

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_import_graph", ROOT / "bench" / "import_graph.py")
graph = sys.modules.setdefault(_spec.name, importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(graph)


@pytest.fixture(scope="module")
def known():
    return graph.modules()


@pytest.fixture(scope="module")
def found(known):
    return graph.all_imports(known)


def _edges(found):
    edges: dict[str, set[str]] = {}
    for imp in found:
        edges.setdefault(imp.module, set()).update(imp.targets)
    return edges


def test_no_import_cycle_between_modules(found):
    assert graph.cycles(_edges(found)) == []


def test_no_import_cycle_between_packages(found):
    assert graph.cycles(graph.package_graph(_edges(found))) == []


def test_every_module_is_in_a_layer(known):
    for module in known:
        graph.layer_of(module)  # raises for a module no layer names


def test_no_module_imports_a_higher_layer(found):
    assert [f"{imp.where()} -> {target}" for imp, target in graph.upward(found)] == []


def test_imports_inside_functions_are_only_of_heavy_optional_dependencies_named_in_a_comment(found):
    assert [f"{imp.where()} {', '.join(imp.targets + imp.external)}"
            for imp in graph.unjustified_function_imports(found)] == []


def test_every_imported_project_module_exists(found):
    assert [f"{imp.where()} {', '.join(imp.missing)}" for imp in found if imp.missing] == []


def test_the_docs_write_down_the_same_layers():
    text = (ROOT / "docs" / "pipeline.md").read_text()
    section = text.split("\n## Layers", 1)[1].split("\n## ", 1)[0]
    rows = [re.findall(r"`([\w.]+)`", line.split(" — ")[0]) for line in section.splitlines()
            if re.match(r"\d+\. ", line)]
    assert tuple(tuple(r) for r in rows) == graph.LAYERS


def test_the_walk_finds_a_cycle_an_upward_import_and_a_hidden_import(tmp_path):
    """The checks above can fail: two modules of a made-up tree, one importing the other inside a function."""
    low, high = tmp_path / "low.py", tmp_path / "high.py"
    low.write_text("def f():\n    import pipeline.cli\n    from pipeline.cli import main  # lazy\n")
    high.write_text("import pipeline.io.layout\n")
    known = {"pipeline.io.layout": low, "pipeline.cli": high}
    found = [imp for name, path in known.items() for imp in graph.imports_of(name, path, known)]
    assert graph.cycles(_edges(found)) == [["pipeline.cli", "pipeline.io.layout"]]
    assert {(imp.module, t) for imp, t in graph.upward(found)} == {("pipeline.io.layout", "pipeline.cli")}
    hidden = graph.unjustified_function_imports(found)
    assert [(imp.module, imp.line, imp.in_function) for imp in hidden] == [("pipeline.io.layout", 2, True),
                                                                           ("pipeline.io.layout", 3, True)]
    assert hidden[1].comment == "# lazy"


def test_a_commented_import_of_a_heavy_optional_dependency_is_allowed_in_a_function(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("def f():\n    try:  # sam2 and transformers: optional\n        import sam2\n"
                    "        import transformers\n    except ImportError:\n        pass\n\n"
                    "def g():\n    import distributed\n")
    found = graph.imports_of("pipeline.eval.m", path, {"pipeline.eval.m": path})
    assert [imp.line for imp in graph.unjustified_function_imports(found)] == [9]  # no comment names it


def test_the_raw_formats_panda_limits_are_the_urdfs():
    """pipeline.io.layout holds the limits (io is below sim); they must stay those Pinocchio reads from the URDF."""
    limits = arm_limits()
    np.testing.assert_allclose(PANDA_JOINT_LOWER, limits.lower, atol=1e-9)
    np.testing.assert_allclose(PANDA_JOINT_UPPER, limits.upper, atol=1e-9)
