"""The shipped data and models are found from the installed package: a non-editable install, run
from another directory, evaluates a shipped expert to its committed numbers and writes only there.
"""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from polymimic.cli import main
from polymimic.dataset import (
    SHIPPED_DATA,
    SHIPPED_EXPERTS,
    clips_dir,
    demo_policy,
    import_dir,
    load_spec,
    released_models,
    resolve_checkpoint,
)

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "polymimic"


def _shipped_files() -> set[str]:
    """Every file under polymimic/data and polymimic/models, as a wheel names it."""
    return {
        p.relative_to(REPO).as_posix()
        for folder in (PACKAGE / "data", PACKAGE / "models")
        for p in folder.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }


def _tree(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel, site folder): polymimic built as a wheel and installed non-editable."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"  # build a copy: setuptools writes build/ and *.egg-info where it builds
    shutil.copytree(PACKAGE, src / "polymimic", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    build = [*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"), str(src)]
    subprocess.run(build, check=True, capture_output=True, timeout=120)
    wheel = next((tmp / "dist").glob("polymimic-*.whl"))
    site = tmp / "site"
    install = [*pip, "install", "--no-deps", "--no-compile", "--target", str(site), str(wheel)]
    subprocess.run(install, check=True, capture_output=True, timeout=120)
    return wheel, site


def _run_installed(site: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(site), "PYTHONDONTWRITEBYTECODE": "1"}
    env.pop("POLYMIMIC_DATA", None)
    cmd = [sys.executable, "-m", "polymimic.cli", *args]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_wheel_holds_the_clips_spec_raw_sources_and_models(installed):
    wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    assert _shipped_files() <= names
    specs, _ = load_spec(SHIPPED_DATA / "dataset.toml")
    for spec in specs:
        assert f"polymimic/data/clips/{spec.name}.npz" in names
        assert spec.source.relative_to(REPO).as_posix() in names
    for model in released_models().values():
        assert model.path.relative_to(REPO).as_posix() in names
    assert "polymimic/models/released.toml" in names


def test_installed_eval_of_a_shipped_expert_reproduces_it_and_writes_only_into_cwd(
    installed, tmp_path
):
    _, site = installed
    site_before = _tree(site)
    r = _run_installed(site, tmp_path, "eval", "--checkpoint", "walk")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.eval.csv", "walk.eval.json"]
    assert _tree(site) == site_before
    fresh = json.loads((tmp_path / "walk.eval.json").read_text())
    assert Path(fresh["checkpoint"]) == site / "polymimic" / "models" / "experts" / "walk.pt"
    saved = json.loads((SHIPPED_EXPERTS / "walk" / "eval.json").read_text())
    assert fresh["success"] == saved["success"] == 1.0
    for key in ("gt_err", "gt_err_max"):
        assert fresh["clips"]["walk"][key] == pytest.approx(saved["clips"]["walk"][key], abs=1e-6)
    assert f"{saved['clips']['walk']['gt_err']:.4f}" in r.stdout

    listed = _run_installed(site, tmp_path, "models", "--json")
    assert listed.returncode == 0, listed.stderr
    paths = {m["name"]: Path(m["path"]) for m in json.loads(listed.stdout)}
    installed_models = site / "polymimic" / "models"
    assert paths["walk"] == installed_models / "experts" / "walk.pt"
    assert paths[demo_policy()[1].stem] == installed_models / "unified" / demo_policy()[1].name


def test_checkpoint_names_resolve_to_released_models_and_paths_stay_paths(tmp_path, capsys):
    assert resolve_checkpoint("walk") == SHIPPED_EXPERTS / "walk.pt"
    assert (
        resolve_checkpoint("stage3_bc_ppo_seed0")
        == PACKAGE / "models/unified/stage3_bc_ppo_seed0.pt"
    )
    assert resolve_checkpoint(tmp_path / "walk.pt") == tmp_path / "walk.pt"  # .pt: a path
    (tmp_path / "walk").write_bytes(b"")
    assert resolve_checkpoint(tmp_path / "walk") == tmp_path / "walk"  # a file wins
    with pytest.raises(SystemExit) as e:
        main(["eval", "--checkpoint", "wallk"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "'wallk' is neither a checkpoint file nor a released model" in err and "walk," in err


def test_motions_import_writes_to_the_data_folder_or_cwd_never_the_package(tmp_path, monkeypatch):
    monkeypatch.delenv("POLYMIMIC_DATA", raising=False)
    assert import_dir() == Path("clips") and clips_dir() == SHIPPED_DATA / "clips"
    data = tmp_path / "data"
    (data / "raw").mkdir(parents=True)
    shutil.copy(SHIPPED_DATA / "raw/accad_female1/Female1_A01_Stand.bvh", data / "raw/stand.bvh")
    (data / "dataset.toml").write_text(
        '[[clip]]\nname = "stand"\nsource = "raw/stand.bvh"\nend_s = 1.0\n'
    )
    monkeypatch.setenv("POLYMIMIC_DATA", str(data))
    monkeypatch.chdir(tmp_path)
    assert import_dir() == data / "clips"
    assert main(["motions", "import"]) == 0
    assert sorted(p.name for p in (data / "clips").iterdir()) == ["stand.npz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]
