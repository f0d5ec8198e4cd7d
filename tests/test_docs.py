"""The docs state what the code does: the key table and the schema in docs/interface.md are current."""

from pathlib import Path

from cobotguard.interface.keys import markdown_table
from cobotguard.interface.messages import proto_text

ROOT = Path(__file__).resolve().parents[1]


def test_interface_doc_matches_code():
    doc = (ROOT / "docs" / "interface.md").read_text()
    assert markdown_table() in doc, "docs/interface.md key table is stale (regenerate from keys.markdown_table())"
    assert proto_text() in doc, "docs/interface.md proto schema is stale (messages.proto_text())"


def test_readme_opens_with_the_two_commands():
    head = (ROOT / "README.md").read_text().split("\n\n")[:4]
    text = "\n".join(head)
    assert "make demo" in text and "make test" in text
