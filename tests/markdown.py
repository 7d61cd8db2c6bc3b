"""The Markdown tables of a report, parsed as GitHub (GFM) parses them: a table is a header row,
a delimiter row (``| --- | :-: |``) with as many cells, then its body rows; cells are split at
every ``|`` not escaped as ``\\|`` (inside backticks too: GFM splits there as well)."""
from __future__ import annotations

import re

DELIMITER_CELL = re.compile(r"^\s*:?-+:?\s*$")


def cells(line: str) -> list[str]:
    """The cells of one table row (the outer pipes are not cells)."""
    s = line.strip()
    parts, cur, i = [], "", 0
    while i < len(s):
        if s[i] == "\\" and i + 1 < len(s):
            cur += s[i:i + 2]
            i += 2
            continue
        if s[i] == "|":
            parts.append(cur)
            cur = ""
        else:
            cur += s[i]
        i += 1
    parts.append(cur)
    if s.startswith("|"):
        parts = parts[1:]
    if s.endswith("|") and not s.endswith("\\|"):
        parts = parts[:-1]
    return [p.strip() for p in parts]


def is_delimiter(line: str) -> bool:
    c = cells(line) if line.lstrip().startswith("|") else []
    return bool(c) and all(DELIMITER_CELL.match(x) for x in c)


def tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """Every table of text as (header cells, body rows' cells): a line starting with '|' and
    followed by a delimiter row, and the rows starting with '|' after it. AssertionError for a
    header with another number of cells than its delimiter row (GFM shows no table then) and
    for a delimiter row without a header."""
    lines = text.splitlines()
    out = []
    i = 0
    while i < len(lines):
        if is_delimiter(lines[i]):
            raise AssertionError(f"line {i + 1}: a delimiter row without a header row: {lines[i]!r}")
        if not (lines[i].lstrip().startswith("|") and i + 1 < len(lines) and is_delimiter(lines[i + 1])):
            i += 1    # (a paragraph may start with '|': "||q_tilde||^2 ...")
            continue
        head, delim = cells(lines[i]), cells(lines[i + 1])
        assert len(delim) == len(head), \
            f"line {i + 1}: {len(head)} header cells but {len(delim)} in the delimiter row: {lines[i]!r}"
        body = []
        j = i + 2
        while j < len(lines) and lines[j].lstrip().startswith("|"):
            body.append(cells(lines[j]))
            j += 1
        out.append((head, body))
        i = j
    return out


def assert_tables_well_formed(text: str, at_least: int = 1) -> list[tuple[list[str], list[list[str]]]]:
    """Every table of text has as many cells in each row as in its header; at least that many tables."""
    got = tables(text)
    assert len(got) >= at_least, f"{len(got)} table(s), expected at least {at_least}"
    for head, body in got:
        for row in body:
            assert len(row) == len(head), f"{len(row)} cells in a row of a table of {len(head)} columns " \
                                          f"{head}: {row}"
    return got
