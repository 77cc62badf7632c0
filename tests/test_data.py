"""data.py as a specification: collection, the automatic CoT annotations, the dataset file, stage sequences, batches."""
import re
import zipfile

import numpy as np
import pytest
import torch

import data
import sim
from model import ACT, IMG_NEXT, N_LOC, PAD, TEXT, THINK, loc_value

@pytest.fixture(scope="module")
def files(sim_dataset, tmp_path_factory):
    """The session's 8 `single` episodes (conftest.py) and 3 `long` ones collected here."""
    long_path = str(tmp_path_factory.mktemp("data") / "long.npz")
    data.save_dataset(long_path, data.collect("long", 3, verbose=False), "long")
    return {"single": sim_dataset, "long": long_path}


@pytest.fixture(scope="module")
def single(files):
    return data.load_dataset(files["single"])


@pytest.fixture(scope="module")
def long(files):
    return data.load_dataset(files["long"])


@pytest.fixture(scope="module")
def toks(single):
    return data.build_tokenizers(single)


def episodes(d):
    for e, (s, t) in enumerate(zip(d["episode_starts"][:-1], d["episode_starts"][1:])):
        yield e, slice(s, t)


# ---- collection --------------------------------------------------------------------------------------------------
def test_only_successful_episodes_are_kept():
    env = sim.PickPlaceEnv("single", max_steps=5)
    assert data.record_episode(env, 0) is None          # the expert cannot finish in 5 steps


def test_a_few_episodes_are_collected_in_this_process_whatever_the_workers(monkeypatch):
    """Spawning a worker costs seconds (it imports torch and MuJoCo), more than a few episodes take, so collect runs
    fewer than data.SPAWN_MIN episodes in its own process."""
    def no_spawn(*a, **kw):
        raise AssertionError("a process pool was started for a few episodes")
    monkeypatch.setattr(data.multiprocessing, "get_context", no_spawn)
    eps = data.collect("single", 2, seed_start=0, verbose=False, workers=2)
    assert len(eps) == 2
    with pytest.raises(AssertionError, match="process pool"):
        next(data.expert_episodes("single", "train", 0.0, 0, 2))


def test_more_workers_collect_the_same_episodes():
    """data.py --workers k runs the expert in k spawned processes, a block of seeds each, and reads their episodes
    back in seed order. Each episode depends on its seed alone, so two workers give what one gives."""
    def first(workers, n=6):
        stream = data.expert_episodes("single", "train", 0.0, 40, workers, block=2)
        eps = [next(stream) for _ in range(n)]
        stream.close()                                  # ends the pool
        return eps
    one, two = first(1), first(2)
    assert any(ep is not None for ep in one)
    for a, b in zip(one, two):
        assert (a is None) == (b is None)
        if a is not None:
            assert a.keys() == b.keys() and a["seed"] == b["seed"]
            for k in a:
                assert np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k], k


class Fumbler:
    """A stand-in policy: goes down where it starts and closes on nothing."""
    def reset(self, instruction):
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        return np.array([0.0, 0.0, -1.0, 1.0 if self.calls > 4 else -1.0], np.float32)


class ExpertDriver:
    """The scripted expert as the policy that drives before a takeover."""
    def __init__(self, env, seed):
        self.env, self.seed = env, seed

    def reset(self, instruction):
        self.expert, self.opening, self.close = sim.ScriptedExpert(self.env, seed=self.seed), [], []

    def act(self, obs):
        a = self.expert.act(obs)
        self.opening.append(obs["state"][3])
        self.close.append(a[3] > 0)
        return a


def test_a_takeover_episode_counts_the_releases_of_the_policys_part(tmp_path):
    """ReleaseMemory's labels of a takeover episode go on from where the unrecorded policy left the memory, exactly as
    one memory over the whole episode counts: a policy that placed the first object of `long` before the takeover
    leaves the recorded part starting at 1, not 0, and a release under way at the takeover (the fingers opening, or
    holding with the open command still to come) is counted too."""
    env = sim.PickPlaceEnv("long", holdout=sim.HOLDOUT, max_steps=2 * sim.MAX_STEPS["long"])
    plain = data.record_episode(env, 3)
    assert plain["release_start"] == [0, 0, 0, 0]
    whole = data.releases(plain["states"][:, 3], plain["actions"][:, 3] > 0)
    first = int(np.flatnonzero(whole == 1)[0])           # the step whose query first reads one release
    opened = int(np.flatnonzero(plain["actions"][:first, 3] <= 0)[-1])    # ... and the open command that made it
    for k in sorted({opened - 2, opened, opened + 1, first, first + 2}):   # before, during and after the release
        driver = ExpertDriver(env, 3)
        ep = data.record_episode(env, 3, policy=driver, takeover=k)
        assert ep is not None and len(driver.opening) == k
        got = data.releases(ep["states"][:, 3], ep["actions"][:, 3] > 0, ep["release_start"])
        one = data.releases(np.concatenate([driver.opening, ep["states"][:, 3]]),       # one memory, all the steps
                            np.concatenate([driver.close, ep["actions"][:, 3] > 0]))
        assert np.array_equal(got, one[k:]) and got[-1] == 2, (k, ep["release_start"], got)
    ep = data.record_episode(env, 3, policy=ExpertDriver(env, 3), takeover=first + 2)
    ep.update(data.annotate_episode(ep))
    path = str(tmp_path / "takeover.npz")
    data.save_dataset(path, [ep], "long")
    m = data.release_counts(data.load_dataset(path))
    assert m[0] == 1 and m[-1] == 2, m                        # the first object's release before, the second's after
    assert data.release_counts(data.merge_datasets([data.load_dataset(path)] * 2))[0] == 1
    with np.load(path) as z:                                  # a file written before release_start: every count from 0
        arrays = {k: z[k] for k in z.files if k != "release_start"}
    np.savez(str(tmp_path / "older.npz"), **arrays)
    assert data.release_counts(data.load_dataset(str(tmp_path / "older.npz")))[0] == 0
    env.close()


def test_takeover_records_only_the_experts_way_out():
    env = sim.PickPlaceEnv("single", holdout=sim.HOLDOUT, max_steps=2 * sim.MAX_STEPS["single"])
    policy, k = Fumbler(), 10
    ep = data.record_episode(env, 3, policy=policy, takeover=k)
    assert ep is not None and policy.calls == k
    env.reset(seed=3)
    policy.reset("")
    for _ in range(k):
        obs, *_ = env.step(policy.act(None))
    assert np.allclose(ep["states"][0], obs["state"]) and np.array_equal(ep["images"][0], obs["image"]), \
        "the first recorded step is where the policy left the world"
    assert ep["states"][0, 3] < 0.1 and ep["actions"][0, 3] < 0, "the expert opens the empty closed hand first"
    assert not np.any(np.all(ep["actions"] == policy.act(None), axis=1)), "no policy action is recorded"
    eps = data.collect("single", 3, seed_start=data.TAKEOVER_SEED_START, verbose=False, policy=Fumbler(),
                       takeover=(5, 15))
    assert len(eps) == 3 and all(ep["states"][0, 2] < 0.15 for ep in eps)   # every one starts lowered by the policy


def test_a_fumbled_grasp_is_recorded_from_the_empty_raised_hand_on(tmp_path):
    """sim.FumblingExpert botches one grasp (closes beside the target, or the target slips out of the shut fingers)
    and raises the empty hand; record_episode(fumble=True) records only the expert's way out from there: the first
    recorded state has the fingers shut on nothing above the table, the expert opens them first (a reach, not a
    release) and finishes, and the release memory counted only the targets placed before (what slipped was not let
    go). data.py --fumble writes such episodes from their own seeds."""
    env = data.collection_env("long", "train", takeover=True)
    kinds = {}
    for seed in range(data.FUMBLE_SEED_START, data.FUMBLE_SEED_START + 40):
        fumbler = sim.FumblingExpert(env, seed=seed)
        obs, _ = env.reset(seed=seed)
        while not fumbler.hand_over:
            obs, *_ = env.step(fumbler.act(obs))
        kinds.setdefault((fumbler.kind, fumbler.fumble_target), seed)
        if len(kinds) == 4:
            break
    assert {k for k, _ in kinds} == {"miss", "slip"} and {t for _, t in kinds} == {0, 1}, kinds
    for (kind, target), seed in kinds.items():
        ep = data.record_episode(env, seed, fumble=True)
        assert ep is not None, (kind, seed)
        fumbler = sim.FumblingExpert(env, seed=seed)
        assert fumbler.kind == kind
        assert ep["states"][0, 3] < 0.1 and ep["states"][0, 2] > 0.05, (kind, ep["states"][0])   # shut, raised
        assert ep["actions"][0, 3] < 0, "the expert opens the empty hand first"
        # the first target placed before a fumble of the second is the one release counted; the slip is none
        count = data.releases(ep["states"][:, 3], ep["actions"][:, 3] > 0, ep["release_start"])
        carry = (ep["phases"] == "carry") & (ep["expert_target"] == target)
        assert count[0] == target and np.all(count[carry] == target) and count[-1] == 2, (kind, target, count)
        seg = data.annotate_episode(ep)["segment"]
        assert seg[0] == "reach" and "release" not in seg[:5], "opening the empty hand releases nothing"
    env.close()
    path = str(tmp_path / "single_fumble.npz")
    data.main(["--suite", "single", "--fumble", "--episodes", "2", "--workers", "1", "--out", path])
    d = data.load_dataset(path)
    assert d["seeds"].min() >= data.FUMBLE_SEED_START and d["states"][0, 3] < 0.1
    assert "--fumble" in data.regenerate_hint(path)


def test_training_seeds_never_reach_evaluation_seeds(single):
    assert single["seeds"].max() < data.EVAL_SEED_START
    assert list(single["seeds"]) == sorted(set(single["seeds"]))
    with pytest.raises(AssertionError, match="evaluation seeds"):
        data.collect("single", 1, seed_start=data.EVAL_SEED_START, verbose=False)
    bad = dict(single, seeds=single["seeds"] + data.EVAL_SEED_START)
    with pytest.raises(AssertionError, match="training data only"):
        data.build_tokenizers(bad)


def test_a_dataset_on_the_fresh_grounding_scenes_seeds_says_so(tmp_path, capsys):
    """Seeds from QA_SEED_START are the layouts the stages draw their grounding scenes from: a validation set there
    is not held out (the README's once was), and data.py says so; seeds below it pass without the note."""
    for start, noted in ((data.QA_SEED_START, True), (data.QA_SEED_START - 2, False)):
        data.main(["--suite", "single", "--episodes", "1", "--workers", "1", "--seed-start", str(start),
                   "--out", str(tmp_path / f"v{start}.npz")])
        assert ("fresh grounding scenes" in capsys.readouterr().out) == noted, start


def test_recorded_arrays_have_the_documented_shapes(single):
    T = single["episode_starts"][-1]
    assert single["images"].shape == (T, 64, 64, 3) and single["images"].dtype == np.uint8
    assert single["states"].shape == single["actions"].shape == (T, 4)
    assert single["object_pos"].shape == (T, 1, 3) and single["object_bboxes"].shape == (T, 1, 4)
    assert single["instructions"].dtype.kind == "U" and single["cot_reasoning"].dtype.kind == "U"


# ---- temporal anchors --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("suite", ["single", "long"])
def test_segments_agree_with_the_expert_phases_on_95_percent_of_frames(suite, single, long):
    d = {"single": single, "long": long}[suite]
    expert = data.expert_segments(d["phases"], d["expert_target"], d["target_names"].shape[1])
    agree = np.mean(d["segment"] == expert)
    assert agree >= 0.95, f"{suite}: segments agree with the expert on {agree:.1%} of frames"


@pytest.mark.parametrize("suite", ["single", "long"])
def test_every_segment_boundary_is_a_gripper_state_change(suite, single, long):
    d = {"single": single, "long": long}[suite]
    for _, sl in episodes(d):
        seg, grip = d["segment"][sl], d["gripper"][sl]
        close, opening = d["actions"][sl, 3] > 0, d["states"][sl, 3]
        bounds = [t for t in range(1, len(seg)) if seg[t] != seg[t - 1]]
        assert all(grip[t] != grip[t - 1] for t in bounds)
        assert bounds == [t for t in range(1, len(grip)) if grip[t] != grip[t - 1]]
        for t in bounds:
            if seg[t] in ("grasp", "release"):       # these start exactly where the gripper command switches
                assert close[t] != close[t - 1] and close[t] == (seg[t] == "grasp")
            elif seg[t] == "carry":                  # after the fingers have stopped closing on the object
                assert close[t] and close[t - 1] and opening[t] >= opening[t - 1] - 0.01
            else:                                    # reach / retreat: after the gripper is open again
                assert not close[t] and opening[t] >= data.OPEN_LEVEL
        switches = [t for t in range(1, len(close)) if close[t] != close[t - 1]]
        assert set(switches) <= set(bounds)


def test_segments_come_in_order_one_round_per_target(single, long):
    one = ["reach", "grasp", "carry", "release"]
    for d, K in ((single, 1), (long, 2)):
        for _, sl in episodes(d):
            seg, tgt = d["segment"][sl], d["segment_target"][sl]
            runs = [(s, k) for i, (s, k) in enumerate(zip(seg, tgt)) if i == 0 or s != seg[i - 1]]
            rounds = [(s, k) for k in range(K) for s in one]
            assert runs in (rounds, rounds + [("retreat", K - 1)])   # success can end the episode before the retreat


# ---- subtasks, bboxes, motion reasoning ----------------------------------------------------------------------------
def test_subtask_sentences_name_the_object_and_the_container(long):
    for e, sl in episodes(long):
        for sub, kind, k in zip(long["cot_subtask"][sl], long["segment"][sl], long["segment_target"][sl]):
            obj, cont = long["target_names"][e][k], long["container_names"][e]
            into = "onto" if cont.endswith("plate") else "into"
            assert sub == "Subtask: " + {"reach": f"reach toward the {obj}", "grasp": f"grasp the {obj}",
                                         "carry": f"carry the {obj} toward the {cont}",
                                         "release": f"release the {obj} {into} the {cont}",
                                         "retreat": f"retreat from the {cont}"}[kind] + "."


def test_bbox_is_the_manipulated_object_in_location_words(long):
    env = sim.PickPlaceEnv("long")
    env.reset(seed=0)    # the camera is fixed, so any episode's projection maps the stored positions
    T = len(long["segment"])
    centre = env.project(long["object_pos"][np.arange(T), long["segment_target"]]) / 64    # (T, 2) in [0, 1]
    box = long["bbox"]
    assert ((box[:, :2] <= centre) & (centre <= box[:, 2:])).all()
    for text, b in zip(long["cot_bbox"], box):
        words = re.fullmatch(r"BBox: \[(<loc\d+>)(<loc\d+>)(<loc\d+>)(<loc\d+>)\]\.", text).groups()
        # each coordinate's bin (1/64 of the image) holds it: the bin centre is within half a bin
        assert np.allclose([loc_value(w) for w in words], np.clip(b, 0, 1 - 1e-9), atol=0.5 / N_LOC + 1e-6)


def test_direction_words_follow_the_world_frame():
    w = lambda d: data.direction_words(d, 0.01)
    assert w([0, 0.05, -0.05]) == "forward and lower"
    assert w([-0.03, 0.03, 0]) == "forward-left"
    assert w([0.02, -0.02, 0.02]) == "backward-right and upper"
    assert w([0, 0, 0.03]) == "upper"
    assert w([0.005, -0.004, 0.009]) == "still"                 # inside the dead zone
    assert w([0.06, 0.015, 0]) == "right"                       # a minor axis (< 1/3 of the largest) is not named


def test_left_is_image_left_and_forward_is_image_up():
    env = sim.PickPlaceEnv("single")
    env.reset(seed=0)
    p = np.array([0.0, 0.0, 0.05])
    (u, v), (u_left, _), (_, v_fwd), (_, v_up) = env.project([p, p - [0.05, 0, 0], p + [0, 0.05, 0], p + [0, 0, 0.05]])
    assert u_left < u and v_fwd < v and v_up < v    # columns grow to the right, rows downward


def hand_made_trajectory(final=False):
    """reach forward-left and down (t 0-5), close while holding still (6-8), carry backward-right (9-14),
    open while holding still (15-17), retreat up (18-20); final: pass the state after the last move too."""
    moves = ([(-0.01, 0.01, -0.01)] * 6 + [(0, 0, 0)] * 3 + [(0.015, -0.015, 0)] * 6 + [(0, 0, 0)] * 3
             + [(0, 0, 0.015)] * 3)
    ee_all = np.cumsum([(0.0, 0.0, 0.1)] + moves, axis=0)
    ee = ee_all[:-1]                                                   # ee[t + 1] - ee[t] = moves[t]
    T = len(ee)
    close = np.array([0] * 6 + [1] * 9 + [0] * 6, bool)
    opening = np.r_[[1.0] * 6, 1.0, 0.7, [0.5] * 8, 0.6, 0.75, [1.0] * 3]
    states = np.c_[ee, opening].astype(np.float32)
    actions = np.c_[np.zeros((T, 3)), np.where(close, 1.0, -1.0)].astype(np.float32)
    obj = np.repeat(ee[6][None, None], T, 0)                           # (T, 1, 3): the object at the grasp
    return data.annotate(states, actions, obj, np.tile([0.1, 0.2, 0.3, 0.4], (T, 1, 1)), ["red cube"], "blue bowl",
                         np.r_[ee_all[-1], 1.0] if final else None)


def test_motion_reasoning_on_a_hand_made_trajectory():
    ann = hand_made_trajectory()
    segs = [(s, i) for i, s in enumerate(ann["segment"]) if i == 0 or s != ann["segment"][i - 1]]
    assert segs == [("reach", 0), ("grasp", 6), ("carry", 9), ("release", 15), ("retreat", 18)]
    r = ann["cot_reasoning"]
    assert r[0] == ("Reasoning: globally the gripper should progress forward-left and lower, locally it is moving "
                    "forward-left and lower; the gripper is open.")
    assert r[6] == "Reasoning: globally the gripper should stay still, locally it is still; the gripper is closing."
    assert r[9] == ("Reasoning: globally the gripper should progress backward-right, locally it is moving "
                    "backward-right; the gripper is closed.")
    assert r[16] == "Reasoning: globally the gripper should stay still, locally it is still; the gripper is opening."
    assert r[18] == ("Reasoning: globally the gripper should progress upper, locally it is moving upper; "
                     "the gripper is open.")
    assert ann["cot_subtask"][9] == "Subtask: carry the red cube toward the blue bowl."
    assert ann["cot_bbox"][0] == "BBox: [<loc6><loc12><loc19><loc25>]."      # 64 bins: 6.4, 12.8, 19.2, 25.6


def test_the_last_frame_reads_its_local_motion_from_the_state_after_it(single):
    """The last frame's next state is not in the episode: annotate takes it as final_state (record_episode keeps
    it) instead of calling the last frame "still" whatever its action did."""
    assert hand_made_trajectory()["cot_reasoning"][-1].endswith("locally it is still; the gripper is open.")
    assert hand_made_trajectory(final=True)["cot_reasoning"][-1].endswith("locally it is moving upper; "
                                                                          "the gripper is open.")
    env = sim.PickPlaceEnv("single")
    ep = data.record_episode(env, 0)
    env.close()
    local = data.direction_words(ep["final_state"][:3] - ep["states"][-1][:3], data.LOCAL_DEAD_ZONE)
    assert local != "still", "seed 0's last action moves the hand"
    assert f"locally it is moving {local};" in data.annotate_episode(ep)["cot_reasoning"][-1]
    assert "locally it is still;" in data.annotate_episode(ep | {"final_state": None})["cot_reasoning"][-1]
    lasts = single["episode_starts"][1:] - 1          # the collected file's last frames (before: all of them still)
    assert sum("locally it is still" in str(r) for r in single["cot_reasoning"][lasts]) < len(lasts) / 2


# ---- tokenizers on the data ----------------------------------------------------------------------------------------
def all_texts(d):
    return [data.prompt_text(s) for s in d["instructions"]] + [s for p in data.part_texts(d) for s in np.unique(p)]


def test_text_tokenizer_is_exact_on_every_annotation(toks, single, long):
    tok, _ = toks
    for s in all_texts(single) + all_texts(long):       # long's words ("then") are unseen: character fallback
        assert tok.decode(tok.encode(s)) == s


def test_fast_round_trip_on_held_out_chunks(single):
    chunks = data.action_chunks(single["actions"], single["episode_starts"])
    train = single["episode"] < 6
    fast = data.FastTokenizer(scale=10).fit(chunks[train])
    held = fast.normalize(chunks[~train])
    err = np.stack([fast.decode(ids, 8, 4) - c for ids, c in zip(fast.encode_batch(held), held)])
    assert np.sqrt((err ** 2).mean(axis=(1, 2))).max() <= 0.5 / fast.scale   # rounding error, DCT is orthonormal
    assert (np.abs(err) > 1 / fast.scale).mean() <= 1e-3
    assert np.mean([len(i) for i in fast.encode_batch(held)]) < 8 * 4


# ---- sequences -----------------------------------------------------------------------------------------------------
def dataset(single, toks, mode, **kw):
    return data.SequenceDataset(single, *toks, mode=mode, **kw)


def row_text(tok, batch, r, mask=None):
    keep = batch["types"][r] != PAD if mask is None else batch[mask][r]
    return tok.decode(batch["tokens"][r][keep].tolist())


def parts(single, t):
    return [str(single[k][t]) for k in ("cot_subtask", "cot_bbox", "cot_reasoning")]


@pytest.mark.parametrize("mode", ["stage1", ("stage2", 1), ("stage2", 2), ("stage2", 3), "stage3", "nocot"])
def test_stage_sequences_have_the_documented_layout(mode, single, toks):
    tok, fast = toks
    t = 20
    b = dataset(single, toks, mode).batch([t])
    p = parts(single, t)
    k = {"stage1": 0, "stage3": 3, "nocot": 0}.get(mode, mode[1])
    think = "" if mode in ("stage1", "nocot") else "<|start_of_thinking|>" + "<|thinking|>" * k + "<|end_of_thinking|>"
    cot = " ".join(p) if mode == "stage1" else "".join(" " + x for x in p[k:]) if mode != "nocot" else ""
    img_next = "" if mode == "nocot" else "<img_next>" * 16
    fast_ids = tok.encode_actions(fast.encode(fast.normalize(data.action_chunks(
        single["actions"], single["episode_starts"])[t])))
    act_text = "".join(f"<act_{i - tok.action_offset}>" for i in fast_ids)
    actions = "" if mode == "stage3" else " Action:" + act_text + "<eos>"
    prompt = "<bos>" + data.prompt_text(single["instructions"][single["episode"][t]])
    assert row_text(tok, b, 0) == prompt + think + cot + img_next + actions
    # loss masks: exactly the explicit CoT text plus the end-of-CoT <img_next> target, and the FAST tokens + EOS
    assert row_text(tok, b, 0, "cot_mask") == (cot + "<img_next>" if cot else "")
    assert b["tokens"][0][b["act_mask"][0]].tolist() == ([] if mode == "stage3" else fast_ids + [tok.eos_id])
    assert (b["act_mask"] == (b["types"] == ACT)).all()
    assert ((b["types"] == THINK).sum().item()) == (0 if mode in ("stage1", "nocot") else k)


def test_stage2_k1_has_no_subtask_text_but_bbox_and_reasoning(single, toks):
    text = row_text(toks[0], dataset(single, toks, ("stage2", 1)).batch([5]), 0)
    assert "Subtask" not in text and "BBox: [" in text and "Reasoning: " in text


def test_stage2_k3_has_no_cot_text(single, toks):
    b = dataset(single, toks, ("stage2", 3)).batch([5, 30])
    text = row_text(toks[0], b, 0)
    assert not any(w in text for w in ("Subtask", "BBox", "Reasoning")) and not b["cot_mask"].any()


def test_roles_mark_each_cot_part_and_the_latent_that_replaced_it(single, toks):
    tok = toks[0]
    b = dataset(single, toks, ("stage2", 1)).batch([5])
    role, types = b["role"][0], b["types"][0]
    assert role[types == THINK].tolist() == [1]
    for r, start in ((2, " BBox"), (3, " Reasoning")):
        assert tok.decode(b["tokens"][0][role == r].tolist()).startswith(start)
    b3 = dataset(single, toks, "stage3").batch([5])
    assert b3["role"][0][b3["types"][0] == THINK].tolist() == [1, 2, 3]


def test_img_next_and_actions_flags(single, toks):
    b = dataset(single, toks, ("stage2", 3), img_next=False).batch([5])
    assert not (b["types"] == IMG_NEXT).any() and (b["types"] == ACT).any()
    b = dataset(single, toks, "nocot", img_next=True).batch([5])       # the "latent visual only" ablation
    assert (b["types"] == IMG_NEXT).sum() == 16 and not (b["types"] == THINK).any()
    b = dataset(single, toks, "stage3").batch([5])
    assert not (b["types"] == ACT).any() and (b["types"][0][-16:] == IMG_NEXT).all()
    with pytest.raises(ValueError, match="mode"):
        dataset(single, toks, ("stage2", 4))


def test_collate_aligns_the_cot_start_and_thinking_tokens_across_the_batch(single, toks):
    tok = toks[0]
    lengths = [len(data.prompt_ids(tok, s)) for s in single["instructions"]]
    short, longest = int(np.argmin(lengths)), int(np.argmax(lengths))
    assert lengths[short] < lengths[longest]
    idx = [single["episode_starts"][short], single["episode_starts"][longest]]
    b = dataset(single, toks, ("stage2", 2)).batch(idx)
    types, tokens = b["types"], b["tokens"]
    assert (types == THINK).sum(1).tolist() == [2, 2]
    assert ((types == THINK)[0] == (types == THINK)[1]).all()
    P = max(lengths)
    assert (tokens[:, P] == tok.start_think_id).all()                      # first token after " @ " in one column
    assert (types[:, P] == TEXT).all() and (types[:, P + 3] == TEXT).all()  # the markers are TEXT, not THINK
    assert (tokens[:, P + 3] == tok.end_think_id).all()
    gap = P - lengths[short]
    assert (types[0, :gap] == PAD).all() and (tokens[0, :gap] == tok.pad_id).all() and tokens[0, gap] == tok.bos_id
    right = types[:, P:] == PAD                                            # right padding only at the end
    assert all(np.all(np.diff(r.numpy().astype(int)) >= 0) for r in right)


def test_frames_state_and_action_chunks(single, toks):
    _, fast = toks
    starts = single["episode_starts"]
    last, t = starts[1] - 1, 3
    nxt = dataset(single, toks, "stage1").batch([t, last])
    end = dataset(single, toks, "stage1", future="chunk_end").batch([t, last])
    imgs = single["images"]
    assert (nxt["image"][0].numpy() == imgs[t]).all() and (nxt["image_next"][0].numpy() == imgs[t + 1]).all()
    assert (end["image_next"][0].numpy() == imgs[t + 8]).all()
    assert (nxt["image_next"][1].numpy() == imgs[last]).all() and (end["image_next"][1].numpy() == imgs[last]).all()
    assert np.allclose(nxt["state"][0].numpy(), data.normalize_state(single["states"][t]))
    assert nxt["state"].abs().max() <= 1 and nxt["actions"].shape == (2, 8, 4)
    chunk = fast.unnormalize(nxt["actions"][1].numpy())                   # the last step: padded past the end
    a = single["actions"][last]
    assert np.allclose(chunk[0], fast.unnormalize(fast.normalize(a)), atol=1e-5)
    assert np.allclose(chunk[1:, :3], 0, atol=1e-5) and np.allclose(chunk[1:, 3], chunk[0, 3])


# ---- the dataset file ----------------------------------------------------------------------------------------------
def test_dataset_file_loads_without_pickle(files):
    with np.load(files["single"], allow_pickle=False) as z:
        assert int(z["format_version"]) == data.FORMAT_VERSION


@pytest.mark.parametrize("damage", ["corrupt", "truncated", "wrong_version", "missing_key", "image_byte_flipped"])
def test_damaged_dataset_files_are_refused_with_what_to_do(damage, files, tmp_path):
    raw = open(files["single"], "rb").read()
    path = str(tmp_path / "bad.npz")
    if damage == "corrupt":
        open(path, "wb").write(bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8)))
    elif damage == "truncated":
        open(path, "wb").write(raw[:len(raw) // 2])
    else:
        with np.load(files["single"]) as z:
            arrays = dict(z)
        if damage == "wrong_version":
            arrays["format_version"] = np.array(data.FORMAT_VERSION + 1)
        elif damage == "missing_key":
            del arrays["cot_reasoning"]
        np.savez(path, **arrays)      # stored, not compressed: a flipped byte of an image is caught by the CRC alone
        if damage == "image_byte_flipped":
            with zipfile.ZipFile(path) as zf:
                info = zf.getinfo("images.npy")
            raw = bytearray(open(path, "rb").read())
            raw[info.header_offset + 30 + len(info.filename) + 1000] ^= 0xFF    # past the headers, in the pixels
            open(path, "wb").write(bytes(raw))
    with pytest.raises(ValueError, match="python data.py"):
        data.load_dataset(path)


def test_missing_dataset_file_says_how_to_make_it(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"python data.py --suite single --out \S+nope.npz"):
        data.load_dataset(str(tmp_path / "nope.npz"))
    with pytest.raises(FileNotFoundError, match=r"python data.py --suite long --dart-noise <the noise it had> --out"):
        data.load_dataset(str(tmp_path / "dart_long.npz"))
    with pytest.raises(FileNotFoundError, match=r"python eval.py --takeover \S+takeover_single.npz --ckpt"):
        data.load_dataset(str(tmp_path / "takeover_single.npz"))    # recovery data is not the expert's alone


def test_a_file_loaded_again_is_read_once_and_cannot_be_changed(sim_dataset, tmp_path):
    path = str(tmp_path / "single.npz")
    data.save_dataset(path, data.collect("single", 2, seed_start=0, verbose=False), "single")
    a, b = data.load_dataset(path), data.load_dataset(path)
    assert a is not b and a["images"] is b["images"]              # the same arrays, not a second read
    with pytest.raises(ValueError, match="read-only"):
        a["actions"][0] = 0.0
    data.save_dataset(path, data.collect("single", 1, seed_start=5, verbose=False), "single")   # rewritten
    c = data.load_dataset(path)
    assert list(c["seeds"]) == [5] and list(a["seeds"]) == [0, 1]


def test_single_and_long_files_merge_episode_by_episode(sim_dataset, tmp_path):
    long_path = str(tmp_path / "long.npz")
    data.save_dataset(long_path, data.collect("long", 2, seed_start=0, verbose=False), "long")
    a, b = data.load_dataset(sim_dataset), data.load_dataset(long_path)
    m = data.load_dataset(f"{sim_dataset},{long_path}")
    assert len(m["seeds"]) == len(a["seeds"]) + len(b["seeds"])
    assert len(m["images"]) == m["episode_starts"][-1] == len(a["images"]) + len(b["images"])
    first_long = m["episode_starts"][len(a["seeds"])]
    assert np.array_equal(m["images"][first_long], b["images"][0])
    # the files' images are read straight into one array, the rest merged: the same as merging each file's load
    alone = data.merge_datasets([a, b])
    assert alone.keys() == m.keys()
    assert all(np.array_equal(m[k], alone[k]) for k in m if m[k].dtype.kind != "f") and \
        all(np.array_equal(m[k], alone[k], equal_nan=True) for k in m if m[k].dtype.kind == "f")
    assert m["target_names"].shape[1] == 2 and m["target_names"][0, 1] == ""
    assert list(m["instructions"][-2:]) == list(b["instructions"])
    ds = data.SequenceDataset(m, *data.build_tokenizers(m), mode="stage1")
    assert len(ds) == len(m["images"])


# ---- grounding questions ---------------------------------------------------------------------------------------------
def test_grounding_questions_ask_about_every_kind_of_thing_with_its_true_box(single):
    tok, _ = data.build_tokenizers(single)
    qa = data.GroundingQuestions(tok, seed=0)
    b = qa.batch(24)
    asked = set()
    for i in range(24):
        question = tok.decode(b["instr"][i][b["instr"][i] > 0])
        assert any(question == "<bos>" + data.prompt_text(q.format(n)) for q in data.QUESTIONS
                   for n in data.THING_NAMES), question
        asked.add(question.split()[-2])                        # the shape or container kind
        answer = tok.decode(b["tokens"][i][b["cot_mask"][i]])  # the answer is all CoT: the BBox, then EOS
        words = re.fullmatch(r".*BBox: \[(<loc\d+>)(<loc\d+>)(<loc\d+>)(<loc\d+>)\]\.<eos>", answer).groups()
        assert np.allclose([loc_value(w) for w in words], np.clip(b["boxes"][i, 0].numpy(), 0, 1 - 1e-9),
                           atol=0.5 / N_LOC + 1e-6)
        assert b["boxes"][i, 1].abs().sum() == 0 and not b["act_mask"][i].any()
    assert {"cube", "cylinder"} & asked and {"bowl", "plate", "basket"} & asked   # objects and containers
    # the first 4 questions are about the scene of seed QA_SEED_START: the box is the asked thing's in that scene
    matched = 0
    for suite in ("single", "long"):
        env = sim.PickPlaceEnv(suite, holdout=sim.HOLDOUT)
        _, info = env.reset(seed=data.QA_SEED_START)
        for i in range(4):
            thing = tok.decode(b["instr"][i][b["instr"][i] > 0]).split(" the ")[1][:-3]   # "red cube"
            names = [n for n, p in info["task"].names.items() if p == thing]
            matched += bool(names) and np.allclose(env.bbox(names[0]), b["boxes"][i, 0].numpy(), atol=1e-6)
    assert matched == 4
    assert data.QA_SEED_START <= qa.next_seed - 1 < data.EVAL_SEED_START
    # each block of seeds is one user's: a run that has drawn all of its block stops instead of taking the next one's
    last = data.GroundingQuestions(tok, seed=0, skip=data.QA_BLOCK - 1)
    last.batch(1, per_scene=1)
    with pytest.raises(RuntimeError, match="all 50000 scenes of their blocks"):
        last.batch(1, per_scene=1)
    assert len(tok.encode("where is the red cube")) == 5                        # the question words are in the vocab


def test_stage3_shares_the_last_two_blocks_of_training_seeds_among_its_processes(single):
    """Stage III's fresh scenes: one process draws from blocks 8 and 9 (100,000 scenes, enough for 15,000 steps of 4),
    two processes one block each, and no process ever reaches the evaluation seeds; three processes are refused."""
    tok, _ = data.build_tokenizers(single)
    assert data.stage3_blocks(0, 1) == (data.QA_STAGE3_BLOCK, 2)
    assert [data.stage3_blocks(r, 2) for r in (0, 1)] == [(data.QA_STAGE3_BLOCK, 1), (data.QA_STAGE3_BLOCK + 1, 1)]
    for world in (1, 2):
        spans = []
        for r in range(world):
            block, blocks = data.stage3_blocks(r, world)
            g = data.GroundingQuestions(tok, block=block, blocks=blocks, seed=0, skip=blocks * data.QA_BLOCK - 1)
            g.batch(1, per_scene=1)                      # the last scene of its blocks is its own, below the evaluation's
            spans.append((g.first_seed, g.next_seed))
            assert g.next_seed <= data.EVAL_SEED_START
            with pytest.raises(RuntimeError, match=f"all {blocks * data.QA_BLOCK} scenes"):
                g.batch(1, per_scene=1)
        assert spans[0][0] == data.QA_SEED_START + data.QA_STAGE3_BLOCK * data.QA_BLOCK
        assert spans[-1][1] == data.EVAL_SEED_START and all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
    with pytest.raises(SystemExit, match="2 processes or fewer, not 3"):
        data.stage3_blocks(0, 3)


def test_grounding_task_samples_ground_the_instruction_itself_with_the_gripper_anywhere(single):
    """GroundingQuestions(task=True): the first sample of each fresh scene is its own task, the instruction, then the
    Subtask and BBox of its first target (nothing after them), with the grounding head's maps of that target and
    its container; the other samples of the scene stay questions, and the gripper is somewhere new in each scene."""
    tok, _ = data.build_tokenizers(single)
    b = data.GroundingQuestions(tok, seed=0, task=True).batch(8, per_scene=4)
    envs = [sim.PickPlaceEnv(s, holdout=sim.HOLDOUT) for s in ("single", "long")]
    for row, seed in ((0, data.QA_SEED_START), (4, data.QA_SEED_START + 1)):
        prompt = tok.decode(b["instr"][row][b["instr"][row] > 0])
        infos = [env.reset(seed=seed)[1] for env in envs]
        match = [(env, i["task"]) for env, i in zip(envs, infos)
                 if prompt == "<bos>" + data.prompt_text(i["instruction"])]
        assert len(match) == 1, prompt                                 # the scene's own instruction
        env, task = match[0]
        obj, cont = task.targets[0], task.container
        text = tok.decode(b["tokens"][row][b["cot_mask"][row]])
        m = re.fullmatch(r"Subtask: reach toward the (.+)\. BBox: \[(<loc\d+>)(<loc\d+>)(<loc\d+>)(<loc\d+>)\]\.", text)
        assert m and m.group(1) == task.names[obj], text                  # no Reasoning, no EOS: nothing to move
        assert np.allclose([loc_value(w) for w in m.groups()[1:]], np.clip(env.bbox(obj), 0, 1 - 1e-9),
                           atol=0.5 / N_LOC + 1e-6)
        assert np.allclose(b["boxes"][row].numpy(), [env.bbox(obj), env.bbox(cont)], atol=1e-6)
        roles = b["role"][row][b["cot_mask"][row]].tolist()
        assert roles == [1] * roles.index(2) + [2] * (len(roles) - roles.index(2)) and roles[0] == 1
        assert not b["act_mask"][row].any()
        for q in range(row + 1, row + 4):                                  # the rest of the scene: questions
            assert tok.decode(b["instr"][q][b["instr"][q] > 0]).split(" the ")[0] in ("<bos>where is", "<bos>find")
            assert b["image"][q].equal(b["image"][row])
    assert not np.allclose(b["state"][0, :2].numpy(), b["state"][4, :2].numpy())   # the gripper moved at random
    plain = data.GroundingQuestions(tok, seed=0).batch(8, per_scene=4)
    assert not (plain["role"] == 1).any()                                  # task=False: questions only


def test_grounding_batches_with_placed_scenes_name_the_second_target_once_the_first_is_in(single):
    """GroundingQuestions(task=True, placed=1): every scene of batch() is a `long` one whose first target already lies
    in the container, and its task sample names the second target; placed=0 leaves the batches as they were."""
    tok, _ = data.build_tokenizers(single)
    g = data.GroundingQuestions(tok, seed=0, task=True, placed=1.0)
    for _ in range(3):
        b = g.batch(4, per_scene=4)                                  # one scene: g.envs["long"] holds it now
        env = g.envs["long"]
        task = env.task
        assert env.in_container(task.targets[0]) and not env.in_container(task.targets[1])
        text = tok.decode(b["tokens"][0][b["cot_mask"][0]])
        assert text.startswith(f"Subtask: reach toward the {task.names[task.targets[1]]}."), text
        assert np.allclose(b["boxes"][0, 0].numpy(), env.bbox(task.targets[1]), atol=1e-6)
    plain, off = (data.GroundingQuestions(tok, seed=0, task=True, **kw).batch(8, per_scene=4)
                  for kw in ({}, {"placed": 0.0, "pairs": 0.0}))
    assert all(plain[k].equal(off[k]) for k in ("instr", "tokens", "image", "boxes"))


def test_minimal_pairs_differ_only_in_where_the_first_target_lies(single):
    """GroundingQuestions(task=True, pairs=1): each scene gives two task samples with the same instruction, hand and
    layout, the first with the first target where the layout put it and naming it, the second with it placed in the
    container and naming the second target; the images differ, and only around the first target's two places."""
    tok, _ = data.build_tokenizers(single)
    g = data.GroundingQuestions(tok, seed=0, task=True, pairs=1.0)
    b = g.batch(4, per_scene=4)
    env, task = g.envs["long"], g.envs["long"].task
    names = [tok.decode(b["tokens"][i][b["cot_mask"][i]]).split(".")[0] for i in (0, 1)]
    assert names == [f"Subtask: reach toward the {task.names[t]}" for t in task.targets], names
    assert b["instr"][0].equal(b["instr"][1]) and b["state"][0].equal(b["state"][1])
    assert env.in_container(task.targets[0]) and b["image"][1].equal(b["image"][2])   # the questions: placed scene
    moved = (b["image"][0] != b["image"][1]).any(-1).numpy()                          # (H, W) changed pixels
    first, now = np.array(task.layout[task.targets[0]][:2]), env.body_pos(task.targets[0])[:2]
    assert 0 < moved.sum() < 0.1 * moved.size
    rows, cols = np.nonzero(moved)
    uv = np.stack([cols, rows], 1) / moved.shape[0]                                   # image (x, y) in [0, 1]
    ends = [env.project(np.array([[*p, 0.0]]))[0] / env.image_size for p in (first, now)]
    assert all(min(np.linalg.norm(q - e) for e in ends) < 0.15 for q in uv)          # near where it was or is


def test_task_samples_put_the_stage3_tail_after_each_fresh_scenes_task(single):
    """GroundingQuestions.task_samples(n, stage3_tail): n fresh scenes, each its own task's prompt followed by exactly
    the latent block that SequenceDataset(mode="stage3") writes (no CoT, no action target), with the boxes of the
    first target and its container: what Stage III's --box-fresh trains the box readout on."""
    tok, fast = data.build_tokenizers(single)
    tail = data.stage3_tail(tok)
    s = data.SequenceDataset(single, tok, fast, mode="stage3")[3]
    assert {k: s[k] for k in tail} == tail
    for img_next in (True, False):     # a --no-img-next chain (the "latent text CoT" ablation) has no <img_next>
        s = data.SequenceDataset(single, tok, fast, mode="stage3", img_next=img_next, actions=False)[3]
        for t in (data.stage3_tail(tok, img_next=img_next), data.fresh_tail(tok, "stage3", img_next)):
            assert {k: s[k] for k in t} == t
    b = data.collate(data.GroundingQuestions(tok, seed=0, task=True).task_samples(3, tail), tok.pad_id)
    envs = {s: sim.PickPlaceEnv(s, holdout=sim.HOLDOUT) for s in ("single", "long")}
    for row in range(3):
        prompt = tok.decode(b["instr"][row][b["instr"][row] > 0])
        match = [(env, i) for env in envs.values() for i in [env.reset(seed=data.QA_SEED_START + row)[1]]
                 if prompt == "<bos>" + data.prompt_text(i["instruction"])]
        assert len(match) == 1, prompt
        env, info = match[0]
        task = info["task"]
        assert np.allclose(b["boxes"][row].numpy(), [env.bbox(task.targets[0]), env.bbox(task.container)], atol=1e-6)
        after = b["tokens"][row][b["types"][row] != PAD].tolist()[-len(tail["tokens"]):]
        assert after == tail["tokens"]
    assert not b["cot_mask"].any() and not b["act_mask"].any()
    assert not b["image"][0].equal(b["image"][1])                        # one scene per sample
    with pytest.raises(AssertionError, match="task=True"):
        data.GroundingQuestions(tok, seed=0).task_samples(2, tail)
    # placed=1: `long` scenes whose first target already rests in the container; the boxes are the second's
    g = data.GroundingQuestions(tok, seed=0, task=True)
    env = envs["long"]
    for row, s in enumerate(g.task_samples(2, tail, placed=1.0)):
        _, info = env.reset(seed=data.QA_SEED_START + row)
        task = info["task"]
        assert s["prefix"] == data.prompt_ids(tok, info["instruction"]) and len(task.targets) == 2
        assert np.allclose(s["boxes"], [env.bbox(task.targets[1]), env.bbox(task.container)], atol=1e-6)
    g = data.GroundingQuestions(tok, seed=0, task=True)
    first = g.scene(1, placed=True)[0]
    assert g.envs["long"].in_container(g.envs["long"].task.targets[0])  # where the expert would have put it
    text = tok.decode(first["tokens"])
    assert g.envs["long"].task.names[g.envs["long"].task.targets[1]] in text.split("BBox")[0], text


def test_first_frac_fills_its_share_of_each_batch_with_the_first_targets_frames(single, long):
    """Sampler(first_frac): the first rows of every batch are frames of two-target episodes that work on the first
    target (their Subtask names it, not the second); at 0 the batches are exactly those of before."""
    from stage1_explicit import Sampler
    merged = data.merge_datasets([single, long])
    tok, fast = data.build_tokenizers(merged)
    ds = data.SequenceDataset(merged, tok, fast, mode="stage1")
    names = {str(i): tuple(n) for i, n in zip(merged["instructions"], merged["target_names"])}
    plain, off = Sampler(ds, 16, seed=3), Sampler(ds, 16, seed=3, first_frac=0.0)
    on = Sampler(ds, 16, seed=3, first_frac=0.25)
    firsts = 0
    for _ in range(5):
        a, b, c = plain(), off(), on()
        assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)
        for r in range(16):
            first, second = names[tok.decode(c["instr"][r][c["instr"][r] > 0].tolist())[5:-3]]   # minus <bos>, " @ "
            subtask = row_text(tok, c, r, "cot_mask").split("BBox")[0]
            works_on_first = bool(second) and first in subtask and second not in subtask
            assert works_on_first or r >= 4, subtask
            firsts += works_on_first
    assert firsts < 5 * 16, "the other rows are drawn from all frames"
    with pytest.raises(ValueError, match="two-target"):
        Sampler(data.SequenceDataset(single, tok, fast, mode="stage1"), 16, 0, first_frac=0.25)


def test_cot_drop_leaves_the_cot_text_out_of_its_share_of_the_samples_and_nothing_else(single):
    """Sampler(cot_drop): a dropped sample is its full sample minus the CoT text (no CoT targets, no CoT roles), with
    the same prompt, img_next and action tokens; the others are untouched; about cot_drop of the samples drop it; at 0
    the batches are exactly those of before; a share outside [0, 1) is refused."""
    from stage1_explicit import Sampler
    tok, fast = data.build_tokenizers(single)
    ds = data.SequenceDataset(single, tok, fast, mode="stage1")
    plain, off, on = Sampler(ds, 16, seed=5), Sampler(ds, 16, seed=5, cot_drop=0.0), Sampler(ds, 16, seed=5, cot_drop=0.5)
    idx, drop = on.draw()
    assert np.array_equal(idx, plain.indices()) and drop.dtype == bool
    a, b = off(), Sampler(ds, 16, seed=5)()
    assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)
    for i, d in zip(idx, drop):
        full, got = ds[int(i)], ds.__getitem__(int(i), drop_cot=bool(d))
        assert got["prefix"] == full["prefix"]
        if not d:
            assert got["tokens"] == full["tokens"] and got["cot_mask"] == full["cot_mask"]
            continue
        assert not any(got["cot_mask"]) and not any(got["role"])
        cot = np.asarray(full["role"]) > 0          # the CoT parts' tokens (their end-of-CoT target is not text)
        assert got["tokens"] == [t for t, c in zip(full["tokens"], cot) if not c]
        assert got["act_mask"] == [m for m, c in zip(full["act_mask"], cot) if not c] and any(got["act_mask"])
    shares = [on.draw()[1].mean() for _ in range(50)]
    assert 0.4 < np.mean(shares) < 0.6
    batch = on()
    assert batch["tokens"].shape[0] == 16
    with pytest.raises(ValueError, match="share"):
        Sampler(ds, 16, 0, cot_drop=1.0)


def test_random_shift_moves_each_image_by_at_most_k_pixels_and_keeps_its_content():
    """Every shifted image is the k-pixel edge-padded original cropped back at some offset in [-k, k]; the offsets
    differ across the batch; k = 0 returns the images untouched."""
    g = torch.Generator().manual_seed(0)
    image = torch.randint(0, 256, (8, 64, 64, 3), dtype=torch.uint8, generator=g)
    assert data.random_shift(image, 0) is image
    out = data.random_shift(image, 3, generator=g)
    assert out.shape == image.shape and out.dtype == torch.uint8
    padded = np.pad(image.numpy(), ((0, 0), (3, 3), (3, 3), (0, 0)), mode="edge")
    offsets = []
    for b in range(8):
        found = [(i, j) for i in range(7) for j in range(7)
                 if np.array_equal(out[b].numpy(), padded[b, i:i + 64, j:j + 64])]
        assert found, f"image {b} is not a crop of its padded original"
        offsets.append(found[0])
    assert len(set(offsets)) > 1 and any(o != (3, 3) for o in offsets)


def test_random_shift_moves_the_box_labels_with_their_image():
    """A box that framed a white square before the shift frames it after (stage3_flow.py --shift: L_box's labels)."""
    g = torch.Generator().manual_seed(1)
    image = torch.zeros(6, 64, 64, 3, dtype=torch.uint8)
    image[:, 20:28, 30:38] = 255
    boxes = torch.tensor([30, 20, 38, 28], dtype=torch.float32).div(64).expand(6, 2, 4).clone()
    out, moved = data.random_shift(image, 3, generator=g, boxes=boxes)
    for b in range(6):
        rows, cols = np.nonzero(out[b, :, :, 0].numpy() == 255)
        seen = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]) / 64
        assert np.allclose(moved[b, 0].numpy(), seen) and np.allclose(moved[b, 1].numpy(), seen), (b, seen)
    assert not torch.equal(moved, boxes)
    assert data.random_shift(image, 0, boxes=boxes)[1] is boxes


def test_place_boxes_of_a_dataset_say_where_each_target_is_released(single, long):
    """data.place_bboxes: per step, where the current target goes. At the release it lies there (its box within
    1-2 px); in `long` the two targets' places differ, and the container's own box is farther off."""
    merged = data.merge_datasets([single, long])
    place = data.place_bboxes(merged)
    centre = lambda b: (b[:, :2] + b[:, 2:]) / 2
    release = merged["phases"] == "open"
    k = merged["segment_target"][release]
    held = merged["object_bboxes"][release][np.arange(len(k)), k]
    err = np.linalg.norm(centre(place[release]) - centre(held), axis=1)
    assert err.max() < 0.04 and err.mean() < 0.02
    second = k == 1
    assert second.any()
    off = np.linalg.norm(centre(merged["container_bbox"][release]) - centre(held), axis=1)
    assert off[second].mean() > 2 * err[second].mean()
    tok, fast = data.build_tokenizers(merged)
    ds = data.SequenceDataset(merged, tok, fast, mode="stage3", place_box=True)
    plain = data.SequenceDataset(merged, tok, fast, mode="stage3")
    i = int(np.flatnonzero(release & (merged["segment_target"] == 1))[0])
    j = int(np.flatnonzero(ds.index == i)[0])
    assert np.allclose(ds[j]["boxes"][1], place[i]) and np.allclose(ds[j]["boxes"][0], plain[j]["boxes"][0])
    g = data.GroundingQuestions(tok, seed=0, task=True, place_box=True)
    s = g.task_samples(1, data.stage3_tail(tok), placed=1.0)[0]
    assert np.allclose(s["boxes"][1], g.envs["long"].place_bbox(1), atol=1e-6)


def test_place_boxes_of_single_follow_the_single_spot(tmp_path, monkeypatch):
    """With sim.SINGLE_AT_FIRST the `single` expert sets its target down at long's first spot, and place_bboxes says
    so: at the release the target lies in its place box, which is not the container centre's box. A `single`-only
    file (one target column, no padding) counts as `single` too."""
    monkeypatch.setattr(sim, "SINGLE_AT_FIRST", True)
    path = str(tmp_path / "single_spot.npz")
    data.save_dataset(path, data.collect("single", 2, verbose=False), "single")
    d = data.load_dataset(path)
    centre = lambda b: (b[:, :2] + b[:, 2:]) / 2
    release = d["phases"] == "open"
    held = centre(d["object_bboxes"][release][:, 0])
    spot = np.linalg.norm(centre(data.place_bboxes(d)[release]) - held, axis=1)
    monkeypatch.setattr(sim, "SINGLE_AT_FIRST", False)       # the centre's box: 3.2 cm off in the world, 2-3 px
    off = np.linalg.norm(centre(data.place_bboxes(d)[release]) - held, axis=1)
    assert spot.mean() < 0.02 and off.mean() > 0.03, (spot.mean(), off.mean())
    assert (spot < off).all(), "on every release frame the spot's box is the nearer one"


def test_place_points_are_the_target_and_where_the_expert_sets_it_down(single, long):
    """data.place_points (the world readout's label, stage3_flow.py --world-head): per step, the current target's
    centre and where it goes, in the table's frame, normalised as the state. At the release the target lies at its
    place point (within the expert's jitter and the slack of the fingers); the first column is the target's own
    position; fresh task scenes carry the same label, live from the sim (eval.oracle_world gives it too)."""
    import eval as E
    merged = data.merge_datasets([single, long])
    w = data.place_points(merged)
    span = np.array(data.STATE_STATS["high"][:3]) - np.array(data.STATE_STATS["low"][:3])
    metres = lambda x: x * span + data.STATE_STATS["low"][:3]
    k = merged["segment_target"]
    assert np.allclose(metres(w[:, 0]), merged["object_pos"][np.arange(len(k)), k], atol=1e-5)
    release = merged["phases"] == "open"
    err = np.linalg.norm(metres(w[release, 1])[:, :2] - metres(w[release, 0])[:, :2], axis=1)
    assert err.max() < 0.012 and err.mean() < 0.008, (err.max(), err.mean())
    second = release & (k == 1)
    assert second.any()
    cont = merged["container_pos"][second, :2]          # the second's place is not the container's centre
    assert np.linalg.norm(metres(w[second, 1])[:, :2] - cont, axis=1).min() > 0.025
    tok, fast = data.build_tokenizers(merged)
    ds = data.SequenceDataset(merged, tok, fast, mode="stage3")
    assert np.allclose(ds[5]["world"], w[ds.index[5]])
    g = data.GroundingQuestions(tok, seed=0, task=True, place_box=True)
    s = g.task_samples(1, data.stage3_tail(tok), placed=1.0)[0]
    env = g.envs["long"]
    assert np.allclose(s["world"], E.oracle_world(env), atol=1e-6)
    assert np.allclose(metres(s["world"][1]), env.place_point(1), atol=1e-6)
    question = g.scene(2)[1]                            # a question has no world label: zeros
    assert data.collate([s, question], tok.pad_id)["world"][1].abs().sum() == 0


def test_steer_chunks_relabel_the_carry_for_a_moved_goal(long):
    """data.steer_frames marks the chunks that lie wholly in one target's carry, lowering and release; steer_chunks
    gives them back unchanged for a goal not moved, and for a goal moved by delta, a hand driven by the relabelled
    chunk ends delta further on, where a hand driven by the expert's clipped proportional rule reaches its goal."""
    steer = data.steer_frames(long)
    assert 0.1 < steer.mean() < 0.5
    for t in np.flatnonzero(steer)[:50]:
        assert set(long["phases"][t:t + data.HORIZON]) <= set(data.STEER_PHASES)
        assert len(set(long["expert_target"][t:t + data.HORIZON])) == 1
    assert not steer[long["phases"] == "reach"].any()
    # a noiseless expert 1.5 cm from its goal over 8 steps: it gets there; told the goal is 2 cm further, it goes on
    D, goal = sim.MAX_DELTA, np.array([[0.015, -0.01]])
    hand, chunk = np.zeros(2), np.zeros((1, data.HORIZON, 4), np.float32)
    for t in range(data.HORIZON):
        chunk[0, t, :2] = np.clip((goal[0] - hand) / D, -1, 1)
        hand = hand + D * chunk[0, t, :2]
    assert np.allclose(data.steer_chunks(chunk, goal, np.zeros((1, 2))), chunk)
    delta = np.array([[0.02, 0.03]])
    moved = data.steer_chunks(chunk, goal, delta)
    assert np.allclose(D * moved[0, :, :2].sum(0), goal[0] + delta[0], atol=1e-3)
    assert np.array_equal(moved[..., 2:], chunk[..., 2:])          # height and gripper as they were
    noisy = chunk + 0.05                                            # the expert's noise: kept step by step
    assert np.allclose(data.steer_chunks(noisy, goal, np.zeros((1, 2))), noisy, atol=1e-6)


def test_release_memory_counts_each_object_held_and_let_go_from_the_robots_own_signals(single, long):
    """ReleaseMemory counts a release once the fingers, closed on something, are open again: in the demonstrations
    it turns to 1 where `long` turns to its second target (within the release) and ends at one count per target;
    fingers closed on nothing, or a grasp held to the end, count nothing."""
    for d, n_targets in ((single, 1), (long, 2)):
        m = data.release_counts(d)
        for e, s in episodes(d):
            mem, seg, k = m[s], d["segment"][s], d["segment_target"][s]
            assert mem[0] == 0 and mem[-1] == n_targets and np.all(np.diff(mem) >= 0)
            assert np.all(mem[seg == "grasp"] == k[seg == "grasp"])      # while grasping target k: k let go so far
            off = np.flatnonzero(np.minimum(mem, n_targets - 1) != k)   # only late in a release may they differ
            assert np.all(seg[off] == "release")
    m = data.release_counts(long)
    moved = data.current_after_release(long, m)        # the labels of a --memory readout move on with the count
    diff = moved["segment_target"] != long["segment_target"]
    assert diff.any() and np.all(long["segment"][diff] == "release") and np.all(moved["segment_target"][diff] == 1)
    assert np.allclose(moved["bbox"][diff], long["object_bboxes"][diff, 1], atol=1e-4)
    assert np.array_equal(moved["bbox"][~diff], long["bbox"][~diff])
    shut = np.r_[np.ones(3), 0.67, 0.33, np.zeros(5), 0.5, np.ones(3)]  # closed on nothing: the fingers meet
    close = np.r_[np.zeros(3, bool), np.ones(7, bool), np.zeros(4, bool)]
    assert np.all(data.releases(shut, close) == 0)
    held = np.r_[np.ones(3), np.full(7, 0.66), 0.67, 0.69, np.ones(2)]  # on an object, let go at step 10
    assert data.releases(held, close).tolist() == [0] * 12 + [1, 1]      # counted once the fingers are open again
    assert np.all(data.releases(held[:10], close[:10]) == 0)             # still holding at the end
    slipped = np.r_[np.ones(3), np.full(4, 0.66), np.zeros(3), 0.5, np.ones(3)]   # held, then it slipped out
    assert np.all(data.releases(slipped, close) == 0), "what slipped out of shut fingers was not let go"


def test_memory_prompt_says_how_many_things_the_hand_has_let_go(long, toks):
    """With memory_prompt the prompt of each frame is the instruction with " #k" before " @ " once ReleaseMemory
    counts k > 0 (the demonstrations of `long` after the first release, and the fresh scenes whose first target is
    placed); without it, and in the questions, the prompt is the instruction alone."""
    tok, fast = toks
    instr = "put the red cube and then the blue cylinder in the white bowl"
    assert data.prompt_text(instr) == data.prompt_text(instr, 0) == instr + " @ "
    assert data.prompt_text(instr, 1) == instr + " #1 @ "
    plain = data.SequenceDataset(long, tok, fast, mode="stage3")
    marked = data.SequenceDataset(long, tok, fast, mode="stage3", memory_prompt=True)
    mem = data.release_counts(long)
    assert set(mem) == {0, 1, 2}
    for i in range(len(marked)):
        t = marked.index[i]
        want = data.prompt_ids(tok, long["instructions"][long["episode"][t]], int(mem[t]))
        assert marked[i]["prefix"] == want and marked[i]["memory"] == mem[t]
        assert plain[i]["prefix"] == data.prompt_ids(tok, long["instructions"][long["episode"][t]])
    g = data.GroundingQuestions(tok, seed=0, task=True, placed=1.0, memory_prompt=True)
    b = g.batch(4, per_scene=4)
    texts = [tok.decode(row[row > 0].tolist()) for row in b["instr"]]
    assert texts[0].endswith(" #1 @ ") and b["memory"][0] == 1             # the task sample, first target placed
    assert not any("#" in t for t in texts[1:]) and (b["memory"][1:] == 0).all()   # the questions


def test_fresh_tail_is_what_each_stage3_sequence_has_after_its_prompt(single):
    """data.fresh_tail(tok, mode, img_next): a fresh scene's sample ends exactly as a demonstration's Stage III sample
    of that mode (no action tokens): the latent block for "stage3", the img_next block for the latent-visual "nocot"
    variant, nothing for the no-CoT one. The explicit "stage1" sequences have a CoT text, which no fresh scene has."""
    tok, fast = data.build_tokenizers(single)
    for mode, img_next in (("stage3", True), ("nocot", True), ("nocot", False)):
        tail = data.fresh_tail(tok, mode, img_next)
        s = data.SequenceDataset(single, tok, fast, mode=mode, img_next=img_next, actions=False)[5]
        assert {k: s[k] for k in tail} == tail, (mode, img_next)
    assert len(data.fresh_tail(tok, "nocot", True)["tokens"]) == data.N_IMG_NEXT
    with pytest.raises(ValueError, match="no CoT text"):
        data.fresh_tail(tok, "stage1")
