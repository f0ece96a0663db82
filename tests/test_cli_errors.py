"""The CLI's top level: a UserError is one line and exit 2, anything else one line and exit 1
(``--debug`` re-raises), and a closed output pipe ends the command quietly."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from polymimic import cli, humanoid
from polymimic.dataset import SHIPPED_DATA
from polymimic.errors import UserError

ROOT = Path(__file__).parents[1]


def _raise(exc: BaseException):
    def build_mjcf(**kwargs):
        raise exc

    return build_mjcf


def test_user_error_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.setattr(humanoid, "build_mjcf", _raise(UserError("in.bvh: bad\nthing")))
    assert cli.main(["humanoid"]) == 2
    assert capsys.readouterr().err == "polymimic: error: in.bvh: bad thing\n"


def test_unexpected_exception_is_one_line_exit_1(monkeypatch, capsys):
    monkeypatch.setattr(humanoid, "build_mjcf", _raise(KeyError("body")))
    assert cli.main(["humanoid"]) == 1
    err = capsys.readouterr().err
    assert err == (
        "polymimic: internal error: KeyError: 'body' (rerun with --debug for the traceback)\n"
    )


@pytest.mark.parametrize("argv", [["--debug", "humanoid"], ["humanoid", "--debug"]])
def test_debug_re_raises(monkeypatch, argv):
    monkeypatch.setattr(humanoid, "build_mjcf", _raise(ZeroDivisionError("x")))
    with pytest.raises(ZeroDivisionError):
        cli.main(argv)


def test_closed_pipe_exits_quietly(tmp_path):
    """`polymimic humanoid | head -1`: the reader goes away before the output is written."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "polymimic.cli", "humanoid"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        env=env,
    )
    proc.stdout.close()  # nobody reads: the command's first write meets a broken pipe
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141
    assert err == ""


@pytest.mark.parametrize("fps", ["1e5", "0", "-30", "nan"])
def test_import_output_rate_is_bounded(tmp_path, capsys, fps):
    src = SHIPPED_DATA / "raw" / "accad_female1" / "Female1_A01_Stand.bvh"
    argv = ["motions", "import", str(src), "--out", str(tmp_path / "out"), "--fps", fps]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"polymimic: error: {src}: output frame rate must be 1 to 1000 Hz")
    assert err.count("\n") == 1 and not (tmp_path / "out").exists()
