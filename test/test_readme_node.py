"""The docs stay true: docs/parameters.md has a row per parameter spec, with its default and range
(regenerate the table with `python -m robust_backend.live.parameters --readme docs/parameters.md`), and
the README's node section names the topics, services and how to run the node."""
from __future__ import annotations

from pathlib import Path

from robust_backend.live import parameters as P

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PARAMETERS_DOC = ROOT / "docs" / "parameters.md"
FIX = "regenerate it: python -m robust_backend.live.parameters --readme docs/parameters.md"


def _rows() -> dict:
    text = PARAMETERS_DOC.read_text()
    assert P.README_BEGIN in text and P.README_END in text, "docs/parameters.md lost its parameter table markers"
    block = text.split(P.README_BEGIN)[1].split(P.README_END)[0]
    return {line.split("|")[1].strip().strip("`"): line for line in block.splitlines() if line.startswith("| `")}


def test_every_parameter_has_a_row_with_its_default_and_range():
    rows = _rows()
    table = {line.split("|")[1].strip().strip("`"): line for line in P.markdown_table(P.node_parameters()).splitlines()
             if line.startswith("| `")}
    for name, expected in table.items():
        assert name in rows, f"parameter {name} is missing from docs/parameters.md; {FIX}"
        got, want = rows[name].split(" | "), expected.split(" | ")
        assert got[:4] == want[:4], f"the row of {name} is stale (default/range/runtime): {rows[name]!r}; {FIX}"
    assert set(rows) <= set(table), f"docs/parameters.md lists unknown parameters: {set(rows) - set(table)}; {FIX}"


def test_readme_documents_topics_services_and_how_to_run():
    text = README.read_text()
    for needle in ("`odometry_edges`", "`loop_closures`", "`path`", "`loop_closures/accepted`",
                   "`loop_closures/rejected`", "`loop_closures/markers`", "`diagnostics`", "`~/save`", "`~/reset`",
                   "ros2 run robust_backend backend_node --ros-args --params-file config/backend.yaml",
                   ".venv/bin/backend_node --ros-args", "make demo"):
        assert needle in text, needle


def test_config_yaml_is_the_generated_one():
    """config/backend.yaml (what `ros2 run ... --params-file` users start from) lists every
    parameter with its default: it is generated, and must not drift from the specs."""
    path = ROOT / "config" / "backend.yaml"
    assert path.read_text() == P.yaml_text(P.node_parameters()), \
        "config/backend.yaml is stale; regenerate it: python -m robust_backend.live.parameters --yaml config/backend.yaml"
