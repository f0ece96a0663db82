"""A seeded corpus of mutated checkpoints, made at test time from the committed walk expert:
every case ends in the one-line UserError naming the file or in a valid policy (finite actions).

Mutations: each top-level entry dropped or of a wrong type; each actor tensor dropped, of a
wrong type, shape or dtype, or holding NaN/inf; extra actor tensors; config and obs_layout
leaves dropped, retyped or added, their JSON text cut or garbled; negative or non-finite
normaliser statistics; deep nesting; bit flips of the file with and without a checksum; cut
files.
"""

import json
import time

import numpy as np
import pytest
import torch

from polymimic.dataset import SHIPPED_EXPERTS
from polymimic.errors import UserError
from polymimic.policy import checkpoint as ckpt
from polymimic.policy.loader import load_policy

WALK = SHIPPED_EXPERTS / "walk.pt"
SEED = 15
CASE_SECONDS = 5.0  # each case's time budget

TOP_KEYS = ("kind", "config", "clips", "obs_layout", "sim", "iteration", "samples", "wall_s",
            "best", "actor", "source_checkpoint", "format", "humanoid")  # fmt: skip
ACTOR_KEYS = ("log_std", "normalizer.mean", "normalizer.var", "normalizer.count",
              "net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias", "net.4.weight",
              "net.4.bias")  # fmt: skip
WRONG_VALUES = {
    "None": None,
    "int": -1,
    "float": 1.5,
    "bool": True,
    "str": "x",
    "list": [1, "a"],
    "dict": {"a": 1},
    "tensor": torch.tensor([3.0]),
}
TENSOR_CHANGES = ("drop", "None", "str", "float", "list", "transposed", "grown", "flat",
                  "scalar", "double", "long", "bool", "half", "nan", "inf", "-inf")  # fmt: skip


def _corpus() -> list[tuple]:
    """(id, kind, *arguments) for every case; random choices from SEED."""
    rng = np.random.default_rng(SEED)
    cases = [(f"top-{k}-{w}", "top", k, w) for k in TOP_KEYS for w in ("drop", *WRONG_VALUES)]
    cases += [(f"actor-{k}-{c}", "tensor", k, c) for k in ACTOR_KEYS for c in TENSOR_CHANGES]
    cases += [(f"actor-extra-{i}", "extra", f"net.{2 * i + 6}.weight") for i in range(3)]
    cases += [("actor-extra-odd", "extra", "normalizer.median")]
    for which, n in (("config", 40), ("obs_layout", 16)):
        for i in range(n):
            op = ("drop", "retype", "add")[i % 3]
            cases.append((f"{which}-leaf-{i}-{op}", "json", which, op, int(rng.integers(1 << 30))))
        for i in range(6):
            cases.append((f"{which}-text-cut-{i}", "text", which, "cut", float(rng.random())))
            cases.append((f"{which}-text-byte-{i}", "text", which, "byte", float(rng.random())))
    for i in range(4):
        cases.append(
            (f"var-negative-{i}", "stat", "normalizer.var", "negative", int(rng.integers(1224)))
        )
    for name in ("normalizer.var", "normalizer.count"):
        for change in ("negative", "nan", "inf"):
            cases.append((f"{name}-{change}", "stat", name, change, 0))
    cases += [("nested-sim", "nested", "sim", 40), ("nested-clips", "nested", "clips", 40)]
    for checksum in (False, True):
        for i in range(30):
            at, bit = float(rng.random()), int(rng.integers(8))
            cases.append((f"flip-{'sum' if checksum else 'plain'}-{i}", "flip", checksum, at, bit))
    cases += [(f"cut-{i}", "cut", float(rng.random())) for i in range(10)]
    return cases


CASES = _corpus()


def test_the_corpus_is_large_enough():
    assert len(CASES) >= 250 and len({c[0] for c in CASES}) == len(CASES)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: the cases are small, and thread hand-offs dominate on a busy CPU."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def walk():
    """(raw dict as stored, file bytes, the same checkpoint saved with a checksum: bytes)."""
    raw = torch.load(WALK, weights_only=True)
    return raw, WALK.read_bytes()


@pytest.fixture(scope="module")
def with_checksum(walk, tmp_path_factory):
    path = ckpt.save_checkpoint(
        tmp_path_factory.mktemp("sum") / "walk.pt", ckpt.load_checkpoint(WALK)
    )
    return path.read_bytes()


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _copy(raw: dict) -> dict:
    out = dict(raw)
    out["actor"] = dict(raw["actor"])
    return out


def _changed_tensor(t: torch.Tensor, change: str):
    if change in WRONG_VALUES:
        return WRONG_VALUES[change]
    if change == "transposed":
        return t.T if t.dim() == 2 else t.reshape(1, -1)
    if change == "grown":
        return torch.cat([t.reshape(-1), t.reshape(-1)[:1]]) if t.dim() else t.reshape(1)
    if change == "flat":
        return t.reshape(-1)
    if change == "scalar":
        return t.reshape(-1)[0]
    if change in ("double", "long", "bool", "half"):
        return t.to(getattr(torch, change))
    t = t.clone()
    t.view(-1)[t.numel() // 3] = float(change)  # "nan", "inf", "-inf"
    return t


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, (*path, i))
    yield path  # containers too: the root last


def _mutate_json(doc: dict, op: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    paths = [p for p in _leaves(doc) if p]
    path = paths[int(rng.integers(len(paths)))]
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if op == "drop":
        del parent[path[-1]]
    elif op == "retype":
        options = [None, "x", -7, 1e300, True, [], {}, [1, [2]], "1e400"]
        parent[path[-1]] = options[int(rng.integers(len(options)))]
    elif isinstance(parent, dict):
        parent[f"unknown_{seed % 97}"] = 1
    else:
        parent.append("extra")
    return doc


def _nested(depth: int):
    out = {"leaf": torch.zeros(1)}
    for _ in range(depth):
        out = {"x": out}
    return out


def _case_file(case, walk, with_checksum, folder):
    """The bytes (or dict) of one case written to a file; returns its path."""
    raw, blob = walk
    name, kind, *args = case
    path = folder / f"{name}.pt"
    if kind in ("flip", "cut"):
        data = bytearray(with_checksum if kind == "flip" and args[0] else blob)
        if kind == "flip":
            at = int(args[1] * len(data))
            data[at] ^= 1 << args[2]
        else:
            data = data[: int(args[0] * len(data))]
        path.write_bytes(bytes(data))
        return path
    d = _copy(raw)
    if kind == "top":
        key, change = args
        if change == "drop":
            del d[key]
        else:
            d[key] = WRONG_VALUES[change]
    elif kind == "tensor":
        key, change = args
        if change == "drop":
            del d["actor"][key]
        else:
            d["actor"][key] = _changed_tensor(raw["actor"][key], change)
    elif kind == "extra":
        d["actor"][args[0]] = torch.zeros(4)
    elif kind == "json":
        which, op, seed = args
        d[which] = json.dumps(_mutate_json(json.loads(raw[which]), op, seed))
    elif kind == "text":
        which, op, where = args
        text = raw[which]
        at = int(where * len(text))
        d[which] = text[:at] if op == "cut" else text[:at] + "\x00}" + text[at + 1 :]
    elif kind == "stat":
        key, change, index = args
        t = raw["actor"][key].clone()
        t.view(-1)[index] = {"negative": -1.0, "nan": float("nan"), "inf": float("inf")}[change]
        d["actor"][key] = t
    elif kind == "nested":
        d[args[0]] = _nested(args[1]) if args[0] == "sim" else [_nested(args[1])]
    torch.save(d, path)
    return path


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_a_mutated_checkpoint_is_refused_in_one_line_or_loads(case, walk, with_checksum, folder):
    path = _case_file(case, walk, with_checksum, folder)
    t0 = time.perf_counter()
    try:
        policy = load_policy(path)
    except UserError as e:
        message = str(e)
        assert "\n" not in message and message.startswith(f"{path}: "), message
        policy = None
    assert time.perf_counter() - t0 < CASE_SECONDS
    path.unlink()
    if policy is None:
        return
    mean, std = policy.actor.act(torch.zeros(3, policy.actor.obs_dim))
    assert bool(torch.isfinite(mean).all() & torch.isfinite(std).all())
    name, kind, *args = case
    if kind == "flip" and args[0]:  # a checksum: only a file whose content is unchanged loads
        original = walk[0]["actor"]
        assert all(torch.equal(policy.data["actor"][k], v) for k, v in original.items())
        assert policy.data["config"] == json.loads(walk[0]["config"])
