"""Stage I on two processes (torchrun, DDP over gloo on CPU): both ranks end with the same weights and the same EMA
target, the loss falls, only rank 0 prints and logs, each metrics line records the world size, and a run resumes
from its checkpoint under torchrun. Stages II and III run under torchrun too, and their ranks agree."""
import json
import os
import subprocess
import sys

import pytest
import torch

import stage1_explicit
from model import load_checkpoint

pytestmark = pytest.mark.xdist_group("ddp")   # one worker runs its module fixtures, once

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def torchrun(args, dump, n=2, script="stage1_explicit.py"):
    """Run a stage's script on n processes; every rank saves its final weights to dump/rank{r}.pt."""
    os.makedirs(dump, exist_ok=True)
    env = {**os.environ, "LARA_DUMP_RANKS": str(dump), "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n),
           script, *args]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"torchrun failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


def rank_weights(dump, part=0):
    """[rank 0's state dict of the part-th trained module (0: the VLM, 1: Stage III's DiT), rank 1's]"""
    return [torch.load(os.path.join(dump, f"rank{r}.pt"))[part] for r in (0, 1)]


@pytest.fixture(scope="module")
def ddp_run(sim_dataset, tmp_path_factory):
    """10 steps on 2 processes, then --resume to 20: (out folder, [dump after 10, dump after 20], [stdouts])."""
    root = tmp_path_factory.mktemp("ddp")
    out, dumps = str(root / "stage1"), [str(root / "dump10"), str(root / "dump20")]
    base = ["--data", sim_dataset, "--out", out, "--quick", "--log-every", "5", "--threads", "1"]
    logs = [torchrun(base + ["--steps", "10"], dumps[0]), torchrun(base + ["--steps", "20", "--resume"], dumps[1])]
    return out, dumps, logs


def metrics(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def test_both_ranks_end_with_identical_weights_and_ema_target(ddp_run):
    _, dumps, _ = ddp_run
    for dump in dumps:
        w0, w1 = rank_weights(dump)
        differ = [k for k in w0 if not torch.equal(w0[k], w1[k])]
        assert not differ, f"{dump}: the ranks diverged in {differ[:5]}"
        ema = [k for k in w0 if k.startswith("vision_ema.")]
        assert ema, "no EMA target encoder in the weights"
        # the target really moved away from the online encoder (tau_v < 1), so its agreement is not trivial
        assert any(not torch.equal(w0[k], w0[k.replace("vision_ema.", "vision.")]) for k in ema)


def test_rank0_checkpoint_holds_the_weights_of_every_rank(ddp_run):
    out, dumps, _ = ddp_run
    ck = load_checkpoint(os.path.join(out, "ckpt.pt"), "stage1")
    w1 = rank_weights(dumps[1])[1]
    assert all(torch.equal(ck["model"][k], w1[k]) for k in w1)
    assert not os.path.exists(os.path.join(out, "ckpt.pt.tmp"))


def test_loss_falls_and_only_rank0_logs_with_the_world_size(ddp_run):
    out, _, logs = ddp_run
    rows = metrics(out)
    assert all(r["world_size"] == 2 for r in rows)
    for key, ratio in (("L_cot", 0.9), ("L_act_dis", 0.98)):
        assert rows[-1][key] < ratio * rows[0][key], f"{key}: {rows[0][key]:.3f} -> {rows[-1][key]:.3f}"
    assert logs[0].count("stage1 step 10/10") == 1                 # one copy of each line, not one per rank


def test_resume_under_torchrun_continues_from_the_checkpoint_step(ddp_run):
    out, _, logs = ddp_run
    assert [r["step"] for r in metrics(out)] == [5, 10, 15, 20]     # continued at step 11, did not start over
    assert load_checkpoint(os.path.join(out, "ckpt.pt"), "stage1")["step"] == 20
    assert "stage1 step 15/20" in logs[1]


def test_global_batch_must_divide_by_the_number_of_processes(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "3")                            # as torchrun --nproc_per_node 3 would
    with pytest.raises(SystemExit, match="use a multiple of 3"):
        stage1_explicit.main(["--batch-size", "8", "--quick"])


def test_stages_2_and_3_train_under_torchrun_and_their_ranks_agree(ddp_run, sim_dataset, tmp_path):
    """Every parameter that a stage trains must get a gradient on every rank, or DDP stops at the second step (Stage
    III's default once trained the VLM's grounding head, which only the grounding questions reach)."""
    s1, _, _ = ddp_run
    quick = ["--data", sim_dataset, "--quick", "--threads", "1", "--log-every", "1"]
    s2, s3 = str(tmp_path / "stage2"), str(tmp_path / "stage3")
    torchrun(["--init", os.path.join(s1, "ckpt.pt"), "--out", s2, "--steps-per-substage", "2", *quick],
             str(tmp_path / "dump2"), script="stage2_curriculum.py")
    log = torchrun(["--init", os.path.join(s2, "ckpt.pt"), "--out", s3, "--steps", "3", *quick],
                   str(tmp_path / "dump3"), script="stage3_flow.py")
    assert "stage3 step 3/3" in log
    for dump, parts in (("dump2", (0,)), ("dump3", (0, 1))):
        for part in parts:
            w0, w1 = rank_weights(str(tmp_path / dump), part)
            differ = [k for k in w0 if not torch.equal(w0[k], w1[k])]
            assert not differ, f"{dump}, module {part}: the ranks diverged in {differ[:5]}"
    assert all(r["world_size"] == 2 for r in metrics(s3))
