"""The measuring instruments of eval.py and diagnostics.py: perturbations, intervals, funnels, effective rank, PNG
output, image and action reliance, BBox parsing."""
import json
import re
import struct
import zlib

import numpy as np
import pytest

import diagnostics as dg
import eval as ev
from stage1_explicit import NO_COT_TEXT


def test_gaussian_kernel_is_normalised_with_the_stated_sigma():
    k = ev.gaussian_kernel(15, 5.0)
    assert np.isclose(k.sum(), 1.0) and np.argmax(k) == 7
    assert np.isclose(k[7] / k[12], np.exp(25 / 50))          # exp(-x^2 / (2 sigma^2)) at x = 5
    wide, xw = ev.gaussian_kernel(41, 3.0), np.arange(41) - 20
    assert np.isclose((wide * xw ** 2).sum(), 9.0, rtol=1e-3)   # variance sigma^2 when untruncated


def test_blur_spreads_an_impulse_into_the_kernel_and_keeps_flat_images():
    img = np.zeros((21, 21, 3), np.uint8)
    img[10, 10] = 255
    out = ev.gaussian_blur(img, 5, 1.0).astype(float)
    k = ev.gaussian_kernel(5, 1.0)
    assert np.allclose(out[8:13, 8:13, 0], np.round(255 * np.outer(k, k)), atol=1)
    assert out[:8].sum() == 0                                  # nothing beyond the kernel's radius
    flat = np.full((16, 16, 3), 77, np.uint8)
    assert np.array_equal(ev.gaussian_blur(flat, 9, 3.0), flat)


def test_noise_has_the_stated_std_and_stays_in_range():
    img = np.full((64, 64, 3), 128, np.uint8)
    out = ev.gaussian_noise(img, 30.0, np.random.default_rng(0)).astype(float)
    assert abs(out.std() - 30.0) < 1.5 and abs(out.mean() - 128) < 1.5
    assert ev.gaussian_noise(np.zeros((8, 8, 3), np.uint8), 50.0, np.random.default_rng(0)).min() == 0


def test_paper_kernels_scale_to_our_image_size():
    assert ev.scaled_blur(15, 5.0, 224) == (15, 5.0)                 # unchanged at the paper's size
    k, s = ev.scaled_blur(15, 5.0, 64)
    assert k % 2 == 1 and k == 5 and np.isclose(s, 5.0 * 64 / 224)
    assert ev.scaled_blur(9, 3.0, 64)[0] == 3
    names = list(ev.perturbations(64))
    assert names[0] == "clean" and len(names) == 5


def test_effective_rank_of_known_matrices():
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(50, 50)))
    for r in (1, 3, 10):
        M = Q[:, :r] @ np.eye(r) @ Q[:r]                       # r equal singular values
        assert np.isclose(dg.effective_rank(M), r, atol=1e-6)
    M = Q[:, :2] @ np.diag([1.0, 1e-9]) @ Q[:2]              # one dominant direction
    assert dg.effective_rank(M) < 1.01


def test_wilson_interval_contains_the_rate_and_shrinks_with_n():
    lo, hi = ev.wilson(45, 50)
    assert lo < 0.9 < hi and 0 <= lo and hi <= 1
    lo2, hi2 = ev.wilson(450, 500)
    assert hi2 - lo2 < hi - lo
    assert ev.wilson(0, 10)[0] == 0.0 and ev.wilson(10, 10)[1] == 1.0


def test_png_writer_round_trips(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (7, 5, 3)).astype(np.uint8)
    path = tmp_path / "x.png"
    dg.write_png(str(path), img)
    raw = path.read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", raw[16:24])
    assert (w, h) == (5, 7)
    idat = raw[raw.index(b"IDAT") + 4:raw.index(b"IEND") - 8]
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(7, 1 + 5 * 3)
    assert np.array_equal(rows[:, 1:].reshape(7, 5, 3), img)


# ---- the shortcut check -------------------------------------------------------------------------------------------
def _tiny_vlm(sim_dataset):
    import torch
    import data
    from model import LaRAVLA, ModelConfig
    tok, fast = data.build_tokenizers(sim_dataset)
    torch.manual_seed(0)
    model = LaRAVLA(ModelConfig(vocab_size=tok.vocab_size, d_model=32, n_layer=2, n_head=2))
    return model, tok, fast, {"img_next": True, "horizon": 8}


def test_image_reliance_is_equal_for_a_blind_model_and_differs_for_one_that_looks(sim_dataset):
    import torch
    model, tok, fast, dcfg = _tiny_vlm(sim_dataset)
    with torch.no_grad():            # large random weights: every output depends strongly on every input
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.3)
    looks = ev.image_reliance((model, tok, fast, dcfg), sim_dataset, n=32)
    assert set(looks) == {"L_cot", "L_subtask", "L_bbox", "L_reasoning", "L_act_dis", NO_COT_TEXT}
    assert looks[NO_COT_TEXT]["own"] != looks["L_act_dis"]["own"]      # other sequences: the CoT text left out
    assert all(abs(v["own"] - v["shuffled"]) > 1e-4 for v in looks.values())
    with torch.no_grad():            # a blind encoder: every image gives the same visual tokens
        model.vision.proj[0].weight.zero_()
        model.vision.proj[0].bias.zero_()
    blind = ev.image_reliance((model, tok, fast, dcfg), sim_dataset, n=32)
    assert all(abs(v["own"] - v["shuffled"]) < 1e-6 for v in blind.values())


def test_image_reliance_over_draws_is_the_mean_of_single_draws_with_the_rises_standard_error(sim_dataset):
    """draws=k averages the single-draw values of seeds 0 .. k-1 and gives each rise's standard error over them."""
    model, tok, fast, dcfg = _tiny_vlm(sim_dataset)
    one = [ev.image_reliance((model, tok, fast, dcfg), sim_dataset, n=8, seed=s) for s in range(3)]
    three = ev.image_reliance((model, tok, fast, dcfg), sim_dataset, n=8, draws=3)
    assert set(three) == set(one[0]) and all("rise_se" not in v for v in one[0].values())
    for k, v in three.items():
        rises = [o[k]["shuffled"] - o[k]["own"] for o in one]
        assert v["own"] == pytest.approx(np.mean([o[k]["own"] for o in one]), abs=1e-6)
        assert v["shuffled"] == pytest.approx(np.mean([o[k]["shuffled"] for o in one]), abs=1e-6)
        assert v["rise_se"] == pytest.approx(np.std(rises, ddof=1) / np.sqrt(3), abs=1e-6)


def test_action_reliance_tells_which_inputs_the_dit_uses(sim_dataset):
    import torch
    from model import ActionExpert, DiTConfig
    model, tok, fast, dcfg = _tiny_vlm(sim_dataset)
    dit = ActionExpert(DiTConfig(d_cond=32, d_model=32, n_layer=2, n_head=2, state_cols=(0, 1, 2, 3)))
    with torch.no_grad():            # large random weights: the loss depends on every input
        for p in [*model.parameters(), *dit.parameters()]:
            if p.dim() > 1:
                p.normal_(0, 0.3)
    uses = dg.action_reliance((model, dit, tok, fast, dcfg, "stage3"), sim_dataset, n=32)
    assert abs(uses["shuffled images"] - uses["own"]) > 1e-4 and abs(uses["shuffled DiT state"] - uses["own"]) > 1e-4
    with torch.no_grad():            # a blind encoder and a DiT that ignores its state
        model.vision.proj[0].weight.zero_()
        model.vision.proj[0].bias.zero_()
        dit.state_in.weight.zero_()
    ignores = dg.action_reliance((model, dit, tok, fast, dcfg, "stage3"), sim_dataset, n=32)
    assert abs(ignores["shuffled images"] - ignores["own"]) < 1e-6
    assert abs(ignores["shuffled DiT state"] - ignores["own"]) < 1e-6


def test_shuffled_images_go_to_other_samples():
    import torch
    b = {"image": torch.arange(6)[:, None], "image_next": torch.arange(6)[:, None] + 10, "state": torch.zeros(6)}
    from stage1_explicit import shuffle_images
    s = shuffle_images(b, seed=3)
    assert sorted(s["image"].flatten().tolist()) == list(range(6)) and (s["image"] != b["image"]).all()
    assert torch.equal(s["image_next"] - 10, s["image"]) and s["state"] is b["state"]


def test_bbox_parsing_and_iou():
    assert np.allclose(dg.parse_bbox("Subtask: x. BBox: [<loc0><loc16><loc31><loc63>]. Reasoning: y."),
                       [0.5 / 64, 16.5 / 64, 31.5 / 64, 63.5 / 64])
    assert dg.parse_bbox("BBox: [<loc0><loc16><loc31>].") is None
    assert dg.iou([0, 0, 0.5, 0.5], [0, 0, 0.5, 0.5]) == 1.0 and dg.iou([0, 0, 0.1, 0.1], [0.2, 0.2, 0.3, 0.3]) == 0
    assert np.isclose(dg.iou([0, 0, 0.2, 0.1], [0.1, 0, 0.3, 0.1]), 1 / 3)


class _ExpertPolicy:
    """The scripted expert behind the Policy interface: it must pass every mark of the funnel."""
    def __init__(self, env):
        self.env = env

    def reset(self, instruction):
        import sim
        self.expert = sim.ScriptedExpert(self.env, seed=0)

    def act(self, obs):
        return self.expert.act(obs)


class _CloseAtOnce:
    """Closes its fingers where it starts, above everything, and stays there."""
    def reset(self, instruction):
        pass

    def act(self, obs):
        return np.array([0, 0, 0, 1.0], np.float32)


def test_funnel_marks_where_an_episode_fails():
    import sim
    env = sim.PickPlaceEnv("single")
    ok, _, _, _, marks = ev.rollout(_ExpertPolicy(env), env, ev.data.EVAL_SEED_START)
    assert ok and marks == {"reached": True, "closed on it": True, "lifted": True, "success": True}
    ok, _, _, _, marks = ev.rollout(_CloseAtOnce(), env, ev.data.EVAL_SEED_START)
    assert not ok and marks == {"reached": False, "closed on it": False, "lifted": False, "success": False}
    ok, _, _, _, marks = ev.rollout(_CloseFirstThenExpert(env), env, ev.data.EVAL_SEED_START)
    assert ok and marks == {"reached": True, "closed on it": False, "lifted": True, "success": True}
    env.close()


def test_failed_episodes_are_listed_and_their_strip_replays_the_same_tasks(tmp_path):
    res = ev.success_rate(_CloseAtOnce(), "single", episodes=2, max_steps=8)
    assert res["failed"] == [ev.data.EVAL_SEED_START, ev.data.EVAL_SEED_START + 1]
    caps = ev.rollout_strip(_CloseAtOnce(), str(tmp_path / "f.png"), res["failed"], ["single"] * 2, max_steps=8)
    import sim
    env = sim.PickPlaceEnv("single", holdout=ev.HOLDOUT)       # the tasks success_rate gave those seeds
    for seed, cap in zip(res["failed"], caps):
        assert f'"{env.reset(seed=seed)[1]["instruction"]}" -> failure' in cap
    w, h = struct.unpack(">II", (tmp_path / "f.png").read_bytes()[16:24])
    assert h == 2 * (64 * 2 + 2)                                  # a row per failed episode
    env.close()


class _CloseFirstThenExpert(_ExpertPolicy):
    """Closes the fingers once where it starts (a grasp aimed at nothing), then does what the expert does."""
    def reset(self, instruction):
        super().reset(instruction)
        self.t = 0

    def act(self, obs):
        self.t += 1
        return np.array([0, 0, 0, 1.0], np.float32) if self.t == 1 else self.expert.act(obs)


class _FirstOnly(_ExpertPolicy):
    """The expert until the first target lies released in the container; then it stays where it is, open."""
    def act(self, obs):
        first = self.env.task.targets[0]
        if self.env.in_container(first) and not self.env.held(first) and self.expert.phase == "retreat":
            return np.array([0, 0, 0, -1.0], np.float32)
        return self.expert.act(obs)


def test_long_funnel_marks_the_second_target_apart():
    import sim
    env = sim.PickPlaceEnv("long")
    ok, _, _, _, marks = ev.rollout(_ExpertPolicy(env), env, ev.data.EVAL_SEED_START)
    assert ok and tuple(marks) == ev.LONG_MARKS + ev.LONG_CAUSES
    assert all(marks[m] for m in ev.LONG_MARKS) and not any(marks[c] for c in ev.LONG_CAUSES), marks
    ok, _, _, _, marks = ev.rollout(_FirstOnly(env), env, ev.data.EVAL_SEED_START)
    assert not ok and marks == {"reached": True, "closed on it": True, "lifted": True, "placed": True,
                                "reached 2nd": False, "lifted 2nd": False, "success": False,
                                **dict.fromkeys(ev.LONG_CAUSES, False), "idle hand": True}   # it stays where it is
    ok, _, _, _, marks = ev.rollout(_ShutAndStill(), env, ev.data.EVAL_SEED_START)
    assert not ok and marks["idle hand"] and marks["idle hand, fingers shut"], marks    # closed on nothing, still
    # the second-named object first: reached and lifted, but before the first was placed, so no mark of the second's
    ok, _, _, _, marks = ev.rollout(_SecondFirst(env), env, ev.data.EVAL_SEED_START)
    assert not ok and marks["2nd first"] and marks["placed"], marks
    assert not marks["reached 2nd"] and not marks["lifted 2nd"], marks
    env.close()


class _ShutAndStill:
    """Closes the fingers on nothing and never moves: an idle hand with its fingers shut."""
    def reset(self, instruction):
        pass

    def act(self, obs):
        return np.array([0, 0, 0, 1.0], np.float32)


class _SecondFirst(_ExpertPolicy):
    """The expert with the two targets in the wrong order: the second-named object first."""
    def act(self, obs):
        task = self.env.task
        named, task.targets = task.targets, task.targets[::-1]
        try:
            return self.expert.act(obs)
        finally:
            task.targets = named


class _FlingsFirst(_ExpertPolicy):
    """The expert, until its first target has been between both fingers for a step; then that target is thrown off
    the table."""
    def act(self, obs):
        import sim
        first = self.env.task.targets[0]
        if self.env.grasped(first):
            self.env.place(first, np.array([sim.TABLE_XY[0] + 0.1, 0, 0.03]))
        return self.expert.act(obs)


class _Circles:
    """Moves the open hand round a circle 4 cm across, all episode long."""
    def reset(self, instruction):
        self.t = 0

    def act(self, obs):
        self.t += 1
        return np.array([np.cos(self.t / 3), np.sin(self.t / 3), 0, -1.0], np.float32) * 0.3


class _Teleports:
    """Puts the targets where `where` says at its first step (index -> xyz given the container's position), then holds
    still, open."""
    def __init__(self, env, where):
        self.env, self.where = env, where

    def reset(self, instruction):
        self.t = 0

    def act(self, obs):
        if self.t == 0:
            cont = self.env.body_pos(self.env.task.container)
            for i, xyz in self.where.items():
                self.env.place(self.env.task.targets[i], xyz(cont))
        self.t += 1
        return np.array([0, 0, 0, -1.0], np.float32)


def test_long_failure_causes_are_told_apart():
    """Each cause of a failed `long` episode is marked when it happens and only then."""
    import sim
    env = sim.PickPlaceEnv("long")
    seed = ev.data.EVAL_SEED_START
    ok, _, _, _, marks = ev.rollout(_SecondFirst(env), env, seed)
    assert not ok, "both in the container, but not in the order the instruction names them"
    assert marks["2nd first"] and not marks["stacked"] and not marks["off table"], marks
    low, high = 0.032, 0.09          # heights of a target's centre above the container: on its base, above another
    on_top = {0: lambda c: c + [0, 0, low], 1: lambda c: c + [0, 0, high]}
    _, _, _, _, marks = ev.rollout(_Teleports(env, on_top), env, seed)
    assert marks["stacked"] and not marks["off table"] and not marks["success"], marks   # (it also rose before the 1st)
    side_by_side = {0: lambda c: c + [0, -0.032, low], 1: lambda c: c + [0, 0.032, low]}
    ok, _, _, _, marks = ev.rollout(_Teleports(env, side_by_side), env, seed)
    assert ok and not any(marks[c] for c in ev.LONG_CAUSES), marks
    other = {0: lambda c: env.body_pos(env.task.distractors[-1]) + [0, 0, 0.06]}    # dropped into the other container
    env.reset(seed=seed)
    assert env.task.kind(env.task.distractors[-1]) in sim.KINDS        # the last distractor: the other container
    _, _, _, _, marks = ev.rollout(_Teleports(env, other), env, seed)
    assert marks["other container"] and not marks["stacked"] and not marks["off table"], marks
    assert not marks["success"] and not marks["placed"], marks
    off_table = {1: lambda c: np.array([sim.TABLE_XY[0] + 0.1, 0, 0.03])}
    _, _, _, _, marks = ev.rollout(_Teleports(env, off_table), env, seed)
    assert marks["off table"] and not marks["off table, once held"], marks      # never in the fingers: pushed
    assert not marks["stacked"] and not marks["2nd first"], marks
    _, _, _, _, marks = ev.rollout(_FlingsFirst(env), env, seed)
    assert marks["off table"] and marks["off table, once held"] and not marks["success"], marks
    assert marks["idle hand"], marks       # then the expert waits at the edge of its reach, over the lost target
    _, _, _, _, marks = ev.rollout(_Circles(), env, seed)
    assert not marks["success"] and not marks["idle hand"], marks              # a hand that keeps moving
    env.close()



class _LiftsSecondOnce(_ExpertPolicy):
    """The expert, but at its first step the second target is lifted 4 cm (teleported up, then back where it lay
    at the next step): '2nd first' happens in an episode that then succeeds."""
    def act(self, obs):
        import sim
        env, second = self.env, self.env.task.targets[1]
        self.t = getattr(self, "t", -1) + 1
        if self.t < 2:
            x, y, yaw = env.task.layout[second]
            env.place(second, np.array([x, y, sim.TABLE_Z + sim.HALF + 0.04 * (self.t == 0)]), yaw)
        return self.expert.act(obs)

    def reset(self, instruction):
        super().reset(instruction)
        self.t = -1


def test_long_failure_causes_are_marked_in_failures_only():
    """The causes say why an episode failed: a success in which one of them happened at some step marks none."""
    import sim
    env = sim.PickPlaceEnv("long")
    ok, _, _, _, marks = ev.rollout(_LiftsSecondOnce(env), env, ev.data.EVAL_SEED_START)
    env.close()
    assert ok and marks["lifted 2nd"], marks
    assert not any(marks[c] for c in ev.LONG_CAUSES), marks


class _NamesTarget:
    """A stand-in for an explicit-CoT policy whose Subtask names the object phrase it is told to (0: the first named
    in the instruction, 1: the second) or neither (the first's colour with the second's shape, as the Stage I model
    often writes)."""
    def __init__(self, which):
        self.which = which

    def reset(self, instruction):
        import sim
        self.objects = re.findall(rf"({'|'.join(sim.OBJECT_COLOURS)}) ({'|'.join(sim.SHAPES)})", instruction)

    def query(self, obs):
        import sim
        named = [f"{c} {s}" for c, s in self.objects[:2]]
        if self.which == "mix":    # the first's colour with the second's shape, or another object if that is one
            (c1, _), (_, s2) = self.objects[:2]
            name = next(n for n in [f"{c1} {s2}"] + [f"{c} {s}" for c in sim.OBJECT_COLOURS for s in sim.SHAPES]
                        if n not in named)
        else:
            name = named[self.which]
        return {"cot": f"Subtask: reach toward the {name}. BBox: [<loc0><loc0><loc1><loc1>]."}


def test_subtask_at_start_tells_which_target_the_cot_names():
    for which, expect in ((0, "first"), (1, "second"), ("mix", "other")):
        res = dg.subtask_at_start(_NamesTarget(which), "long", 6)
        assert res[expect] == 1.0 and res["n"] == 6, (which, res)


class _OpensHigh(_ExpertPolicy):
    """The expert, but it opens the fingers as soon as it starts to lower its target over the container."""
    def act(self, obs):
        a = self.expert.act(obs)
        return np.array([0, 0, 0, -1.0], np.float32) if self.expert.phase == "lower" else a


def test_release_watch_tells_a_placement_from_a_drop():
    import sim
    env = sim.PickPlaceEnv("long", holdout=ev.HOLDOUT)
    watch = ev.ReleaseWatch(_ExpertPolicy(env), env)
    ok, *_ = ev.rollout(watch, env, ev.data.EVAL_SEED_START)
    r = ev.release_scores(watch.releases)
    assert ok and set(r) == {0, 1} and all(v["n"] == 1 for v in r.values()), watch.releases
    assert all(v["within_1cm"] == 1 and v["dropped_3.5cm"] == 0 and v["moving"] == 0 for v in r.values()), r
    assert abs(r[1]["first_r"] - sim.SLOT_FIRST) < 0.01 and r[1]["gap"] > 2 * sim.HALF and r[1]["no_room"] == 0, r
    assert "gap" not in r[0]
    let_go = [{"target": 1, "slot_err": 0.0, "drop": 0.0, "speed": 0.0, "first_r": 0.01, "gap": g}
              for g in (0.03, 0.07)]
    assert ev.release_scores(let_go)[1]["no_room"] == 0.5        # one of the two let go on or against the first
    watch = ev.ReleaseWatch(_OpensHigh(env), env)
    ev.rollout(watch, env, ev.data.EVAL_SEED_START)
    first = ev.release_scores(watch.releases)[0]
    assert first["dropped_3.5cm"] == 1 and first["drop"] > 0.05, watch.releases
    res = ev.placements("expert", episodes=2)
    assert res["k"] == 2 and res["releases"][1]["n"] == 2
    env.close()


class _PushesOpen:
    """Lowers the open hand around the first target, then moves it sideways, so that one finger pushes the target,
    and lifts away: the target is touched and let be, but never held."""
    def __init__(self, env):
        self.env, self.touched, self.grasped = env, False, False

    def reset(self, instruction):
        self.t = 0

    def act(self, obs):
        import sim
        env = self.env
        p, ee = env.body_pos(env.task.targets[0]), env.ee_pos()
        self.touched |= env.held(env.task.targets[0])
        self.grasped |= env.grasped(env.task.targets[0])
        goal = (np.array([p[0], p[1], 0.09]) if self.t < 25 else np.array([p[0], p[1], 0.035]) if self.t < 40
                else ee + (0.02, 0, 0) if self.t < 55 else ee + (0, 0, 0.02))
        self.t += 1
        return np.append(np.clip((goal - ee) / sim.MAX_DELTA, -1, 1), -1.0).astype(np.float32)


def test_release_watch_counts_no_push_and_reads_the_last_step():
    """A release is a target let go from between both fingers: one open finger pushing it is none. A release in the
    step that ends the episode counts (rollout calls episode_end)."""
    import sim
    env = sim.PickPlaceEnv("long", holdout=ev.HOLDOUT, max_steps=80)
    pusher = _PushesOpen(env)
    watch = ev.ReleaseWatch(pusher, env)
    ev.rollout(watch, env, ev.data.EVAL_SEED_START)
    assert pusher.touched and not pusher.grasped and watch.releases == [], watch.releases
    env.close()
    # the step in which the expert's first target leaves the fingers, then an episode that ends right there
    env = sim.PickPlaceEnv("long", holdout=ev.HOLDOUT)
    obs, _ = env.reset(seed=ev.data.EVAL_SEED_START)
    expert, held, last = sim.ScriptedExpert(env, seed=0), False, None
    for t in range(env.max_steps):
        obs, *_ = env.step(expert.act(obs))
        name = env.task.targets[0]
        if held and not env.held(name):
            last = t
            break
        held = held or env.grasped(name)
    env.close()
    assert last is not None
    for steps, n in ((last + 1, 1), (last, 0)):
        env = sim.PickPlaceEnv("long", holdout=ev.HOLDOUT, max_steps=steps)
        watch = ev.ReleaseWatch(_ExpertPolicy(env), env)
        _, taken, *_ = ev.rollout(watch, env, ev.data.EVAL_SEED_START)
        assert taken == steps and len(watch.releases) == n, (steps, watch.releases)
        env.close()


def test_place_gain_tells_a_dit_that_steers_by_the_place_point_from_one_that_does_not(sim_dataset):
    """diagnostics.place_gain moves the place point by 2 cm and reads the change of the first action, in the env's
    units: a DiT whose action follows its world input's place point one for one (1 = 2 cm a step) scores 1, one
    that follows the place box scores something, one that ignores both 0; the expert's gain lies in (0, 1]."""
    from types import SimpleNamespace

    import pytest
    import torch

    import data
    import sim
    from model import TEXT
    d = data.load_dataset(sim_dataset)
    tok, fast = data.build_tokenizers(d)
    half = fast._mid_half()[1]
    low, high = (np.array(data.STATE_STATS[k][:3]) for k in ("low", "high"))

    class FakeDiT:
        def __init__(self, by):
            self.by, self.boxes, self.cfg = by, object(), SimpleNamespace(place_box=True, memory=False)
            self.world = object() if by == "world" else None

        def sample(self, noise, state, cond, pad, steps=None, boxes=None, world=None, memory=None):
            a = torch.zeros_like(noise)
            if self.by == "world":       # the place point in metres, as an action that moves there in one step
                place = world[:, 3:5].numpy() * (high - low)[:2] + low[:2]
                a[:, 0, :2] = torch.as_tensor(place / (sim.MAX_DELTA * half[:2]), dtype=a.dtype)
            elif self.by == "box":
                a[:, 0, :2] = 10 * (boxes[:, 4:6] + boxes[:, 6:8]) / 2     # 10 x the place box centre
            return a

    def gain(by):
        model = lambda b: (torch.zeros(len(b["state"]), 3, 8), torch.full((len(b["state"]), 3), TEXT))
        policy = SimpleNamespace(model=model, dit=FakeDiT(by), tok=tok, fast=fast, dcfg={"img_next": True})
        return dg.place_gain(policy, d, n=16)

    follows, box, blind = gain("world"), gain("box"), gain("none")
    seen = []
    ones = lambda b: (torch.ones(len(b["state"]), 3, 8), torch.full((len(b["state"]), 3), TEXT))
    policy = SimpleNamespace(model=ones, dit=FakeDiT("none"), tok=tok, fast=fast, dcfg={"img_next": True})
    policy.dit.sample = lambda noise, state, cond, *a, **k: seen.append(cond.abs().sum().item()) or noise
    dg.place_gain(policy, d, n=4, without_vlm=True)
    assert seen and max(seen) == 0                               # without_vlm: the DiT sees zeroed VLM states
    assert set(follows) == {"1st carry", "1st lower"}           # single: one target
    for k in follows:
        assert abs(follows[k]["dit"] - 1.0) < 1e-3, follows[k]
        assert abs(box[k]["dit"]) > 0.005 and blind[k]["dit"] == 0.0
        assert 0.3 < follows[k]["expert"] <= 1.0
    with pytest.raises(ValueError, match="place box"):
        dg.place_gain(SimpleNamespace(dit=None), d)


def test_readout_watch_scores_the_readouts_against_the_sim_in_each_phase():
    """diagnostics.ReadoutWatch: while a driver acts, every 4th step it reads the reader's box and world readouts
    (whatever calls them) against the sim's truth, labelled by phase. A readout that returns the truth scores 0, one
    moved 0.15 image widths (and 3 cm) scores exactly that and counts as pointing elsewhere ('far'), and the expert's
    `long` episode passes through the four phases in order."""
    from types import SimpleNamespace

    import torch

    import sim
    env = sim.PickPlaceEnv(suite="long", holdout=sim.HOLDOUT)

    class Truth(torch.nn.Module):        # a readout that knows the sim's values, plus an offset
        def __init__(self, fn, off):
            super().__init__()
            self.fn, self.off = fn, off

        def forward(self, cond, pad):
            return torch.as_tensor(self.fn(env) + self.off, dtype=torch.float32).reshape(1, -1)

    def reader(dx):
        d = dg.data.world_points(np.zeros(3), np.zeros(3))        # 2 cm in the normalised frame, per axis
        dw = dg.data.world_points(np.full(3, 0.02), np.full(3, 0.02)) - d
        dit = SimpleNamespace(boxes=Truth(lambda e: dg.oracle_boxes(e, place=True), np.array([dx, 0, dx, 0])),
                              world=Truth(dg.oracle_world, dx * 10 * dw * np.array([1, 0, 0])),
                              cfg=SimpleNamespace(place_box=True))
        return SimpleNamespace(dit=dit, reset=lambda instruction: None, remember=lambda obs, action=None: None,
                               query=lambda obs: (dit.boxes(None, None), dit.world(None, None)))

    for dx in (0.0, 0.15):
        watch = dg.ReadoutWatch(_ExpertPolicy(env), reader(dx), env)
        ok, steps, *_ = ev.rollout(watch, env, ev.data.EVAL_SEED_START)
        phases = [r["phase"] for r in watch.records]
        assert ok and len(phases) == (steps + 3) // 4
        assert list(dict.fromkeys(phases)) == list(dg.READ_PHASES), phases       # each phase, in order
        for r in watch.records:
            assert np.allclose([r["target_box"], r["place_box"]], dx, atol=1e-5), r
            assert np.allclose([r["target_xy"], r["place_xy"]], 0.2 * dx, atol=1e-5), r
        scores = dg.readout_scores(watch.records)
        assert set(scores) == set(dg.READ_PHASES) and sum(v["n"] for v in scores.values()) == len(phases)
        assert np.isclose(scores["carry 2nd"]["target_box"][0], dx, atol=1e-5)
        assert all(v["far"] == (dx > dg.FAR) for v in scores.values())
    env.close()


def test_subtask_after_first_reads_whether_the_cot_moves_on_to_the_second_target():
    """diagnostics.subtask_after_first: the expert places the first target of `long`, then the CoT's Subtask is read;
    a model that names the second object scores 'second' 1, one that names the first again 'first' 1, and the
    observation it reads has the first target in the container (after_first)."""
    import sim
    env = sim.PickPlaceEnv(suite="long", holdout=sim.HOLDOUT)
    obs, info = dg.after_first(env, ev.data.EVAL_SEED_START, extra=8)
    assert obs is not None and env.in_container(info["task"].targets[0])
    env.close()

    class Names:            # whatever it sees, names the k-th object of its instruction (0: the first target)
        def __init__(self, k):
            self.k = k

        def reset(self, instruction):
            named = sorted((instruction.find(n), n) for n in ev.data.THING_NAMES
                           if n in instruction and n.split()[-1] in ("cube", "cylinder"))
            self.name = named[self.k][1]

        def query(self, obs):
            return {"cot": f"Subtask: reach toward the {self.name}. BBox: []"}

    for k, name in ((1, "second"), (0, "first")):
        res = dg.subtask_after_first(Names(k), episodes=1, extra=(0, 4))
        assert all(v[name] == 1.0 and v["n"] == 1 for v in res.values()), res


def test_subtask_at_start_plays_the_seeds_it_is_given():
    """--grounding --seed N and the pipeline's seed offset reach the t = 0 measures: the instructions a policy is
    reset with are those of the seeds from seed_start, and another start gives other episodes."""
    import sim

    class Record:
        def __init__(self):
            self.seen = []

        def reset(self, instruction):
            self.seen.append(instruction)

        def query(self, obs):
            return {"cot": ""}

    start = ev.data.EVAL_SEED_START + 7
    env = sim.PickPlaceEnv(suite="long", holdout=sim.HOLDOUT)
    expected = [env.reset(seed=start + i)[1]["instruction"] for i in range(3)]
    env.close()
    a, b = Record(), Record()
    dg.subtask_at_start(a, "long", 3, seed_start=start)
    dg.subtask_at_start(b, "long", 3)
    assert a.seen == expected and a.seen != b.seen


def test_a_policy_setting_the_command_does_not_read_stops_it():
    """eval.py's commands that do not act with --ckpt's policy refuse its settings instead of ignoring them."""
    import pytest
    for argv, flag in ((["--bench-model", "--unstick", "0.01"], "--unstick"),
                       (["--pipeline", "--quick", "--flow-steps", "4"], "--flow-steps"),
                       (["--grounding", "--ckpt", "x.pt", "--mode", "latent"], "--mode"),
                       (["--latency", "--exec-horizon", "2"], "--exec-horizon")):
        with pytest.raises(SystemExit, match=flag):
            ev.main(argv)
    assert ev.policy_kwargs(ev.parse_config(ev.Args, ["--unstick", "0.01"]))["unstick"] == 0.01


def test_settings_that_cannot_work_together_are_refused():
    """No episodes to score, and an ensembling policy (a chunk at every step) told how many actions of a chunk to
    execute, stop with a message instead of a ZeroDivisionError or a flag silently ignored."""
    import pytest
    with pytest.raises(SystemExit, match="--episodes 0: evaluate at least one episode"):
        ev.main(["--ckpt", "x.pt", "--episodes", "0"])
    with pytest.raises(SystemExit, match="--ensemble acts on a new chunk at every step"):
        ev.main(["--ckpt", "x.pt", "--ensemble", "0.5", "--exec-horizon", "2"])


def test_a_shuffle_of_one_sample_is_refused():
    """A batch of one cannot be shuffled across itself: it would report 'shuffled' losses equal to 'own' ones."""
    import pytest
    from stage1_explicit import derangement
    with pytest.raises(ValueError, match="at least 2"):
        derangement(1)
    assert derangement(2).tolist() == [1, 0]


def test_image_reliance_scores_a_model_without_cot_on_its_own_sequences(sim_dataset):
    """A --cot none Stage I model never saw CoT text: it is measured on its no-CoT sequences, by L_act_dis alone."""
    model, tok, fast, dcfg = _tiny_vlm(sim_dataset)
    explicit = ev.image_reliance((model, tok, fast, dcfg), sim_dataset, n=8)
    nocot = ev.image_reliance((model, tok, fast, {**dcfg, "cot": "none", "img_next": False}), sim_dataset, n=8)
    assert set(nocot) == {"L_act_dis"}
    assert nocot["L_act_dis"]["own"] != explicit["L_act_dis"]["own"]     # another sequence before the action tokens


def test_every_closed_loop_measure_refuses_training_seeds():
    """Evaluation plays layouts the demonstrations never saw: each closed-loop or CoT measure that takes a seed_start
    refuses one below data.EVAL_SEED_START (before, only success_rate did). The readout diagnostics
    (readout_at_start, readout_after_first) may play the demonstrations' layouts on purpose, to compare."""
    import pytest
    start = ev.data.EVAL_SEED_START - 1
    for measure in (lambda: ev.success_rate(_CloseAtOnce(), "single", 1, seed_start=start),
                    lambda: ev.placements("expert", 1, seed_start=start),
                    lambda: ev.readout_in_loop(None, episodes=1, seed_start=start),
                    lambda: dg.bbox_at_start(None, "single", 1, seed_start=start),
                    lambda: dg.subtask_at_start(None, "long", 1, seed_start=start),
                    lambda: dg.subtask_after_first(None, 1, seed_start=start)):
        with pytest.raises(ValueError, match="evaluation seeds start at"):
            measure()


def test_first_episodes_counts_the_successes_of_those_seeds_alone():
    """The robustness table's clean cell plays the same seeds as its perturbed cells (eval.first_episodes)."""
    start = ev.data.EVAL_SEED_START
    r = {"rate": 0.7, "ci": ev.wilson(7, 10), "n": 10, "k": 7, "failed": [start + 1, start + 6, start + 9]}
    cut = ev.first_episodes(r, 5, start)
    assert (cut["k"], cut["n"], cut["failed"]) == (4, 5, [start + 1]) and cut["ci"] == ev.wilson(4, 5)
    assert ev.first_episodes(r, 10, start) is r


def expert_frames_and_truths(suite, seed, every=3):
    """An expert episode, its demonstration annotation, and true_cot on every `every`-th frame of it."""
    import data
    import sim
    env, shadow = sim.PickPlaceEnv(suite, split="all"), sim.PickPlaceEnv(suite, split="all")
    obs, _ = env.reset(seed=seed)
    expert = sim.ScriptedExpert(env, seed=seed)
    rec, truths = {k: [] for k in ("states", "actions", "object_pos", "object_bboxes")}, {}
    for t in range(env.max_steps):
        if t % every == 0:
            truths[t] = dg.true_cot(env, shadow, seed + t)
        rec["states"].append(obs["state"])
        rec["object_pos"].append([env.body_pos(n) for n in env.task.targets])
        rec["object_bboxes"].append([env.bbox(n) for n in env.task.targets])
        rec["actions"].append(expert.act(obs))
        obs, _, terminated, truncated, info = env.step(rec["actions"][-1])
        if terminated or truncated:
            break
    assert info["success"]
    task, r = env.task, {k: np.asarray(v, np.float32) for k, v in rec.items()}
    ann = data.annotate(r["states"], r["actions"], r["object_pos"], r["object_bboxes"],
                        [task.names[n] for n in task.targets], task.names[task.container])
    env.close(), shadow.close()
    return ann, truths


def test_true_cot_of_the_experts_own_frames_is_their_annotation():
    """On the frames of a demonstration the true CoT (the expert playing on from a copy of the world, annotated) says
    what the demonstration's annotation says: the same BBox of the same target, the same Subtask away from the ends of
    a grasp or a release (where the expert's resume reads the phase off the world and may lift at once), and the
    same gripper state in most frames."""
    for suite, seed in (("single", 3), ("long", 5)):
        ann, truths = expert_frames_and_truths(suite, seed)
        box = np.mean([truths[t][1] == " " + ann["cot_bbox"][t] for t in truths])
        sub = [truths[t][0] == ann["cot_subtask"][t] for t in truths]
        steady = [ok for t, ok in zip(truths, sub) if ann["segment"][t] in ("reach", "carry")
                  and ann["segment"][max(t - 4, 0)] == ann["segment"][min(t + 4, len(ann["segment"]) - 1)]]
        grip = np.mean([truths[t][2].split(";")[-1] == ann["cot_reasoning"][t].split(";")[-1] for t in truths])
        assert box >= 0.95, (suite, box)
        assert np.mean(steady) >= 0.95 and len(steady) >= 5, (suite, steady)
        assert np.mean(sub) >= 0.6 and grip >= 0.6, (suite, np.mean(sub), grip)
        assert truths[0][0] == ann["cot_subtask"][0] and truths[0][2] == " " + ann["cot_reasoning"][0]


def test_true_cot_names_a_grasp_that_closed_on_air_a_reach():
    """Fingers closed far from every object open again before the expert reaches: the true CoT names it a reach
    toward the target, with its box, and the gripper open, not opening (the annotator calls the opening of an empty
    hand no release since the thirty-fifth round; before, it called it a release of the target)."""
    import sim
    env, shadow = sim.PickPlaceEnv("single", split="all"), sim.PickPlaceEnv("single", split="all")
    env.reset(seed=5)
    for _ in range(6):
        env.step(np.array([0, 0, 0, 1.0]))
    target = env.task.targets[0]
    assert env.gripper_opening() < 0.1 and np.linalg.norm(env.body_pos(target) - env.ee_pos()) > sim.HOLD_DIST
    sub, box, reasoning = dg.true_cot(env, shadow, 5)
    assert sub == f"Subtask: reach toward the {env.task.names[target]}.", sub
    assert dg.parse_bbox(box) is not None and dg.iou(dg.parse_bbox(box), env.bbox(target)) > 0.7
    assert reasoning.endswith("the gripper is open."), reasoning
    env.close(), shadow.close()


def test_cot_agreement_scores_count_the_subtask_confusion_and_the_parts():
    true = ["Subtask: reach toward the red cube.", " BBox: [<loc10><loc10><loc20><loc20>].",
            " Reasoning: globally the gripper should progress left, locally it is moving left; the gripper is open."]
    same = "".join(true)
    carry = ("Subtask: carry the red cube toward the blue bowl. BBox: [<loc10><loc10><loc20><loc30>]. Reasoning: "
             "globally the gripper should progress right, locally it is moving left; the gripper is closed.")
    r = dg.cot_agreement_scores([(true, same, 1.0), (true, carry, 0.2), (true, "Subtask: ", 0.9)])
    assert r["queries"] == 3 and r["confusion"]["reach"] == {"reach": 1, "grasp": 0, "carry": 1, "release": 0,
                                                             "retreat": 0, "none": 1}
    closed = r["reach_by_hand"]["fingers closed"]
    assert closed["carry"] == 1 and sum(closed.values()) == 1
    assert r["reach_by_hand"]["fingers open"]["reach"] == 1 and r["reach_by_hand"]["fingers open"]["none"] == 1
    assert np.isclose(r["bbox_iou"], (1 + 0.5) / 3) and np.isclose(r["motion"], 1 / 3)
    assert np.isclose(r["gripper"], 1 / 3)


def test_layout_bias_splits_each_saved_result_by_whether_the_target_container_is_the_central_one(tmp_path, capsys):
    """eval.py --layout-bias: a policy that failed exactly on the layouts whose target container is the more central
    one scores 0 of those and all of the others; one that failed on none scores all of both."""
    start, n = ev.data.EVAL_SEED_START, 20
    central = dg.central_target("single", range(start, start + n))
    assert 0 < central.sum() < n                       # both kinds of layout among these seeds
    failed = [start + i for i in range(n) if central[i]]
    r = {"n": n, "failed": failed}
    k = int(central.sum())
    assert dg.success_by_layout(r, central, start) == {"central": (0, k), "other": (n - k, n - k)}
    (tmp_path / "results").mkdir()
    now = ev.sim.LAYOUT_VERSION
    (tmp_path / "results" / "summary.json").write_text(json.dumps({"success": {"single": r}, "layouts": now}))
    (tmp_path / "results" / "ablation_no_cot.json").write_text(json.dumps(
        {"results": {"nocot single": {"n": n, "failed": []}, "nocot long": {"n": 5, "failed": []}}, "layouts": now}))
    (tmp_path / "results" / "ablation_text_cot__explicit.json").write_text(json.dumps(   # older layouts (no key)
        {"results": {"explicit single": {"n": n, "failed": []}}}))
    out = ev.main(["--layout-bias", "--root", str(tmp_path), "--episodes", str(n)])
    assert out["main run, latent"]["single"] == {"central": (0, k), "other": (n - k, n - k)}
    assert out["no_cot, nocot"]["single"] == {"central": (k, k), "other": (n - k, n - k)}
    assert sum(out["no_cot, nocot"]["long"]["central"]) + sum(out["no_cot, nocot"]["long"]["other"]) == 10   # 5 + 5
    assert not any(name.startswith("text_cot") for name in out), "played on other layouts: not split by these"
    printed = capsys.readouterr().out
    assert f"all of them, single: central {k}/{2 * k}" in printed
    assert "skipped, played on the layouts before" in printed and "ablation_text_cot__explicit.json" in printed
