"""The field's file formats in and out: up axis, safe pickles (PHC / SMPLSim, MoSh++), AMASS
SMPL-H and SMPL-X export, and `motions check` / `import` / `list` on any file.

Every sample is made here from a shipped clip (no third-party data): a z-up export, its y-up
twin, a PHC pickle of it. The round trips are judged by the committed walk expert.
"""

from __future__ import annotations

import fnmatch
import io
import json
import os
import pickle
import sys
import types
import zlib
from collections import OrderedDict

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from polymimic import humanoid
from polymimic.cli import main
from polymimic.dataset import SHIPPED_DATA, SHIPPED_EXPERTS, clips_dir
from polymimic.errors import UserError
from polymimic.eval.core import run_trials, summarize
from polymimic.motion import upaxis
from polymimic.motion.amass import (
    HAND_POSE_KEY,
    PELVIS_TEMPLATE,
    export_amass,
    export_filename,
    import_amass,
    qpos_to_smpl,
)
from polymimic.motion.clip import load_clip, save_clip
from polymimic.motion.importer import import_clips, import_file
from polymimic.motion.pickles import load_pickle
from polymimic.motion.quality import check_paths
from polymimic.policy.loader import load_policy

Z_UP_TO_Y_UP = Rotation.from_euler("x", -90, degrees=True)


@pytest.fixture(scope="module")
def walk():
    return load_clip(clips_dir() / "walk.npz")


def to_y_up(arrays: dict) -> dict:
    """An AMASS-style export turned into a y-up file: the world rotated -90 deg about x, the
    pelvis (trans + J0) with it; root_orient / poses[:, :3] rotated; the rest untouched."""
    out = dict(arrays)
    pelvis = Z_UP_TO_Y_UP.apply(arrays["trans"] + PELVIS_TEMPLATE)
    out["trans"] = pelvis - PELVIS_TEMPLATE
    for key in ("root_orient", "poses"):
        if key in out:
            out[key] = np.array(out[key])
            out[key][:, :3] = (Z_UP_TO_Y_UP * Rotation.from_rotvec(out[key][:, :3])).as_rotvec()
    out.pop("up_axis", None)  # a y-up file in the wild does not say so: the motion must tell
    return out


def write_y_up_smplx(clip, path):
    export_amass(clip, path, "amass-smplx")
    with np.load(path) as z:
        arrays = to_y_up(dict(z))
    np.savez(path, **arrays)
    return path


def phc_motion_of(clip, fps=True) -> dict:
    """A PHC / SMPLSim motion dict of a clip (PHC's keys; SMPL-order pose_aa, hands kept)."""
    aa, trans = qpos_to_smpl(clip.qpos)
    motion = {
        "pose_aa": aa.reshape(clip.num_frames, 72),
        "trans_orig": trans,
        "root_trans_offset": trans + PELVIS_TEMPLATE,
        "pose_quat_global": np.zeros((clip.num_frames, 24, 4)),  # ignored
        "beta": np.arange(16) / 10.0,
        "gender": "female",
    }
    if fps:
        motion["fps"] = int(clip.fps)
    return motion


def write_pickle(path, obj, protocol=4):
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=protocol)
    return path


# --------------------------------------------------------------------------------------------
# pickles: plain data only, never code


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_a_code_payload_is_never_run(tmp_path, protocol):
    marker = tmp_path / "marker"
    path = write_pickle(tmp_path / "evil.pkl", {"pose_aa": _Payload(marker)}, protocol)
    with pytest.raises(UserError, match=r"refused: the pickle asks for the global '(posix|os)"):
        load_pickle(path)
    # through the CLI: one line naming the file, exit 2, nothing written, nothing run
    assert main(["motions", "import", str(path), "--out", str(tmp_path / "out")]) == 2
    assert not marker.exists() and not (tmp_path / "out").exists()
    # zlib-compressed (joblib's compress=True) the same
    (tmp_path / "evil.z.pkl").write_bytes(zlib.compress(path.read_bytes()))
    with pytest.raises(UserError, match="evil.z.pkl: refused"):
        load_pickle(tmp_path / "evil.z.pkl")
    assert not marker.exists()


def test_numpy_cannot_be_used_as_a_callable(tmp_path):
    # GLOBAL numpy.ndarray + REDUCE: numpy's constructor would allocate what the file says
    stream = b"\x80\x02cnumpy\nndarray\nK\x10\x85R."
    (tmp_path / "alloc.pkl").write_bytes(stream)
    with pytest.raises(UserError, match="alloc.pkl: not a readable pickle"):
        load_pickle(tmp_path / "alloc.pkl")
    for bad in (b"", b"\x80\x04garbage", b"\x78\x9cnot zlib"):
        (tmp_path / "bad.pkl").write_bytes(bad)
        with pytest.raises(UserError, match="bad.pkl: (not a readable pickle|compressed)"):
            load_pickle(tmp_path / "bad.pkl")


def test_plain_data_of_every_protocol(tmp_path):
    data = {
        "f": np.asfortranarray(np.arange(12.0).reshape(3, 4)),
        "i": np.arange(5, dtype=np.int16),
        "u": np.array("neutral"),
        "o": np.array(["a", None, 3], dtype=object),
        "s": np.float32(2.5),
        "od": OrderedDict(a=1, b=[1, 2, (3, 4)]),
        "set": {1, 2},
        "bytes": b"\x00\xff",
    }
    for protocol in range(6):
        got = load_pickle(write_pickle(tmp_path / f"p{protocol}.pkl", data, protocol))
        assert got.keys() == data.keys()
        for k in ("f", "i", "u", "o"):
            assert got[k].dtype == data[k].dtype and (got[k] == data[k]).all()
        assert got["s"] == 2.5 and type(got["s"]) is np.float32
        assert got["od"] == data["od"] and got["set"] == {1, 2} and got["bytes"] == b"\x00\xff"


def _joblib_style_dump(obj, path, monkeypatch, compress=False):
    """A file in joblib's layout (from joblib's numpy_pickle.py): each array pickled as a
    joblib.numpy_pickle.NumpyArrayWrapper, then one padding-length byte, the padding, the
    array's bytes. Written with a stand-in module, so joblib need not be installed."""

    class NumpyArrayWrapper:
        pass

    module = types.ModuleType("joblib.numpy_pickle")
    module.NumpyArrayWrapper = NumpyArrayWrapper
    NumpyArrayWrapper.__module__ = "joblib.numpy_pickle"
    NumpyArrayWrapper.__qualname__ = "NumpyArrayWrapper"
    monkeypatch.setitem(sys.modules, "joblib", types.ModuleType("joblib"))
    monkeypatch.setitem(sys.modules, "joblib.numpy_pickle", module)

    class Writer(pickle._Pickler):
        def save(self, o, save_persistent_id=True):
            if type(o) is not np.ndarray:
                return super().save(o, save_persistent_id)
            wrapper = NumpyArrayWrapper()
            wrapper.__dict__.update(subclass=np.ndarray, shape=o.shape, order="C",
                                    dtype=o.dtype, allow_mmap=True,
                                    numpy_array_alignment_bytes=16)  # fmt: skip
            super().save(wrapper)
            self.framer.commit_frame(force=True)
            pad = 16 - (self.stream.tell() + 1) % 16
            self.stream.write(bytes([pad]) + b"\xff" * pad + np.ascontiguousarray(o).tobytes())

    stream = io.BytesIO()
    writer = Writer(stream, protocol=4)
    writer.stream = stream
    writer.dump(obj)
    data = stream.getvalue()
    path.write_bytes(zlib.compress(data, 3) if compress else data)
    return path


def test_joblib_layout_and_a_lying_array(tmp_path, monkeypatch, walk):
    motions = {"0-walk": phc_motion_of(walk)}
    for compress in (False, True):
        path = _joblib_style_dump(motions, tmp_path / f"j{compress}.pkl", monkeypatch, compress)
        got = load_pickle(path)["0-walk"]
        np.testing.assert_array_equal(got["pose_aa"], motions["0-walk"]["pose_aa"])
        assert got["fps"] == 30 and got["gender"] == "female"
    # an array wrapper that claims more bytes than the file holds is refused, not allocated
    big = _joblib_style_dump({"a": np.zeros(4)}, tmp_path / "big.pkl", monkeypatch)
    data = big.read_bytes().replace(b"K\x04\x85", b"J\x00\xe1\xf5\x05\x85")  # shape 4 -> 1e8
    big.write_bytes(data)
    with pytest.raises(UserError, match="big.pkl: not a readable pickle .*needs 800000000 bytes"):
        load_pickle(big)


# --------------------------------------------------------------------------------------------
# PHC / SMPLSim and MoSh++ pickles


def test_phc_pickle_imports_as_its_npz_twin(tmp_path, walk):
    twin = import_amass(export_amass(walk, tmp_path / "walk_poses.npz"), "walk")
    path = write_pickle(tmp_path / "walk.pkl", {"0-ACCAD_walk_poses": phc_motion_of(walk)})
    clip = import_file(path)
    assert clip.name == "walk"  # one motion: named after the file
    np.testing.assert_allclose(clip.qpos, twin.qpos, atol=1e-9)
    assert clip.meta["gender"] == "female" and clip.meta["betas"][:3] == [0.0, 0.1, 0.2]
    assert "not applied" in clip.meta["skeleton"] and clip.meta["pickle_layout"] == "phc"
    assert clip.meta["up_axis"]["source_up"] == "z"
    # the pelvis given only as root_trans_offset (trans + J0) lands in the same place
    only_offset = {k: v for k, v in phc_motion_of(walk).items() if k != "trans_orig"}
    again = import_file(write_pickle(tmp_path / "offset.pkl", only_offset))
    np.testing.assert_allclose(again.qpos, twin.qpos, atol=1e-9)


def test_phc_pickle_frame_rate_and_several_motions(tmp_path, walk):
    no_rate = write_pickle(tmp_path / "norate.pkl", phc_motion_of(walk, fps=False))
    with pytest.raises(UserError, match="norate.pkl: the file stores no frame rate; .*--fps-in"):
        import_file(no_rate)
    assert import_file(no_rate, fps_in=30.0).meta["source_fps"] == 30.0
    with pytest.raises(UserError, match="says 30 fps but --fps-in says 60"):
        import_file(write_pickle(tmp_path / "rate.pkl", phc_motion_of(walk)), fps_in=60.0)
    two = {"a/walk one": phc_motion_of(walk), "b": phc_motion_of(walk)}
    clips = import_clips(write_pickle(tmp_path / "two.pkl", two))
    assert [c.name for c in clips] == ["a_walk_one", "b"]
    with pytest.raises(UserError, match="holds 2 motions"):
        import_file(tmp_path / "two.pkl")
    with pytest.raises(UserError, match="list.pkl: not a PHC/SMPLSim motion pickle"):
        import_file(write_pickle(tmp_path / "list.pkl", [1, 2]))


def test_mosh_pickles_both_layouts_and_y_up(tmp_path, walk):
    aa, trans = qpos_to_smpl(walk.qpos)
    T = walk.num_frames
    fullpose = np.zeros((T, 165))
    fullpose[:, :66] = aa[:, :22].reshape(T, 66)
    cfg = {"surface_model": {"gender": "male", "type": "smplx"}}
    current = {"fullpose": fullpose, "trans": trans, "betas": np.zeros(16),
               "stageii_debug_details": {"mocap_frame_rate": 30.0, "cfg": cfg}}  # fmt: skip
    settings = {"gender": "female", "fitting_model": "smplh"}
    legacy = {"pose_est_fullposes": fullpose[:, :156], "pose_est_trans": trans,
              "mocap_framerate": 30.0, "ps": settings}  # fmt: skip
    twin = import_amass(export_amass(walk, tmp_path / "t.npz"), "walk")
    hands = [3 * humanoid.BODY_INDEX[h] + 4 + k for h in ("L_Hand", "R_Hand") for k in range(3)]
    body = np.setdiff1d(np.arange(humanoid.NQ), hands)  # MoSh++ has no SMPL hand slot
    for name, d, model, gender in (("cur", current, "smplx", "male"),
                                   ("old", legacy, "smplh", "female")):  # fmt: skip
        clip = import_file(write_pickle(tmp_path / f"{name}.pkl", d, protocol=2))
        assert clip.meta["amass_model"] == model and clip.meta["gender"] == gender
        np.testing.assert_allclose(clip.qpos[:, body], twin.qpos[:, body], atol=1e-9)
    # a y-up MoSh++ pickle (as SAMP's) is detected and turned upright
    yup = to_y_up({"poses": fullpose, "trans": trans})
    current_y = dict(current, fullpose=yup["poses"], trans=yup["trans"])
    clip = import_file(write_pickle(tmp_path / "y.pkl", current_y))
    assert clip.meta["up_axis"]["source_up"] == "y"
    np.testing.assert_allclose(clip.qpos[:, body], twin.qpos[:, body], atol=1e-8)


# --------------------------------------------------------------------------------------------
# up axis


# The y-up twins the detection leaves undecided (then z is assumed), with the cues' votes: in a
# y-up crawl the floor says y and the head ahead of the feet (source z) says z; getting up from
# the floor travels too little for the floor cue, and a lying body gives no upright verdict.
CRAWL_VOTES = {"floor": {"y"}, "upright": {"z"}}
UNDECIDED_Y_UP_TWINS = {
    "crawl": CRAWL_VOTES,
    "crawl_backwards": CRAWL_VOTES,
    "lie_to_crouch": {"floor": set(), "upright": set()},
}


def test_up_axis_detected_on_every_shipped_clip_and_its_y_up_twin(model):
    for path in sorted(clips_dir().glob("*.npz")):
        clip = load_clip(path)
        for source_up, turn in (("z", np.eye(3)), ("y", Z_UP_TO_Y_UP.as_matrix())):
            qpos = upaxis.rotate_world(clip.qpos, turn)
            evidence = upaxis.up_evidence(upaxis.body_positions(qpos, model))
            if source_up == "y" and path.stem in UNDECIDED_Y_UP_TWINS:
                assert upaxis.votes(evidence) == UNDECIDED_Y_UP_TWINS[path.stem]
                assert upaxis.detect_up(evidence) is None
                _, info = upaxis.orient_z_up(qpos, "auto", model=model)
                assert info["source_up"] == "z" and info["how"].startswith("assumed")
                continue
            assert upaxis.detect_up(evidence) == source_up, (path.stem, evidence)
            back, info = upaxis.orient_z_up(qpos, "auto", model=model)
            assert info["source_up"] == source_up and info["how"] == "detected"
            np.testing.assert_allclose(back[:, :3], clip.qpos[:, :3], atol=1e-9)
            dots = np.abs(np.sum(back[:, 3:7] * clip.qpos[:, 3:7], axis=1))
            np.testing.assert_allclose(dots, 1.0, atol=1e-9)


def test_up_axis_forced_and_stated(tmp_path, walk):
    path = write_y_up_smplx(walk, tmp_path / "walk_stageii.npz")
    lying = import_amass(path, up="z")  # forced wrong: the check below flags it
    assert lying.meta["up_axis"] == {"source_up": "z", "how": "forced with --up"}
    row = check_paths([str(path)], up="z")[0]
    assert not row["ok"] and not row["goals"]["floating"] and row["float_cm"] > 100
    assert check_paths([str(path)])[0]["ok"]
    with np.load(path) as z:
        stated = dict(z, up_axis=np.array("Y_UP"))
    np.savez(tmp_path / "stated.npz", **stated)
    assert import_amass(tmp_path / "stated.npz").meta["up_axis"]["how"] == "the file's up_axis key"
    with pytest.raises(UserError, match="--up z is not supported for .bvh"):
        import_file(humanoid_bvh(), up="z")


def humanoid_bvh():
    return SHIPPED_DATA / "raw" / "accad_female1" / "Female1_B03_Walk1.bvh"


def short_bvh(path, frames=40):
    """The shipped walk BVH cut to its first frames (a fast source to retarget)."""
    lines = humanoid_bvh().read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("Frames:"))
    lines[at] = f"Frames:\t{frames}"
    path.write_text("\n".join(lines[: at + 2 + frames]) + "\n")
    return path


# --------------------------------------------------------------------------------------------
# export: fields, names, conventions


def test_export_fields_and_file_names(tmp_path, monkeypatch, walk):
    T = walk.num_frames
    h = export_amass(walk, tmp_path / export_filename("walk", "amass"), "amass")
    x = export_amass(walk, tmp_path / export_filename("walk", "amass-smplx"), "amass-smplx")
    # the globs of AMASS's tools (SMPL-H *_poses.npz, SMPL-X *_stageii.npz)
    assert fnmatch.fnmatch(h.name, "*_poses.npz") and fnmatch.fnmatch(x.name, "*_stageii.npz")
    with np.load(h, allow_pickle=False) as z:
        shapes = {k: z[k].shape for k in z.files}
        assert shapes["poses"] == (T, 156) and shapes["trans"] == (T, 3)
        assert shapes["dmpls"] == (T, 8) and shapes["betas"] == (16,)
        assert float(z["mocap_framerate"]) == float(z["mocap_frame_rate"]) == 30.0
        assert str(z["gender"]) == "neutral" and str(z["up_axis"]) == "z"
        assert "trans + J0" in str(z["pelvis_convention"]) and "CC BY 3.0" in str(z["attribution"])
        hands_h = z[HAND_POSE_KEY]
        assert np.abs(hands_h).max() > 0.005  # the walk's hand hinges are kept
    with np.load(x, allow_pickle=False) as z:
        want = {"root_orient": (T, 3), "pose_body": (T, 63), "pose_hand": (T, 90),
                "pose_jaw": (T, 3), "pose_eye": (T, 6), "poses": (T, 165), "trans": (T, 3),
                "betas": (16,), "gender": (), "mocap_framerate": (), "mocap_frame_rate": (),
                "surface_model_type": ()}  # fmt: skip
        assert {k: z[k].shape for k in want} == want
        assert str(z["surface_model_type"]) == "smplx" and str(z["gender"]) == "neutral"
        parts = ("root_orient", "pose_body", "pose_jaw", "pose_eye", "pose_hand")
        np.testing.assert_array_equal(z["poses"], np.concatenate([z[k] for k in parts], 1))
        np.testing.assert_array_equal(z[HAND_POSE_KEY], hands_h)
    # CLI: default names in the current folder, or inside a folder given as --out
    monkeypatch.chdir(tmp_path)
    (tmp_path / "out").mkdir()
    assert main(["motions", "export", "walk", "--format", "amass-smplx", "--out", "out"]) == 0
    assert main(["motions", "export", "walk"]) == 0
    assert (tmp_path / "out" / "walk_stageii.npz").exists() and (
        tmp_path / "walk_poses.npz"
    ).exists()
    assert main(["motions", "export", "walk", "--out", "walk_poses.npz/x.npz"]) == 2


# --------------------------------------------------------------------------------------------
# the committed walk expert tracks every round trip as it tracks the shipped walk


def test_walk_expert_tracks_the_export_the_y_up_smplx_and_the_phc_pickle(tmp_path, walk):
    smplh = import_file(export_amass(walk, tmp_path / "walk_poses.npz"), "smplh")
    y_up = import_file(write_y_up_smplx(walk, tmp_path / "y" / "walk_stageii.npz"), "y_up")
    phc = import_file(write_pickle(tmp_path / "walk.pkl", {"k": phc_motion_of(walk)}), "phc")
    assert y_up.meta["up_axis"]["source_up"] == "y"
    # one batch (the actor's numbers differ in the last bits between batch sizes, and a
    # tracked walk amplifies that to ~1 mm of gt_err), so every clip is judged alike
    clips = [walk, smplh, y_up, phc]
    policy = load_policy(SHIPPED_EXPERTS / "walk.pt", backend="cpu")
    names = [c.name for c in clips]
    res = summarize(run_trials(policy.actor, policy.make_env(clips=clips)), names)["clips"]
    base = res["walk"]
    saved = json.loads((SHIPPED_EXPERTS / "walk" / "eval.json").read_text())["gt_err"]
    assert base["success"] and base["gt_err"] == pytest.approx(saved, abs=3e-3)
    for name in names[1:]:
        assert res[name]["success"], (name, res[name])
        assert res[name]["gt_err"] == pytest.approx(base["gt_err"], abs=2e-3), (name, res)
        assert res[name]["gt_err_max"] == pytest.approx(base["gt_err_max"], abs=5e-3), name


# --------------------------------------------------------------------------------------------
# CLI: check any file, import options, list


def test_check_paths_json_and_strict(tmp_path, capsys, walk):
    good = export_amass(walk, tmp_path / "walk_poses.npz")
    lying = write_y_up_smplx(walk, tmp_path / "lying_stageii.npz")
    clip_file = clips_dir() / "walk.npz"
    assert main(["motions", "check", str(good), str(clip_file), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["walk_poses", "walk"] and all(r["ok"] for r in rows)
    assert rows[0]["path"] == str(good) and "float_cm" in rows[1]
    # a missed goal: exit 0 (the check ran), unless --strict
    assert main(["motions", "check", str(lying), "--up", "z", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["ok"] is False
    with pytest.raises(SystemExit) as e:
        main(["motions", "check", str(lying), "--up", "z", "--strict"])
    assert e.value.code == 1
    assert "floating" in capsys.readouterr().out.replace("float cm", "floating")
    # a folder: every file in it, the BVH source with its fidelity figures
    (tmp_path / "src").mkdir()
    short_bvh(tmp_path / "src" / "w.bvh")
    (tmp_path / "src" / "junk.pkl").write_bytes(b"\x80\x04junk")
    rows = check_paths([str(tmp_path / "src")])
    assert [r["name"] for r in rows] == ["junk", "w"]
    assert "not a readable pickle" in rows[0]["error"] and rows[1]["ok"] and "kp_feet_cm" in rows[1]
    assert main(["motions", "check", str(tmp_path / "nothing.npz")]) == 2


def test_import_name_clash_out_file_licence_and_fps_in(tmp_path, capsys, walk):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    export_amass(walk, tmp_path / "a" / "walk.npz")
    write_pickle(tmp_path / "b" / "walk.pkl", phc_motion_of(walk))
    out = tmp_path / "clips"
    assert (
        main(["motions", "import", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)])
        == 2
    )
    assert "name clash" in capsys.readouterr().err and not out.exists()
    # --out an existing file: refused before any source is read (this one does not exist)
    (tmp_path / "file").write_text("x")
    argv = ["motions", "import", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "file")]
    assert main(argv) == 2
    assert "is an existing file" in capsys.readouterr().err
    # a frame rate stored as `fps`, or none at all (then --fps-in); licences carried or given
    with np.load(tmp_path / "a" / "walk.npz") as z:
        arrays = {k: z[k] for k in ("poses", "trans")}
    np.savez(tmp_path / "rate.npz", fps=np.array(30.0), licence=np.array("CC0 1.0"), **arrays)
    np.savez(tmp_path / "norate.npz", **arrays)
    assert main(["motions", "import", str(tmp_path / "norate.npz"), "--out", str(out)]) == 2
    assert "--fps-in" in capsys.readouterr().err
    argv = ["motions", "import", str(tmp_path / "rate.npz"), str(tmp_path / "norate.npz"),
            "--out", str(out), "--fps-in", "30"]  # fmt: skip
    assert main(argv) == 0
    given = ["motions", "import", str(tmp_path / "a"), "--out", str(out / "given"),
             "--licence", "CC BY 4.0, me"]  # fmt: skip
    assert main(given) == 0
    capsys.readouterr()
    assert load_clip(out / "rate.npz").meta["licence"] == "CC0 1.0"
    assert load_clip(out / "norate.npz").meta["licence"].startswith("unknown")
    assert main(["motions", "list", str(out), "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["rate"]["licence"] == "CC0 1.0" and rows["walk"]["licence"] == "CC BY 4.0, me"
    assert rows["walk"]["frames"] == walk.num_frames
    assert main(["motions", "list"]) == 0
    assert "CC BY 3.0" in capsys.readouterr().out  # the shipped clips' attribution


def test_a_polymimic_clip_file_is_a_source_used_as_it_is(tmp_path, walk):
    path = save_clip(walk, tmp_path / "walk.npz")
    clip = import_file(path)
    assert clip.name == "walk" and clip.fps == walk.fps
    np.testing.assert_array_equal(clip.qpos, walk.qpos)
    assert clip.meta["attribution"] == walk.meta["attribution"]
    assert import_file(path, name="again").name == "again"
    for options in ({"fps": 60.0}, {"start_s": 1.0}, {"fps_in": 30.0}):
        with pytest.raises(UserError, match="polymimic clip file"):
            import_file(path, **options)
    # an AMASS npz is still read as a source, not as a clip file
    assert import_file(export_amass(walk, tmp_path / "walk_poses.npz")).meta["source_fps"] == 30.0
