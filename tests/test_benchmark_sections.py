"""benchmarks/*.py --write: one writer for BENCHMARKS.md sections, which keeps hand-written notes."""

from benchmarks.stereo import KEPT_NOTES, write_section

B, E = "<!-- x:begin -->", "<!-- x:end -->"


def test_a_rewrite_replaces_the_numbers_and_keeps_the_notes_marked(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    path.write_text(
        f"# Benchmarks\n\nbefore\n\n{B}\n## X\n\n| a | 1 |\n\nNotes (written by hand): it was loud.\n{E}\nafter\n"
    )
    write_section("## X\n\n| a | 2 |\n", B, E, path)
    text = path.read_text()
    assert "| a | 2 |" in text and "| a | 1 |" not in text
    assert "before" in text and text.rstrip().endswith("after")
    block = text.split(B)[1].split(E)[0]
    assert block.index("| a | 2 |") < block.index(KEPT_NOTES) < block.index("it was loud.")
    write_section("## X\n\n| a | 3 |\n", B, E, path)  # kept again, marked once
    assert path.read_text().count(KEPT_NOTES) == 1 and "it was loud." in path.read_text()


def test_new_notes_win_and_a_missing_section_is_appended(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    path.write_text(f"# Benchmarks\n\n{B}\nold\n\nNotes (written by hand): old notes.\n{E}\n")
    write_section("new\n\nNotes (written by hand): new notes.\n", B, E, path)
    assert "old notes" not in path.read_text() and "new notes" in path.read_text()
    write_section("other\n", "<!-- y:begin -->", "<!-- y:end -->", path)
    assert path.read_text().rstrip().endswith("<!-- y:end -->") and "new notes" in path.read_text()


def test_notes_end_at_the_next_heading(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    path.write_text(f"{B}\n## X\n\nNotes (written by hand): top.\n\n### Table\n\n| a | 1 |\n{E}\n")
    write_section("## X\n\n### Table\n\n| a | 2 |\n", B, E, path)
    block = path.read_text().split(B)[1].split(E)[0]
    assert "top." in block and "| a | 1 |" not in block and block.count("### Table") == 1
