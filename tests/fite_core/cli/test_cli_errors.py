"""The CLI's catch-all and exit codes: an unexpected error is one line with exit code 2 and a hint to
report it (its traceback only with --debug / FITE_DEBUG=1); `fite data check` exits 0 valid, 1 invalid,
2 on usage errors."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from fite_core.cli import data_cmd
from fite_core.cli.common import REPORT_HINT
from fite_core.cli.main import app
from fite_core.data import check as check_module
from fite_core.data.check import FILE_KINDS
from fite_core.data.pose_sequence import UP_AXES
from fite_core.errors import InvalidInputError

runner = CliRunner()


def _boom(*args, **kwargs):
    raise RuntimeError("the disk\nfell off")


def _error_lines(res) -> list[str]:
    return [line for line in res.stderr.splitlines() if line.strip()]


def test_unexpected_error_is_one_line_exit_2_with_a_hint(tmp_path, monkeypatch):
    monkeypatch.delenv("FITE_DEBUG", raising=False)
    monkeypatch.setattr(check_module, "check_file", _boom)
    res = runner.invoke(app, ["data", "check", str(tmp_path / "x.json")])
    assert res.exit_code == 2
    lines = _error_lines(res)
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: unexpected error: RuntimeError: the disk fell off; this is a bug in fite")
    assert REPORT_HINT in lines[0] and "--debug" in lines[0]
    assert "Traceback" not in res.output


def test_unexpected_error_in_any_command_is_caught(monkeypatch):
    # Outside `fite data check` too: `fite body info` on the built-in body, its loader broken.
    monkeypatch.delenv("FITE_DEBUG", raising=False)
    import fite_core.body

    monkeypatch.setattr(fite_core.body, "load_body", _boom)
    res = runner.invoke(app, ["body", "info", "default"])
    assert res.exit_code == 2, res.output
    assert _error_lines(res)[0].startswith("error: unexpected error: RuntimeError")


@pytest.mark.parametrize("how", ["option", "env"])
def test_debug_shows_the_traceback(tmp_path, monkeypatch, how):
    monkeypatch.delenv("FITE_DEBUG", raising=False)
    monkeypatch.setattr(check_module, "check_file", _boom)
    args = ["data", "check", str(tmp_path / "x.json")]
    if how == "option":
        res = runner.invoke(app, ["--debug", *args])
    else:
        res = runner.invoke(app, args, env={"FITE_DEBUG": "1"})
    assert isinstance(res.exception, RuntimeError)  # raised on: Python prints its traceback
    assert "unexpected error" not in res.output


def test_typed_error_stays_a_clean_message(monkeypatch):
    def refuse(*args, **kwargs):
        raise InvalidInputError("pose has 69 values", "72 values")

    monkeypatch.setattr(check_module, "check_file", refuse)
    res = runner.invoke(app, ["data", "check", "x.json"])
    assert res.exit_code == 2
    assert _error_lines(res) == ["error: pose has 69 values; accepted: 72 values"]


def test_help_documents_debug_and_exit_codes():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0 and "--debug" in res.output and "FITE_DEBUG" in res.output
    assert "Exit codes" in res.output
    res = runner.invoke(app, ["data", "check", "--help"])
    assert res.exit_code == 0 and "Exit codes" in res.output and "usage error" in res.output


def test_data_check_exit_codes(tmp_path):
    fit = tmp_path / "f.npz"
    np.savez(fit, pose=np.zeros(72), transl=np.zeros(3))
    assert runner.invoke(app, ["data", "check", str(fit)]).exit_code == 0
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000)  # a hostile file: invalid, not a crash
    res = runner.invoke(app, ["data", "check", str(deep)])
    assert res.exit_code == 1 and "problem: JSON nested too deeply" in res.output
    for usage in (["--kind", "bogus"], ["--up-axis", "x"], ["--no-such-option"]):
        res = runner.invoke(app, ["data", "check", str(fit), *usage])
        assert res.exit_code == 2, (usage, res.output)
    assert runner.invoke(app, ["data", "check"]).exit_code == 2  # FILE missing


def test_data_check_choices_are_the_library_ones():
    assert data_cmd.KindChoice.__args__ == FILE_KINDS
    assert data_cmd.UpAxisChoice.__args__ == UP_AXES
