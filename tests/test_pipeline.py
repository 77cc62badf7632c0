"""End to end: the quick pipeline (data, Stages I-III, every evaluation) and the evaluation harness on its output."""
import json
import os
import shutil

import numpy as np
import pytest
import torch

import eval as ev
import pipeline as P
import stage3_flow

pytestmark = pytest.mark.xdist_group("pipeline")   # one worker runs its module fixtures, once


@pytest.fixture(scope="module")
def quick_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("pipeline"))
    ev.main(["--pipeline", "--quick", "--root", root])
    return root


def test_quick_pipeline_writes_every_table_and_figure(quick_root):
    text = open(os.path.join(quick_root, "results", "summary.md")).read()
    for section in ("## Training", "## Closed-loop success", "## Inference modes and latency", "## Robustness",
                    "## Ablation: forms of CoT supervision", "## CoT supervision vs inference-time reasoning",
                    "## Does the policy look at the image?", "## Latent analysis", "## Rollouts"):
        assert section in text, f"summary.md lacks {section}"
    assert "| latent text CoT | not run: `python eval.py --ablation latent_text_cot` |" in text   # no --ablation run
    for png in ("rollouts.png", "latents_pca.png", "bbox_attention.png"):
        with open(os.path.join(quick_root, "results", png), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    rec = json.load(open(os.path.join(quick_root, "results", "summary.json")))
    S = rec["success"]
    assert set(S) == {"single", "long", "holdout"}
    assert all(0.0 <= r["rate"] <= 1.0 and r["n"] >= 1 for r in S.values())
    # the LaRA policy with the grasp check (the default) and without it, on the same seeds
    assert all(S[k]["regrasp"] is not None and rec["no_check"][k]["regrasp"] is None for k in ("single", "long"))
    assert "| suite | with the check | without | episodes where it fired (successes) |" in text


def test_the_summary_tabulates_why_long_fails_and_reads_records_from_before_a_cause(quick_root, tmp_path):
    """The causes table has a column per eval.LONG_CAUSES; a summary.json of a run from before 'other container' (or
    'idle hand, fingers shut') was counted is written again without that column (and without a column of blanks), and
    one from before the grasp check without the table of the policy without it."""
    def causes_table(text):
        i = text.index("| suite | took the 2nd first")
        return text[i:text.index("\n\n", i)].splitlines()
    header, _, row = causes_table(open(os.path.join(quick_root, "results", "summary.md")).read())
    assert header.count("|") == 2 + len(ev.LONG_CAUSES) and "in the other container" in header
    rec = json.load(open(os.path.join(quick_root, "results", "summary.json")))
    long = rec["success"]["long"]
    assert row.split(" | ")[3] == f"{long['funnel']['other container']}/{long['n']}", row
    del long["funnel"]["other container"]
    shutil.copytree(os.path.join(quick_root, "results"), tmp_path / "results")
    (tmp_path / "results" / "summary.json").write_text(json.dumps(rec))
    header, _, row = causes_table(ev.main(["--pipeline", "--summary-only", "--root", str(tmp_path)]))
    assert "other container" not in header and header.count("|") == row.count("|") == 2 + len(ev.LONG_CAUSES) - 1
    assert row.split(" | ")[-1].rstrip(" |") == f"{long['funnel']['idle hand, fingers shut']}/{long['n']}", row
    del long["funnel"]["idle hand, fingers shut"]                   # from before the idle hand's fingers were told
    (tmp_path / "results" / "summary.json").write_text(json.dumps(rec))
    header, _, row = causes_table(ev.main(["--pipeline", "--summary-only", "--root", str(tmp_path)]))
    assert "fingers shut" not in header and header.count("|") == row.count("|") == 2 + len(ev.LONG_CAUSES) - 2
    assert header.endswith("idle hand at the end |"), header
    del rec["no_check"]                     # from before the grasp check: no table of the policy without it
    (tmp_path / "results" / "summary.json").write_text(json.dumps(rec))
    text = ev.main(["--pipeline", "--summary-only", "--root", str(tmp_path)])
    assert "## Closed-loop success" in text and "with the check" not in text


def test_eval_of_a_tiny_trained_checkpoint_returns_a_rate(quick_root):
    policy = ev.Policy(os.path.join(quick_root, "runs", "stage3", "ckpt.pt"))
    assert policy.mode == "latent" and policy.dit is not None
    r = ev.success_rate(policy, "single", episodes=2, max_steps=12)
    assert 0.0 <= r["rate"] <= 1.0 and r["n"] == 2 and sum(n for _, n in r["families"].values()) == 2
    lo, hi = r["ci"]
    assert 0.0 <= lo <= r["rate"] <= hi <= 1.0


def test_the_grasp_check_opens_fingers_shut_on_nothing(quick_root):
    """A DiT that closes on nothing and holds still (as the trained one carries an empty hand): with the grasp check
    the queued actions are dropped and the fingers open again while the hand rises, over and over, the policy acting
    in between; without it the hand ends idle with its fingers shut. success_rate counts the episodes where it fired."""
    import sim
    ck = os.path.join(quick_root, "runs", "stage3", "ckpt.pt")
    env = sim.PickPlaceEnv("long", max_steps=60)
    close = np.array([0, 0, 0, 1.0], np.float32)
    marks, policies = {}, {}
    for on in (True, False):
        policy = policies[on] = ev.Policy(ck, regrasp=on)

        def scripted(obs, policy=policy):       # close and hold still, a chunk of it queued at every query
            policy.queue = [close] * 3
            return close
        policy._act = scripted
        seen, act = [], policy.act
        policy.act = lambda obs, act=act, seen=seen, p=policy: seen.append(
            (obs["state"].copy(), act(obs), len(p.queue))) or seen[-1][1]
        _, _, _, _, marks[on] = ev.rollout(policy, env, ev.data.EVAL_SEED_START)
        states, actions, queued = map(np.array, zip(*seen))
        reopen = np.all(actions == ev.REOPEN, axis=1)
        if on:
            assert policy.regrasps >= 3 and reopen.any() and not reopen.all()   # the policy acts in between
            assert np.all(queued[reopen] == 0)                                  # its queued chunk was dropped
            assert states[-20:, 3].max() >= ev.data.OPEN_LEVEL                  # the fingers open again
            first = np.flatnonzero(reopen)[0]
            assert states[first + 2, 2] > states[first, 2] + 0.02               # and the hand rises
        else:
            assert policy.regrasps == 0 and not reopen.any() and states[-20:, 3].max() < ev.data.HOLD_LEVEL
    assert marks[False]["idle hand, fingers shut"] and not marks[True]["idle hand, fingers shut"], marks
    env.close()
    assert ev.success_rate(policies[True], "long", episodes=2, max_steps=30)["regrasp"] == [2, 0]
    assert ev.success_rate(policies[False], "long", episodes=2, max_steps=30)["regrasp"] is None


def test_policy_actions_are_valid_env_actions(quick_root):
    import sim
    env = sim.PickPlaceEnv("single")
    obs, info = env.reset(seed=ev.data.EVAL_SEED_START)
    for mode in ("latent", "nocot"):
        policy = ev.Policy(os.path.join(quick_root, "runs", "stage3", "ckpt.pt"), mode=mode)
        policy.reset(info["instruction"])
        chunk, _ = policy.chunk(obs)
        assert chunk.shape == (ev.data.HORIZON, 4) and np.all(np.abs(chunk) <= 1) and np.isfinite(chunk).all()
    env.close()


def test_zero_noise_makes_the_dit_policy_deterministic(quick_root):
    import sim
    env = sim.PickPlaceEnv("single")
    obs, info = env.reset(seed=ev.data.EVAL_SEED_START)
    ck = os.path.join(quick_root, "runs", "stage3", "ckpt.pt")
    chunks = {}
    for scale in (0.0, 1.0):
        for seed in (0, 1):
            policy = ev.Policy(ck, seed=seed, noise_scale=scale)
            policy.reset(info["instruction"])
            chunks[scale, seed] = policy.chunk(obs)[0]
    env.close()
    assert np.array_equal(chunks[0.0, 0], chunks[0.0, 1]), "no noise: the generator's seed does not matter"
    assert not np.allclose(chunks[1.0, 0], chunks[1.0, 1]), "unit noise: two seeds sample two chunks"


def test_a_sampling_policy_plays_a_seed_the_same_whatever_it_played_before(quick_root):
    """rollout reseeds the Policy's noise from the episode's seed: with noise_scale 1, seed S + 1 after an episode of
    seed S gives the episode that a fresh policy gives it (the pipeline plays many suites on one Policy)."""
    import sim
    env = sim.PickPlaceEnv("single", max_steps=8)
    ck, seed = os.path.join(quick_root, "runs", "stage3", "ckpt.pt"), ev.data.EVAL_SEED_START

    def actions(policy, s):
        record = []
        act = policy.act
        policy.act = lambda obs: record.append(act(obs)) or record[-1]
        ev.rollout(policy, env, s)
        del policy.act
        return np.array(record)

    used = ev.Policy(ck, noise_scale=1.0)
    actions(used, seed)
    after, fresh = actions(used, seed + 1), actions(ev.Policy(ck, noise_scale=1.0), seed + 1)
    other = actions(ev.Policy(ck, seed=1, noise_scale=1.0), seed + 1)       # another noise seed, the same episode
    env.close()
    assert np.array_equal(after, fresh)
    assert not np.array_equal(fresh, other), "the noise must matter here, or the first check proves nothing"


def test_policy_takes_the_euler_steps_it_is_given(quick_root):
    import sim
    env = sim.PickPlaceEnv("single")
    obs, info = env.reset(seed=ev.data.EVAL_SEED_START)
    env.close()
    ck = os.path.join(quick_root, "runs", "stage3", "ckpt.pt")
    chunk = {}
    for steps, seed in ((1, 0), (1, 1), (4, 0)):
        policy = ev.Policy(ck, flow_steps=steps, seed=seed)
        policy.reset(info["instruction"])
        chunk[steps, seed] = policy.chunk(obs)[0]
    assert np.array_equal(chunk[1, 0], chunk[1, 1]), "from zero noise one step is deterministic"
    assert not np.allclose(chunk[1, 0], chunk[4, 0]), "4 Euler steps integrate further than the first velocity"
    with pytest.raises(ValueError, match="flow_steps"):
        ev.Policy(ck, flow_steps=0)


def test_policy_computes_the_instruction_film_and_the_dit_taus_once_and_acts_as_without_them(quick_root, monkeypatch):
    """eval.Policy computes the FiLM parameters of its prompts at reset and the DiT's adaLN parameters of its taus once
    (issue 10: they were computed again at every chunk). Every mode acts exactly as generate() without them does, and
    what it computed is what it reads."""
    import sim
    import model as M
    env = sim.PickPlaceEnv("single")
    obs, info = env.reset(seed=ev.data.EVAL_SEED_START)
    env.close()
    plain = M.generate
    for stage, mode in (("stage3", "latent"), ("stage3", "nocot"), ("stage1", "explicit")):
        policy = ev.Policy(os.path.join(quick_root, "runs", stage, "ckpt.pt"), mode=mode)
        policy.reset(info["instruction"])
        assert set(policy.films) == set(map(tuple, policy.prompts))
        seen = {}
        monkeypatch.setattr(ev, "generate", lambda *a, **k: seen.update(k) or plain(*a, **k))
        cached = policy.query(obs)
        assert seen["films"] is policy.films[tuple(policy.prompt)]
        assert (seen["mods"] is None) == (stage == "stage1")
        monkeypatch.setattr(ev, "generate", lambda *a, **k: plain(*a, **{**k, "films": None, "mods": None}))
        again = policy.query(obs)
        assert cached["cot_ids"] == again["cot_ids"] and cached["fast"] == again["fast"]
        if stage == "stage3":
            assert torch.equal(cached["actions"], again["actions"])
        monkeypatch.setattr(ev, "generate", plain)
        if stage == "stage3":      # the cached parameters are the ones it acts on (a continuous chunk shows any change)
            key = tuple(policy.prompt)
            policy.films[key] = [(gamma, beta + 1.0) for gamma, beta in policy.films[key]]
            assert not torch.equal(policy.query(obs)["actions"], cached["actions"])


def test_the_free_dit_of_the_ratio_ceiling_runs_every_vlm_pass_and_skips_only_the_dit(quick_root, monkeypatch):
    """diagnostics.FreeDiT (bench_model's latent_free_dit, the ceiling of the latency ratio): the latent chunk with
    it makes the same VLM passes and gives the DiT the same condition as with the real DiT; its chunk is the noise."""
    import diagnostics
    import sim
    import model as M
    env = sim.PickPlaceEnv("single")
    obs, info = env.reset(seed=ev.data.EVAL_SEED_START)
    env.close()
    policy = ev.Policy(os.path.join(quick_root, "runs", "stage3", "ckpt.pt"), mode="latent")
    policy.reset(info["instruction"])
    policy.noise_scale = 1.0
    passes, conds = [], []
    run, condition = M.Generator._run, M.Generator.condition     # every VLM pass, and how many positions it takes
    monkeypatch.setattr(M.Generator, "_run", lambda g, x, types: passes.append(x.shape[1]) or run(g, x, types))
    monkeypatch.setattr(M.Generator, "condition", lambda g: conds.append(condition(g)) or conds[-1])
    outs = []
    for dit in (policy.dit, diagnostics.FreeDiT()):
        policy.dit, policy.gen = dit, torch.Generator().manual_seed(3)
        outs.append(policy.query(obs))
    assert len(passes) >= 2 and passes[:len(passes) // 2] == passes[len(passes) // 2:]
    assert len(conds) == 2 and torch.equal(conds[0][0], conds[1][0])
    noise = torch.randn(1, policy.dcfg["horizon"], 4, generator=torch.Generator().manual_seed(3))[0]
    assert torch.equal(outs[1]["actions"], noise) and not torch.equal(outs[0]["actions"], noise)


def test_takeover_data_from_a_trained_policy_load_as_a_dataset(quick_root, tmp_path):
    out = str(tmp_path / "takeover.npz")
    ev.main(["--takeover", out, "--ckpt", os.path.join(quick_root, "runs", "stage3", "ckpt.pt"), "--episodes", "2"])
    d = ev.data.load_dataset(out)
    assert len(d["seeds"]) == 2 and d["seeds"].min() >= ev.data.TAKEOVER_SEED_START
    assert d["seeds"].max() < ev.data.EVAL_SEED_START


class RecordingPolicy:
    def __init__(self):
        self.seen = []

    def reset(self, instruction):
        self.instruction = instruction

    def chunk(self, obs):
        self.seen.append((self.instruction, obs["image"].tobytes()))
        return np.zeros((8, 4)), ""


def test_latency_times_every_mode_on_the_same_inputs():
    pols = {"a": RecordingPolicy(), "b": RecordingPolicy(), "c": RecordingPolicy()}
    out = ev.latency(pols, n_calls=5)
    assert set(out) == set(pols) and all(r["n"] == 5 and r["p90_ms"] >= r["median_ms"] >= 0 for r in out.values())
    assert pols["a"].seen == pols["b"].seen == pols["c"].seen          # warm-up + 5 timed calls, same inputs
    assert len(pols["a"].seen) == 6 and len(set(pols["a"].seen)) >= 5


def test_latency_times_frames_from_every_phase_not_only_the_first():
    """The explicit CoT's length differs by phase (the Subtask and Reasoning words), so the timed observations are
    frames all through the expert's episodes: the i-th at its step i * 7 mod 40, the gripper moved on all but the
    first, and a held object (the gripper shut) among them."""
    import sim
    obs = ev.latency_observations(6)
    env = sim.PickPlaceEnv("single")
    first = [env.reset(seed=ev.data.EVAL_SEED_START + i)[0] for i in range(6)]
    env.close()
    assert np.array_equal(obs[0][0]["image"], first[0]["image"])                    # step 0: the first frame
    moved = [np.abs(o["state"][:3] - f["state"][:3]).max() for (o, _), f in zip(obs[1:], first[1:])]
    assert min(moved) > 0.01                                                          # steps 7, 14, 21, 28, 35
    assert min(o["state"][3] for o, _ in obs) < 0.8 * first[0]["state"][3]            # a frame with an object held


def test_latency_lets_the_modes_take_turns_on_each_observation():
    """A load that comes and goes must slow every mode alike: the timed calls go a, b, c, a, b, c, ..."""
    order = []
    pols = {}
    for name in "abc":
        pols[name] = RecordingPolicy()
        pols[name].chunk = (lambda n: lambda obs: (order.append(n), (np.zeros((8, 4)), ""))[1])(name)
    ev.latency(pols, n_calls=4)
    assert order[3:] == list("abc") * 4                                  # after one warm-up call each


def test_perturbed_rollouts_see_perturbed_images():
    """The robustness runs hand the policy the perturbed observation, not the clean one."""
    import sim
    seen = RecordingPolicy()
    seen.act = lambda obs: (seen.seen.append(obs["image"].copy()), np.zeros(4))[1]
    env = sim.PickPlaceEnv("single", max_steps=3)
    ev.rollout(seen, env, ev.data.EVAL_SEED_START, perturb=lambda img, rng: 255 - img)
    clean, _ = env.reset(seed=ev.data.EVAL_SEED_START)
    assert np.array_equal(seen.seen[0], 255 - clean["image"])
    env.close()


class _Stop(Exception):
    pass


def test_the_pipeline_trains_every_stage_with_its_thread_count(monkeypatch, tmp_path):
    """--pipeline --threads N hands N to each stage script (their own default is 2); --stage3-steps sets Stage III's
    steps, with --pipeline only."""
    import stage1_explicit
    import stage2_curriculum
    import stage3_flow
    argvs = {}
    for mod in (stage1_explicit, stage2_curriculum, stage3_flow):
        monkeypatch.setattr(mod, "main", lambda argv, name=mod.__name__: argvs.__setitem__(name, argv))
    P.train_main(str(tmp_path), P.QUICK_BUDGET, str(tmp_path / "runs"), flags2=[], s1=1, s2=1, s3=1, threads=1)
    assert len(argvs) == 3 and all(a[a.index("--threads") + 1] == "1" for a in argvs.values()), argvs

    def stop(*a, threads=None, s3=None, **kw):
        raise _Stop(threads, s3)
    monkeypatch.setattr(P, "train_main", stop)
    with pytest.raises(_Stop) as e:
        ev.main(["--pipeline", "--quick", "--threads", "1", "--root", str(tmp_path)])
    assert e.value.args == (1, P.QUICK_BUDGET.s3)
    with pytest.raises(_Stop) as e:
        ev.main(["--pipeline", "--quick", "--threads", "1", "--stage3-steps", "5", "--root", str(tmp_path)])
    assert e.value.args == (1, 5)
    with pytest.raises(SystemExit, match="--stage3-steps 5: the pipeline's Stage III steps"):
        ev.main(["--stage3-steps", "5"])


def test_the_pipeline_runs_each_stage_under_torchrun_when_its_budget_has_two_processes(quick_root, tmp_path,
                                                                                       monkeypatch):
    """Budget.procs1 = procs3 = 2: Stages I and III are their scripts under torchrun, 2 processes of 1 thread, at the
    budget's global batches (Stage I with as many grounding questions), which the caller's flags override; Stage II,
    whose procs2 is 1, stays in this process; Stage III alone also reads the recovery episodes (recovery_data). A
    real Stage I run on the quick data first."""
    from dataclasses import replace
    B = replace(P.QUICK_BUDGET, procs1=2, procs3=2, b1=32, b3=32, box_fresh3=8)
    P.train_main(quick_root, B, str(tmp_path / "real"), flags3=None, s1=2, batch=8, threads=2)
    ck = P.load_checkpoint(str(tmp_path / "real" / "stage1" / "ckpt.pt"), "stage1")
    lines = [json.loads(line) for line in open(tmp_path / "real" / "stage1" / "metrics.jsonl")]
    assert ck["step"] == 2 and ck["args"]["threads"] == 1 and {m["world_size"] for m in lines} == {2}
    assert (ck["args"]["batch_size"], ck["args"]["qa_batch"]) == (8, 8)

    import stage2_curriculum
    cmds, in_process, stage2_main = [], [], stage2_curriculum.main
    monkeypatch.setattr(P.subprocess, "run", lambda cmd, env: cmds.append((cmd, env)) or
                        P.subprocess.CompletedProcess(cmd, 0))
    monkeypatch.setattr(stage2_curriculum, "main", in_process.append)  # Stage II stays in this process
    P.train_main(quick_root, B, str(tmp_path / "runs"), flags2=[], flags3=["--box-fresh", "0"], s1=1, s2=1, s3=1)
    scripts = [os.path.basename(c[c.index("--nproc_per_node") + 2]) for c, _ in cmds]
    assert scripts == ["stage1_explicit.py", "stage3_flow.py"] and len(in_process) == 1, scripts
    for cmd, env in cmds:
        assert cmd[1:6] == ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"], cmd
        assert cmd[-2:] == ["--threads", "1"] and env["OMP_NUM_THREADS"] == "1"
    def last(cmd, flag):                                                # argparse takes a flag's last value
        return cmd[len(cmd) - cmd[::-1].index(flag)]
    s1, s3 = (c for c, _ in cmds)
    assert (last(s1, "--batch-size"), last(s1, "--qa-batch")) == ("32", "32") and "--batch-size" not in in_process[0]
    assert (last(s3, "--batch-size"), last(s3, "--box-fresh")) == ("32", "0"), s3  # the budget's batch, the caller's
    plain = P.train_data(quick_root)                 # no recovery episodes in this budget: every stage the same
    assert last(s1, "--data") == last(in_process[0], "--data") == last(s3, "--data") == plain

    import stage1_explicit                                              # each stage its own: Stage I here, Stages
    cmds.clear(), in_process.clear()                                    # II and III under torchrun
    monkeypatch.setattr(stage1_explicit, "main", in_process.append)
    monkeypatch.setattr(stage2_curriculum, "main", stage2_main)         # run_stage finds its script by its module
    P.train_main(quick_root, replace(B, procs1=1, procs2=2), str(tmp_path / "split"), flags2=[], s1=1, s2=1, s3=1)
    assert [os.path.basename(c[c.index("--nproc_per_node") + 2]) for c, _ in cmds] == ["stage2_curriculum.py",
                                                                                        "stage3_flow.py"]
    assert len(in_process) == 1 and last(in_process[0], "--batch-size") == "32"

    cmds.clear()                                                        # recovery episodes: Stage III's alone
    P.train_main(quick_root, replace(B, procs1=1, procs2=2, fumble_long=5), str(tmp_path / "fumble"), flags2=[],
                 s1=1, s2=1, s3=1)
    assert [last(c, "--data") for c, _ in cmds] == [plain, f"{plain},{quick_root}/data/long_fumble.npz"]
    assert last(in_process[-1], "--data") == plain

    monkeypatch.setattr(P.subprocess, "run", lambda cmd, env: P.subprocess.CompletedProcess(cmd, 1))
    with pytest.raises(SystemExit, match="stage3_flow.py under torchrun exited with code 1"):
        P.train_main(quick_root, replace(B, procs1=1), str(tmp_path / "failed"), s1=1, s3=1)


def test_side_by_side_trains_both_runs_at_once_and_stops_on_a_failed_one(quick_root, tmp_path):
    """The latent analysis's two Stage I runs with Budget.erank_side_by_side: two one-thread processes at once, each
    logging to its --out folder; one that fails stops the pipeline and names its log."""
    import stage1_explicit
    train = f"{quick_root}/data/single.npz,{quick_root}/data/long.npz"
    argvs = [["--quick", "--data", train, "--steps", "2", "--out", str(tmp_path / sub), *flags]
             for sub, flags in (("ema", []), ("no_ema", ["--no-ema"]))]
    P.side_by_side(stage1_explicit.__file__, argvs)
    for sub, tau in (("ema", 0.99), ("no_ema", 0.0)):
        ck = P.load_checkpoint(str(tmp_path / sub / "ckpt.pt"), "stage1")
        assert ck["step"] == 2 and ck["args"]["threads"] == 1 and (ck["args"]["tau_v"] if ck["args"]["ema"]
                                                                   else 0.0) == tau
        assert "stage1 step 2/2" in open(tmp_path / sub / "train.log").read()
    bad = [argvs[0], ["--quick", "--data", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "bad")]]
    with pytest.raises(SystemExit, match=r"exited with code \d+: see .*bad/train.log"):
        P.side_by_side(stage1_explicit.__file__, bad)


def test_an_ablation_at_the_main_budget_trains_its_variant_and_tabulates_it(quick_root, tmp_path):
    """eval.py --ablation NAME (here at the quick budget): the variant's own flags (latent visual CoT: no CoT text,
    img_next kept, no curriculum), evaluated on both suites, written to results/ and into the table, and into the
    pipeline's summary when `--pipeline --summary-only` writes it again (the same text until then)."""
    summary = os.path.join(quick_root, "results", "summary.md")
    before = open(summary).read()
    assert ev.main(["--pipeline", "--summary-only", "--root", quick_root]) == before
    out = ev.main(["--ablation", "latent_visual_cot", "--quick", "--root", quick_root])
    runs = os.path.join(quick_root, "runs", "ablations_main", "latent_visual_cot")
    dcfg = ev.load_checkpoint(os.path.join(runs, "stage1", "ckpt.pt"), "stage1")["data_config"]
    assert dcfg["cot"] == "none" and dcfg["img_next"]
    assert not os.path.exists(os.path.join(runs, "stage2"))                  # this variant has no curriculum
    assert ev.load_checkpoint(os.path.join(runs, "stage3", "ckpt.pt"), "stage3")["step"] == P.QUICK_BUDGET.s3
    assert {k: r["n"] for k, r in out["results"].items()} == {"nocot single": P.QUICK_BUDGET.eval_single,
                                                               "nocot long": P.QUICK_BUDGET.eval_long}
    with open(os.path.join(quick_root, "results", "ablation_latent_visual_cot.json")) as f:
        saved = json.load(f)
    assert saved["results"].keys() == out["results"].keys()
    assert saved["dit_layers"] == stage3_flow.QUICK["dit_layers"]        # the depth of the DiT it trained
    # again with --keep-stages: both stages are there, trained to their steps, so it only evaluates them again
    again = ev.main(["--ablation", "latent_visual_cot", "--quick", "--root", quick_root, "--keep-stages"])
    assert again["train_s"] == {"stage1": None, "stage3": None} and again["results"] == out["results"]
    variants, at_inference = P.ablation_tables(quick_root)
    assert "| x | x | v | latent visual CoT | nocot | " in variants and f"{P.QUICK_BUDGET.s1} (kept)" in variants
    assert f"{P.QUICK_BUDGET.s3} (kept); DiT of {stage3_flow.QUICK['dit_layers']} layers |" in variants
    assert "| no CoT | not run: `python eval.py --ablation no_cot` |" in variants     # the variants not trained here
    assert "| train w/ CoT (LaRA), infer w/ CoT | not run | not run |" in at_inference
    after = ev.main(["--pipeline", "--summary-only", "--root", quick_root])
    assert "| x | x | v | latent visual CoT | nocot | " in after and open(summary).read() == after
    shutil.copytree(os.path.join(quick_root, "results"), tmp_path / "copy" / "results")   # results/ alone: no runs/
    assert ev.main(["--pipeline", "--summary-only", "--root", str(tmp_path / "copy")]) == after
    with pytest.raises(SystemExit, match="no results/ablation_.*json under"):
        ev.main(["--ablation-table", "--root", str(tmp_path)])
    with pytest.raises(SystemExit, match="summary.json not found: run python eval.py --pipeline"):
        ev.main(["--pipeline", "--summary-only", "--root", str(tmp_path)])
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "summary.json").write_text(json.dumps({"success": {}, "latency": {}, "times": {}}))
    with pytest.raises(SystemExit, match="older pipeline, without budget, grounding, robust"):   # before this record
        ev.main(["--pipeline", "--summary-only", "--root", str(tmp_path)])
    with pytest.raises(SystemExit, match="use one of 'no CoT'"):
        ev.main(["--ablation", "latent everything", "--quick", "--root", quick_root])


def test_a_second_training_seed_of_an_ablation_trains_beside_the_first(quick_root):
    """--train-seed k: every stage of the variant trains with --seed k into runs/ablations_main/<slug>__seed<k>, and
    its results go to a file of their own, which the first ablation table shows in a row below the variant's own."""
    before = P.ablation_tables(quick_root)
    out = ev.main(["--ablation", "no_cot", "--quick", "--root", quick_root, "--train-seed", "1"])
    runs = os.path.join(quick_root, "runs", "ablations_main", "no_cot__seed1")
    for stage in ("stage1", "stage3"):
        assert ev.load_checkpoint(os.path.join(runs, stage, "ckpt.pt"), stage)["args"]["seed"] == 1
    with open(os.path.join(quick_root, "results", "ablation_no_cot__seed1.json")) as f:
        assert json.load(f)["train_seed"] == 1 == out["train_seed"]
    variants, at_inference = P.ablation_tables(quick_root)
    assert at_inference == before[1]                                  # the paper's table: the seed-0 runs
    extra = [line for line in variants.splitlines() if line not in before[0].splitlines()]
    assert len(extra) == 1 and extra[0].startswith("| x | x | x | no CoT, training seed 1 | nocot | ")
    assert variants.index("| no CoT | ") < variants.index(extra[0]) < variants.index("| v | x | x | text CoT")
    with pytest.raises(SystemExit, match="--train-seed is the training seed of an --ablation run"):
        ev.main(["--train-seed", "1"])


def test_the_modules_import_each_other_without_a_circle_and_model_imports_none():
    """The imports at the top of each module of the project (not those inside a function, such as eval.main's import
    of pipeline) form no circle, and model.py imports nothing of the project (issue 10: it once imported data.py,
    which imports it)."""
    import ast
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ours = {f[:-3] for f in os.listdir(root) if f.endswith(".py")}
    graph = {}
    for mod in ours:
        tree = ast.parse(open(os.path.join(root, mod + ".py")).read())
        names = set()
        for node in tree.body:                      # module level only
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module.split(".")[0])
        graph[mod] = names & ours
    assert graph["model"] == set()
    assert "pipeline" in ours and "eval" in graph["pipeline"] and "pipeline" not in graph["eval"]

    def reach(start):
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        return seen
    circles = sorted(m for m in graph if m in reach(m))
    assert not circles, {m: sorted(graph[m]) for m in circles}


def test_the_readme_keeps_the_markers_that_the_pipeline_writes_its_results_between(tmp_path):
    """A README edit once dropped the start marker, and `eval.py --pipeline` then left the results block as it was
    (it says so and goes on). The repo's README has each marker once, in order, and update_readme fills what lies
    between them and nothing else."""
    readme = open(os.path.join(os.path.dirname(__file__), "..", "README.md")).read()
    assert readme.count(P.README_START) == 1 and readme.count(P.README_END) == 1
    assert readme.index(P.README_START) < readme.index(P.README_END)
    path = tmp_path / "README.md"
    path.write_text(f"before\n{P.README_START}\nold\n{P.README_END}\nafter\n")
    P.update_readme(str(path), "# title\n\nWritten by\n\n## Training\nnew ![r](rollouts.png)\n")
    assert path.read_text() == (f"before\n{P.README_START}\nWritten by\n\n### Training\nnew ![r](results/rollouts.png)"
                                f"\n{P.README_END}\nafter\n")
