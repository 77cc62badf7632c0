"""The three training stages on small real data from the sim: each trained loss term falls, the curriculum puts the
right number of thinking tokens in, Stage III beats its untrained self, and a stage resumes from its checkpoint."""
import json
import os

import numpy as np
import pytest
import torch

import stage1_explicit
import stage2_curriculum
import stage3_flow
from model import load_checkpoint

SMALL = ["--d-model", "64", "--n-layer", "2", "--batch-size", "16", "--threads", "2"]


def metrics(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def first_last(rows, key, n=2):
    vals = [r[key] for r in rows]
    return np.mean(vals[:n]), np.mean(vals[-n:])


@pytest.fixture(scope="module")
def stage1_run(sim_dataset, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("runs") / "stage1")
    # no grounding questions here (they slow a tiny model's first hundreds of steps); test_stage1_grounding_questions
    # trains on them
    # 500 steps: at 400 this tiny model had only begun to read its image (L_bbox 0.693 own against 0.720 shuffled); at
    # 500, 0.551 against 0.630 on an AMD EPYC, as far apart as at 600 (0.483 against 0.552 on an Intel Xeon)
    stage1_explicit.main(["--data", sim_dataset, "--out", out, "--steps", "500", "--lr", "3e-3", "--log-every", "10",
                          "--qa-batch", "0", *SMALL])
    return out


@pytest.fixture(scope="module")
def stage2_run(sim_dataset, stage1_run):
    out = os.path.join(os.path.dirname(stage1_run), "stage2")
    stage2_curriculum.main(["--data", sim_dataset, "--init", os.path.join(stage1_run, "ckpt.pt"), "--out", out,
                            "--steps-per-substage", "40", "--lr", "2e-3", "--log-every", "10", "--batch-size", "16",
                            "--qa-batch", "0"])
    return out


def test_stage1_every_loss_term_falls(stage1_run):
    rows = metrics(stage1_run)
    assert rows[-1]["step"] == 500
    for key, ratio in (("L_cot", 0.6), ("L_act_dis", 0.75), ("L_vis", 0.75), ("L_ground", 0.5)):
        first, last = first_last(rows, key)
        assert last < ratio * first, f"{key}: {first:.3f} -> {last:.3f}"


def test_stage1_bbox_is_read_from_the_image(stage1_run):
    """The VLM has no end-effector x, y, so only the pixels tell where the target is: after a short Stage I run the
    BBox part of L_cot must be clearly worse with images shuffled across the batch (eval.image_reliance, written by
    Stage I at its end). A model that found a shortcut around the image would score the same on both."""
    with open(os.path.join(stage1_run, "image_reliance.json")) as f:
        r = json.load(f)
    assert r["L_bbox"]["shuffled"] > 1.05 * r["L_bbox"]["own"], r["L_bbox"]
    assert r["L_cot"]["shuffled"] > r["L_cot"]["own"], r["L_cot"]


def test_stage1_grounding_questions_loss_falls(sim_dataset, tmp_path):
    out = str(tmp_path / "stage1_qa")
    # 80 steps, 4 demonstrations a step besides the 8 questions: L_qa 4.86 -> 1.49 on an AMD EPYC (-> 1.42 with 16
    # demonstrations, 4 s slower), where the test asks for half
    stage1_explicit.main(["--data", sim_dataset, "--out", out, "--steps", "80", "--lr", "3e-3", "--log-every", "10",
                          "--qa-batch", "8", *SMALL, "--batch-size", "4"])
    first, last = first_last(metrics(out), "L_qa")
    assert last < 0.5 * first, f"L_qa: {first:.3f} -> {last:.3f}"


def test_stage2_curriculum_thinking_tokens_and_cot_loss(stage2_run):
    rows = metrics(stage2_run)
    assert [r["step"] for r in rows] == list(range(10, 121, 10))
    for r in rows:                           # sub-stage k = 1, 2, 3 over steps 1-40, 41-80, 81-120
        k = (r["step"] - 1) // 40 + 1
        assert r["n_think"] == k, f"step {r['step']}: {r['n_think']} thinking tokens in sub-stage {k}"
        if k == 3:
            assert r["L_cot"] == 0.0           # nothing is explicit any more
        else:
            assert r["L_cot"] > 0.0
    assert rows[-1]["w_cot"] < 0.1 < rows[0]["w_cot"]   # annealed toward zero


def test_stage2_remaining_losses_fall(stage2_run):
    rows = metrics(stage2_run)
    subs = [rows[0:4], rows[4:8], rows[8:12]]              # 4 log lines per sub-stage
    for k, sub in enumerate(subs, 1):
        assert sub[-1]["L_act_dis"] < sub[0]["L_act_dis"], f"L_act_dis did not fall in sub-stage {k}"
        if k < 3:
            assert sub[-1]["L_cot"] < 0.8 * sub[0]["L_cot"], f"the explicit L_cot did not fall in sub-stage {k}"
    first, last = rows[0]["L_act_dis"], rows[-1]["L_act_dis"]
    assert last < 0.95 * first, f"L_act_dis over Stage II: {first:.3f} -> {last:.3f}"


def test_stage3_flow_loss_falls_and_beats_the_untrained_dit(sim_dataset, stage2_run, tmp_path):
    out = str(tmp_path / "stage3")
    init = os.path.join(stage2_run, "ckpt.pt")
    args = ["--data", sim_dataset, "--init", init, "--out", out, "--lr", "1e-3", "--dit-lr", "1e-2",
            "--log-every", "10", "--batch-size", "16", "--dit-d-model", "64", "--dit-layers", "2",
            "--box-fresh", "0"]          # the flow loss alone: no fresh scenes to render (the box tests train on them)
    # 100 steps, from a 600-step Stage I on an AMD EPYC: L_act_con 1.20 -> 0.64, sample error 1.10 against 2.36
    stage3_flow.main(args + ["--steps", "100"])
    first, last = first_last(metrics(out), "L_act_con")
    assert last < 0.7 * first, f"L_act_con: {first:.3f} -> {last:.3f}"
    trained = sample_error(os.path.join(out, "ckpt.pt"), sim_dataset)
    stage3_flow.main(args + ["--steps", "1", "--lr", "0", "--dit-lr", "0", "--out", str(tmp_path / "untrained")])
    untrained = sample_error(str(tmp_path / "untrained" / "ckpt.pt"), sim_dataset)
    assert trained < 0.8 * untrained, f"sample error trained {trained:.3f} vs untrained {untrained:.3f}"
    # --init-stage stage3 goes on from the trained VLM and DiT (here at lr 0: the very same model)
    stage3_flow.main(args + ["--steps", "1", "--lr", "0", "--dit-lr", "0", "--init", os.path.join(out, "ckpt.pt"),
                             "--init-stage", "stage3", "--out", str(tmp_path / "again")])
    again = str(tmp_path / "again" / "ckpt.pt")
    assert sample_error(again, sim_dataset) == pytest.approx(trained, abs=1e-6)
    assert load_checkpoint(again, "stage3")["source_stage"] == "stage2"
    # the trained DiT keeps its shape and sampler: a DiT flag that differs from it is refused, not ignored
    with pytest.raises(SystemExit, match=r"drop --dit-layers 3 \(it has 2\), --flow-steps 2 \(it has 4\)"):
        stage3_flow.main(args + ["--steps", "1", "--init", os.path.join(out, "ckpt.pt"), "--init-stage", "stage3",
                                 "--out", str(tmp_path / "clash"), "--dit-layers", "3", "--flow-steps", "2"])
    # so are what it reads (its state columns) and what its box readout reads for (the target's place, --place-box)
    with pytest.raises(SystemExit, match=r"drop --dit-state z_opening \(it reads state columns \(0, 1, 2, 3\)\), "
                                         r"--no-place-box \(it has place_box=True\)"):
        stage3_flow.main(args + ["--steps", "1", "--init", os.path.join(out, "ckpt.pt"), "--init-stage", "stage3",
                                 "--out", str(tmp_path / "clash"), "--dit-state", "z_opening", "--no-place-box"])
    # a warm start names its checkpoint: the default --init is Stage II's
    with pytest.raises(SystemExit, match=r"--init-stage stage3 starts from a stage3 checkpoint: name it"):
        i = args.index("--init")
        no_init = args[:i] + args[i + 2:]
        stage3_flow.main(no_init + ["--steps", "1", "--init-stage", "stage3", "--out", str(tmp_path / "clash")])


def record_dit_types(monkeypatch):
    """Make stage3_flow.dit_condition record the token types of every batch it conditions the DiT on; returns the list
    they go into."""
    seen, real = [], stage3_flow.dit_condition

    def spy(model, batch):
        seen.append(batch["types"].clone())
        return real(model, batch)
    monkeypatch.setattr(stage3_flow, "dit_condition", spy)
    return seen


def test_stage3_from_a_stage1_model_never_shows_the_dit_the_action_tokens(sim_dataset, stage1_run, tmp_path,
                                                                          monkeypatch):
    """The ablation variants without a curriculum (--init-stage stage1) keep their explicit-CoT sequences in Stage
    III, but never the " Action:" FAST chunk: the DiT attends to every hidden state, so those tokens would hand it the
    answer in training, and eval.generate never has them. Each row ends with the img_next tokens, as at inference."""
    from model import ACT, IMG_NEXT, PAD
    seen = record_dit_types(monkeypatch)
    stage3_flow.main(["--data", sim_dataset, "--init", os.path.join(stage1_run, "ckpt.pt"), "--init-stage", "stage1",
                      "--out", str(tmp_path / "s3"), "--steps", "2", "--batch-size", "4", "--dit-d-model", "64",
                      "--dit-layers", "2", "--log-every", "1"])
    assert len(seen) == 2
    for types in seen:
        assert not (types == ACT).any()
        last = [row[row != PAD][-1].item() for row in types]
        assert last == [IMG_NEXT] * len(last)


def test_stage3_of_a_text_cot_model_keeps_writing_its_cot(sim_dataset, stage1_run, tmp_path):
    """The text-CoT ablation's policy writes its CoT at inference and acts on it, so its Stage III keeps L_cot on the
    explicit sequences (--cot-loss, the default there). With the flow loss alone the VLM forgets how to write it: on an
    AMD EPYC, 40 steps took L_cot from 0.20 to 5.13 without it, and to 0.21 with it."""
    from stage1_explicit import image_reliance

    def l_cot(ckpt):
        return image_reliance(ckpt, sim_dataset, 64)["L_cot"]["own"]
    before = l_cot(os.path.join(stage1_run, "ckpt.pt"))
    after = {}
    for flag in ("--cot-loss", "--no-cot-loss"):
        out = str(tmp_path / flag)
        stage3_flow.main(["--data", sim_dataset, "--init", os.path.join(stage1_run, "ckpt.pt"), "--init-stage",
                          "stage1", "--out", out, "--steps", "30", "--lr", "3e-3", "--batch-size", "16",
                          "--dit-d-model", "64", "--dit-layers", "2", "--log-every", "10", flag])
        after[flag] = l_cot(os.path.join(out, "ckpt.pt"))
        assert ("L_cot" in metrics(out)[-1]) == (flag == "--cot-loss")
    assert after["--cot-loss"] < 1.3 * before, f"L_cot {before:.3f} -> {after['--cot-loss']:.3f} with --cot-loss"
    assert after["--no-cot-loss"] > 3 * before, f"L_cot {before:.3f} -> {after['--no-cot-loss']:.3f} without it"


@pytest.mark.parametrize("img_next", [True, False])
def test_explicit_decoding_for_a_dit_conditions_it_on_the_training_sequence(sim_dataset, stage1_run, monkeypatch,
                                                                            img_next):
    """A text-CoT model's DiT reads the states of the CoT it decodes: decoding that stops where the training sequence
    ends the CoT (at <img_next>, or at " Action:" without img_next) and feeds what follows it conditions the DiT on the
    very tokens of its Stage III training sequence. Here the decoder is handed the sample's own CoT (its logits are
    rigged), and the end marker after it for as long as it asks; without img_next the decoder used to ignore that
    marker and write on to max_cot, and its DiT was trained on sequences that had no end."""
    import data
    import model as M
    ck = load_checkpoint(os.path.join(stage1_run, "ckpt.pt"), "stage1")
    net, (tok, fast) = M.build_model(ck).eval(), M.load_tokenizers(ck)
    ds = data.SequenceDataset(data.load_dataset(sim_dataset), tok, fast, mode="stage1", img_next=img_next,
                              actions=False)
    s = ds[3]
    end = len(s["tokens"]) - (net.cfg.n_img_next if img_next else len(tok.encode(data.ACTION_TEXT)))
    assert s["cot_mask"][end] and not any(s["cot_mask"][end + 1:])     # L_cot teaches the end of the CoT
    script = iter(s["tokens"][:end + 1])
    marker = s["tokens"][end]
    fed = []
    feed = M.Generator.feed

    def rigged_logits(g):
        out = torch.full((1, net.cfg.vocab_size), -1e9)
        out[0, next(script, marker)] = 0.0
        return out

    def record_feed(g, ids, types, latent_first=False):
        fed.extend(ids)
        return feed(g, ids, types, latent_first)
    monkeypatch.setattr(M.Generator, "logits", rigged_logits)
    monkeypatch.setattr(M.Generator, "feed", record_feed)

    class DiT:
        def sample(self, noise, state, cond, pad, **kw):
            self.cond = cond
            return torch.zeros(1, 8, 4)
    dit = DiT()
    out = M.generate(net, tok, torch.tensor(s["image"][None]), torch.tensor(s["state"][None]), s["prefix"],
                     "explicit", img_next=img_next, dit=dit)
    assert out["cot_ids"] == s["tokens"][:end]
    assert fed == s["tokens"]
    assert dit.cond.shape[1] == net.cfg.n_vis + 1 + len(s["prefix"]) + len(s["tokens"])
    decoded, fed[:] = dit.cond, []       # the same CoT handed in (cot_ids, the true-CoT diagnostic): the same states
    out = M.generate(net, tok, torch.tensor(s["image"][None]), torch.tensor(s["state"][None]), s["prefix"],
                     "explicit", img_next=img_next, dit=dit, cot_ids=s["tokens"][:end], max_cot=0)
    assert fed == s["tokens"] and out["cot_ids"] == s["tokens"][:end]
    assert torch.allclose(dit.cond, decoded, atol=1e-5)
    n1, fed[:] = s["role"].count(1), []      # the Subtask handed in, the rest decoded: the same sequence again
    script = iter(s["tokens"][n1:end + 1])
    out = M.generate(net, tok, torch.tensor(s["image"][None]), torch.tensor(s["state"][None]), s["prefix"],
                     "explicit", img_next=img_next, dit=dit, cot_ids=s["tokens"][:n1])
    assert 0 < n1 < end and fed == s["tokens"] and out["cot_ids"] == s["tokens"][:end]
    with pytest.raises(ValueError, match="explicit mode"):
        M.generate(net, tok, torch.tensor(s["image"][None]), torch.tensor(s["state"][None]), s["prefix"], "latent",
                   dit=dit, cot_ids=s["tokens"][:end])


def test_stage3_vlm_layers_trains_only_the_top_blocks_of_the_vlm(sim_dataset, stage2_run, tmp_path):
    init = os.path.join(stage2_run, "ckpt.pt")
    out = str(tmp_path / "top")
    stage3_flow.main(["--data", sim_dataset, "--init", init, "--out", out, "--steps", "2", "--batch-size", "4",
                      "--lr", "1e-2", "--dit-d-model", "32", "--dit-layers", "2", "--box-fresh", "0",
                      "--vlm-layers", "1"])
    ck = load_checkpoint(init, "stage2")
    before, after = ck["model"], load_checkpoint(os.path.join(out, "ckpt.pt"), "stage3")["model"]
    top = f"blocks.{ck['model_config']['n_layer'] - 1}."
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith((top, "ln_f.")) for k in moved), sorted(moved)
    assert any(k.startswith(top) for k in moved)
    with pytest.raises(SystemExit, match="--vlm-layers"):
        stage3_flow.main(["--data", sim_dataset, "--init", init, "--out", out, "--steps", "1", "--vlm-layers", "9"])


def test_stage3_weight_ema_writes_the_moving_average_of_the_weights_beside_the_last_ones(sim_dataset, stage2_run,
                                                                                           tmp_path):
    """--weight-ema d: ckpt_ema.pt holds d * (the average so far) + (1 - d) * (the weights after each step), started at
    the first step's weights, for the VLM and the DiT; ckpt.pt keeps the last weights."""
    run = ["--data", sim_dataset, "--init", os.path.join(stage2_run, "ckpt.pt"), "--batch-size", "4", "--lr", "1e-2",
           "--dit-d-model", "32", "--dit-layers", "2", "--box-fresh", "0", "--weight-ema", "0.25"]
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    stage3_flow.main(run + ["--out", one, "--steps", "1"])     # step 0 is the same in both runs (seed, batch, lr)
    stage3_flow.main(run + ["--out", two, "--steps", "2"])
    w1, w2, avg = (load_checkpoint(p, "stage3") for p in (os.path.join(one, "ckpt.pt"), os.path.join(two, "ckpt.pt"),
                                                           os.path.join(two, "ckpt_ema.pt")))
    assert torch.equal(load_checkpoint(os.path.join(one, "ckpt_ema.pt"))["dit"]["out.weight"], w1["dit"]["out.weight"])
    for part in ("model", "dit"):
        moved = [k for k in w1[part] if not torch.equal(w1[part][k], w2[part][k])]
        assert len(moved) > 10, part
        for k in w1[part]:
            torch.testing.assert_close(avg[part][k], 0.25 * w1[part][k] + 0.75 * w2[part][k])
    assert avg["dit_config"] == w2["dit_config"] and avg["step"] == 2
    with pytest.raises(SystemExit, match="--weight-ema 1.0"):
        stage3_flow.main(run + ["--out", str(tmp_path / "bad"), "--steps", "1", "--weight-ema", "1"])


def test_stage3_oracle_boxes_is_a_diagnostic_that_reads_the_true_boxes(sim_dataset, stage2_run, tmp_path):
    """--oracle-boxes: the DiT reads the true boxes of the current target and the container as 8 more state numbers.
    The policy refuses to act without them, eval.rollout hands them over, and the chunk depends on them."""
    import eval as E
    import sim
    out = str(tmp_path / "oracle")
    stage3_flow.main(["--data", sim_dataset, "--init", os.path.join(stage2_run, "ckpt.pt"), "--out", out,
                      "--steps", "3", "--batch-size", "8", "--dit-d-model", "32", "--dit-layers", "2",
                      "--oracle-boxes", "--no-box-head"])
    ck = load_checkpoint(os.path.join(out, "ckpt.pt"), "stage3")
    assert tuple(ck["dit_config"]["state_cols"]) == tuple(range(12))
    policy = E.Policy(ck)
    assert policy.oracle
    env = sim.PickPlaceEnv(suite="single", max_steps=6)
    obs, info = env.reset(seed=0)
    policy.reset(info["instruction"])
    with pytest.raises(ValueError, match="oracle-boxes"):
        policy.act(obs)
    boxes = E.oracle_boxes(env)
    assert np.allclose(boxes[0], env.bbox(env.task.targets[0])) and np.allclose(boxes[1], env.bbox(env.task.container))
    here, _ = policy.chunk({**obs, "boxes": boxes})
    there, _ = policy.chunk({**obs, "boxes": 1 - boxes})
    assert not np.allclose(here, there)
    ok, steps, *_ = E.rollout(policy, env, 0)
    env.close()
    assert steps == 6


def test_stage3_box_head_reads_the_boxes_off_the_vlm_and_only_l_box_trains_it(sim_dataset, stage2_run, tmp_path):
    """--box-head: the DiT reads the target's and container's boxes off the VLM states itself (model.BoxReadout):
    L_box falls, the flow loss sends no gradient into the readout (the boxes are detached), the policy acts without
    any boxes from the sim, and its chunk depends on the boxes it reads."""
    import data
    import eval as E
    import sim
    from model import ActionExpert, DiTConfig, build_model, flow_matching_loss, load_tokenizers
    out = str(tmp_path / "boxes")
    stage3_flow.main(["--data", sim_dataset, "--init", os.path.join(stage2_run, "ckpt.pt"), "--out", out,
                      "--steps", "60", "--batch-size", "8", "--dit-d-model", "32", "--dit-layers", "2",
                      "--log-every", "10", "--lr", "3e-3", "--dit-lr", "3e-3", "--box-head", "--no-place-box",
                      "--box-placed", "0"])        # the container's box (the place box: the box-teacher test below)
    first, last = first_last(metrics(out), "L_box", n=1)
    # 60 steps: 0.138 -> 0.081 on an AMD EPYC (Zen 5) with Stage I's --cot-drop 0.25; at 40 steps 0.74x in one run
    # and 0.82x under pytest, too near the fifth asked for. The same run with --w-box 0, L_box untrained: 0.185 -> 0.193
    assert last < 0.8 * first, (first, last)
    ck = load_checkpoint(os.path.join(out, "ckpt.pt"), "stage3")
    assert ck["dit_config"]["box_head"] and tuple(ck["dit_config"]["state_cols"]) == (0, 1, 2, 3)
    model, dit = build_model(ck), ActionExpert(DiTConfig(**ck["dit_config"]))
    dit.load_state_dict(ck["dit"])
    tok, fast = load_tokenizers(ck)
    b = data.SequenceDataset(data.load_dataset(sim_dataset), tok, fast, mode="stage3", memory_prompt=True,
                             memory_targets=True).random_batch(4)
    cond, pad = stage3_flow.dit_condition(model, b)
    flow_matching_loss(dit, b["actions"], b["state"], cond, pad, memory=b["memory"]).backward()
    assert all(p.grad is None for p in dit.boxes.parameters())            # no action gradient into the readout
    assert dit.state_in.weight.grad is not None
    policy = E.Policy(ck)
    assert not policy.oracle
    env = sim.PickPlaceEnv(suite="single", max_steps=6)
    obs, info = env.reset(seed=0)
    policy.reset(info["instruction"])
    here, _ = policy.chunk(obs)                                            # no obs["boxes"]: it reads its own
    with torch.no_grad():
        policy.dit.boxes.mlp[-1].bias += 3.0                               # other boxes, same everything else
    there, _ = policy.chunk(obs)
    assert not np.allclose(here, there)
    ok, steps, *_ = E.rollout(policy, env, 0)
    assert steps == 6
    # --true-boxes (a diagnostic): the same DiT acts on the boxes it is handed, not on its readout's
    true = E.Policy(ck, true_boxes=True)
    true.reset(info["instruction"])
    with pytest.raises(ValueError, match="true boxes"):
        true.chunk(obs)                                                    # only eval.rollout hands them over
    boxes = E.oracle_boxes(env, place=ck["dit_config"]["place_box"])
    given, _ = true.chunk({**obs, "boxes": boxes})
    with torch.no_grad():
        true.dit.boxes.mlp[-1].bias += 3.0                                 # its readout no longer matters
    assert np.array_equal(given, true.chunk({**obs, "boxes": boxes})[0])
    assert not np.allclose(given, true.chunk({**obs, "boxes": boxes[::-1].copy()})[0])
    ok, steps, *_ = E.rollout(true, env, 0)
    assert steps == 6
    with pytest.raises(ValueError, match="box readout"):
        E.Policy(os.path.join(stage2_run, "ckpt.pt"), true_boxes=True)
    # --unstick: back at the state of its last query, the policy samples the chunk instead of repeating the mean one
    for unstick, same in ((0.0, True), (0.003, False)):
        p = E.Policy(ck, unstick=unstick)
        p.reset(info["instruction"])
        assert np.array_equal(p.chunk(obs)[0], p.chunk(obs)[0]) == same
    # --ensemble: a chunk every step; the second action averages the two chunks' predictions for that step
    chunks = []
    ens = E.Policy(ck, ensemble=0.5)
    ens.chunk = lambda o: (chunks.append(np.full((8, 4), len(chunks), np.float32) * 0.1) or chunks[-1], "")
    ens.reset(info["instruction"])
    assert np.allclose(ens.act(obs), 0.0) and np.allclose(ens.act(obs), 0.1 / (1 + np.exp(-0.5)))
    env.close()
    from diagnostics import readout_after_first, readout_at_start
    with torch.no_grad():
        policy.dit.boxes.mlp[-1].bias -= 3.0
    r = readout_at_start(policy, episodes=2, seed_start=0)
    assert r["target"]["n"] == 2 and 0 <= r["target"]["iou"] <= 1 and 0 < r["container"]["centre_err"] < 1
    r = readout_after_first(policy, episodes=2, seed_start=0)           # the expert places seeds 0 and 1's first
    assert r["n"] == 2 and r["second"]["n"] == 2 and r["nearer_first"] in (0, 0.5, 1)
    assert r["second"]["centre_err"] != r["first"]["centre_err"]        # one box against two different objects
    with torch.no_grad():                    # a readout pushed to the image's corner is far from every box
        policy.dit.boxes.mlp[-1].bias += 30.0
    assert readout_at_start(policy, episodes=2, seed_start=0)["target"]["iou"] == 0
    strip = os.path.join(out, "far.png")                # and at the turn: both seeds far, both frames drawn
    r = readout_after_first(policy, episodes=2, seed_start=0, strip=strip)
    assert r["far"] == 1 and r["far_seeds"] == [0, 1] and os.path.getsize(strip) > 0
    with pytest.raises(SystemExit, match="--box-head"):
        readout_at_start(E.Policy(os.path.join(stage2_run, "ckpt.pt"), mode="latent"), episodes=1)
    with pytest.raises(SystemExit, match="use one of them"):                # predicted or true boxes, not both
        stage3_flow.main(["--data", sim_dataset, "--init", os.path.join(stage2_run, "ckpt.pt"), "--out", out,
                          "--box-head", "--oracle-boxes"])


def test_stage3_box_teacher_and_fresh_scenes_train_the_readout_and_hand_the_dit_true_boxes(sim_dataset, stage2_run,
                                                                                          tmp_path, monkeypatch):
    """--box-teacher 1 --box-noise 0: the DiT reads every row's true boxes, not its readout's; with noise they are
    moved a little. --box-fresh: L_box also on fresh task scenes, in the same VLM pass, logged as L_box_fresh. Both are
    off without a box readout (--no-box-head)."""
    seen = {"batches": [], "boxes": []}
    to_device, flow = stage3_flow.to_device, stage3_flow.flow_matching_loss

    def record_batch(b, device):
        seen["batches"].append(b)
        return to_device(b, device)

    def record_boxes(dit, actions, state, cond, pad, samples=1, boxes=None, world=None, memory=None):
        seen["boxes"].append((seen["batches"][-1]["boxes"].flatten(1)[:len(actions)], boxes))
        return flow(dit, actions, state, cond, pad, samples=samples, boxes=boxes, world=world, memory=memory)
    monkeypatch.setattr(stage3_flow, "to_device", record_batch)
    monkeypatch.setattr(stage3_flow, "flow_matching_loss", record_boxes)
    base = ["--data", sim_dataset, "--init", os.path.join(stage2_run, "ckpt.pt"), "--batch-size", "8",
            "--dit-d-model", "32", "--dit-layers", "2", "--log-every", "10", "--lr", "3e-3", "--dit-lr", "3e-3"]
    stage3_flow.main(base + ["--out", str(tmp_path / "t"), "--steps", "40", "--box-head", "--box-teacher", "1",
                             "--box-noise", "0", "--box-fresh", "4"])
    for true, fed in seen["boxes"]:
        assert torch.allclose(fed, true.clamp(0, 1))                       # the flow step saw the true boxes
    assert len(seen["batches"][-1]["boxes"]) == 8 + 4                       # the fresh scenes ride in the same pass
    assert all(0 < r["L_box_fresh"] < 1 for r in metrics(str(tmp_path / "t")))
    seen["boxes"].clear()
    stage3_flow.main(base + ["--out", str(tmp_path / "n"), "--steps", "2", "--box-head", "--box-teacher", "1"])
    for true, fed in seen["boxes"]:
        off = (fed - true.clamp(0, 1)).abs()
        assert 0 < off.mean() < 0.05 and fed.min() >= 0 and fed.max() <= 1   # about right, never the same
    seen["boxes"].clear()
    stage3_flow.main(base + ["--out", str(tmp_path / "p"), "--steps", "2", "--box-teacher", "0"])
    assert all(fed is None for _, fed in seen["boxes"])                    # at 0: the readout's own boxes
    with pytest.raises(SystemExit, match="than Stage III's seeds hold"):    # fresh scenes never repeat: 100,010 > 100,000
        stage3_flow.main(base + ["--out", str(tmp_path / "x"), "--box-fresh", "10", "--steps", "10001"])
    seen["boxes"].clear()
    stage3_flow.main(base + ["--out", str(tmp_path / "x"), "--steps", "2", "--no-box-head"])
    assert all(fed is None for _, fed in seen["boxes"]) and len(seen["batches"][-1]["boxes"]) == 8   # both off
    # --place-box: the readout's second box is where the target goes, in the labels and in the checkpoint
    import data
    import eval as E
    from diagnostics import readout_at_start
    stage3_flow.main(base + ["--out", str(tmp_path / "pl"), "--steps", "2", "--place-box", "--box-fresh", "0"])
    place = torch.as_tensor(data.place_bboxes(data.load_dataset(sim_dataset)))
    for row in seen["batches"][-1]["boxes"][:, 1]:
        assert (place - row).abs().max(1).values.min() < 1e-6            # every label is one of the place boxes
    ck = load_checkpoint(str(tmp_path / "pl" / "ckpt.pt"), "stage3")
    assert ck["dit_config"]["place_box"]
    assert set(readout_at_start(E.Policy(ck), episodes=1, seed_start=0)) == {"target", "place"}
    assert not load_checkpoint(str(tmp_path / "x" / "ckpt.pt"), "stage3")["dit_config"]["place_box"]   # off
    stage3_flow.main(base + ["--out", str(tmp_path / "cb"), "--steps", "2", "--no-place-box", "--box-fresh", "0"])
    cont = torch.tensor(data.load_dataset(sim_dataset)["container_bbox"])   # a copy: the loaded arrays are read-only
    for row in seen["batches"][-1]["boxes"][:, 1]:
        assert (cont - row).abs().max(1).values.min() < 1e-6             # --no-place-box: the container's box


def grow_a_trained_dit(sim_dataset, stage2_run, tmp_path, steps, *flags):
    """A box-head Stage III run of 2 steps without the release memory, then `steps` more from it with `flags` added (--init-stage stage3): the
    grown run's folder, and the arguments both runs share."""
    base = ["--data", sim_dataset, "--batch-size", "8", "--log-every", "5", "--lr", "3e-3", "--dit-lr", "3e-3"]
    first = str(tmp_path / "box")
    stage3_flow.main(base + ["--init", os.path.join(stage2_run, "ckpt.pt"), "--out", first, "--steps", "2",
                             "--dit-d-model", "32", "--dit-layers", "2", "--no-memory"])
    grown = str(tmp_path / "grown")
    stage3_flow.main(base + ["--init", os.path.join(first, "ckpt.pt"), "--init-stage", "stage3", "--out", grown,
                             "--steps", str(steps), *flags])
    return grown, base


def test_stage3_world_head_grows_on_a_trained_dit_and_learns_where_things_are(sim_dataset, stage2_run, tmp_path):
    """--init-stage stage3 --world-head: a trained box-head DiT gains a world readout (test_model checks that it
    starts as a no-op), L_world falls, and the policy's chunk then depends on the world values; --true-boxes hands it
    the sim's (eval.oracle_world). A world-head checkpoint goes on only with --world-head."""
    import eval as E
    import sim
    grown, base = grow_a_trained_dit(sim_dataset, stage2_run, tmp_path, 40, "--world-head")
    start, end = first_last(metrics(grown), "L_world", n=1)
    assert end < 0.8 * start, (start, end)             # 0.18 -> 0.13 in 40 steps
    assert "L_world_fresh" in metrics(grown)[-1]
    ck = load_checkpoint(os.path.join(grown, "ckpt.pt"), "stage3")
    assert ck["dit_config"]["world_head"]
    env = sim.PickPlaceEnv(suite="long", max_steps=4)
    obs, info = env.reset(seed=0)
    true = E.Policy(ck, true_boxes=True)
    true.reset(info["instruction"])
    boxes = E.oracle_boxes(env, place=True)
    here = true.chunk({**obs, "boxes": boxes, "world": E.oracle_world(env)})[0]
    true.reset(info["instruction"])
    there = true.chunk({**obs, "boxes": boxes, "world": E.oracle_world(env) + 0.2})[0]
    assert not np.allclose(here, there)
    ok, steps, *_ = E.rollout(true, env, 0)
    assert steps == 4
    with pytest.raises(SystemExit, match="world readout"):
        stage3_flow.main(base + ["--init", os.path.join(grown, "ckpt.pt"), "--init-stage", "stage3", "--out",
                                 str(tmp_path / "x"), "--steps", "2"])


def test_stage3_memory_grows_on_a_trained_dit_and_the_policy_counts_its_own_releases(sim_dataset, stage2_run,
                                                                                     tmp_path, monkeypatch):
    """--init-stage stage3 --memory --memory-prompt: a trained box-head DiT gains the release memory and trains with
    it, and the VLM's prompt says the count. The policy counts its releases from what it measures and commands
    (data.ReleaseMemory), here while the scripted expert acts through it: 0 until the object is let go, 1 after, and
    0 again after reset; its chunk depends on the count, and its prompt reads " #1" once it is 1. A memory checkpoint
    goes on only with --memory."""
    import eval as E
    import sim
    grown, base = grow_a_trained_dit(sim_dataset, stage2_run, tmp_path, 5, "--memory", "--memory-prompt")
    ck = load_checkpoint(os.path.join(grown, "ckpt.pt"), "stage3")
    assert ck["dit_config"]["memory"] and ck["dit"]["memory_in.weight"].abs().sum() > 0
    assert ck["data_config"]["memory_prompt"]
    prompts = []
    generate = E.generate
    monkeypatch.setattr(E, "generate", lambda m, tok, image, state, prompt, *a, **k:
                        prompts.append(tok.decode(prompt)) or generate(m, tok, image, state, prompt, *a, **k))
    policy = E.Policy(ck)
    env = sim.PickPlaceEnv(suite="single")
    obs, info = env.reset(seed=0)
    expert = sim.ScriptedExpert(env, seed=0)
    policy.reset(info["instruction"])
    counts, phases = [], []
    for t in range(env.max_steps):
        policy.remember(obs)
        counts.append(policy.memory_now)
        a = expert.act(obs)
        phases.append(expert.phase)
        policy.remember(obs, a)
        obs, _, done, _, _ = env.step(a)
        if done:
            break
    opened = phases.index("open")                # the expert's release starts here; the count follows it
    assert counts[:opened + 1] == [0] * (opened + 1) and counts[-1] == 1
    assert set(counts) == {0, 1} and sorted(counts) == counts
    here = policy.chunk(obs)[0]
    policy.memory_now = 0
    assert not np.allclose(here, policy.chunk(obs)[0])
    assert prompts[-2].endswith(" #1 @ ") and prompts[-1].endswith(info["instruction"] + " @ ")
    policy.reset(info["instruction"])
    assert policy.memory_now == 0 and policy.memory.count == 0
    with pytest.raises(SystemExit, match="release memory"):
        stage3_flow.main(base + ["--init", os.path.join(grown, "ckpt.pt"), "--init-stage", "stage3", "--out",
                                 str(tmp_path / "x"), "--steps", "2", "--no-memory"])
    # a resume cannot grow it (its optimizer state has no room for the new parameters): it says how to, instead
    with pytest.raises(SystemExit, match="has no release memory; add it with --init"):
        stage3_flow.main(base + ["--out", str(tmp_path / "box"), "--steps", "4", "--resume"])


def test_stage3_place_shift_moves_the_place_input_and_relabels_the_chunk(sim_dataset, stage2_run, tmp_path,
                                                                         monkeypatch):
    """--place-shift: on carry and lowering rows the DiT is told of a place point moved in x, y (the place box
    moves) and trains on the chunk relabelled for it; other rows, and every row without the flag, keep the
    demonstration's boxes and chunk. Without a place box it is refused."""
    seen, flow = [], stage3_flow.flow_matching_loss
    batches, to_device = [], stage3_flow.to_device

    def record_batch(b, device):
        batches.append(b)
        return to_device(b, device)

    def record(dit, actions, state, cond, pad, boxes=None, **kw):
        b = batches[-1]
        seen.append((actions.clone(), b["actions"][:len(actions)].clone(), boxes, b["boxes"][:len(actions)].flatten(1),
                     b["steer"][:len(actions)]))
        return flow(dit, actions, state, cond, pad, boxes=boxes, **kw)
    monkeypatch.setattr(stage3_flow, "to_device", record_batch)
    monkeypatch.setattr(stage3_flow, "flow_matching_loss", record)
    base = ["--data", sim_dataset, "--init", os.path.join(stage2_run, "ckpt.pt"), "--batch-size", "16", "--steps",
            "6", "--dit-d-model", "32", "--dit-layers", "2", "--log-every", "2", "--box-fresh", "0", "--box-noise", "0",
            "--box-teacher", "1"]
    stage3_flow.main(base + ["--out", str(tmp_path / "s"), "--place-shift", "0.03", "--place-shift-frac", "1"])
    shifted = 0
    for act, demo, boxes, true, steer in seen:
        moved = (boxes - true.clamp(0, 1)).abs().amax(1) > 1e-6
        relabelled = (act - demo).abs().flatten(1).amax(1) > 1e-6
        assert not moved[~steer].any() and not relabelled[~steer].any()
        assert torch.equal(boxes[:, :4], true[:, :4].clamp(0, 1))        # the target's box is never moved
        assert moved[steer].all()
        shifted += int(relabelled.sum())
    assert shifted > 0
    seen.clear()
    stage3_flow.main(base + ["--out", str(tmp_path / "n")])
    assert all(torch.equal(act, demo) for act, demo, *_ in seen)
    with pytest.raises(SystemExit, match="place box"):
        stage3_flow.main(base + ["--out", str(tmp_path / "x"), "--place-shift", "0.03", "--no-place-box"])


def test_stage3_cond_drop_hides_the_vlm_states_from_the_dit_on_its_share_of_rows(sim_dataset, stage2_run, tmp_path,
                                                                                 monkeypatch):
    """--cond-drop p: the DiT's flow loss sees the VLM states zeroed on a share p of the rows (all at 1, none at 0),
    while the readouts still read them (L_box is trained either way), with the box teacher or without it: the boxes
    that the DiT reads are then its readout's of the states before they were zeroed, not of the zeros."""
    seen, flow, read = [], stage3_flow.flow_matching_loss, []

    def record(dit, actions, state, cond, pad, **kw):
        seen.append(cond.detach().abs().sum((1, 2)))
        if kw["boxes"] is not None:
            read.append(torch.equal(kw["boxes"], dit.boxes(cond, pad, kw["memory"]).detach()))
        return flow(dit, actions, state, cond, pad, **kw)
    monkeypatch.setattr(stage3_flow, "flow_matching_loss", record)
    base = ["--data", sim_dataset, "--init", os.path.join(stage2_run, "ckpt.pt"), "--batch-size", "8", "--steps", "2",
            "--dit-d-model", "32", "--dit-layers", "2", "--log-every", "1", "--box-fresh", "0"]
    for p, rows_zero in (("1", 8), ("0", 0)):
        seen.clear()
        stage3_flow.main(base + ["--out", str(tmp_path / p), "--cond-drop", p])
        assert all(int((s == 0).sum()) == rows_zero for s in seen), (p, seen)
        assert all(r["L_box"] > 0 for r in metrics(str(tmp_path / p)))
    read.clear()
    stage3_flow.main(base + ["--out", str(tmp_path / "no_teacher"), "--cond-drop", "1", "--box-teacher", "0"])
    assert read == [False, False]     # two steps, each with boxes given, and not those read off the zeroed states


def test_stage3_grounding_questions_keep_the_vlm_answering(sim_dataset, stage2_run, tmp_path):
    """Stage III's flow loss alone lets the VLM forget how to read out a BBox; co-training on the grounding questions
    (--qa-batch) keeps the answers (measured on the main run: L_qa 6.2 without, 0.13 with)."""
    import data
    from model import build_model, load_tokenizers, vlm_losses
    init = os.path.join(stage2_run, "ckpt.pt")
    # 40 steps: with the questions L_qa ends at 0.16x the one without on an AMD EPYC (from a 600-step Stage I)
    base = ["--data", sim_dataset, "--init", init, "--steps", "40", "--lr", "3e-3", "--log-every", "10",
            "--batch-size", "8", "--dit-d-model", "32", "--dit-layers", "1", "--box-fresh", "0"]   # no scenes to render
    losses = {}
    for qa in (0, 8):
        out = str(tmp_path / f"qa{qa}")
        stage3_flow.main(base + ["--out", out, "--qa-batch", str(qa)])
        assert ("L_qa" in metrics(out)[-1]) == (qa > 0)
        ck = load_checkpoint(os.path.join(out, "ckpt.pt"), "stage3")
        model, (tok, _) = build_model(ck).eval(), load_tokenizers(ck)
        with torch.no_grad():
            losses[qa] = vlm_losses(model, data.GroundingQuestions(tok, block=7).batch(32))["L_cot"].item()
    assert losses[8] < 0.8 * losses[0], losses


def sample_error(ckpt, dataset, n=64):
    """Mean L2 distance between DiT samples and the ground-truth normalised chunks of n training samples."""
    from model import ActionExpert, DiTConfig, build_model, euler_sample, load_tokenizers
    import data
    ck = load_checkpoint(ckpt, "stage3")
    model, (tok, fast) = build_model(ck).eval(), load_tokenizers(ck)
    dit = ActionExpert(DiTConfig(**ck["dit_config"])).eval()
    dit.load_state_dict(ck["dit"])
    ds = data.SequenceDataset(data.load_dataset(dataset), tok, fast, mode="stage3",
                              memory_prompt=ck["data_config"]["memory_prompt"], memory_targets=dit.cfg.memory)
    b = ds.batch(np.random.default_rng(0).choice(len(ds), n, replace=False))
    torch.manual_seed(0)
    with torch.no_grad():
        cond, pad = stage3_flow.dit_condition(model, b)
        a = euler_sample(lambda x, t: dit(x, t, b["state"], cond, pad, memory=b["memory"]),
                         torch.randn_like(b["actions"]), 4)
    return float((a - b["actions"]).norm(dim=-1).mean())


def test_resume_continues_from_the_checkpoint_step(sim_dataset, tmp_path):
    out = str(tmp_path / "stage1")
    base = ["--data", sim_dataset, "--out", out, "--log-every", "2", "--quick"]
    stage1_explicit.main(base + ["--steps", "4"])
    stage1_explicit.main(base + ["--steps", "8", "--resume"])
    steps = [r["step"] for r in metrics(out)]
    assert steps == [2, 4, 6, 8]                        # continued at step 5, did not start over
    assert load_checkpoint(os.path.join(out, "ckpt.pt"), "stage1")["step"] == 8
    # the sequences are the checkpoint's: a resume with other data flags would train on a format it never saw
    with pytest.raises(SystemExit, match="trained with {'cot': 'explicit'}"):
        stage1_explicit.main(base + ["--steps", "10", "--resume", "--cot", "none"])


def test_a_resumed_run_goes_on_with_grounding_scenes_it_has_not_seen(sim_dataset, tmp_path, monkeypatch):
    """The fresh grounding scenes are drawn from a block of seeds, one after the other; the checkpoint keeps how many
    were drawn (qa_scenes), and a resumed Stage I, II or III starts past them instead of showing the same scenes
    again (in Stage III the questions and the --box-fresh scenes share the block)."""
    import data
    from model import save_checkpoint
    drawn, scene = [], data.GroundingQuestions.scene

    def spy(self, *a, **k):
        drawn.append(self.next_seed)
        return scene(self, *a, **k)

    monkeypatch.setattr(data.GroundingQuestions, "scene", spy)

    def seeds(run):
        drawn.clear()
        run()
        return sorted(set(drawn))

    def check(first, then, out):
        assert first and then and min(then) == max(first) + 1, (first, then)     # on from where it stopped
        assert load_checkpoint(os.path.join(out, "ckpt.pt"))["qa_scenes"] == len(first) + len(then)

    s1 = str(tmp_path / "s1")
    run1 = ["--data", sim_dataset, "--out", s1, "--quick", "--log-every", "2"]
    check(seeds(lambda: stage1_explicit.main(run1 + ["--steps", "2"])),
          seeds(lambda: stage1_explicit.main(run1 + ["--steps", "4", "--resume"])), s1)

    # Stage II resumes after its last finished sub-stage: its checkpoint cut after the first, with the scenes it drew
    s2 = str(tmp_path / "s2")
    run2 = ["--data", sim_dataset, "--out", s2, "--steps-per-substage", "2", "--batch-size", "4", "--qa-batch", "4",
            "--log-every", "2"]
    first = seeds(lambda: stage2_curriculum.main(run2 + ["--init", os.path.join(s1, "ckpt.pt")]))
    ck = load_checkpoint(os.path.join(s2, "ckpt.pt"), "stage2")
    save_checkpoint(os.path.join(s2, "ckpt.pt"), "stage2", **{k: v for k, v in ck.items() if k not in
                                                              ("stage", "format")} | {"substage": 1})
    check(first, seeds(lambda: stage2_curriculum.main(run2 + ["--resume"])), s2)

    # ... and its flow-matching noise is new too: torch's generator at each step's loss is not the first run's
    states, flow_loss = [], stage3_flow.flow_matching_loss

    def noise_spy(*a, **k):
        states.append(torch.get_rng_state())
        return flow_loss(*a, **k)

    monkeypatch.setattr(stage3_flow, "flow_matching_loss", noise_spy)
    s3 = str(tmp_path / "s3")
    run3 = ["--data", sim_dataset, "--out", s3, "--quick", "--qa-batch", "4", "--box-fresh", "2", "--log-every", "2"]
    drawn.clear()
    stage3_flow.main(run3 + ["--init", os.path.join(s2, "ckpt.pt"), "--steps", "2"])
    assert len(drawn) > len(set(drawn))          # the same seeds: the questions' and the fresh scenes' block
    first, first_states = sorted(set(drawn)), states[:]
    states.clear()
    check(first, seeds(lambda: stage3_flow.main(run3 + ["--steps", "4", "--resume"])), s3)
    assert len(first_states) == len(states) == 2
    assert not any(torch.equal(a, b) for a in first_states for b in states)


def test_missing_corrupt_and_wrong_stage_checkpoints_are_refused(sim_dataset, stage1_run, tmp_path):
    with pytest.raises(FileNotFoundError, match="run python stage1_explicit.py first"):
        stage2_curriculum.main(["--data", sim_dataset, "--init", str(tmp_path / "nope.pt"), "--quick"])
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        stage2_curriculum.main(["--data", sim_dataset, "--init", str(bad), "--quick"])
    with pytest.raises(ValueError, match="from stage1, expected stage2"):
        stage3_flow.main(["--data", sim_dataset, "--init", os.path.join(stage1_run, "ckpt.pt"), "--quick"])


def test_a_curriculum_cut_short_is_refused_until_it_is_resumed(sim_dataset, stage2_run, tmp_path):
    """A Stage II checkpoint saved after sub-stage 1 or 2 (an interrupted run) has learnt fewer latents than a
    policy thinks with: Stage III and the policy refuse it, and stage2_curriculum.py --resume finishes it."""
    import eval as ev
    from model import save_checkpoint
    ck = load_checkpoint(os.path.join(stage2_run, "ckpt.pt"), "stage2")
    assert ck["substage"] == 3
    out = str(tmp_path / "cut")
    save_checkpoint(os.path.join(out, "ckpt.pt"), "stage2", **{k: v for k, v in ck.items()
                                                               if k not in ("stage", "format")} | {"substage": 1})
    with pytest.raises(ValueError, match="sub-stage 1 of 3"):
        stage3_flow.main(["--data", sim_dataset, "--init", os.path.join(out, "ckpt.pt"), "--quick"])
    with pytest.raises(ValueError, match="--resume"):
        ev.Policy(os.path.join(out, "ckpt.pt"))
    stage2_curriculum.main(["--data", sim_dataset, "--out", out, "--resume", "--steps-per-substage", "2",
                            "--batch-size", "4", "--qa-batch", "0", "--log-every", "2"])
    assert load_checkpoint(os.path.join(out, "ckpt.pt"), "stage2")["substage"] == 3


def test_a_question_batch_that_does_not_split_over_the_processes_is_refused(sim_dataset, tmp_path, monkeypatch):
    """--qa-batch is global, like --batch-size: under torchrun each process takes its share, so a share of 0 (it
    used to fail deep in the collate) or a remainder stops the run at its start."""
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(SystemExit, match="--qa-batch 3 is the global batch"):
        stage1_explicit.main(["--data", sim_dataset, "--out", str(tmp_path / "s1"), "--batch-size", "4",
                              "--qa-batch", "3", "--steps", "1"])


def test_bf16_precision_trains_under_autocast_and_says_so(sim_dataset, tmp_path, monkeypatch):
    """--precision bf16 runs the forward passes under bfloat16 autocast: the same seed's losses move a little off
    the fp32 run's (they would be equal if the autocast were off) and stay close to them; every metrics line says
    which precision ran; 'auto' follows the CPU's bf16 flag; a wrong name stops the run before the data load."""
    runs = {}
    for p in ("fp32", "bf16"):
        out = str(tmp_path / p)
        stage1_explicit.main(["--data", sim_dataset, "--out", out, "--steps", "6", "--log-every", "2", "--quick",
                              "--precision", p])
        runs[p] = metrics(out)
        assert {r["precision"] for r in runs[p]} == {p}
    a, b = (np.array([r["L_cot"] for r in runs[p]]) for p in ("fp32", "bf16"))
    assert not np.array_equal(a, b)
    assert np.allclose(a, b, rtol=0.05)
    cpu = torch.device("cpu")
    for flag, want in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(stage1_explicit, "cpu_has_bf16", lambda: flag)
        assert stage1_explicit.resolve_precision("auto", cpu) == want
        assert stage1_explicit.resolve_precision("fp32", cpu) == "fp32"
    with pytest.raises(SystemExit, match="--precision 'fp16'"):
        stage1_explicit.main(["--data", "no/such.npz", "--out", str(tmp_path / "x"), "--precision", "fp16"])


@pytest.mark.parametrize("script", [stage1_explicit, stage2_curriculum, stage3_flow])
def test_help_explains_every_flag(script, capsys):
    """--help prints the docstring of every config field (a % in a docstring once made argparse crash on it)."""
    with pytest.raises(SystemExit) as e:
        stage1_explicit.parse_config(script.Args, ["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--steps" in out and "--seed" in out
    assert "%%" not in out and ("56% at 6000 steps" in out or script is not stage3_flow)


def test_stage3_of_a_no_cot_model_trains_its_box_readout_on_fresh_scenes_too(sim_dataset, tmp_path, capsys,
                                                                             monkeypatch):
    """--box-fresh works for the ablation variants that write no CoT text ("nocot" sequences): the fresh scenes ride
    in the same VLM pass and end as the demonstrations' rows do (here with the img_next block of the latent-visual
    variant). Only a model that writes its CoT text turns it off, since a fresh scene has none."""
    from model import IMG_NEXT, PAD
    s1 = str(tmp_path / "s1")
    stage1_explicit.main(["--data", sim_dataset, "--out", s1, "--steps", "2", "--cot", "none", "--qa-batch", "0",
                          *SMALL])
    seen = record_dit_types(monkeypatch)
    stage3_flow.main(["--data", sim_dataset, "--init", os.path.join(s1, "ckpt.pt"), "--init-stage", "stage1",
                      "--out", str(tmp_path / "s3"), "--steps", "2", "--batch-size", "4", "--box-fresh", "2",
                      "--dit-d-model", "32", "--dit-layers", "2", "--log-every", "1"])
    assert "--box-fresh off" not in capsys.readouterr().out
    assert all(0 < r["L_box_fresh"] < 1 for r in metrics(str(tmp_path / "s3")))
    assert all(len(types) == 4 + 2 for types in seen)                         # 4 demonstrations + 2 fresh scenes
    for types in seen:
        assert [row[row != PAD][-1].item() for row in types] == [IMG_NEXT] * 6
