"""Perturbed references and starts (env/perturb.py), and the perturbed evaluation."""

import csv
import dataclasses
import json
import math

import pytest
import torch

from polymimic.cli import main
from polymimic.dataset import SHIPPED_EXPERTS
from polymimic.env import perturb as P
from polymimic.env.factory import make_library
from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.eval.core import (
    PerturbedEvalConfig,
    TrialPlan,
    run_trials,
    set_up_trials,
    summarize_trials,
    trial_clip_ids,
)
from polymimic.eval.evaluate import _evaluate, format_results
from polymimic.learn.pipeline import write_table
from polymimic.policy.loader import load_policy
from polymimic.rotations import quat_to_matrix

TOL = 2e-4  # m, as tests/test_tracking_env.py: float32 reference vs the simulator's FK
EXPERT = SHIPPED_EXPERTS / "skip_to_stand.pt"


def _rz(yaw: float) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _moved(p: torch.Tensor, yaw: float, pivot_xy: torch.Tensor, offset) -> torch.Tensor:
    """p (..., 3) turned by yaw about the vertical through pivot_xy, then shifted by offset."""
    pivot = torch.tensor([*pivot_xy.tolist(), 0.0])
    return (p.double() - pivot) @ _rz(yaw).double().T + pivot + torch.tensor(offset).double()


def _perturbation(n: int, yaw, offset) -> P.Perturbation:
    p = P.zeros(n)
    p.yaw[:] = torch.as_tensor(yaw, dtype=torch.float64)
    p.offset[:] = torch.as_tensor(offset, dtype=torch.float32)
    return dataclasses.replace(p, moves_reference=True)


def test_the_transform_of_a_reference_state_is_a_rigid_yaw_and_shift(library):
    ids, times = torch.tensor([0, 0]), torch.tensor([0.0, 0.7])
    st = library.state(ids, times)
    yaw, offset = [math.pi / 2, -2.0], [[1.0, -2.0, 0.01], [0.3, 0.2, -0.005]]
    pivot = library.state(ids[:1], times[:1]).root_pos[0, :2]
    t = P.yaw_shift(torch.tensor(yaw), torch.tensor(offset), pivot.expand(2, 2))
    out = P.transform_state(st, t)
    for i in range(2):
        want = _moved(st.body_pos[i], yaw[i], pivot, offset[i])
        torch.testing.assert_close(out.body_pos[i].double(), want, atol=1e-5, rtol=0)
        torch.testing.assert_close(out.root_pos[i].double(), want[0], atol=1e-5, rtol=0)
        r = _rz(yaw[i])
        turned = r @ quat_to_matrix(st.body_quat[i])
        torch.testing.assert_close(quat_to_matrix(out.body_quat[i]), turned, atol=1e-5, rtol=0)
        for got, was in ((out.body_lin_vel, st.body_lin_vel), (out.body_ang_vel, st.body_ang_vel),
                         (out.qvel[:, :3], st.qvel[:, :3])):  # fmt: skip
            torch.testing.assert_close(got[i], was[i] @ r.T, atol=1e-5, rtol=0)
    # hinges and the root-frame angular velocity are what they were; the first frame's root
    # turns about itself: a turned clip starts where it started, shifted by the offset only
    assert torch.equal(out.dof_pos, st.dof_pos) and torch.equal(out.qvel[:, 3:], st.qvel[:, 3:])
    torch.testing.assert_close(out.root_pos[0, :2] - st.root_pos[0, :2], torch.tensor([1.0, -2]))


def test_a_reference_driven_env_reproduces_the_turned_and_shifted_bodies(library):
    n, yaw = 3, [math.pi / 2, 0.7, -3.0]
    offset = [[1.0, -2.0, 0.01], [0.0, 0.0, 0.0], [-4.0, 0.5, -0.01]]
    env = TrackingEnv(library, n, TrackingEnvConfig(drive="reference", spawn_spacing=2.0),
                      eval_mode=True)  # fmt: skip
    env.set_trials(torch.tensor([0, 10, 25]), _perturbation(n, yaw, offset))
    env.reset()
    pivot = library.state(torch.tensor([0]), torch.tensor([0.0])).root_pos[0, :2]
    for _ in range(8):
        _, _, _, _, info = env.step(torch.zeros(n, 69))
        assert info["gt_err"].max() < TOL  # what the env reports: against the moved reference
        ref = library.state(env.clip_ids, env.times)  # the library's, unmoved
        sim = env._sim_bodies().pos
        for i in range(n):
            want = _moved(ref.body_pos[i], yaw[i], pivot, offset[i])
            torch.testing.assert_close(sim[i].double(), want, atol=TOL, rtol=0)
    assert env.times.tolist() == pytest.approx([8 / 30, 18 / 30, 33 / 30])


def test_reference_drive_stays_on_its_reference_under_every_perturbation(library):
    cfg = PerturbedEvalConfig(trials=6, pushes=True, random_start_share=0.5)
    env = TrackingEnv(library, 6, TrackingEnvConfig(drive="reference"), eval_mode=True)
    set_up_trials(env, cfg)
    env.reset()
    assert env.gt_err().max() > 1e-3  # the noisy start is off its reference ...
    for _ in range(5):  # ... and the reference drive puts it back on
        _, _, _, _, info = env.step(torch.zeros(6, 69))
        assert info["gt_err"].max() < TOL
    # training: drawn at every reset, in range, from the env's seed
    moved = TrackingEnvConfig(drive="reference", seed=4, perturb=cfg.perturb)
    train = TrackingEnv(library, 16, moved)
    train.reset()
    drawn = train._ref_transform.cos.clone()
    turn = torch.atan2(train._ref_transform.sin, train._ref_transform.cos)
    assert turn.abs().max() > 1.0 and train._ref_transform.shift[:, 2].abs().max() <= 0.01
    for _ in range(3):
        _, _, _, _, info = train.step(torch.zeros(16, 69))
        assert info["gt_err"].max() < TOL
    again = TrackingEnv(library, 16, moved)
    again.reset()
    assert torch.equal(again._ref_transform.cos, drawn)


def test_perturbations_at_zero_change_nothing(library):
    """The transform at identity, set explicitly, is bit-identical to no transform at all."""
    torch.manual_seed(0)
    actions = 0.3 * torch.randn(10, 2, 69)
    plain = TrackingEnv(library, 2, eval_mode=True)
    ident = TrackingEnv(library, 2, eval_mode=True)
    ident.set_trials(None, _perturbation(2, [0.0, 0.0], [[0.0] * 3] * 2))
    assert torch.equal(plain.reset(), ident.reset())
    for a in actions:
        o1, r1, *_ = plain.step(a)
        o2, r2, *_ = ident.step(a)
        assert torch.equal(o1, o2) and torch.equal(r1, r2)
    assert ident._ref_transform is not None and plain._ref_transform is None
    with pytest.raises(UserError, match="height_offset_m"):
        TrackingEnvConfig(perturb={"height_offset_m": 0.06})


def test_a_push_kicks_the_root_at_its_step(library):
    n = 2
    env = TrackingEnv(library, n, TrackingEnvConfig(action_mode="residual"), eval_mode=True)
    p = P.zeros(n)
    p.push_steps = torch.tensor([[-1], [3]])
    p.push_vel = torch.tensor([[[0.0, 0.0]], [[1.0, 0.0]]], dtype=torch.float64)
    env.set_trials(None, p)
    env.reset()
    for step in range(1, 4):
        env.step(torch.zeros(n, 69))
        dv = env.sim.qvel[1, 0] - env.sim.qvel[0, 0]
        assert (abs(dv) < 1e-9) if step < 3 else (0.6 < dv < 1.1)
    # the schedule training draws: gaps in [0.5, 1.5] x the interval
    cfg = P.PerturbationConfig(push_interval_s=1.0, push_velocity_mps=0.5)
    drawn = P.sample(cfg, 4, torch.Generator().manual_seed(0), max_steps=300, dt=1 / 30)
    gaps = drawn.push_steps.diff(dim=1)
    assert gaps.min() >= 14 and gaps.max() <= 46 and drawn.push_steps.shape[1] >= 21
    size = drawn.push_vel.norm(dim=-1)
    assert size.min() >= 0.25 - 1e-9 and size.max() <= 0.5 + 1e-9


def test_trial_plan_is_per_trial_seeded():
    """Trial k's perturbation and start depend on (seed, k) only: not on N, not on the clip."""
    library = load_policy(EXPERT).make_env(["skip_to_stand", "crouch"]).library

    def plan(trials, seed=0):
        env = TrackingEnv(library, 2 * trials, eval_mode=True,
                          eval_clip_ids=trial_clip_ids(2, trials))  # fmt: skip
        set_up_trials(env, PerturbedEvalConfig(trials=trials, seed=seed))
        return env.eval_start_steps, env._trial_perturbation

    s2, p2 = plan(2)
    s4, p4 = plan(4)
    assert torch.equal(s2, s4[[0, 1, 4, 5]]) and torch.equal(p2.yaw, p4.yaw[[0, 1, 4, 5]])
    assert torch.equal(p4.yaw[:4], p4.yaw[4:])  # trial k of each clip: the same perturbation
    assert (s4[0::2] == 0).all() and (s4[1::2] > 0).all()  # half at the first frame
    assert p4.yaw.abs().max() <= math.pi and p4.offset[:, 2].abs().max() <= 0.01
    assert not torch.equal(plan(2, seed=1)[1].yaw, p2.yaw)


def _crop(seed: int, trials: int = 2, steps: int = 40):
    policy = load_policy(EXPERT)
    env = policy.make_env(["skip_to_stand"], num_envs=trials,
                          eval_clip_ids=trial_clip_ids(1, trials))  # fmt: skip
    set_up_trials(env, PerturbedEvalConfig(trials=trials, seed=seed))
    return run_trials(policy.actor, env, torch.full((trials,), steps))


def test_perturbed_evaluation_of_a_committed_expert_reproduces(tmp_path, capsys, assert_reproduces):
    first, second, other = _crop(0), _crop(0), _crop(1)
    assert torch.equal(first.gt_err, second.gt_err) and torch.equal(first.gt_err_max,
                                                                    second.gt_err_max)  # fmt: skip
    assert not torch.equal(first.gt_err, other.gt_err)
    summary = summarize_trials(first, ["skip_to_stand"])
    assert summary["clips"]["skip_to_stand"]["trials"] == 2
    # the whole command: nominal column unchanged, robust columns, JSON and CSV; the numbers
    # are this test's record of `polymimic eval --checkpoint skip_to_stand --trials 2`
    out = tmp_path / "e"
    assert main(["eval", "--checkpoint", "skip_to_stand", "--trials", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    res = json.loads(out.with_suffix(".json").read_text())
    saved = json.loads((SHIPPED_EXPERTS / "skip_to_stand" / "eval.json").read_text())
    c = res["clips"]["skip_to_stand"]
    assert res["perturbed_eval"]["trials"] == 2 and c["trials"] == 2
    assert c["robust_success"] == res["robust_success"]
    record = {"success": saved["success"], "perturbed_eval": {"trials": 2}}
    record["clips"] = {"skip_to_stand": {**saved["clips"]["skip_to_stand"], **RECORD}}
    assert_reproduces(res, record)  # to the last bit on the recording machine, close on others
    assert c["failed_trials"] == RECORD["failed_trials"]
    assert "robust" in printed and f"{c['robust_gt_err']:.4f}" in printed
    with open(out.with_suffix(".csv")) as f:
        row = next(csv.DictReader(f))
    assert float(row["robust_success"]) == c["robust_success"]


# `polymimic eval --checkpoint skip_to_stand --trials 2` (seed 0) of the robust expert: both
# trials tracked (the expert before the robust recipe fell in both, the first after 0.37 s)
RECORD = {"robust_success": 1.0, "robust_gt_err": 0.05192533585142297, "failed_trials": 0}


@pytest.mark.parametrize(
    "args, message",
    [
        (["--trials", "0"], "trials: 0 is out of range"),
        (["--trials", "-2"], "trials: -2 is out of range"),
        (["--trials", "2", "--set", "perturb.joint_noise_rad=-0.1"], "joint_noise_rad"),
        (["--trials", "2", "--set", "perturb.joint_vel_noise=-1"], "joint_vel_noise"),
        (["--trials", "2", "--set", "perturb.height_offset_m=0.06"], "height_offset_m"),
        (["--trials", "2", "--set", "perturb.yaw_deg=270"], "yaw_deg"),
        (["--trials", "2", "--trial-seed", "-1"], "seed: -1 is out of range"),
        (["--pushes"], "need --trials"),
    ],
)
def test_bad_perturbed_evaluation_input_is_one_line_exit_2(args, message, tmp_path, capsys):
    out = tmp_path / "e"
    assert main(["eval", "--checkpoint", "skip_to_stand", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err
    assert not out.with_suffix(".json").exists()


def test_trainer_row_and_table_gain_robust_success(tmp_path):
    from polymimic.learn.config import make_config
    from polymimic.learn.train import PPOTrainer

    perturb = {"yaw_deg": 180, "height_offset_m": 0.01, "joint_noise_rad": 0.05,
               "push_interval_s": 0.2, "push_velocity_mps": 0.5}  # fmt: skip
    cfg = make_config("tiny", clips=("skip_to_stand",), max_iterations=1, eval_trials=1,
                      env={"perturb": perturb})  # fmt: skip
    run = tmp_path / "run"
    trainer = PPOTrainer(cfg, run, show_progress=False)
    trainer.train()  # training draws them at every reset: turned, noisy, pushed
    assert trainer.env._ref_transform is not None and trainer.env._push_steps is not None
    with open(run / "metrics.csv") as f:
        row = next(csv.DictReader(f))
    assert 0.0 <= float(row["eval_robust_success"]) <= 1.0
    ev = json.loads((run / "eval_best.json").read_text())
    assert ev["perturbed_eval"]["trials"] == 1
    rows = {"Stage 2: x": [{"success": 1.0, "gt_err": 0.05, "robust_success": 0.75,
                            "clips": {"walk": (True, 0.05)}}]}  # fmt: skip
    info = {"clips": ["walk"], "preset": "cpu", "seeds": 1, "train_wall_s": 60, "jobs": 1,
            "wall_s": 60, "eval_trials": 4}  # fmt: skip
    write_table(rows, tmp_path / "t", info)
    md = (tmp_path / "t" / "table1.md").read_text()
    assert "Robust success, 4 trials per clip" in md and "| 0.7500 |" in md
    assert next(csv.DictReader(open(tmp_path / "t" / "table1.csv")))["robust_success"] == "0.75"


def test_every_failed_trial_is_listed_with_its_start_and_perturbation(capsys):
    class Flailing:  # every hinge driven to the end of its range: it falls in every trial
        def act(self, obs):
            mean = torch.full((obs.shape[0], 69), 3.0)
            return mean, torch.ones_like(mean)

    env_cfg, cfg = TrackingEnvConfig(), PerturbedEvalConfig(trials=3, seed=5)
    res = _evaluate(Flailing(), env_cfg, ["crouch"], cfg)
    failed = res["clips"]["crouch"]["failed"]
    assert [f["trial"] for f in failed] == [0, 1, 2] and res["failed_trials"] == 3
    library = make_library(env_cfg, ["crouch"])
    plan = TrialPlan.perturbed(library.durations, env_cfg.sim.control_dt, cfg)
    for f, start, yaw, offset in zip(
        failed, plan.start_steps, plan.perturbation.yaw, plan.perturbation.offset, strict=True
    ):
        assert f["start_s"] == pytest.approx(float(start) * env_cfg.sim.control_dt, abs=1e-4)
        assert f["yaw_deg"] == pytest.approx(math.degrees(float(yaw)), abs=0.01)
        assert f["offset_m"] == pytest.approx(offset.tolist(), abs=1e-4)
        assert f["gt_err_max"] > 0.5 and 0 < f["first_failure_s"] < 5
    assert format_results(res).count("crouch trial ") == 3
