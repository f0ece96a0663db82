"""Checkpoints: each structural problem is one line naming the file, before any env is built;
a content checksum catches changed bytes; the committed checkpoints (no checksum) still load."""

import json

import pytest
import torch

from polymimic.cli import main
from polymimic.dataset import SHIPPED_EXPERTS, released_models
from polymimic.env.tracking import TrackingEnv
from polymimic.errors import UserError
from polymimic.policy import checkpoint as ckpt
from polymimic.policy.loader import load_policy

WALK = SHIPPED_EXPERTS / "walk.pt"


@pytest.fixture(scope="module")
def walk_raw():
    """walk.pt as torch.load gives it (config and obs_layout JSON text), without its checksum:
    the structural checks are what the mutations below exercise (and a checkpoint written
    before checksums existed has none)."""
    raw = torch.load(WALK, weights_only=True)
    raw.pop(ckpt.CHECKSUM_KEY, None)
    return raw


def _fresh(raw):
    """A copy that a mutation may change in place (tensors cloned, JSON decoded)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    out["actor"] = {k: v.clone() for k, v in raw["actor"].items()}
    out["config"] = json.loads(raw["config"])
    return out


def _with(key, value):
    def change(d):
        d[key] = value
        return d

    return change


def _drop(key):
    def change(d):
        del d[key]
        return d

    return change


def _config(change):
    def mutate(d):
        change(d["config"])
        return d

    return mutate


def _actor(key, fn):
    def mutate(d):
        if fn is None:
            del d["actor"][key]
        else:
            d["actor"][key] = fn(d["actor"].get(key))
        return d

    return mutate


def _nan_at(t, value=float("nan")):
    t = t.clone()
    t.view(-1)[t.numel() // 2] = value
    return t


def _negative(t):
    t = t.clone()
    t.view(-1)[0] = -1.0
    return t


# (mutation of a fresh copy of walk.pt, or a whole new top level; words the message must hold)
CASES = {
    "top-level list": (lambda d: [1, 2], "the top level is a list"),
    "top-level tensor": (lambda d: torch.zeros(3), "the top level is a Tensor"),
    "top-level str": (lambda d: "walk", "the top level is a str"),
    "top-level None": (lambda d: None, "the top level is a NoneType"),
    "no config": (_drop("config"), "no 'config' entry"),
    "no obs_layout": (_drop("obs_layout"), "no 'obs_layout' entry"),
    "no actor": (_drop("actor"), "no 'actor' entry"),
    "no format": (_drop("format"), "format None"),
    "config a list": (_with("config", [1, 2]), "'config' is a list"),
    "config not JSON": (_with("config", "{walk"), "'config' is not JSON"),
    "config a JSON list": (_with("config", "[1, 2]"), "'config' is a JSON list"),
    "obs_layout an int": (_with("obs_layout", 3), "'obs_layout' is a int"),
    "actor a list": (_with("actor", [1.0]), "'actor' is a list"),
    "clips an int": (_with("clips", 7), "'clips' is a int"),
    "clips of ints": (_with("clips", [1, 2]), "'clips' holds a non-string"),
    "iteration a str": (_with("iteration", "220"), "'iteration' is a str"),
    "best not JSON": (_with("best", "{"), "'best' is not JSON"),
    "weight of the wrong shape": (
        _actor("net.0.weight", lambda t: t[:, :-1]),
        "actor['net.0.weight'] has shape (512, 1223), its config needs (512, 1224)",
    ),
    "missing weight": (_actor("net.2.bias", None), "actor misses ['net.2.bias']"),
    "extra weight": (
        _actor("net.6.weight", lambda t: torch.zeros(2)),
        "actor has unexpected ['net.6.weight']",
    ),
    "float64 weight": (_actor("net.4.bias", lambda t: t.double()), "is torch.float64, expected"),
    "int weight": (_actor("net.4.bias", lambda t: t.long()), "is torch.int64, expected floating"),
    "weight a str": (_actor("net.4.bias", lambda t: "0.1"), "actor['net.4.bias'] is a str"),
    "NaN weight": (_actor("net.2.weight", _nan_at), "actor['net.2.weight'] holds NaN or inf"),
    "inf weight": (
        _actor("net.0.bias", lambda t: _nan_at(t, float("inf"))),
        "actor['net.0.bias'] holds NaN or inf",
    ),
    "negative variance": (
        _actor("normalizer.var", _negative),
        "actor['normalizer.var'] (a normaliser statistic) is negative",
    ),
    "negative count": (_actor("normalizer.count", lambda t: -t), "'normalizer.count'] (a norm"),
    "NaN variance": (_actor("normalizer.var", _nan_at), "'normalizer.var'] holds NaN or inf"),
    "config of another width": (
        _config(lambda c: c["policy"].update(actor_hidden=[256, 256])),
        "actor['net.0.weight'] has shape (512, 1224), its config needs (256, 1224)",
    ),
    "config with an unknown field": (
        _config(lambda c: c["policy"].update(width=3)),
        "bad config (config.policy: unknown field 'width'",
    ),
    "config with a wrong type": (
        _config(lambda c: c["env"].update(num_future="two")),
        "bad config (config.env.num_future",
    ),
    "config with an absurd num_future": (
        _config(lambda c: c["env"].update(num_future=10**9)),
        "bad config (config.env.num_future",
    ),
    "config with 10,000 layers": (
        _config(lambda c: c["policy"].update(actor_hidden=[8] * 10**4)),
        "a list of 10000 items (at most 4096)",
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_each_structural_problem_is_one_line_naming_the_file(name, walk_raw, tmp_path):
    mutate, words = CASES[name]
    data = mutate(_fresh(walk_raw))
    path = tmp_path / "bad.pt"
    torch.save(data, path)
    with pytest.raises(UserError) as e:
        load_policy(path)
    message = str(e.value)
    assert "\n" not in message and message.startswith(f"{path}: not a polymimic checkpoint: ")
    assert words in message, message


def test_the_cli_refuses_a_bad_checkpoint_before_building_any_env(
    walk_raw, tmp_path, monkeypatch, capsys
):
    data = _fresh(walk_raw)
    data["actor"]["normalizer.var"] = _negative(data["actor"]["normalizer.var"])
    torch.save(data, tmp_path / "bad.pt")

    def no_env(*args, **kwargs):
        raise AssertionError("an environment was built")

    monkeypatch.setattr(TrackingEnv, "__init__", no_env)
    for argv in (
        ["eval", "--checkpoint", str(tmp_path / "bad.pt"), "--out", str(tmp_path / "e")],
        ["render", "--checkpoint", str(tmp_path / "bad.pt"), "--out", str(tmp_path / "r.mp4")],
        ["export", "onnx", "--checkpoint", str(tmp_path / "bad.pt"), "--out", str(tmp_path)],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "is negative" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pt"]  # nothing written


def test_a_checksum_is_written_and_verified(walk_raw, tmp_path):
    data = ckpt.load_checkpoint(WALK)
    unsummed = tmp_path / "unsummed.pt"  # as written before checksums existed: still loads
    torch.save(walk_raw, unsummed)
    assert ckpt.CHECKSUM_KEY not in torch.load(unsummed, weights_only=True)
    ckpt.load_checkpoint(unsummed)
    path = ckpt.save_checkpoint(tmp_path / "walk.pt", data)
    raw = torch.load(path, weights_only=True)
    assert raw["checksum"] == ckpt.content_checksum(raw) and len(raw["checksum"]) == 64
    reloaded = ckpt.load_checkpoint(path)
    for k, v in data["actor"].items():
        assert torch.equal(reloaded["actor"][k], v)
    assert reloaded["config"] == data["config"]

    # one flipped bit inside the weights' bytes: torch loads it, the checksum refuses it
    blob = bytearray(path.read_bytes())
    weights = raw["actor"]["net.0.weight"].numpy().tobytes()
    at = blob.find(weights[4000:4064]) + 17
    assert at > 17
    blob[at] ^= 0x10
    flipped = tmp_path / "flipped.pt"
    flipped.write_bytes(bytes(blob))
    changed = torch.load(flipped, weights_only=True)["actor"]["net.0.weight"]
    assert not torch.equal(changed, raw["actor"]["net.0.weight"])  # it did load, changed
    with pytest.raises(UserError, match="not a polymimic checkpoint: checksum mismatch") as e:
        load_policy(flipped)
    assert str(e.value).startswith(str(flipped)) and "\n" not in str(e.value)

    # metadata are covered too; the checksum is independent of the entries' order
    edited = dict(raw, iteration=raw["iteration"] + 1)
    torch.save(edited, tmp_path / "edited.pt")
    with pytest.raises(UserError, match="checksum mismatch"):
        ckpt.load_checkpoint(tmp_path / "edited.pt")
    assert ckpt.content_checksum(dict(reversed(list(raw.items())))) == raw["checksum"]
    # a re-save of a loaded checkpoint writes a fresh checksum (test_export edits this way)
    data["actor"]["normalizer.mean"] += 0.5
    ckpt.load_checkpoint(ckpt.save_checkpoint(tmp_path / "resaved.pt", data))


def test_fp16_checkpoints_carry_the_checksum_of_what_they_store(tmp_path):
    data = ckpt.load_checkpoint(WALK)
    path = ckpt.save_checkpoint(tmp_path / "half.pt", data, half=True)
    assert torch.load(path, weights_only=True)["actor"]["net.0.weight"].dtype == torch.float16
    policy = load_policy(path)
    assert policy.actor.net[0].weight.dtype == torch.float32


def test_non_finite_weights_are_never_saved(tmp_path):
    data = ckpt.load_checkpoint(WALK)
    data["actor"]["net.4.bias"] = _nan_at(data["actor"]["net.4.bias"])
    with pytest.raises(FloatingPointError, match="net.4.bias'] holds NaN or inf"):
        ckpt.save_checkpoint(tmp_path / "nan.pt", data)
    data = ckpt.load_checkpoint(WALK)
    data["actor"]["net.4.bias"] = data["actor"]["net.4.bias"] + 1e5  # beyond fp16's range
    with pytest.raises(FloatingPointError):
        ckpt.save_checkpoint(tmp_path / "half.pt", data, half=True)
    assert not list(tmp_path.iterdir())


def test_finite_agrees_with_isfinite():
    x = torch.randn(40, 3)
    assert ckpt.finite(x) and ckpt.finite(torch.zeros(0)) and ckpt.finite(torch.tensor(2.0))
    assert ckpt.finite(torch.arange(3))  # integers are always finite
    for bad in (float("nan"), float("inf"), -float("inf")):
        y = x.clone()
        y[7, 1] = bad
        assert not ckpt.finite(y) and not ckpt.finite(y.half())


def test_every_committed_checkpoint_still_loads():
    models = released_models()
    assert len(models) >= 13
    for m in models.values():
        raw = torch.load(m.path, weights_only=True)
        assert ckpt.checkpoint_problem(raw) is None, m.name
        policy = load_policy(m.path)
        assert policy.clips and policy.actor.obs_dim == policy.obs_layout["obs_dim"]


def test_shipped_models_are_verified_against_their_release_digests(tmp_path, monkeypatch):
    """The committed models predate the in-file checksum: SHA256SUMS guards their bytes."""
    import hashlib
    import shutil

    from polymimic import dataset

    walk = dataset.SHIPPED_EXPERTS / "walk.pt"
    assert dataset.released_digest(walk) == hashlib.sha256(walk.read_bytes()).hexdigest()
    ckpt.load_checkpoint(walk)  # the shipped file itself loads
    assert dataset.released_digest(tmp_path / "walk.pt") is None  # not a shipped file
    models = tmp_path / "models"
    (models / "experts").mkdir(parents=True)
    flipped = bytearray(walk.read_bytes())
    flipped[len(flipped) // 2] ^= 0x10  # one bit in the middle of the weights
    (models / "experts" / "walk.pt").write_bytes(bytes(flipped))
    shutil.copy(dataset._RELEASED_DIGESTS, models / "SHA256SUMS")
    monkeypatch.setattr(dataset, "_MODELS", models)
    monkeypatch.setattr(dataset, "_RELEASED_DIGESTS", models / "SHA256SUMS")
    with pytest.raises(UserError, match="differ from its release") as e:
        ckpt.load_checkpoint(models / "experts" / "walk.pt")
    assert "\n" not in str(e.value)
