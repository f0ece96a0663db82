"""Stages 2-3 and the whole pipeline at smoke size."""

import csv
import json
import shutil
from pathlib import Path

import pytest

from polymimic.cli import main
from polymimic.configs import apply_overrides
from polymimic.errors import UserError
from polymimic.learn.config import make_config, make_distill_config
from polymimic.learn.distill import DistillTrainer, ExpertBank
from polymimic.learn.pipeline import PIPELINE_PRESETS
from polymimic.learn.train import PPOTrainer


@pytest.fixture(scope="module")
def experts(tmp_path_factory):
    root = tmp_path_factory.mktemp("experts")
    paths = {}
    for clip in ("walk", "swing"):
        PPOTrainer(make_config("tiny", clips=(clip,)), root / clip, show_progress=False).train()
        paths[clip] = root / clip / "checkpoints" / "best.pt"
    return paths


def _smoke_cfg(experts, ratio):
    experts = {k: str(v) for k, v in experts.items()}
    return make_distill_config(
        "smoke", clips=("walk", "swing"), experts=experts, dagger_ratio=ratio
    )


def test_expert_bank_routes_each_row_to_its_clip_expert(experts):
    import torch

    bank = ExpertBank.from_checkpoints(experts)
    obs = torch.randn(6, bank.experts[0].obs_dim)
    ids = torch.tensor([0, 1, 1, 0, 1, 0])
    mean, _ = bank.label(obs, ids)
    for i, e in enumerate(bank.experts):
        rows = ids == i
        torch.testing.assert_close(mean[rows], e.act(obs[rows])[0])


def test_expert_labels_keep_each_experts_own_action_clip(experts):
    import dataclasses

    import torch

    shipped = ExpertBank.from_checkpoints(experts)
    first = shipped.clip_names[0]
    envs = {c: dataclasses.replace(e, action_clip=0.01 if c == first else e.action_clip)
            for c, e in shipped.envs.items()}  # fmt: skip
    bank = ExpertBank(
        dict(zip(shipped.clip_names, shipped.experts, strict=True)), shipped.obs_layout, envs
    )
    obs = 10 * torch.randn(64, bank.experts[0].obs_dim)
    ids = torch.arange(64) % 2
    raw, _ = shipped.label(obs, ids)
    mean, _ = bank.label(obs, ids)
    assert raw[ids == 0].abs().max() > 0.01  # the clamp has something to cut
    assert mean[ids == 0].abs().max() <= 0.01
    torch.testing.assert_close(mean[ids == 1], raw[ids == 1])
    wide = torch.full((64, bank.experts[0].act_dim), 5.0)
    assert bank.clamp(wide, ids)[ids == 0].max() == pytest.approx(0.01)
    assert bank.clamp(wide, ids)[ids == 1].max() == pytest.approx(
        envs[shipped.clip_names[1]].action_clip
    )


def test_a_mirrored_clip_is_labelled_by_the_mirror_of_its_clips_expert(experts, tmp_path):
    import torch

    from polymimic.learn.pipeline import write_mirrored_clips
    from polymimic.policy.mirrored import MirroredActor

    (walk_m, source), *_ = write_mirrored_clips(("walk",), tmp_path).items()
    assert source == "walk" and walk_m.endswith("walk_mirrored.npz")
    bank = ExpertBank.from_checkpoints(
        {"walk": experts["walk"], walk_m: f"mirror:{experts['walk']}"}
    )
    mirrored = bank.experts[1]
    assert isinstance(mirrored, MirroredActor) and mirrored.actor is not bank.experts[0]
    obs = torch.randn(4, mirrored.obs_dim)
    mean, _ = bank.label(obs, torch.tensor([1, 1, 0, 1]))
    index, sign = mirrored.obs_index, mirrored.obs_sign
    want = bank.experts[0].act(sign * obs[:, index])[0][:, mirrored.act_index] * mirrored.act_sign
    torch.testing.assert_close(mean[[0, 1, 3]], want[[0, 1, 3]])
    # "mirror:" wants a mirrored clip, and the expert of the clip it mirrors
    with pytest.raises(UserError, match="'swing' is not a mirrored clip"):
        ExpertBank.from_checkpoints({"swing": f"mirror:{experts['swing']}"})
    with pytest.raises(UserError, match=r"trained on \['swing'\], not 'walk'"):
        ExpertBank.from_checkpoints({walk_m: f"mirror:{experts['swing']}"})


def test_pipeline_mirror_adds_each_clips_mirror_to_stages_2_and_3(tmp_path):
    from polymimic.configs import merge
    from polymimic.learn.pipeline import PIPELINE_PRESETS, plan_jobs, write_mirrored_clips

    pp = merge(PIPELINE_PRESETS["smoke"], {"mirror": True, "dagger_ratios": (0.5,)})
    experts = {c: tmp_path / f"{c}.pt" for c in pp.clips}
    mirrored = write_mirrored_clips(pp.clips, tmp_path / "m")
    jobs = {j.name: j for j in plan_jobs(pp, experts, tmp_path / "runs", 1, (), mirrored)}
    distill, finetune = jobs["distill_r0.5 seed0"].cfg, jobs["finetune_r0.5 seed0"].cfg
    m_walk, m_swing = (str(tmp_path / "m" / f"{c}_mirrored.npz") for c in ("walk", "swing"))
    assert distill.clips == finetune.clips == ("walk", "swing", m_walk, m_swing)
    assert distill.experts[m_swing] == "mirror:" + distill.experts["swing"]
    assert jobs["scratch seed0"].cfg.clips == ("walk", "swing")  # the baseline: the clips only
    plain = plan_jobs(merge(pp, {"mirror": False}), experts, tmp_path / "runs", 1)
    assert plain[0].cfg.clips == ("walk", "swing") and set(plain[0].cfg.experts) == {
        "walk",
        "swing",
    }


def test_a_warm_started_distillation_begins_as_its_init_policy(tmp_path, experts):
    import torch

    from polymimic.configs import merge

    cfg = _smoke_cfg(experts, 0.5)
    cfg.num_envs = 8
    DistillTrainer(cfg, tmp_path / "first", show_progress=False).train()
    init = tmp_path / "first" / "checkpoints" / "last.pt"
    trainer = DistillTrainer(
        merge(cfg, {"seed": 1}), tmp_path / "warm", show_progress=False, init_checkpoint=init
    )
    want = torch.load(init, weights_only=False)["actor"]
    got = trainer.student.state_dict()
    assert set(got) == set(want) and all(torch.equal(got[k], want[k]) for k in want)
    assert trainer.payload()["init_checkpoint"] == str(init)
    # an actor of another shape is refused in one line, before any weight is copied
    other = merge(cfg, {"policy": {"actor_hidden": (16,)}})
    with pytest.raises(UserError, match=r"hidden units, activation.*policy.actor_hidden"):
        DistillTrainer(other, tmp_path / "other", show_progress=False, init_checkpoint=init)
    resume = ["train", "distill", "--resume", "--run", str(tmp_path / "warm")]
    assert main([*resume, "--init", str(init)]) == 2  # --init starts a run, --resume goes on


def test_distill_warmup_then_dagger_mix(tmp_path, experts):
    cfg = _smoke_cfg(experts, 0.75)
    cfg.num_envs = 8
    trainer = DistillTrainer(cfg, tmp_path / "d", show_progress=False)
    assert trainer.student_share() == 0.0  # pure BC warm-up first
    trainer.train()
    assert trainer.student_share() == 0.75
    rows = list(csv.DictReader(open(tmp_path / "d" / "metrics.csv")))
    assert [float(r["student_share"]) for r in rows] == [0.0, 0.75]
    assert (tmp_path / "d" / "checkpoints" / "best.pt").is_file()


def test_distill_bad_inputs(tmp_path, experts):
    with pytest.raises(UserError, match=r"\[0, 1\]"):
        DistillTrainer(_smoke_cfg(experts, 1.5), tmp_path / "a")
    cfg = _smoke_cfg(experts, 0.5)
    cfg.experts.pop("swing")
    with pytest.raises(UserError, match="swing"):
        DistillTrainer(cfg, tmp_path / "b")
    # an expert whose observation layout differs (other K)
    other = tmp_path / "other"
    PPOTrainer(
        make_config("tiny", clips=("swing",), env={"num_future": 2}), other, show_progress=False
    ).train()
    cfg = _smoke_cfg(experts, 0.5)
    cfg.experts["swing"] = str(other / "checkpoints" / "best.pt")
    with pytest.raises(UserError, match="incompatible observation layouts"):
        DistillTrainer(cfg, tmp_path / "c")
    assert not (tmp_path / "c").exists()
    # experts label the student's states: one trained on other physics is refused
    cfg = apply_overrides(_smoke_cfg(experts, 0.5), ["env.sim.armature=0.02"])
    with pytest.raises(
        UserError, match="expert for 'walk' was trained at 1/60 s x 2, armature 0.15"
    ):
        DistillTrainer(cfg, tmp_path / "e")
    # ... and so is one whose action means another PD target, or that the student cannot output
    rescaled = ["env.residual_scale=0.25", "env.action_scale=1.0"]
    with pytest.raises(UserError, match="expert for 'walk' acts by .* at .* rad per unit action"):
        DistillTrainer(apply_overrides(_smoke_cfg(experts, 0.5), rescaled), tmp_path / "f")
    narrower = ["env.action_clip=0.5"]
    with pytest.raises(UserError, match="acts up to \\+-1, .* clips at \\+-0.5"):
        DistillTrainer(apply_overrides(_smoke_cfg(experts, 0.5), narrower), tmp_path / "g")
    assert not any((tmp_path / d).exists() for d in "efg")


def test_smoke_pipeline_writes_table_and_plots(tmp_path, experts, capsys, monkeypatch):
    from polymimic.learn import pipeline

    written = []  # (finished, planned, rows) of every table write: rows land as runs finish
    real_write = pipeline.write_table

    def spy(rows, out_dir, info):
        written.append((info.get("finished_trainings"), info.get("planned_trainings"), len(rows)))
        return real_write(rows, out_dir, info)

    monkeypatch.setattr(pipeline, "write_table", spy)
    edir = tmp_path / "experts"
    edir.mkdir()
    for clip, p in experts.items():
        (edir / f"{clip}.pt").write_bytes(p.read_bytes())
    out = tmp_path / "results"
    args = [
        "pipeline",
        "--preset",
        "smoke",
        "--out",
        str(out),
        "--runs",
        str(tmp_path / "runs"),
        "--experts-dir",
        str(edir),
        "--dagger-ratios",
        "0,0.75",
    ]
    assert main(args) == 0
    assert [w[0] for w in written[:5]] == [1, 2, 3, 4, 5] and written[0][1] == 5
    assert written[0][2] < written[-1][2] and written[-1][:2] == (5, 5)
    table = (out / "table1.md").read_text()
    assert "Partial" not in table and "Stage 3 at the end of its budget" in table
    for row in (
        "Stage 1: Expert walk",
        "Stage 2: BC w/o DAgger",
        "Stage 2: BC 25%, DAgger 75%",
        "Stage 3: BC 25%, DAgger 75% + PPO",
        "Baseline: Direct PPO w/o BC",
    ):
        assert row in table
    rows = list(csv.DictReader(open(out / "table1.csv")))
    assert {"walk_gt_err", "swing_success"} <= set(rows[0])
    assert (out / "success_stage2.png").stat().st_size > 1000
    assert (out / "success_stage3.png").stat().st_size > 1000
    data = json.loads((out / "table1.json").read_text())
    assert data["info"]["dagger_ratios"] == [0.0, 0.75]
    # every stage 2-3 row is evaluated from its release copy, with its logs beside it
    from polymimic.eval.evaluate import evaluate_checkpoint

    row = next(r for r in rows if r["experiment"] == "Stage 3: BC 25%, DAgger 75% + PPO")
    assert row["checkpoint"] == str(out / "checkpoints" / "stage3_bc25_dagger75_ppo_seed0.pt")
    again = evaluate_checkpoint(row["checkpoint"])
    assert again["gt_err"] == pytest.approx(float(row["gt_err"]), abs=1e-6)
    assert (out / "runs" / "stage3_bc25_dagger75_ppo_seed0" / "metrics.csv").is_file()
    assert (out / "checkpoints" / "stage3_bc25_dagger75_ppo_seed0_end.pt").is_file()  # last.pt
    assert int(row["samples"]) > 0 and row["best_iteration"]
    assert "`" + row["checkpoint"] + "`" in table
    # a second invocation reuses every run: nothing is trained again
    runs_before = sorted(p.stat().st_mtime_ns for p in (tmp_path / "runs").rglob("last.pt"))
    assert main(args) == 0
    assert sorted(p.stat().st_mtime_ns for p in (tmp_path / "runs").rglob("last.pt")) == runs_before
    # and with the runs folder gone (a new machine, a fresh clone) it resumes from the released
    # outputs alone: nothing is trained, the table is the same
    shutil.rmtree(tmp_path / "runs")
    before = json.loads((out / "table1.json").read_text())["rows"]
    assert main(args) == 0
    assert not list((tmp_path / "runs").rglob("last.pt"))
    assert json.loads((out / "table1.json").read_text())["rows"] == before


@pytest.mark.parametrize("name", sorted(PIPELINE_PRESETS))
def test_every_row_of_a_preset_is_the_students_policy_class(name):
    # a fine-tune loads its student's weights: another network size would fail at the end of
    # stage 2; and the baseline is compared with the students at their size
    pp = PIPELINE_PRESETS[name]
    assert pp.finetune.policy == pp.distill.policy
    assert pp.scratch.policy == pp.distill.policy
    assert pp.finetune.env == pp.distill.env


def test_pipeline_rejects_bad_ratio(tmp_path):
    assert (
        main(["pipeline", "--preset", "smoke", "--dagger-ratios", "0,2", "--out", str(tmp_path)])
        == 2
    )


def test_distill_resume_continues_the_run(tmp_path, experts):
    cfg = _smoke_cfg(experts, 0.5)
    run = tmp_path / "d"
    DistillTrainer(cfg, run, show_progress=False).train()
    with pytest.raises(UserError, match="--resume"):
        DistillTrainer(cfg, run, show_progress=False)
    trainer = DistillTrainer(
        None, run, show_progress=False, resume=True, overrides=["max_iterations=4"]
    )
    assert trainer.iteration == 2 and trainer.samples == 2 * 8 * 4
    summary = trainer.train()
    assert summary["iteration"] == 4 and summary["samples"] == 4 * 8 * 4
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]


def test_a_bf16_student_update_fits_the_labels_as_the_fp32_one_does(tmp_path, experts):
    """bf16 autocast for the student's fit (emulated, slow but exact enough, where the CPU has
    no bf16 instructions: a tiny network); ``bf16=None`` resolves per the CPU, as ppo.bf16."""
    import torch

    from polymimic.learn.ppo import native_bf16

    for bf16 in (False, True):
        cfg = _smoke_cfg(experts, 0.5)
        cfg.bf16, cfg.lr, cfg.num_envs = bf16, 3e-3, 8
        trainer = DistillTrainer(cfg, tmp_path / str(bf16), show_progress=False)
        summary = trainer.train()
        assert summary["update_precision"] == ("bf16" if bf16 else "fp32")
        torch.manual_seed(0)
        first = trainer.update()["action_mse"]
        for _ in range(60):
            last = trainer.update()["action_mse"]
        assert last < 0.1 * first  # fp32 and bf16 alike: 1/50 and 1/30 here
    cfg = _smoke_cfg(experts, 0.5)
    cfg.bf16 = None
    trainer = DistillTrainer(cfg, tmp_path / "none", show_progress=False)
    assert trainer.bf16 is native_bf16(trainer.device)


def test_distill_lr_decays_linearly_over_the_budget(tmp_path, experts):
    cfg = _smoke_cfg(experts, 0.5)
    cfg.lr, cfg.lr_final_frac, cfg.max_iterations = 1e-3, 0.1, 4
    trainer = DistillTrainer(cfg, tmp_path / "d", show_progress=False)
    trainer.train()
    rows = list(csv.DictReader(open(tmp_path / "d" / "metrics.csv")))
    # the lr of each update is set from the progress before it: 0, 1/4, 2/4, 3/4
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3, 7.75e-4, 5.5e-4, 3.25e-4])


def test_pipeline_reuses_finished_runs_and_refuses_a_changed_config(tmp_path, experts):
    from polymimic.configs import merge
    from polymimic.learn.pipeline import PIPELINE_PRESETS, Job, run_job

    cfg = merge(PIPELINE_PRESETS["smoke"].scratch, {"clips": ("walk",)})
    job = Job("scratch", "scratch", cfg, tmp_path / "scratch")
    first = run_job(job)
    mtime = (tmp_path / "scratch" / "checkpoints" / "last.pt").stat().st_mtime_ns
    assert run_job(job, threads=1) == first  # reused (thread counts do not matter)
    assert (tmp_path / "scratch" / "checkpoints" / "last.pt").stat().st_mtime_ns == mtime
    changed = Job("scratch", "scratch", merge(cfg, {"seed": 3}), job.run)
    with pytest.raises(UserError, match="different configuration"):
        run_job(changed)
    # a partial run (checkpoint, no summary) is resumed, not refused or restarted
    (tmp_path / "scratch" / "summary.json").unlink()
    resumed = run_job(job)
    assert resumed["iteration"] == first["iteration"] and resumed["samples"] == first["samples"]
    assert (tmp_path / "scratch" / "summary.json").is_file()


def test_finetune_cli_takes_the_students_env_and_policy_and_keeps_set_overrides(tmp_path, experts):
    DistillTrainer(_smoke_cfg(experts, 0.5), tmp_path / "d", show_progress=False).train()
    student = tmp_path / "d" / "checkpoints" / "best.pt"
    run = tmp_path / "ft"
    args = ["train", "finetune", "--init", str(student), "--clips", "walk", "swing",
            "--preset", "tiny", "--run", str(run), "--set", "env.start_prob=0.5"]  # fmt: skip
    assert main(args) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env"]["num_future"] == 1  # the student's observation layout
    assert cfg["env"]["start_prob"] == 0.5  # --set applies on top of it
    assert cfg["policy"]["actor_hidden"] == [32]
    # the student's observation statistics are kept: its network was fitted to them
    assert cfg["freeze_actor_normalizer"] is True
    import torch

    from polymimic.policy.checkpoint import load_checkpoint

    before = load_checkpoint(student)["actor"]
    after = load_checkpoint(run / "checkpoints" / "last.pt")["actor"]
    for key in ("normalizer.mean", "normalizer.var", "normalizer.count"):
        assert torch.equal(before[key], after[key]), key
    assert not torch.equal(before["net.0.weight"], after["net.0.weight"])  # PPO did update


def test_finetune_best_counts_only_policies_that_ppo_has_updated(tmp_path, experts):
    init = experts["walk"]
    overrides = ["ppo.critic_warmup_iterations=2", "max_iterations=3"]
    cfg = make_config("tiny", overrides, clips=("walk",))
    t = PPOTrainer(cfg, tmp_path / "a", init_checkpoint=init, kind="finetune", show_progress=False)
    assert t.train()["best"]["iteration"] == 3  # evaluations 1 and 2 are the initial actor
    # no evaluation after the warm-up at all: best.pt is the final policy
    cfg = make_config("tiny", ["ppo.critic_warmup_iterations=5"], clips=("walk",))
    t = PPOTrainer(cfg, tmp_path / "b", init_checkpoint=init, kind="finetune", show_progress=False)
    assert t.train()["best"]["iteration"] == 2
    assert (tmp_path / "b" / "checkpoints" / "best.pt").is_file()


def test_a_warm_start_must_mean_the_same_pd_targets_by_its_actions(tmp_path, experts):
    rescaled = ["env.residual_scale=0.25", "env.action_scale=1.0"]
    cfg = make_config("tiny", rescaled, clips=("walk",))
    with pytest.raises(UserError, match="acts by .* this run's env by .* other PD targets"):
        PPOTrainer(cfg, tmp_path / "a", init_checkpoint=experts["walk"], show_progress=False)
    # a wider action clip keeps the meaning of the actions it starts from
    cfg = make_config("tiny", ["env.action_clip=2.0"], clips=("walk",))
    PPOTrainer(cfg, tmp_path / "b", init_checkpoint=experts["walk"], show_progress=False)


def test_pipeline_trains_a_missing_expert_from_a_warm_start_and_scores_held_out_clips(
    tmp_path, experts
):
    """The ACCAD-31 path at smoke size: an expert trained (warm-started) as a job, released
    into OUT/experts; a held-out clip evaluated zero-shot for every unified row; no baseline;
    and a second invocation without the runs folder trains nothing."""
    empty = tmp_path / "no_experts"
    empty.mkdir()
    out, runs = tmp_path / "results", tmp_path / "runs"
    args = [
        "pipeline", "--preset", "smoke", "--out", str(out), "--runs", str(runs),
        "--experts-dir", str(empty),
        "--set", "clips=walk", "--set", "held_out=swing", "--set", "baseline=false",
        "--set", "dagger_ratios=0.5", "--set", f"expert_init={experts['walk']}",
    ]  # fmt: skip
    assert main(args) == 0
    assert (out / "experts" / "walk.pt").is_file() and (out / "experts" / "walk").is_dir()
    from polymimic.policy.checkpoint import load_checkpoint

    assert load_checkpoint(runs / "experts" / "walk" / "checkpoints" / "last.pt")[
        "init_checkpoint"
    ] == str(experts["walk"])
    data = json.loads((out / "table1.json").read_text())
    assert list(data["rows"]) == [
        "Stage 1: Expert walk",
        "Stage 2: BC 50%, DAgger 50%",
        "Stage 3: BC 50%, DAgger 50% + PPO",
    ]
    assert data["info"]["planned_trainings"] == 3 and data["info"]["held_out"] == ["swing"]
    student = data["rows"]["Stage 2: BC 50%, DAgger 50%"][0]
    assert list(student["held_out"]["clips"]) == ["swing"] and list(student["clips"]) == ["walk"]
    assert "Held-out clips, zero-shot" in (out / "table1.md").read_text()
    distill_cfg = json.loads(
        (out / "runs" / "stage2_bc50_dagger50_seed0" / "config.json").read_text()
    )
    assert distill_cfg["experts"] == {"walk": str(out / "experts" / "walk.pt")}
    shutil.rmtree(runs)
    assert main(args) == 0
    assert not list(runs.rglob("last.pt"))
    assert json.loads((out / "table1.json").read_text())["rows"] == data["rows"]


def test_a_table_of_many_clips_puts_the_clips_in_rows(tmp_path):
    from polymimic.learn.pipeline import write_table

    clips = [f"c{i}" for i in range(9)]
    row = {"success": 1.0, "gt_err": 0.05, "seed": 0, "clips": {c: (True, 0.05) for c in clips}}
    row["held_out"] = {"success": 0.0, "gt_err": 0.7, "clips": {"h": (False, 0.7)}}
    info = {"preset": "p", "clips": clips, "held_out": ["h"], "seeds": 1, "jobs": 1, "wall_s": 1,
            "train_wall_s": 1}  # fmt: skip
    write_table({"Stage 2: BC w/o DAgger": [row]}, tmp_path, info)
    md = (tmp_path / "table1.md").read_text()
    assert "| c8 |  | 1.00 (0.050) |" in md and "| h |  | 0.00 (0.700) |" in md
    assert "| Stage 2: BC w/o DAgger | 1.0000 | 0.0500 | 0.0000 |" in md
    # experts only (the unified rows still training): every line of the clip table has the
    # header's columns
    expert = {"success": 1.0, "gt_err": 0.04, "seed": 0, "clips": {c: (True, 0.04) for c in clips}}
    write_table({f"Stage 1: Expert {c}": [expert] for c in clips}, tmp_path, info)
    table = [ln for ln in (tmp_path / "table1.md").read_text().splitlines() if ln.startswith("| c")]
    assert table[0] == "| clip | expert |" and "| c8 | 1.00 (0.040) |" in table
    assert {ln.count("|") for ln in table} == {3}


def test_a_job_that_starts_alone_gets_every_core():
    from polymimic.learn.pipeline import _auto_threads

    # the distillation after its experts (nothing else ready, nothing running): both cores
    assert _auto_threads(cores=2, workers=2, ready=1, running=0) == 2
    # two experts side by side, or one starting beside a running job: a core each
    assert _auto_threads(cores=2, workers=2, ready=2, running=0) == 1
    assert _auto_threads(cores=2, workers=2, ready=1, running=1) == 1
    assert _auto_threads(cores=16, workers=3, ready=4, running=0) == 5
    assert _auto_threads(cores=1, workers=2, ready=2, running=0) == 1


def test_the_long_baseline_continues_seed_0s_run_instead_of_training_its_samples_again(
    tmp_path, capsys
):
    from polymimic.configs import merge
    from polymimic.learn.pipeline import PIPELINE_PRESETS, Job, plan_jobs, run_job

    per_iteration = 8 * 4  # the smoke preset: 8 envs x horizon 4
    pp = merge(
        PIPELINE_PRESETS["smoke"],
        {
            "dagger_ratios": (0.5,),
            "scratch": {"max_samples": 2 * per_iteration, "max_iterations": 50},
            "long_scratch_samples": 4 * per_iteration,
        },
    )
    experts = {c: tmp_path / f"{c}.pt" for c in pp.clips}
    jobs = plan_jobs(pp, experts, tmp_path / "runs", 2)
    baselines = [j.name for j in jobs if j.kind == "scratch"]
    assert baselines == ["scratch seed0", "scratch_long seed0", "scratch seed1"]
    first, long = jobs[-3], jobs[-2]
    assert long.after == (first.name,) and long.continues == first.run
    # with two lanes the longest paths start first; the rest keeps its order
    parallel = plan_jobs(pp, experts, tmp_path / "runs", 2, workers=2)
    assert [j.name for j in parallel] == baselines + [j.name for j in jobs[:-3]]
    assert merge(long.cfg, {"max_samples": first.cfg.max_samples}) == first.cfg

    short = run_job(first)
    assert (short["stop_reason"], short["samples"]) == ("max_samples", 2 * per_iteration)
    longer = run_job(long, threads=1)  # a resume: it takes this invocation's threads
    assert (longer["stop_reason"], longer["samples"]) == ("max_samples", 4 * per_iteration)
    resumed_cfg = json.loads((long.run / "config.json").read_text())
    assert (resumed_cfg["threads"], resumed_cfg["env"]["sim"]["nthread"]) == (1, 1)
    assert json.loads((first.run / "config.json").read_text())["threads"] == 0
    assert "continues" in capsys.readouterr().out
    # the first two iterations were not trained again: they are the seed-0 run's own rows
    with open(first.run / "metrics.csv") as f:
        shared = [r["wall_s"] for r in csv.DictReader(f)]
    with open(long.run / "metrics.csv") as f:
        walls = [r["wall_s"] for r in csv.DictReader(f)]
    assert len(shared) == 2 and walls[:2] == shared and len(walls) == 4
    assert json.loads((first.run / "summary.json").read_text()) == short  # left as it was
    assert json.loads((long.run / "config.json").read_text())["max_samples"] == 4 * per_iteration

    # without the seed-0 run on this machine (a released row keeps no last.pt): from the start
    alone = Job(long.name, "scratch", long.cfg, tmp_path / "alone", continues=tmp_path / "gone")
    assert run_job(alone)["samples"] == 4 * per_iteration
    assert "training from the start" in capsys.readouterr().out


def test_simulated_wall_follows_the_schedule_and_the_long_path_first_is_shorter():
    from polymimic.learn.pipeline import Job, simulated_wall

    def job(name, after=()):
        return Job(name, "scratch", None, Path(name), after=after)

    seconds = {"a": 10.0, "b": 10.0, "c": 5.0, "d": 5.0}
    chain_first = [job("a"), job("b", ("a",)), job("c"), job("d")]
    # a and c start; d when c ends (5); b when a ends (10); b ends at 20
    assert simulated_wall(chain_first, seconds, workers=2) == 20.0
    # c and d first leave a-then-b alone on one lane: 5 + 10 + 10
    assert simulated_wall(chain_first[2:] + chain_first[:2], seconds, workers=2) == 25.0
    assert simulated_wall(chain_first, seconds, workers=1) == 30.0
    with pytest.raises(ValueError, match="not in the plan"):
        simulated_wall([job("b", ("a",))], seconds, workers=2)


def test_run_status_takes_a_shipped_expert_from_any_install_as_the_same(tmp_path):
    from polymimic.configs import to_dict
    from polymimic.learn.config import DistillConfig
    from polymimic.learn.pipeline import run_status

    def config(experts):
        return DistillConfig(clips=("walk", "crawl", "walk_m"), experts=experts)

    here = {
        "walk": "polymimic/models/experts/walk.pt",
        "crawl": "results/x/experts/crawl.pt",
        "walk_m": "mirror:polymimic/models/experts/walk.pt",
    }
    run = tmp_path / "run"
    run.mkdir()
    # written by a pipeline whose package was installed from another checkout
    elsewhere = here | {
        "walk": "/other/checkout/polymimic/models/experts/walk.pt",
        "walk_m": "mirror:/other/checkout/polymimic/models/experts/walk.pt",
    }
    (run / "config.json").write_text(json.dumps(to_dict(config(elsewhere))))
    assert run_status(run, config(here)) == "new"
    # another expert, or another user expert path, is another configuration
    for changed in ({"walk": "polymimic/models/experts/crawl.pt"}, {"crawl": "/y/crawl.pt"}):
        with pytest.raises(UserError, match="different configuration"):
            run_status(run, config(here | changed))


def test_pipeline_refuses_a_run_whose_expert_file_was_released_again(tmp_path, experts):
    """The configuration names experts by path; a path that now holds another expert (a
    continued expert released in place) must not reuse the run or the release made from the
    old one, nor the fine-tune of its student."""
    from polymimic.configs import merge
    from polymimic.learn.pipeline import (
        INPUTS_FILE,
        PIPELINE_PRESETS,
        ROW_FILE,
        Job,
        release_run,
        released_row,
        run_job,
    )

    walk = tmp_path / "walk.pt"
    shutil.copyfile(experts["walk"], walk)
    cfg = _smoke_cfg({"walk": walk, "swing": experts["swing"]}, 0.5)
    job = Job("distill", "distill", cfg, tmp_path / "d")
    run_job(job)
    assert set(json.loads((job.run / INPUTS_FILE).read_text())["experts"]) == {"walk", "swing"}
    ft_cfg = merge(PIPELINE_PRESETS["smoke"].finetune, {"clips": cfg.clips})
    student = job.run / "checkpoints" / "best.pt"
    finetune = Job("ft", "finetune", ft_cfg, tmp_path / "ft", student, teacher_experts=cfg.experts)
    run_job(finetune)
    run_job(job), run_job(finetune)  # the same files: both reused
    out = tmp_path / "out"
    release_run(job.run, out, "stage2", "distill")
    (out / "runs" / "stage2" / ROW_FILE).write_text(json.dumps({"eval_trials": 0}))
    assert released_row(job, out, "stage2", 0) == {"eval_trials": 0}

    shutil.copyfile(experts["swing"], walk)  # released again under the same path
    for refused in (lambda: run_job(job), lambda: run_job(finetune)):
        with pytest.raises(UserError, match="other expert files than those of walk"):
            refused()
    with pytest.raises(UserError, match="other expert files than those of walk"):
        released_row(job, out, "stage2", 0)


def test_an_outside_experts_row_is_evaluated_once_per_file_and_trial_count(
    tmp_path, experts, monkeypatch
):
    from polymimic.learn import pipeline

    calls = []

    def fake_evaluate(path, clips, perturbed):
        calls.append(perturbed)
        clip = clips[0]
        return {"success": 1.0, "gt_err": 0.05, "samples": 10, "iteration": 1,
                "clips": {clip: {"success": 1.0, "gt_err": 0.05}}}  # fmt: skip

    monkeypatch.setattr(pipeline, "evaluate_checkpoint", fake_evaluate)
    expert = tmp_path / "walk.pt"
    shutil.copyfile(experts["walk"], expert)
    runs = tmp_path / "runs"
    row = pipeline._outside_expert_row(expert, "walk", runs, 16, "p16")
    assert pipeline._outside_expert_row(expert, "walk", runs, 16, "p16") == row
    assert len(calls) == 1  # a resumed pipeline reads the row back
    pipeline._outside_expert_row(expert, "walk", runs, 4, "p4")
    assert len(calls) == 2  # another trial count is another row
    shutil.copyfile(experts["swing"], expert)  # released again under the same path
    pipeline._outside_expert_row(expert, "walk", runs, 4, "p4")
    assert len(calls) == 3
