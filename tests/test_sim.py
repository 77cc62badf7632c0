"""The pick-place world as a specification: determinism, camera geometry, success semantics, spaces, the expert.

    python -m pytest -q tests/test_sim.py
"""
import gymnasium
import numpy as np
import pytest

import sim


@pytest.fixture(scope="module")
def env():
    env = sim.PickPlaceEnv(suite="single", split="all")
    yield env
    env.close()


@pytest.fixture(scope="module")
def long_env():
    env = sim.PickPlaceEnv(suite="long", split="all")
    yield env
    env.close()


def run_expert(env, seed, until=None):
    """Steps the expert; stops before executing the first action whose phase is `until`. Returns the infos."""
    obs, info = env.reset(seed=seed)
    expert, infos = sim.ScriptedExpert(env, seed=seed), [info]
    for _ in range(env.max_steps):
        action = expert.act(obs)
        if expert.phase == until:
            return infos, expert
        obs, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        if terminated or truncated:
            break
    return infos, expert


def isolate(env, name):
    """Move every other object and container out of view and the hand to a back corner."""
    for i, other in enumerate(n for n in env.task.bodies if n != name):
        env.place(other, [2.0 + 0.3 * i, -2.0, sim.HALF])
    env.data.qpos[:3] = sim.EE_HIGH
    env.place(name, env.body_pos(name))


def colour_mask(image, colour):
    """Pixels whose colour points the same way in RGB as `colour`: shading scales it, the white lights keep its hue."""
    rgb = image.astype(float) + 1e-6
    ref = np.array(sim.RGB[colour])
    cos = rgb @ ref / (np.linalg.norm(rgb, axis=-1) * np.linalg.norm(ref))
    return (cos > 0.97) & (rgb.max(-1) > 30)


def iou(a, b):
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


# ---------------------------------------------------------------- determinism and variety
def test_same_seed_gives_identical_observations(env):
    actions = np.random.default_rng(0).uniform(-1, 1, (15, 4))
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=11)
        frames = [(obs["image"].copy(), obs["state"].copy(), info["instruction"])]
        for a in actions:
            obs, *_ = env.step(a)
            frames.append((obs["image"].copy(), obs["state"].copy(), None))
        runs.append(frames)
    for (im1, st1, ins1), (im2, st2, ins2) in zip(*runs):
        assert np.array_equal(im1, im2) and np.array_equal(st1, st2) and ins1 == ins2


def test_reset_world_is_reset_without_the_render(env, long_env):
    # GroundingQuestions lays its scenes out with reset_world and renders once it has moved the hand: that must be
    # the same world, the same task and the same random stream as reset's
    for e, seed in ((env, 5), (long_env, 6)):
        obs, info = e.reset(seed=seed)
        after_reset = e.np_random.random()
        info2 = e.reset_world(seed=seed)
        qpos = e.data.qpos.copy()
        assert e.np_random.random() == after_reset
        assert info2["task"] == info["task"] and info2["instruction"] == info["instruction"]
        assert np.array_equal(e.render(), obs["image"])
        e.reset(seed=seed)
        assert np.array_equal(e.data.qpos, qpos)


def test_different_seeds_give_different_layouts_and_instructions(env):
    layouts, instructions, images = set(), set(), []
    for seed in range(8):
        obs, info = env.reset(seed=seed)
        layouts.add(tuple(np.round(np.concatenate(list(info["objects"].values())), 4)))
        instructions.add(info["instruction"])
        images.append(obs["image"])
    assert len(layouts) == 8
    assert len(instructions) >= 6
    assert all(not np.array_equal(images[0], im) for im in images[1:])


def test_instruction_names_the_targets_and_the_container(long_env):
    for seed in range(5):
        _, info = long_env.reset(seed=seed)
        task = info["task"]
        text = task.instruction
        assert len(task.targets) == 2 and len(set(task.targets)) == 2
        assert task.names[task.container] in text
        positions = [text.index(task.names[t]) for t in task.targets]
        assert positions == sorted(positions), "the targets are named in pick order"
        assert 1 <= len([d for d in task.distractors if d.startswith("obj")]) <= 2
        assert len([d for d in task.distractors if d.startswith("cont")]) == 1


def test_objects_do_not_overlap(long_env):
    for seed in range(10):
        _, info = long_env.reset(seed=seed)
        xy = {n: p[:2] for n, p in info["objects"].items()}
        names = list(xy)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                min_gap = 0.15 if a.startswith("cont") and b.startswith("cont") else 0.06
                assert np.linalg.norm(xy[a] - xy[b]) > min_gap, (seed, a, b)


def test_the_layout_sampler_draws_what_rng_uniform_and_np_hypot_would():
    """sim._sample_layout is written for speed; its layouts, and so every recorded dataset, must stay those of the
    plain rule: each centre rng.uniform inside the table, kept if np.hypot to every earlier one is far enough."""
    def plain(rng, radii, footprints):
        for _ in range(1000):
            xy = []
            for r, fp in zip(radii, footprints):
                for _ in range(50):
                    p = rng.uniform(-sim.TABLE_XY + fp, sim.TABLE_XY - fp)
                    if all(np.hypot(*(p - q)) > r + rq + 0.01 for q, rq in zip(xy, radii)):
                        xy.append(p)
                        break
            if len(xy) == len(radii):
                return xy
    for n in (3, 4, 5, 6):
        radii, footprints = [0.09] * 2 + [0.045] * (n - 2), [0.08] * 2 + [0.03] * (n - 2)
        a, b = np.random.default_rng(n), np.random.default_rng(n)
        for _ in range(300):
            want, got = plain(a, radii, footprints), sim._sample_layout(b, radii, footprints)
            assert np.array_equal(np.array(want), np.array(got))
        assert a.random() == b.random()          # and the generator is left where the plain rule leaves it


# ---------------------------------------------------------------- the camera
def test_world_frame_matches_the_image(env):
    env.reset(seed=0)
    ee = env.ee_pos()
    u0, v0 = env.project(ee)
    u1, _ = env.project(ee + [0.05, 0, 0])
    _, v1 = env.project(ee + [0, 0.05, 0])
    _, v2 = env.project(ee + [0, 0, 0.05])
    assert u1 > u0 + 3, "+x is image right"
    assert v1 < v0 - 2 and v2 < v0 - 2, "+y (forward) and +z (up) are image up"


def test_target_bbox_matches_its_colour_in_the_image(env):
    ious = []
    for seed in range(6):
        _, info = env.reset(seed=seed)
        target = info["task"].targets[0]
        colour = info["task"].names[target].split()[0]
        for xy in ([-0.15, -0.14], [0.15, 0.14], [0.0, 0.0]):
            env.place(target, [*xy, sim.HALF], yaw=0.2)
            isolate(env, target)
            mask = colour_mask(env.render(), colour)
            rows, cols = np.nonzero(mask)
            assert cols.max() - cols.min() + 1 >= 4, "at least 4 px wide"
            seen = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]) / env.image_size
            ious.append(iou(seen, env.bbox(target)))
    assert min(ious) >= 0.6, ious


def test_every_object_is_at_least_4px_wide(env, long_env):
    for e in (env, long_env):
        for seed in range(10):
            _, info = e.reset(seed=seed)
            for name in info["objects"]:
                x1, y1, x2, y2 = e.bbox(name) * e.image_size
                assert x2 - x1 >= 4 and y2 - y1 >= 4, (seed, name, x2 - x1, y2 - y1)


# ---------------------------------------------------------------- success semantics
def test_object_put_into_the_container_is_success(env):
    _, info = env.reset(seed=3)
    task = info["task"]
    kind = task.kind(task.container)
    env.place(task.targets[0], env.body_pos(task.container) + [0, 0, sim.BASE_TOP[kind] + sim.HALF + 0.002])
    for _ in range(10):
        _, reward, terminated, _, info = env.step([0, 0, 0, -1])
        if terminated:
            break
    assert info["success"] and terminated and reward == 1.0


def test_object_dropped_beside_the_container_is_not_success(env):
    infos, expert = run_expert(env, seed=5, until="lower")     # carried over the container, still held
    task = infos[-1]["task"]
    c = env.body_pos(task.container)[:2]
    others = [p[:2] for n, p in infos[-1]["objects"].items() if n not in (task.container, task.targets[0])]
    spots = [c + 0.14 * np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)]
    spots = [p for p in spots if np.all(np.abs(p) < sim.EE_HIGH[:2] - 0.02)]
    beside = max(spots, key=lambda p: min(np.linalg.norm(p - q) for q in others))   # a free spot on the table
    for t in range(40):                 # carry it beside the container, lower, open, wait
        ee = env.ee_pos()
        goal = np.append(beside, 0.05 if t > 15 else 0.12)
        gripper = 1 if t < 25 else -1
        _, _, terminated, _, info = env.step(np.append(np.clip((goal - ee) / sim.MAX_DELTA, -1, 1), gripper))
        assert not info["success"] and not terminated
    target = env.body_pos(task.targets[0])
    assert target[2] < sim.HALF + 0.01 and np.linalg.norm(target[:2] - c) > 0.1, "it lies on the table beside it"


def test_closing_on_nothing_and_releasing_is_not_success(env):
    _, info = env.reset(seed=2)
    c = env.body_pos(info["task"].container)
    start = env.body_pos(info["task"].targets[0])
    script = [(np.append(c[:2], 0.1), -1, 25), (np.append(c[:2], 0.04), -1, 10), (None, 1, 6), (None, -1, 6),
              (np.append(c[:2], 0.12), -1, 10)]
    for goal, gripper, n in script:
        for _ in range(n):
            move = np.zeros(3) if goal is None else np.clip((goal - env.ee_pos()) / sim.MAX_DELTA, -1, 1)
            _, _, terminated, _, info = env.step(np.append(move, gripper))
            assert not info["success"] and not terminated
        if gripper == 1:
            assert env.gripper_opening() < 0.1, "closed on nothing, the fingers meet"
    assert np.allclose(env.body_pos(info["task"].targets[0]), start, atol=1e-3)


def test_object_held_low_inside_the_container_is_not_success(env):
    infos, _ = run_expert(env, seed=1, until="open")     # lowered into the container, fingers still closed
    target = infos[-1]["task"].targets[0]
    for _ in range(8):                                  # press it onto the base and hold it there, still
        _, _, terminated, _, info = env.step([0, 0, -0.3, 1])
        assert not info["success"] and not terminated
    assert env.in_container(target) and env.held(target)


def test_object_stacked_on_another_is_not_success(long_env):
    _, info = long_env.reset(seed=0)
    task = info["task"]
    base = long_env.body_pos(task.container)[2] + sim.BASE_TOP[task.kind(task.container)] + sim.HALF
    bottom, top = task.targets
    long_env.place(bottom, long_env.body_pos(task.container) + [0, 0, base + 0.002])
    long_env.place(top, long_env.body_pos(task.container) + [0, 0, base + 2 * sim.HALF + 0.004])
    for _ in range(15):
        _, _, terminated, _, info = long_env.step([0, 0, 0, -1])
        assert not info["success"] and not terminated
    assert long_env.in_container(bottom) and not long_env.in_container(top), "the top one rests on the bottom one"
    long_env.place(top, long_env.body_pos(task.container) + [0.1, 0.1, sim.HALF])     # only one in: still no
    assert not long_env.step([0, 0, 0, -1])[4]["success"]


def test_long_success_needs_the_named_order(long_env):
    """`long` says "X into C, then Y": both objects resting in the container is a success only if Y came after X."""
    for first_named_first in (False, True):
        _, info = long_env.reset(seed=0)
        task = info["task"]
        c = long_env.body_pos(task.container)
        z = c[2] + sim.BASE_TOP[task.kind(task.container)] + sim.HALF + 0.002
        spots = dict(zip(task.targets, ([0, -sim.SLOT_FIRST], [0, sim.SLOT_FIRST])))
        wins = []
        for name in (task.targets if first_named_first else task.targets[::-1]):
            long_env.place(name, [c[0] + spots[name][0], c[1] + spots[name][1], z])
            for _ in range(15):
                _, _, terminated, _, info = long_env.step([0, 0, 0, -1])
                wins.append(info["success"])
                if terminated:
                    break
        assert all(long_env.in_container(n) for n in task.targets)
        assert any(wins) == first_named_first, (first_named_first, long_env.arrived)


def test_grasped_means_between_both_fingers_and_held_any_touch(env):
    infos, _ = run_expert(env, seed=1, until="open")     # lowered into the container, fingers still closed on it
    target = infos[-1]["task"].targets[0]
    assert env.held(target) and env.grasped(target)
    left, right = (env.data.geom_xpos[env.model.geom(f).id].copy() for f in ("finger_l", "finger_r"))
    out = (left - right) / np.linalg.norm(left - right)
    env.place(target, left + out * sim.HALF)              # against the outside of the left finger alone
    assert env.held(target) and not env.grasped(target)


def test_truncation_at_the_step_limit():
    env = sim.PickPlaceEnv(max_steps=5)
    env.reset(seed=0)
    for t in range(5):
        _, _, terminated, truncated, _ = env.step(np.zeros(4))
        assert not terminated and truncated == (t == 4)
    env.close()


# ---------------------------------------------------------------- spaces and bad actions
def test_observations_and_actions_stay_in_their_spaces(env):
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=4)
    assert env.observation_space.contains(obs)
    for _ in range(60):
        action = rng.uniform(-3, 3, 4)      # out of range: clipped, not rejected
        obs, *_ = env.step(action)
        assert env.observation_space.contains(obs)
        assert env.action_space.contains(np.clip(action, -1, 1).astype(np.float32))
    assert obs["image"].dtype == np.uint8 and obs["image"].shape == (64, 64, 3)


def test_actions_move_at_most_max_delta_per_step(env):
    env.reset(seed=0)
    for a in ([1, 0, 0, -1], [0, -1, 0, -1], [0, 0, 1, -1], [5, 0, 0, -1]):
        for _ in range(3):
            before = env.ee_pos()
            env.step(a)
            step = env.ee_pos() - before
            assert np.abs(step).max() <= sim.MAX_DELTA * 1.15
        assert np.abs(step).max() > sim.MAX_DELTA * 0.7, "a full action moves about MAX_DELTA"


@pytest.mark.parametrize("action, message", [([np.nan, 0, 0, 0], "finite"), ([0, np.inf, 0, 0], "finite"),
                                             ([0, 0, 0], "shape"), (np.zeros((2, 4)), "shape")])
def test_bad_actions_raise_value_error(env, action, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


# ---------------------------------------------------------------- the scripted expert
def test_expert_succeeds_on_most_episodes(env, long_env):
    single = [run_expert(env, seed)[0][-1]["success"] for seed in range(100, 115)]
    long = [run_expert(long_env, seed)[0][-1]["success"] for seed in range(100, 106)]
    assert sum(single) >= 14 and sum(long) >= 5, (single, long)


def test_expert_phases_follow_the_script(long_env):
    obs, _ = long_env.reset(seed=3)
    expert, seen = sim.ScriptedExpert(long_env, seed=3), []
    for _ in range(long_env.max_steps):
        obs, _, terminated, truncated, _ = long_env.step(expert.act(obs))
        if not seen or seen[-1] != (expert.target_index, expert.phase):
            seen.append((expert.target_index, expert.phase))
        if terminated or truncated:
            break
    assert terminated
    script = [(i, p) for i in (0, 1) for p in sim.ScriptedExpert.PHASES]
    assert seen == script[:len(seen)] and len(seen) >= len(script) - 1, seen


def finish(env, expert, obs):
    for _ in range(env.max_steps - env.t):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            return info["success"]
    return False


def test_expert_takes_over_from_whatever_state_another_driver_left():
    """resume() reads the target and the phase off the world: after random motions with random gripper commands,
    in the middle of the expert's own grasp, or after the first object of `long` is placed, it still finishes."""
    wins = []
    for suite, seeds in (("single", range(6)), ("long", range(3))):
        env = sim.PickPlaceEnv(suite=suite, split="all", max_steps=2 * sim.MAX_STEPS[suite])
        for seed in seeds:
            rng = np.random.default_rng(seed)
            obs, _ = env.reset(seed=seed)
            for _ in range(int(rng.integers(5, 30))):
                obs, *_ = env.step(rng.uniform(-1, 1, 4))
            expert = sim.ScriptedExpert(env, seed=seed)
            expert.resume()
            wins.append(finish(env, expert, obs))
        env.close()
    assert sum(wins) >= len(wins) - 1, wins


def test_resume_reads_the_phase_off_the_world(env, long_env):
    run_expert(env, 5, until="lift")                          # the target is held, about to be lifted
    fresh = sim.ScriptedExpert(env, seed=1)
    fresh.resume()
    assert (fresh.target_index, fresh.phase) == (0, "lift")
    env.reset(seed=5)                                         # closed on nothing, far from every object
    for _ in range(6):
        obs, *_ = env.step(np.array([0, 0, 0, 1.0]))
    assert env.gripper_opening() < 0.1
    fresh = sim.ScriptedExpert(env, seed=1)
    fresh.resume()
    assert fresh.phase == "reach" and fresh.act(obs)[3] < 0, "an empty closed hand opens and reaches again"
    obs, _ = long_env.reset(seed=3)                           # long: the first object placed, the hand retreated
    expert = sim.ScriptedExpert(long_env, seed=3)
    obs, *_ = long_env.step(expert.act(obs))
    while not (expert.target_index == 1 and expert.phase == "reach"):
        obs, *_ = long_env.step(expert.act(obs))
    assert long_env.in_container(long_env.task.targets[0])
    fresh = sim.ScriptedExpert(long_env, seed=1)
    fresh.resume()
    assert (fresh.target_index, fresh.phase) == (1, "reach"), "the placed first object is not picked again"


def test_resume_lifts_only_a_target_between_both_fingers(env, monkeypatch):
    """A target that one finger touches is not in the hand: resume() opens and reaches again instead of lifting."""
    run_expert(env, 5, until="lift")                          # the target between both fingers
    fresh = sim.ScriptedExpert(env, seed=1)
    fresh.resume()
    assert fresh.phase == "lift"
    one_finger = {next(iter(env.finger_geoms))}
    monkeypatch.setattr(env, "_fingers_on", lambda name: one_finger)   # the same world, one finger on the target
    assert env.held(env.task.targets[0]) and not env.grasped(env.task.targets[0])
    fresh = sim.ScriptedExpert(env, seed=1)
    fresh.resume()
    assert fresh.phase != "lift"


def test_the_roles_are_laid_out_in_random_order():
    """The container laid out first lands anywhere and the second where there is room left, farther out: laid out
    target first, the target container was the more central one in 70% of layouts. Now about half, as for objects."""
    for suite in ("single", "long"):
        rng, central, n = np.random.default_rng(0), 0, 400
        for _ in range(n):
            t = sim.sample_task(rng, suite)
            r = lambda name: np.hypot(*t.layout[name][:2])
            central += r(t.container) < r(next(d for d in t.distractors if d.startswith("cont")))
        assert 0.42 < central / n < 0.58, (suite, central / n)     # 400 draws: std 0.025


def test_copy_from_gives_a_world_that_moves_alike_and_apart():
    """copy_from copies the whole world: the copy and the original, moved alike, stay alike (positions, boxes,
    success); moving the copy alone leaves the original where it was."""
    a, b = sim.PickPlaceEnv("long", split="all"), sim.PickPlaceEnv("long", split="all")
    a.reset(seed=4)
    infos, expert = run_expert(a, 4, until="carry")           # an object in the hand, the fingers squeezing
    b.copy_from(a)
    for _ in range(12):
        act = expert.act(None)
        obs_a, *_ = a.step(act)
        obs_b, *_ = b.step(act)
        assert np.array_equal(obs_a["state"], obs_b["state"]) and np.array_equal(obs_a["image"], obs_b["image"])
    assert all(np.array_equal(a.bbox(n), b.bbox(n)) for n in a.task.bodies)
    here = a.ee_pos()
    for _ in range(5):
        b.move(np.array([1.0, 0, 0, -1.0]))
    assert np.array_equal(a.ee_pos(), here) and not np.allclose(b.ee_pos(), here)
    with pytest.raises(ValueError, match="same suite"):
        sim.PickPlaceEnv("single").copy_from(a)
    a.close(), b.close()


# ---------------------------------------------------------------- holdout split and registration
def test_holdout_split_semantics():
    combo = lambda task, name: (*task.names[name].split(), task.kind(task.container))
    for suite in ("single", "long"):
        rng = np.random.default_rng(0)
        train = [sim.sample_task(rng, suite, sim.HOLDOUT, "train") for _ in range(200)]
        held = [sim.sample_task(rng, suite, sim.HOLDOUT, "holdout") for _ in range(50)]
        assert not any(combo(t, n) in sim.HOLDOUT for t in train for n in t.targets)
        assert all(combo(t, t.targets[0]) in sim.HOLDOUT for t in held)
        assert len({combo(t, t.targets[0]) for t in held}) == len(sim.HOLDOUT), "every held-out combination occurs"
    env = sim.PickPlaceEnv(holdout=sim.HOLDOUT, split="holdout")
    _, info = env.reset(seed=0)
    assert combo(info["task"], info["task"].targets[0]) in sim.HOLDOUT
    env.close()
    with pytest.raises(ValueError, match="holdout"):
        sim.PickPlaceEnv(holdout=[("purple", "cube", "bowl")])


def test_tasks_are_pure_functions_of_the_seed():
    a = sim.sample_task(np.random.default_rng(42), "long")
    b = sim.sample_task(np.random.default_rng(42), "long")
    assert a == b


def test_registered_with_gymnasium():
    for env_id, n_targets in (("LaRA/PickPlace-v0", 1), ("LaRA/PickPlaceLong-v0", 2)):
        env = gymnasium.make(env_id)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs) and len(info["task"].targets) == n_targets
        obs, *_ = env.step(env.action_space.sample())
        env.close()


def test_place_bbox_is_where_the_expert_puts_each_target(long_env):
    """place_bbox(i): the box of target i put down at the expert's slot. After a `long` expert episode each placed
    target lies there (1-2 px off: the expert's jitter and the object's height), the two slots lie apart, and the
    second one is opposite the first target's resting place, not a fixed spot."""
    centre = lambda b: (np.asarray(b[:2]) + b[2:]) / 2
    obs, info = long_env.reset(seed=3)
    expert = sim.ScriptedExpert(long_env, seed=3)
    for _ in range(long_env.max_steps):
        obs, _, terminated, truncated, info = long_env.step(expert.act(obs))
        if terminated or truncated:
            break
    assert info["success"]
    task = long_env.task
    place = [long_env.place_bbox(i) for i in range(2)]
    for i, name in enumerate(task.targets):
        assert np.linalg.norm(centre(place[i]) - centre(long_env.bbox(name))) < 0.03
    assert np.linalg.norm(centre(place[0]) - centre(place[1])) > 0.06
    c = long_env.body_pos(task.container)
    long_env.place(task.targets[0], [c[0] + 0.03, c[1], c[2] + sim.PLACE_Z])    # the first one moved aside
    sim.mujoco.mj_forward(long_env.model, long_env.data)
    moved = long_env.place_bbox(1)
    assert centre(moved)[0] < centre(long_env.bbox(task.targets[0]))[0] - 0.05  # the free spot moved with it


def test_second_slot_keeps_its_distance_from_where_the_first_came_to_rest(monkeypatch):
    """slot_offset: the second target goes opposite the first, SLOT_APART from it, but between SLOT_FIRST and SLOT_MAX
    from the centre. With the defaults (SLOT_MAX = SLOT_FIRST) it is always SLOT_FIRST from the centre."""
    first = sim.slot_offset(2, 0, np.zeros(2))
    assert np.allclose(first, [0, -sim.SLOT_FIRST])
    for rel in ([0, -0.032], [0, -0.015], [0.01, 0.0]):
        second = sim.slot_offset(2, 1, np.array(rel))
        assert np.isclose(np.linalg.norm(second), sim.SLOT_FIRST) and np.dot(second, rel) < 0
    monkeypatch.setattr(sim, "SLOT_FIRST", 0.036)
    monkeypatch.setattr(sim, "SLOT_APART", 0.072)
    monkeypatch.setattr(sim, "SLOT_MAX", 0.042)
    near = np.array([0, -0.015])                 # the first came to rest nearer the centre than its slot
    assert np.allclose(sim.slot_offset(2, 1, near), [0, 0.042])                     # as far away as allowed
    assert np.allclose(sim.slot_offset(2, 1, np.array([0, -0.036])), [0, 0.036])   # 7.2 cm apart
    assert np.allclose(sim.slot_offset(2, 1, np.array([[0, -0.05]] * 3)), [[0, 0.036]] * 3)   # never nearer


def test_single_spot_sends_the_single_target_where_long_puts_its_first(env, monkeypatch):
    """SINGLE_AT_FIRST (LARA_SINGLE_SPOT=first): the `single` target's slot, the expert's placement and place_bbox are
    long's first spot, SLOT_FIRST before the centre, instead of the centre."""
    assert np.allclose(sim.slot_offset(1, 0, np.zeros(2)), 0)
    monkeypatch.setattr(sim, "SINGLE_AT_FIRST", True)
    assert np.allclose(sim.slot_offset(1, 0, np.zeros(2)), [0, -sim.SLOT_FIRST])
    assert sim.run_expert_episode(env, 5)[0]
    rel = env.body_pos(env.task.targets[0])[:2] - env.body_pos(env.task.container)[:2]
    assert np.linalg.norm(rel - [0, -sim.SLOT_FIRST]) < 0.008          # set down at the spot, not the centre (3.2 cm)
    box = env.place_bbox(0)
    target = env.bbox(env.task.targets[0])
    assert np.abs((box[:2] + box[2:]) / 2 - (target[:2] + target[2:]) / 2).max() < 0.03


def test_a_misspelt_single_spot_is_refused():
    """LARA_SINGLE_SPOT takes 'centre' or 'first'; anything else stops at import with a message, not a silent centre."""
    import os
    import subprocess
    import sys
    env = {**os.environ, "LARA_SINGLE_SPOT": "frist"}
    run = subprocess.run([sys.executable, "-c", "import sim"], env=env, capture_output=True, text=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert run.returncode != 0 and "use 'centre' (the default) or 'first'" in run.stderr
