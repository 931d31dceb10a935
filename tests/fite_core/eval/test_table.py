import json
import math

import pytest

from fite_core.errors import InvalidInputError
from fite_core.eval.metrics import FrameMetrics
from fite_core.eval.table import CellResult, EvalTable

SCORES = {
    "FITE": {"tight": (0.042e-5, 0.987), "dress": (1.355e-5, 0.933)},
    "POP": {"tight": (0.044e-5, 0.986)},
}
EXPECTED_MARKDOWN = (
    "| Method | tight | dress |\n|---|---|---|\n| FITE | 0.042/0.987 | 1.355/0.933 |\n| POP | 0.044/0.986 | n/a |\n"
)


def test_markdown_like_paper_table_1() -> None:
    table = EvalTable.from_scores(SCORES)
    assert table.to_markdown() == EXPECTED_MARKDOWN


def test_markdown_rounds_to_three_decimals() -> None:
    table = EvalTable.from_scores({"FITE": {"Christine": (0.45449e-5, 0.96251)}})
    assert table.format_cell("FITE", "Christine") == "0.454/0.963"


def test_written_files(tmp_path) -> None:
    table = EvalTable.from_scores(SCORES, config={"mode": "points"})
    md = table.write_markdown(tmp_path / "table.md")
    js = table.write_json(tmp_path / "table.json")
    assert md.read_text() == EXPECTED_MARKDOWN
    data = json.loads(js.read_text())
    assert data["methods"] == ["FITE", "POP"] and data["outfits"] == ["tight", "dress"]
    assert data["config"] == {"mode": "points"}
    cell = data["results"]["FITE"]["dress"]
    assert cell["chamfer"] == 1.355e-5 and cell["cosine"] == 0.933
    assert math.isclose(cell["chamfer_x1e5"], 1.355)
    assert data["results"]["POP"]["dress"] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.json", "table.md"]  # no temporary files left


def test_a_failed_write_keeps_the_old_file(tmp_path, monkeypatch) -> None:
    target = tmp_path / "table.md"
    EvalTable.from_scores(SCORES).write_markdown(target)
    monkeypatch.setattr(EvalTable, "to_markdown", lambda self: 123)  # fh.write(123) fails mid-write
    with pytest.raises(TypeError):
        EvalTable.from_scores({"X": {"tight": (1.0, 1.0)}}).write_markdown(target)
    assert target.read_text() == EXPECTED_MARKDOWN
    assert [p.name for p in tmp_path.iterdir()] == ["table.md"]


def test_cells_from_frames_are_means() -> None:
    def frame(c: float, s: float) -> FrameMetrics:
        return FrameMetrics(c, s, c, c, s, s, diagonal=2.0, mode="points")

    cell = CellResult.from_frames([frame(1e-5, 0.9), frame(3e-5, 0.8)])
    assert cell.chamfer == pytest.approx(2e-5) and cell.cosine == pytest.approx(0.85)
    assert cell.chamfer_scaled == pytest.approx(2.0)
    table = EvalTable(methods=("FITE",), outfits=("tight",), cells={"FITE": {"tight": cell}})
    frames = table.to_dict()["results"]["FITE"]["tight"]["frames"]
    assert [f["chamfer"] for f in frames] == [1e-5, 3e-5]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"methods": (), "outfits": ("a",), "cells": {}}, "no methods"),
        ({"methods": ("m", "m"), "outfits": ("a",), "cells": {}}, "repeated method"),
        ({"methods": ("m|x",), "outfits": ("a",), "cells": {}}, "method name"),
        ({"methods": ("m",), "outfits": ("a",), "cells": {"z": {}}}, "unknown method"),
        ({"methods": ("m",), "outfits": ("a",), "cells": {"m": {"b": CellResult(0.0, 1.0)}}}, "unknown outfit"),
        ({"methods": ("m",), "outfits": ("a",), "cells": {"m": {"a": CellResult(math.nan, 1.0)}}}, "finite"),
    ],
)
def test_bad_tables_raise(kwargs, match) -> None:
    with pytest.raises(InvalidInputError, match=match):
        EvalTable(**kwargs)


def test_empty_cell_raises() -> None:
    with pytest.raises(InvalidInputError, match="no frames"):
        CellResult.from_frames([])


def test_a_trained_method_worse_than_its_floor_is_flagged() -> None:
    scores = {
        "fite": {"tight": (1.0e-5, 0.95), "dress": (3.0e-5, 0.90)},
        "lbs": {"tight": (2.0e-5, 0.94), "dress": (2.5e-5, 0.91)},
    }
    table = EvalTable.from_scores(scores)
    plain = table.to_markdown()
    assert "floor" not in plain
    flagged = EvalTable(table.methods, table.outfits, table.cells, floors={"fite": "lbs"})
    assert flagged.worse_than_floor("fite", "dress") and not flagged.worse_than_floor("fite", "tight")
    assert not flagged.worse_than_floor("lbs", "dress")  # a floor has no floor
    md = flagged.to_markdown()
    assert "| fite | 1.000/0.950 | 3.000/0.900 (worse than its floor) |" in md
    assert "Worse than its floor (fite's is lbs): fite on dress." in md
    data = flagged.to_dict()
    assert data["floors"] == {"fite": "lbs"}
    assert data["results"]["fite"]["dress"]["worse_than_floor"] is True
    assert data["results"]["fite"]["tight"]["worse_than_floor"] is False
    with pytest.raises(InvalidInputError, match="floor 'pop' of 'fite'"):
        EvalTable(table.methods, table.outfits, table.cells, floors={"fite": "pop"})
