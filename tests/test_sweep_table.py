"""The sweep results table (exactrl/sweep_table.py): values round-trip, columns grow, and an
interrupted append never costs or duplicates a complete row."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from exactrl.errors import InvalidInputError
from exactrl.sweep_table import Table, format_value, holds, parse_value, read_table

values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**18), 10**18),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(alphabet=st.characters(exclude_categories=("Cs",)), min_size=1).filter(holds),
)


@given(values)
def test_every_value_reads_back_as_itself(value) -> None:
    back = parse_value(format_value(value))
    if isinstance(value, float) and math.isnan(value):
        assert isinstance(back, float) and math.isnan(back)
    else:
        assert back == value and type(back) is type(value)


@given(st.lists(st.dictionaries(st.sampled_from("abcdef"), values, min_size=1), max_size=6))
def test_rows_come_back_in_order_with_the_union_of_columns(tmp_path_factory, rows) -> None:
    path = tmp_path_factory.mktemp("t") / "results.csv"
    table = Table(path)
    for i, row in enumerate(rows):
        table.append({"cell_id": str(i) + "x", **row})
    back = read_table(path)
    assert [r["cell_id"] for r in back] == [str(i) + "x" for i in range(len(rows))]
    for row, got in zip(rows, back, strict=True):
        for key, value in row.items():
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(got[key])
            else:
                assert got[key] == value
        assert all(got[key] is None for key in set(got) - set(row) - {"cell_id"})


def test_an_interrupted_append_is_skipped_then_cut_off(tmp_path) -> None:
    path = tmp_path / "results.csv"
    table = Table(path)
    table.append({"cell_id": "a", "x": 1})
    table.append({"cell_id": "b", "x": 2})
    with open(path, "a") as f:  # what a kill in the middle of a write leaves
        f.write("c,3")
    assert [r["cell_id"] for r in read_table(path)] == ["a", "b"]
    again = Table(path)  # a resumed sweep
    again.append({"cell_id": "c", "x": 30})
    assert path.read_text() == "cell_id,x\na,1\nb,2\nc,30\n"


def test_strings_with_line_breaks_are_refused(tmp_path) -> None:
    """A row is one line: csv would quote a newline but leave a lone carriage return bare (its
    reader then splits the row), and a cut inside a quoted newline would break resume."""
    for text in ("0\r0", "a\nb", "x\r\ny"):
        with pytest.raises(InvalidInputError, match="line break"):
            format_value(text)


def test_a_last_line_cut_inside_a_character_is_skipped(tmp_path) -> None:
    path = tmp_path / "results.csv"
    Table(path).append({"cell_id": "a", "env": "é"})
    with open(path, "ab") as f:
        f.write("b,é".encode()[:-1])  # half of the two bytes of é
    assert read_table(path) == [{"cell_id": "a", "env": "é"}]
    Table(path).append({"cell_id": "b", "env": "ü"})
    assert [r["env"] for r in read_table(path)] == ["é", "ü"]


def test_a_new_column_rewrites_the_header_and_keeps_the_rows(tmp_path) -> None:
    path = tmp_path / "results.csv"
    table = Table(path)
    table.append({"cell_id": "a", "x": 1})
    table.append({"cell_id": "b", "y": "nchain"})
    assert path.read_text() == "cell_id,x,y\na,1,\nb,,nchain\n"
    assert read_table(path)[0] == {"cell_id": "a", "x": 1, "y": None}


def test_a_duplicated_cell_keeps_its_first_row(tmp_path) -> None:
    path = tmp_path / "results.csv"
    table = Table(path)
    table.append({"cell_id": "a", "x": 1})
    table.append({"cell_id": "a", "x": 2})
    assert read_table(path) == [{"cell_id": "a", "x": 1}]


def test_values_the_table_cannot_hold_are_refused_in_one_line(tmp_path) -> None:
    with pytest.raises(InvalidInputError, match=r"read back as 1\.5"):
        format_value("1.5")
    with pytest.raises(InvalidInputError, match="got list"):
        format_value([1])
    path = tmp_path / "results.csv"
    path.write_text("cell_id,x\na,1,2\n")
    with pytest.raises(InvalidInputError, match="line 2 has 3 fields"):
        read_table(path)
