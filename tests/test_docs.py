"""The docs state what the code does: the key table and the schema in docs/interface.md are current."""

from pathlib import Path

from cobotguard import graph
from cobotguard.interface.keys import limits_markdown_table, markdown_table
from cobotguard.interface.messages import proto_text

ROOT = Path(__file__).resolve().parents[1]


def test_interface_doc_matches_code():
    doc = (ROOT / "docs" / "interface.md").read_text()
    assert markdown_table() in doc, "docs/interface.md key table is stale (regenerate from keys.markdown_table())"
    assert proto_text() in doc, "docs/interface.md proto schema is stale (messages.proto_text())"
    assert limits_markdown_table() in doc, "docs/interface.md limits are stale (keys.limits_markdown_table())"


def test_interface_doc_shows_the_process_graph():
    doc = (ROOT / "docs" / "interface.md").read_text()
    assert graph.markdown() in doc, "docs/interface.md graph table is stale (graph.markdown())"
    assert graph.mermaid() in doc, "docs/interface.md data-flow diagram is stale (graph.mermaid())"
    supervision = doc.split("## Supervision and health", 1)[1]
    for n in graph.available_nodes():  # the supervision section names the workers of every node that runs
        assert f"| `{n.name}` |" in supervision, f"docs/interface.md: no supervision row for {n.name}"


def test_readme_opens_with_the_two_commands():
    head = (ROOT / "README.md").read_text().split("\n\n")[:4]
    text = "\n".join(head)
    assert "make demo" in text and "make test" in text


def test_scenario_bounds_in_the_doc_are_the_code_s():
    from cobotguard.interface.keys import GOAL_PATH_MAX_WAYPOINTS, PAYLOAD_MAX_BYTES, SCENARIO_MAX_OBSTACLES
    from cobotguard.scenario import OBSTACLE_POSITION_MAX_M, OBSTACLE_SIZE_MAX_M

    doc = " ".join((ROOT / "docs" / "scenarios.md").read_text().split())
    for phrase in (f"at most {SCENARIO_MAX_OBSTACLES} obstacles", f"{GOAL_PATH_MAX_WAYPOINTS} waypoints",
                   f"(0, {OBSTACLE_SIZE_MAX_M:g}] m", f"+-{OBSTACLE_POSITION_MAX_M:g} m",
                   f"{PAYLOAD_MAX_BYTES['scenario'] // 1024} KiB"):
        assert phrase in doc, f"docs/scenarios.md does not say {phrase!r}"
