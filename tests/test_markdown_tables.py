"""The tests' Markdown table parser (tests/markdown.py) catches what GitHub would not show as
a table: a cell with an unescaped pipe, a row with another number of cells."""
from __future__ import annotations

import pytest

import markdown


def test_escaped_pipes_stay_in_their_cell() -> None:
    ((head, body),) = markdown.tables("text\n\n| a | max \\|\\|q\\|\\| [deg] |\n|---|---|\n| 1 | \\|u_P\\| |\n")
    assert head == ["a", "max \\|\\|q\\|\\| [deg]"] and body == [["1", "\\|u_P\\|"]]


@pytest.mark.parametrize("text", [
    "| beta | max ||q_tilde|| [deg] |\n| --- | --- |\n| 2 | 1 |\n",      # the header splits at the pipes
    "| beta | q |\n| --- | --- |\n| 2 | |u_P| |\n",                          # a row does
    "| --- | --- |\n| 2 | 1 |\n",                                             # no header
])
def test_an_unescaped_pipe_or_a_lost_header_is_caught(text: str) -> None:
    with pytest.raises(AssertionError):
        markdown.assert_tables_well_formed(text)


def test_a_paragraph_may_start_with_a_pipe() -> None:
    assert markdown.tables("||q_tilde(t)||^2 (solid) under the bound\n") == []
