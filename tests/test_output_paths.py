"""Output paths are checked before any work, in one line, exit 2; `view --host` fails fast on a
name it cannot resolve."""

import socket
import time

import pytest

from polymimic.cli import main
from polymimic.env.tracking import TrackingEnv
from polymimic.errors import UserError
from polymimic.utils import check_output_dir, check_output_file
from polymimic.viz import viewer


@pytest.fixture
def spots(tmp_path):
    """A regular file, a folder, and paths that no output may take."""
    file = tmp_path / "file.txt"
    file.write_text("mine")
    folder = tmp_path / "folder"
    folder.mkdir()
    return {"file": file, "folder": folder, "under_file": file / "out", "proc": "/proc/polymimic"}


def test_output_folder_and_file_checks(spots, tmp_path):
    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # a check creates nothing
    check_output_dir(spots["folder"])
    check_output_file(spots["file"])  # an existing file is overwritten
    check_output_file(tmp_path / "new" / "x.json")
    refused = [
        (check_output_dir, spots["file"], "is an existing file, expected a folder"),
        (check_output_dir, spots["under_file"] / "x", "which is a file, not a folder"),
        (check_output_dir, "/proc/polymimic", "is inside /proc"),
        (check_output_dir, "/sys/kernel/polymimic", "is inside /sys"),
        (check_output_file, spots["folder"], "is an existing folder, expected a file"),
        (check_output_file, spots["under_file"], "which is a file, not a folder"),
        (check_output_file, "/proc/self/polymimic.json", "is inside /proc"),
    ]
    for check, path, words in refused:
        with pytest.raises(UserError, match=words) as e:
            check(path, "--out")
        assert str(e.value).startswith(f"--out {path}: ") and "\n" not in str(e.value)


@pytest.mark.parametrize(
    "argv, where",
    [
        (["train", "expert", "--preset", "tiny", "--run", "{file}"], "file"),
        (["train", "expert", "--preset", "tiny", "--run", "{under_file}"], "under_file"),
        (["train", "scratch", "--preset", "tiny", "--run", "{proc}"], "proc"),
        (["train", "finetune", "--init", "walk", "--run", "{file}"], "file"),
        (["train", "distill", "--preset", "smoke", "--run", "{under_file}"], "under_file"),
        (["eval", "--checkpoint", "walk", "--out", "{under_file}"], "under_file"),
        (["eval", "--checkpoint", "walk", "--out", "{proc}"], "proc"),
        (["render", "--checkpoint", "walk", "--out", "{folder}"], "folder"),
        (["export", "onnx", "--checkpoint", "walk", "--out", "{file}"], "file"),
        (["demo", "--out", "{file}"], "file"),
        (["pipeline", "--preset", "smoke", "--out", "{under_file}"], "under_file"),
        (["pipeline", "--preset", "smoke", "--runs", "{file}"], "file"),
        (["plot", "{folder}", "--out", "{folder}"], "folder"),
        (["motions", "import", "x.bvh", "--out", "{file}"], "file"),
        (["motions", "render", "walk", "--out", "{under_file}"], "under_file"),
        (["humanoid", "--out", "{folder}"], "folder"),
    ],
)
def test_every_writing_command_checks_its_output_first(argv, where, spots, monkeypatch, capsys):
    def no_env(*args, **kwargs):
        raise AssertionError("work started before the output path was checked")

    monkeypatch.setattr(TrackingEnv, "__init__", no_env)
    argv = [a.format(**spots) for a in argv]
    t0 = time.perf_counter()
    assert main(argv) == 2
    assert time.perf_counter() - t0 < 10
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(spots[where]) in err, err
    assert any(w in err for w in ("is an existing", "which is a file", "is inside /proc")), err
    assert spots["file"].read_text() == "mine" and not list(spots["folder"].iterdir())


def test_view_fails_fast_on_a_host_it_cannot_resolve_or_serve(capsys):
    t0 = time.perf_counter()
    assert main(["view", "--host", "no-such-host.invalid", "--port", "0"]) == 2
    assert time.perf_counter() - t0 < 10  # before: a hang in viser's server start
    err = capsys.readouterr().err.strip()
    assert err.startswith("polymimic: error: --host no-such-host.invalid: cannot resolve")
    assert len(err.splitlines()) == 1
    with pytest.raises(UserError, match="not an address of this machine"):
        viewer.check_host("192.0.2.1")  # TEST-NET-1: resolvable, not ours
    viewer.check_host("127.0.0.1")
    viewer.check_host("localhost")


def test_view_gives_up_on_a_resolver_that_does_not_answer(monkeypatch):
    monkeypatch.setattr(socket, "getaddrinfo", lambda *a, **k: time.sleep(30))
    t0 = time.perf_counter()
    with pytest.raises(UserError, match="no answer from name resolution in 0.2 s"):
        viewer.check_host("slow.example", timeout_s=0.2)
    assert time.perf_counter() - t0 < 2
