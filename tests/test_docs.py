"""The README's generated blocks equal the tables of the documents they come from (examples/readme_blocks.py)."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("readme_blocks", ROOT / "examples" / "readme_blocks.py")
blocks = importlib.util.module_from_spec(spec)
spec.loader.exec_module(blocks)


@pytest.mark.parametrize("name", sorted(blocks.BLOCKS))
def test_the_readme_block_is_its_documents_table(name):
    readme = (ROOT / "README.md").read_text()
    assert blocks.current(readme, name) is not None, f"README.md has no block {name!r}"
    assert blocks.current(readme, name) == blocks.block(name), (
        f"README.md's block {name!r} differs from {blocks.BLOCKS[name]}: run python examples/readme_blocks.py")


def test_a_stale_block_is_found(tmp_path):
    # negative control: a block edited by hand no longer equals its document's table
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "reacher_em.md").write_text("Generated at revision `abcdef1`.\n\n| a |\n|---|\n| 1 |\n")
    readme = tmp_path / "README.md"
    readme.write_text("x\n<!-- generated: reacher-em -->\nold\n<!-- end: reacher-em -->\ny\n")
    assert blocks.current(readme.read_text(), "reacher-em") != blocks.block("reacher-em", tmp_path)
    blocks.rewrite(readme, tmp_path)
    assert blocks.current(readme.read_text(), "reacher-em") == blocks.block("reacher-em", tmp_path)
    assert readme.read_text().startswith("x\n") and readme.read_text().endswith("y\n")
    assert "revision `abcdef1`" in readme.read_text()
