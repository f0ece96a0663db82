"""The shipped data and models are found from the installed package: a non-editable install, run
from another directory, evaluates a shipped expert to its committed numbers and writes only there.
"""

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from polymimic.cli import main
from polymimic.configs import apply_overrides
from polymimic.dataset import (
    PAPER_CLIPS,
    SHIPPED_DATA,
    SHIPPED_EXPERTS,
    clip_groups,
    clips_dir,
    demo_policy,
    expand_clips,
    import_dir,
    load_spec,
    released_models,
    resolve_checkpoint,
    resolve_clip,
)
from polymimic.errors import UserError
from polymimic.learn.config import make_config
from polymimic.learn.pipeline import PIPELINE_PRESETS
from polymimic.motion.clip import load_clip
from polymimic.motion.quality import check_shipped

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


# The seven clips the committed models were trained and evaluated on: name -> (source, crop).
TABLE1_CLIPS = {
    "walk": ("Female1_B03_Walk1.bvh", (None, None)),
    "skip_to_walk": ("Female1_B27_SkipToWalk1.bvh", (None, None)),
    "skip_to_stand": ("Female1_A15_SkipToStand.bvh", (None, None)),
    "crouch": ("Female1_A07_Crouch.bvh", (None, None)),
    "crouch_to_lie": ("Female1_A08_CrouchToLie.bvh", (None, None)),
    "swing": ("Female1_A03_SwingT2.bvh", (None, None)),
    "crawl": ("Female1_A11_CrawlForward.bvh", (0.0, 5.0)),
}


def test_the_spec_names_every_shipped_accad_take_once_and_keeps_table1s_clips():
    specs, _ = load_spec(SHIPPED_DATA / "dataset.toml")
    raw = sorted((SHIPPED_DATA / "raw" / "accad_female1").glob("*.bvh"))
    assert len(raw) == 31 and sorted(s.source for s in specs) == raw
    assert clip_groups(SHIPPED_DATA / "dataset.toml")["accad31"] == tuple(s.name for s in specs)
    assert all(s.family for s in specs)
    by_name = {s.name: s for s in specs}
    for name, (source, crop) in TABLE1_CLIPS.items():
        spec = by_name[name]
        assert (spec.source.name, (spec.start_s, spec.end_s)) == (source, crop), name
    assert set(PAPER_CLIPS) < set(TABLE1_CLIPS)


def test_every_clip_of_the_spec_resolves_and_loads_as_imported_from_its_source():
    specs, attribution = load_spec(SHIPPED_DATA / "dataset.toml")
    for spec in specs:
        clip = load_clip(resolve_clip(spec.name))
        assert clip.name == spec.name and clip.meta["dataset_source"] == spec.source.name
        assert clip.meta["source_sha256"] == hashlib.sha256(spec.source.read_bytes()).hexdigest()
        assert clip.meta["crop_s"] == [spec.start_s, spec.end_s]
        assert clip.meta["attribution"] == attribution and clip.fps == 30.0


def test_a_clip_that_misses_a_retarget_goal_says_why_and_the_others_meet_them():
    """Checked on two short clips: `run` misses only the skating goal and carries the note."""
    specs = {s.name: s for s in load_spec(SHIPPED_DATA / "dataset.toml")[0]}
    assert [n for n, s in specs.items() if s.retarget_note] == ["run"]
    assert "skating" in specs["run"].retarget_note
    rows = {r["name"]: r for r in check_shipped(["run", "stand"])}
    assert [g for g, ok in rows["run"]["goals"].items() if not ok] == ["skating"]
    assert rows["stand"]["ok"]


def test_leave_out_split_spans_the_families_and_is_disjoint_from_training():
    groups = clip_groups(SHIPPED_DATA / "dataset.toml")
    held_out, train = groups["accad31_held_out"], groups["accad31_train"]
    assert len(held_out) >= 6 and not set(held_out) & set(train)
    assert sorted(held_out + train) == sorted(groups["accad31"])
    assert not set(held_out) & set(TABLE1_CLIPS)
    family = {s.name: s.family for s in load_spec(SHIPPED_DATA / "dataset.toml")[0]}
    assert len({family[c] for c in held_out}) == len(held_out)  # one per family
    for c in held_out:  # each leaves at least two takes of its family in training
        assert sum(family[t] == family[c] for t in train) >= 2, c
    doc = (REPO / "results" / "accad31_leave_out.md").read_text()
    assert sorted(re.findall(r"\| `(\w+)` \|", doc)) == sorted(held_out)


def test_clip_groups_expand_in_configs_and_on_the_command_line(tmp_path, monkeypatch, capsys):
    data = tmp_path / "data"
    data.mkdir()
    spec = "".join(f'[[clip]]\nname = "{n}"\nsource = "raw/{n}.bvh"\n' for n in "abc")
    groups = '[groups]\nall = ["a", "b", "c", "a"]\nsome = ["c", "b"]\n'
    rest = 'rest = {of = "all", without = "some"}\n'
    (data / "dataset.toml").write_text(spec + groups + rest)
    monkeypatch.setenv("POLYMIMIC_DATA", str(data))
    assert clip_groups() == {"all": ("a", "b", "c"), "some": ("c", "b"), "rest": ("a",)}
    assert expand_clips(["some", "a", "b"]) == ("c", "b", "a")
    assert make_config("tiny", ["clips=rest"]).clips == ("a",)
    pipeline = apply_overrides(PIPELINE_PRESETS["smoke"], ["clips=some"])
    assert pipeline.clips == ("c", "b")
    with pytest.raises(UserError, match="'some' is a group of clips"):
        resolve_clip("some")
    assert main(["eval", "--checkpoint", str(tmp_path / "x.pt"), "--clips", "rest"]) == 2
    assert "a.npz: clip 'a' is not imported yet" in capsys.readouterr().err  # expanded
    for bad, message in (
        ('bad = ["a", "z"]', "unknown clip"),
        ('a = ["b"]', "both a clip and a group"),
        ('x = {of = "y", without = "some"}\ny = {of = "x", without = "some"}', "through itself"),
        ('x = {of = "nope", without = "some"}', "'nope', which is no group"),
        ('x = {of = "all"}', "exactly 'of' and 'without'"),
    ):
        (data / "dataset.toml").write_text(spec + groups + bad + "\n")
        with pytest.raises(UserError, match=message):
            clip_groups()
    (data / "dataset.toml").unlink()
    assert expand_clips(["all"]) == ("all",)  # no spec, no groups


def test_the_unshipped_female1_takes_are_the_other_50_under_names_of_their_own(
    tmp_path, monkeypatch
):
    """data/accad_female1_more (outside the package): the 50 Female1 takes the package does not
    ship, each with a name no shipped clip has and its provenance row; the spec imports (its
    clips are not committed: `POLYMIMIC_DATA=data/accad_female1_more polymimic motions import`
    writes them in about a minute)."""
    more = REPO / "data" / "accad_female1_more"
    specs, attribution = load_spec(more / "dataset.toml")
    shipped, shipped_attribution = load_spec(SHIPPED_DATA / "dataset.toml")
    assert len(specs) == 50 and attribution == shipped_attribution
    assert not {s.name for s in specs} & {s.name for s in shipped}
    assert not {s.source.name for s in specs} & {s.source.name for s in shipped}
    assert clip_groups(more / "dataset.toml")["accad_more50"] == tuple(s.name for s in specs)
    sources = (more / "SOURCES.md").read_text()
    for spec in specs:
        assert spec.family and spec.source.parent == more / "raw", spec.name
        digest = hashlib.sha256(spec.source.read_bytes()).hexdigest()
        assert f"| `{spec.source.name}` | `{spec.name}` |" in sources and digest[:16] in sources
    short = next(s for s in specs if s.name == "run_with_box")  # 52 frames
    data = tmp_path / "more"
    (data / "raw").mkdir(parents=True)
    shutil.copy(short.source, data / "raw")
    (data / "dataset.toml").write_text(
        f'attribution = "{attribution}"\n[[clip]]\nname = "{short.name}"\n'
        f'source = "raw/{short.source.name}"\nfamily = "{short.family}"\n'
    )
    monkeypatch.setenv("POLYMIMIC_DATA", str(data))
    assert main(["motions", "import"]) == 0
    clip = load_clip(data / "clips" / f"{short.name}.npz")
    assert clip.meta["source_sha256"] == hashlib.sha256(short.source.read_bytes()).hexdigest()
    assert clip.meta["attribution"] == attribution and clip.num_frames == 52


def test_a_spec_includes_others_and_reads_their_clips_from_their_folders(
    tmp_path, monkeypatch, capsys
):
    """`include`: a data folder of your own extends the shipped dataset (by the name
    "polymimic") or another folder's spec without copying them: their clips, groups and
    attribution come first, each clip file stays in its own spec's clips/ (one name, one file),
    groups may name groups, and `motions import` imports only the folder's own clips."""
    other = tmp_path / "other"
    (other / "clips").mkdir(parents=True)
    (other / "dataset.toml").write_text(
        'attribution = "theirs"\n[[clip]]\nname = "b"\nsource = "raw/b.bvh"\nfamily = "walk"\n'
        '[groups]\nbs = ["b"]\n'
    )
    (other / "clips" / "b.npz").write_bytes(b"")  # present is enough for resolve_clip
    mine = tmp_path / "mine"
    mine.mkdir()
    # the shipped spec twice (directly and through the other one) counts once
    (other / "dataset.toml").write_text(
        'include = ["polymimic"]\n' + (other / "dataset.toml").read_text()
    )
    head = 'include = ["polymimic", "../other/dataset.toml"]\nattribution = "mine"\n'
    own = '[[clip]]\nname = "a"\nsource = "raw/a.bvh"\n'
    groups = '[groups]\nboth = ["bs", "a", "walk"]\nmost = {of = "both", without = "bs"}\n'
    (mine / "dataset.toml").write_text(head + own + groups)
    monkeypatch.setenv("POLYMIMIC_DATA", str(mine))

    specs, attribution = load_spec()
    shipped, shipped_attribution = load_spec(SHIPPED_DATA / "dataset.toml")
    assert [s.name for s in specs] == [s.name for s in shipped] + ["b", "a"]
    assert attribution.split("\n") == [shipped_attribution, "theirs", "mine"]
    assert [s.included for s in specs[-2:]] == [True, False]
    assert specs[-2].source == (other / "raw" / "b.bvh").resolve()
    groups_now = clip_groups()
    assert groups_now["accad31"] == clip_groups(SHIPPED_DATA / "dataset.toml")["accad31"]
    assert groups_now["both"] == ("b", "a", "walk") and groups_now["most"] == ("a", "walk")
    assert resolve_clip("walk") == SHIPPED_DATA / "clips" / "walk.npz"  # the shipped file
    assert resolve_clip("b") == (other / "clips" / "b.npz").resolve()
    with pytest.raises(UserError, match="clip 'a' is not imported yet"):
        resolve_clip("a")
    (other / "clips" / "b.npz").unlink()
    with pytest.raises(UserError, match=f"POLYMIMIC_DATA={other.resolve()} polymimic motions"):
        resolve_clip("b")
    (mine / "raw").mkdir()  # a short take (52 frames) as the own clip's source
    shutil.copy(REPO / "data/accad_female1_more/raw/Female1_C22_RunWithBox.bvh", mine / "raw/a.bvh")
    assert main(["motions", "import"]) == 0
    assert sorted(p.name for p in (mine / "clips").iterdir()) == ["a.npz"]  # only the own one
    assert resolve_clip("a") == mine / "clips" / "a.npz"
    assert load_clip(mine / "clips" / "a.npz").meta["attribution"] == "mine"  # not the others'
    out = capsys.readouterr().out
    assert f"{len(shipped)} clips of an included spec are read from {SHIPPED_DATA / 'clips'}" in out
    assert f"1 clips of an included spec are read from {(other / 'clips').resolve()} (1 not" in out

    for bad, message in (
        ('include = ["dataset.toml"]\n', "includes itself"),
        ('include = ["../nowhere/dataset.toml"]\n', "dataset spec not found"),
        ('include = "polymimic"\n', "must be a list"),
        ('include = ["polymimic"]\n' + own.replace('"a"', '"walk"', 1), "not unique.*walk"),
        ('include = ["polymimic"]\n[groups]\naccad31 = ["walk"]\n', "already defined"),
    ):
        (mine / "dataset.toml").write_text(bad)
        with pytest.raises(UserError, match=message):
            load_spec() if "groups" not in bad else clip_groups()


def test_the_81_take_data_folder_is_the_shipped_and_the_other_50_takes(monkeypatch):
    """data/accad_female1_all: the 31 shipped takes and the 50 others by inclusion; its leave-out
    split holds out accad31's eight takes and the second take of one of them."""
    monkeypatch.setenv("POLYMIMIC_DATA", str(REPO / "data" / "accad_female1_all"))
    groups = clip_groups()
    assert len(groups["accad81"]) == 81 == len(set(groups["accad81"])) == len(load_spec()[0])
    assert groups["accad81"][:31] == groups["accad31"]
    held_out = set(groups["accad31_held_out"])
    train = set(groups["accad81_train"])
    assert not train & (held_out | {"walk_to_stand_take2"})
    assert train | held_out | {"walk_to_stand_take2"} == set(groups["accad81"])
    assert resolve_clip("walk") == SHIPPED_DATA / "clips" / "walk.npz"
    leave_out = PIPELINE_PRESETS["accad81_leave_out"]
    assert expand_clips(leave_out.held_out) == groups["accad31_held_out"]
    assert expand_clips(leave_out.clips) == groups["accad81_train"]
