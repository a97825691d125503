"""flightpose.core.tables: the one markdown-table builder of the generated documents."""

import pytest

from flightpose.core.tables import markdown_row, markdown_table


def test_markdown_table_lines():
    text = markdown_table(("", "near", "all"), [["goal", "92.0", 84], ["x", "–", None]])
    assert text == "| | near | all |\n|---|---|---|\n| goal | 92.0 | 84 |\n| x | – | None |"
    assert markdown_table(("a", "b"), [], align=("l", "r")) == "| a | b |\n|:---|---:|"
    assert markdown_row(["`a\\|b`", ""]) == "| `a\\|b` | |"


def test_markdown_table_names_the_row_that_does_not_fit():
    with pytest.raises(ValueError, match=r"row 1: expected 2 cells .* found 3"):
        markdown_table(("a", "b"), [[1, 2], [1, 2, 3]])
    with pytest.raises(ValueError, match="align: expected 2 entries"):
        markdown_table(("a", "b"), [], align=("l",))
