"""data.py: demonstrations with automatic CoT annotations, and the stage-specific sequences and batches.

Paper: section "Data Collection" and appendix "Details of Data Pipeline". The pipeline is "anchor first, generate
later", with the simulator's ground truth standing in for the paper's models:

  * semantic anchor: the manipulated object(s) and the container, read from the Task (paper: Qwen3-VL on the first
    frame and the instruction);
  * temporal anchors: each trajectory is cut into atomic stages (reach, grasp, carry, release, retreat; one round
    per target in `long`) at the changes of the gripper state, with keyframes at the boundaries;
  * a subtask sentence per segment that names the object (paper: Qwen3-VL on the keyframes);
  * the manipulated object's bbox in every frame from the camera projection (paper: GroundingDINO + SAM3);
  * motion reasoning from the end-effector trajectory: the global direction to the segment's goal and the local
    motion to the next step, as direction words, plus the gripper state.

All of it is computed from the recorded trajectory (states, actions, object positions), never from the expert's
internal phase, which is stored so that the tests can check the segmentation against it. One option of Stage III
reads the phase (steer_frames: which chunks --place-shift may relabel); the annotation never does.

Directions (sim.py's frame, camera at -y looking toward +y): +y forward / -y backward (image up / down),
+x right / -x left (image right / left), +z upper / -z lower.

The dataset file is one .npz of plain arrays (np.load(..., allow_pickle=False)): per step images (uint8 64x64),
states [ee xyz, gripper opening], actions, the annotations (segment, gripper state, bbox, cot_subtask, cot_bbox,
cot_reasoning) and the ground truth they came from (object and container positions, object bboxes, the expert's
phase); per episode the seed, the instruction and the object names; episode_starts; format_version.

Seeds: training episodes use seeds 0, 1, 2, ... (`--seed-start`; an episode the expert fails is skipped and the next
seed is used); evaluation uses seeds from EVAL_SEED_START = 1_000_000 upward. collect() asserts that the ranges never
meet. Training data leave out sim.HOLDOUT's combinations (split "train") so that eval.py can test generalisation.

    python data.py --suite single --out data/single.npz    # 2400 episodes: collect, annotate, write one .npz
    python data.py --fast-report data/single.npz                         # FAST tokens per chunk vs H x D
    python data.py --bench-batch data/single.npz                         # time to load, and to build a batch of 32
"""
import argparse
import collections
import itertools
import multiprocessing
import os
import time
import zipfile

import numpy as np
import torch

import sim
from model import ACT, IMG_NEXT, MAX_MEMORY, PAD, TEXT, THINK, FastTokenizer, TextTokenizer, loc_word

FORMAT_VERSION = 3          # 2: BBox as location words; 3: the roles laid out in random order (sim.sample_task),
                            # the last frame's local motion read from the state after it (annotate)
EVAL_SEED_START = 1_000_000
TAKEOVER_SEED_START = 200_000    # recovery episodes (eval.py --takeover): training layouts the demos do not use
FUMBLE_SEED_START = 300_000      # recovery episodes after a botched grasp (data.py --fumble): the same, further on
HORIZON = 8                # action chunk length H (paper: 8 on LIBERO)
N_IMG_NEXT = 16            # <img_next> tokens per sequence (paper: 16)
OPEN_LEVEL = 0.95          # gripper opening at which the gripper counts as open again
GLOBAL_DEAD_ZONE = 0.01    # metres: closer than this to the segment's goal along an axis is "no motion"
LOCAL_DEAD_ZONE = 0.25 * sim.MAX_DELTA   # metres per step: slower than this along an axis is "still"
MINOR = 1 / 3              # an axis is named only if it is at least this fraction of the largest one
# The state is normalised to [-1, 1] by the workspace limits (fixed numbers, so nothing to fit or to lose).
STATE_STATS = {"low": [*map(float, sim.EE_LOW), 0.0], "high": [*map(float, sim.EE_HIGH), 1.0]}


DEFAULT_EPISODES = {"single": 2400, "long": 600}   # 600 / 150 until the tenth round (EXPERIMENTS.md)


def check_eval_seeds(seed_start):
    """Refuse an evaluation that would start below EVAL_SEED_START, on the demonstrations' layouts."""
    if seed_start < EVAL_SEED_START:
        raise ValueError(f"evaluation seeds start at {EVAL_SEED_START} (below it lie the training layouts), got "
                         f"{seed_start}")
    return seed_start


def regenerate_hint(path):
    """How to make the dataset file at path again, guessed from its name (the repo's commands name their files so)."""
    name = os.path.basename(path)
    suite = "long" if "long" in name else "single"
    if "takeover" in name:      # recovery data: a trained policy drives, the expert finishes (eval.py --takeover)
        return f"run python eval.py --takeover {path} --ckpt <the policy's ckpt.pt> --suite {suite} to regenerate it"
    noise = " --dart-noise <the noise it had>" if "dart" in name else ""
    noise += " --fumble" if "fumble" in name else ""
    return f"run python data.py --suite {suite}{noise} --out {path} to regenerate it"


# ----------------------------------------------------------------------------------------------------------------
# 1. Collection with the scripted expert
# ----------------------------------------------------------------------------------------------------------------
def record_episode(env, seed, noise=0.0, policy=None, takeover=0, fumble=False):
    """One seeded expert episode, recorded per step (the observation before the action). None if it failed.

    noise > 0 is DART (Laskey et al. 2017): the env executes the expert's action plus Gaussian noise of that std on
    the motion, but the expert's own action is what gets recorded, so the data show how to recover from a drift.

    policy (an object with reset(instruction) and act(obs)) drives the first `takeover` steps unrecorded, then the
    expert takes over from wherever the policy left the world (ScriptedExpert.resume) and only its part is recorded:
    the states a trained policy reaches, with the expert's way out of them (DAgger, Ross et al. 2011, with the expert
    finishing the episode instead of labelling the policy's actions). None if the policy succeeded before.
    The episode's release_start is ReleaseMemory's state (state()) before its first recorded step, after the
    policy's unrecorded part (all zeros without a policy): its memory labels go on from there, a release under way
    at the takeover included, exactly as one memory over the whole episode would count.

    fumble: the policy is sim.FumblingExpert (one grasp botched, the empty hand raised), which drives until it hands
    over; the recorded part is how the expert gets out of that state."""
    obs, info = env.reset(seed=seed)
    task, expert, memory = info["task"], sim.ScriptedExpert(env, seed=seed), ReleaseMemory()
    if fumble:
        policy, takeover = sim.FumblingExpert(env, seed=seed), env.max_steps
    if policy is not None:
        if hasattr(policy, "reset"):
            policy.reset(info["instruction"])
        for _ in range(takeover):
            if getattr(policy, "hand_over", False):
                break
            memory.observe(obs["state"][3])
            a = policy.act(obs)
            memory.command(bool(a[3] > 0))
            obs, _, terminated, truncated, info = env.step(a)
            if terminated or truncated:
                return None
        if fumble and not policy.hand_over:
            return None
        expert.resume()
    rng = np.random.default_rng([seed, 7])
    rec = {k: [] for k in ("images", "states", "actions", "phases", "expert_target", "object_pos", "container_pos",
                           "object_bboxes", "container_bbox")}
    for _ in range(env.max_steps):
        a = expert.act(obs)
        rec["images"].append(obs["image"])
        rec["states"].append(obs["state"])           # [ee x, y, z, gripper opening]: the ee and the gripper
        rec["actions"].append(a)
        rec["phases"].append(expert.phase)           # for the tests only; the annotator never reads it
        rec["expert_target"].append(expert.target_index)
        rec["object_pos"].append([env.body_pos(n) for n in task.targets])
        rec["container_pos"].append(env.body_pos(task.container))
        rec["object_bboxes"].append([env.bbox(n) for n in task.targets])
        rec["container_bbox"].append(env.bbox(task.container))
        executed = a.copy()
        if noise > 0:
            executed[:3] = np.clip(a[:3] + rng.normal(0, noise, 3), -1, 1)
        obs, _, terminated, truncated, info = env.step(executed)
        if terminated or truncated:
            break
    if not info["success"]:
        return None
    ep = {k: np.asarray(v, np.float32 if k in ("object_pos", "container_pos", "object_bboxes", "container_bbox")
                        else None)
          for k, v in rec.items()}
    ep["task"], ep["seed"], ep["release_start"] = task, seed, memory.state()
    ep["final_state"] = obs["state"]             # after the last action: the last frame's local motion (annotate)
    return ep


def annotated_episodes(env, seeds, noise=0.0, policy=None, takeover=(0, 0), fumble=False):
    """record_episode of each seed in env, annotated (None where it failed), then env closed. With a policy, each
    seed's takeover step is drawn from takeover = [low, high). Each reset is complete, so the order does not matter."""
    try:
        for seed in seeds:
            steps = int(np.random.default_rng([seed, 11]).integers(*takeover)) if policy is not None else 0
            ep = record_episode(env, seed, noise, policy, steps, fumble)
            if ep is not None:
                ep.update(annotate_episode(ep))
            yield ep
    finally:
        env.close()


def collection_env(suite, split, takeover=False):
    """The env of a collection; a takeover or recovery episode gets twice the step limit, so that the expert has its
    own full budget left after the unrecorded start."""
    return sim.PickPlaceEnv(suite=suite, holdout=sim.HOLDOUT, split=split,
                            max_steps=2 * sim.MAX_STEPS[suite] if takeover else None)


def collect_seeds(suite, split, noise, seeds, fumble=False):
    """The expert's annotated episodes of these seeds (a worker's block in expert_episodes)."""
    return list(annotated_episodes(collection_env(suite, split, fumble), seeds, noise, fumble=fumble))


SPAWN_MIN = 100     # episodes; 50 `single` ones took 9.5 s in one process and 11.0 s in two, 100 took 13.0 and 11.2


def expert_episodes(suite, split, noise, seed_start, workers, block=25, fumble=False):
    """The expert's annotated episodes (None where it failed) of seeds seed_start, seed_start + 1, ... in order,
    computed in blocks of seeds by `workers` processes (spawned, so that no MuJoCo or torch state is shared), a few
    blocks ahead of the reader. Each episode depends on its seed alone, so any number of workers gives the same."""
    if workers <= 1:
        yield from annotated_episodes(collection_env(suite, split, fumble), itertools.count(seed_start), noise,
                                      fumble=fumble)
        return
    pool = multiprocessing.get_context("spawn").Pool(workers)
    starts, pending = itertools.count(seed_start, block), collections.deque()
    try:
        while True:
            while len(pending) < 2 * workers:
                a = next(starts)
                pending.append(pool.apply_async(collect_seeds, (suite, split, noise, range(a, a + block), fumble)))
            yield from pending.popleft().get()
    finally:
        # the blocks in flight finish before the pool closes: Pool.terminate() (what `with Pool()` does on exit)
        # with tasks in flight can deadlock in CPython, and did here once, in the test suite
        for r in pending:
            r.wait(timeout=600)
        if all(r.ready() for r in pending):
            pool.close()
        else:                   # a worker hung for ten minutes: nothing better is left
            pool.terminate()
        pool.join()


def collect(suite="single", n_episodes=200, seed_start=0, split="train", verbose=True, noise=0.0, policy=None,
            takeover=(0, 0), workers=1, fumble=False):
    """n successful expert episodes from seeds seed_start, seed_start + 1, ..., each annotated (noise: DART), the
    expert's collected by `workers` processes (the same episodes for any number).
    With a policy, each episode is a takeover (record_episode) after a number of policy steps drawn per seed from
    takeover = [low, high); the episode limit is doubled, so that the expert has its own full budget left.
    fumble: each episode is a recovery after a botched grasp (record_episode), recorded from the hand-over on."""
    if policy is None:
        # a spawned worker first imports torch and MuJoCo (seconds): below SPAWN_MIN episodes one process is faster
        stream = expert_episodes(suite, split, noise, seed_start, workers if n_episodes >= SPAWN_MIN else 1,
                                 fumble=fumble)
    else:
        stream = annotated_episodes(collection_env(suite, split, takeover=True), itertools.count(seed_start), noise,
                                    policy, takeover)
    episodes, seed, t0, last_print = [], seed_start, time.time(), 0.0
    while len(episodes) < n_episodes:
        assert seed < EVAL_SEED_START, f"training seed {seed} reached the evaluation seeds (>= {EVAL_SEED_START})"
        ep = next(stream)
        if ep is not None:
            episodes.append(ep)
        seed += 1
        done, now = len(episodes), time.time()
        if verbose and (now - last_print > 2 or done == n_episodes):
            left = (now - t0) / max(done, 1) * (n_episodes - done)
            print(f"episode {done}/{n_episodes}: seed {seed - 1}, {seed - seed_start - done} failed, "
                  f"{now - t0:.1f}s, {left:.0f}s left", flush=True)
            last_print = now
    stream.close()
    if verbose:
        steps = sum(len(ep["actions"]) for ep in episodes)
        agree = np.mean(np.concatenate([ep["segment"] == expert_segments(ep["phases"], ep["expert_target"],
                                                                         len(ep["task"].targets)) for ep in episodes]))
        print(f"collected {n_episodes} {suite} episodes ({steps} steps, seeds {seed_start}..{seed - 1}, "
              f"{seed - seed_start - n_episodes} failed and skipped) in {time.time() - t0:.1f}s; "
              f"segments agree with the expert's phases on {agree:.1%} of frames")
    return episodes


# ----------------------------------------------------------------------------------------------------------------
# 2. The annotation pipeline (paper, appendix "Details of Data Pipeline")
# ----------------------------------------------------------------------------------------------------------------
def gripper_states(opening, close_cmd, ee):
    """Per step "open" | "closing" | "closed" | "opening", from the gripper command, the measured opening and the hand.

    A close command starts "closing"; it becomes "closed" once the opening has stopped falling (the fingers rest on
    the object) and the hand moves on. An open command starts "opening"; it becomes "open" once the opening is back
    above OPEN_LEVEL and the hand moves on (at once if the fingers were shut on nothing: nothing is released). The
    hand holds still while the gripper acts (and squeezes), so "moves on" marks the end of the grasp or release.
    Within one command the state changes once: noise cannot make it flicker.
    """
    T, out, done = len(opening), [], False
    for t in range(T):
        if t == 0 or close_cmd[t] != close_cmd[t - 1]:
            # already open (as after reset), or shut on nothing (a missed grasp): no release, the reach goes on
            done = not close_cmd[t] and (opening[t] >= OPEN_LEVEL or opening[t] < HOLD_LEVEL)
        nxt = min(t + 1, T - 1)
        moving = np.abs(ee[nxt] - ee[t]).max() > LOCAL_DEAD_ZONE
        settled = opening[nxt] >= opening[t] - 0.01 if close_cmd[t] else opening[t] >= OPEN_LEVEL
        done = done or (settled and moving)
        out.append(("closed" if done else "closing") if close_cmd[t] else ("open" if done else "opening"))
    return out


def segment(gripper, ee, object_pos):
    """Temporal anchors: [(kind, start, end, target index)] with end exclusive; the boundaries are the keyframes.

    Each run of one gripper state is a segment: closing = grasp, closed = carry, opening = release, and open = reach
    when a grasp follows it (in `long` the stretch between two objects is the reach toward the next one) or retreat
    after the last release. The target of a grasp is the target object nearest to the gripper when it starts.
    """
    runs, start = [], 0
    for t in range(1, len(gripper) + 1):
        if t == len(gripper) or gripper[t] != gripper[start]:
            runs.append((gripper[start], start, t))
            start = t
    kind_of = {"closing": "grasp", "closed": "carry", "opening": "release"}
    segs, target = [], 0
    for i, (state, s, e) in enumerate(runs):
        if state == "open":
            nxt = next((r for r in runs[i:] if r[0] == "closing"), None)
            if nxt is None:
                segs.append(("retreat", s, e, target))
                continue
            target = int(np.argmin(np.linalg.norm(object_pos[nxt[1]] - ee[nxt[1]], axis=1)))
            segs.append(("reach", s, e, target))
        else:
            if state == "closing":
                target = int(np.argmin(np.linalg.norm(object_pos[s] - ee[s], axis=1)))
            segs.append((kind_of[state], s, e, target))
    return segs


def direction_words(delta, dead_zone):
    """(3,) xyz displacement -> "forward-left and lower", "right", "upper", ... or "still".

    An axis is named when it moves more than dead_zone and at least MINOR of the largest axis."""
    d = np.asarray(delta, float)
    big = (np.abs(d) > dead_zone) & (np.abs(d) >= MINOR * np.abs(d).max())
    horizontal = []
    if big[1]:
        horizontal.append("forward" if d[1] > 0 else "backward")
    if big[0]:
        horizontal.append("right" if d[0] > 0 else "left")
    words = "-".join(horizontal)
    if big[2]:
        vertical = "upper" if d[2] > 0 else "lower"
        words = f"{words} and {vertical}" if words else vertical
    return words or "still"


def reasoning_text(ee_now, ee_next, goal, gripper):
    """Motion reasoning: global direction to the segment's goal, local motion to the next step, gripper state."""
    g = direction_words(goal - ee_now, GLOBAL_DEAD_ZONE)
    local = direction_words(ee_next - ee_now, LOCAL_DEAD_ZONE)
    g = "stay still" if g == "still" else f"progress {g}"
    local = "it is still" if local == "still" else f"it is moving {local}"
    return f"globally the gripper should {g}, locally {local}; the gripper is {gripper}"


def subtask_text(kind, obj, container):
    """The subtask sentence of one segment, naming the object (and the container)."""
    into = "onto" if container.endswith("plate") else "into"
    return {"reach": f"reach toward the {obj}", "grasp": f"grasp the {obj}",
            "carry": f"carry the {obj} toward the {container}", "release": f"release the {obj} {into} the {container}",
            "retreat": f"retreat from the {container}"}[kind]


def bbox_text(box):
    """[x1 y1 x2 y2] in [0, 1] -> "BBox: [<loc9><loc33><loc14><loc38>]." (one location word per coordinate)."""
    return "BBox: [" + "".join(loc_word(v) for v in box) + "]."


def annotate(states, actions, object_pos, object_bboxes, obj_names, container_name, final_state=None):
    """The CoT annotations of one trajectory: per step the segment, its target, the gripper state and the three
    CoT parts "Subtask: ...", "BBox: [...]", "Reasoning: ..." (the format of DESIGN.md, "The sequence").

    states (T, 4), actions (T, 4), object_pos (T, K, 3), object_bboxes (T, K, 4); obj_names: K target phrases.
    final_state (4,): the state after the last action, from which the last frame's local motion is read (without
    it the last frame is "still", whatever its action did)."""
    ee, T = states[:, :3].astype(np.float64), len(states)
    ee_after = np.concatenate([ee[1:], ee[-1:] if final_state is None else np.asarray(final_state[None, :3], float)])
    gripper = gripper_states(states[:, 3], actions[:, 3] > 0, ee)
    out = {k: [] for k in ("segment", "segment_target", "bbox", "cot_subtask", "cot_bbox", "cot_reasoning")}
    for kind, s, e, k in segment(gripper, ee, object_pos):
        goal = ee[min(e, T - 1)]                       # the ee position at the segment's end keyframe
        sub = subtask_text(kind, obj_names[k], container_name)
        for t in range(s, e):
            box = np.round(object_bboxes[t, k], 4)
            out["segment"].append(kind)
            out["segment_target"].append(k)
            out["bbox"].append(box)
            out["cot_subtask"].append(f"Subtask: {sub}.")
            out["cot_bbox"].append(bbox_text(box))
            out["cot_reasoning"].append(f"Reasoning: {reasoning_text(ee[t], ee_after[t], goal, gripper[t])}.")
    out = {k: np.asarray(v) for k, v in out.items()}
    out["gripper"] = np.asarray(gripper)
    return out


# The expert's phases as segments, only to check the annotator against (in `long` the stretch between two objects,
# the expert's retreat and the next reach, is one reach segment).
PHASE_TO_SEGMENT = {"reach": "reach", "descend": "reach", "close": "grasp", "lift": "carry", "carry": "carry",
                    "lower": "carry", "open": "release", "retreat": "retreat"}


HOLD_STEPS, HOLD_LEVEL = 4, 0.3   # fingers told to close this many steps running, still this open: they hold something


class ReleaseMemory:
    """The one memory a policy may keep (stage3_flow.py --memory; not in the paper, whose policy acts on the current
    frame alone): how many times so far its hand has held something and let it go. It is counted from the robot's
    own measurements and commands only: the fingers told to close HOLD_STEPS steps running and still at least
    HOLD_LEVEL open rest on something (an object holds them at about 0.66; closed on nothing they reach 0 in 3
    steps), and the hand has let it go once the fingers are open again (OPEN_LEVEL) after an open command. Nothing
    of the sim's truth goes in, so a policy counts in closed loop exactly as the demonstrations are labelled (it also
    counts an object dropped outside the container). The VLM does not see whether the first object of `long` lies
    in the container (EXPERIMENTS.md, fifteenth round); this count tells which of the named targets is current.

    Per step: observe(opening) -> the count that this step's query reads; then command(close) with the step's
    gripper command."""

    def __init__(self, state=(0, 0, 0, 0)):
        """state: what state() returned, to go on counting where another memory stopped (a takeover episode)."""
        self.count, self.closed_for, holding, letting_go = (int(v) for v in state)
        self.holding, self.letting_go, self.opening = bool(holding), bool(letting_go), 1.0

    def state(self):
        """[count, closed_for, holding, letting_go]: all that the next observe and command read."""
        return [self.count, self.closed_for, int(self.holding), int(self.letting_go)]

    def observe(self, opening):
        self.opening = float(opening)
        if self.holding and self.opening < HOLD_LEVEL:    # shut on nothing: what slipped out was not let go
            self.holding = False
        if self.letting_go and self.opening >= OPEN_LEVEL:
            self.count, self.letting_go = self.count + 1, False
        return min(self.count, MAX_MEMORY)

    def shut_on_nothing(self):
        """The fingers told to close HOLD_STEPS steps running are shut past HOLD_LEVEL at the last observe: they
        missed what they went for, or it slipped out (eval.Policy's grasp check)."""
        return self.closed_for >= HOLD_STEPS and self.opening < HOLD_LEVEL

    def command(self, close):
        if close:
            self.closed_for += 1
            self.holding = self.holding or (self.closed_for >= HOLD_STEPS and self.opening >= HOLD_LEVEL)
        else:
            self.letting_go = self.letting_go or self.holding
            self.closed_for, self.holding = 0, False


def releases(opening, close_cmd, start=(0, 0, 0, 0)):
    """ReleaseMemory's count at every step of one episode: opening (T,) measured, close_cmd (T,) bool -> (T,) int;
    start: the memory's state before the first step (a takeover episode's release_start)."""
    mem, out = ReleaseMemory(start), np.zeros(len(opening), np.int64)
    for t, (o, c) in enumerate(zip(opening, close_cmd)):
        out[t] = mem.observe(o)
        mem.command(bool(c))
    return out


def release_counts(d):
    """releases() of every episode of a loaded dataset, concatenated: (T,) int."""
    s = d["episode_starts"]
    return np.concatenate([releases(d["states"][a:b, 3], d["actions"][a:b, 3] > 0, n)
                           for a, b, n in zip(s[:-1], s[1:], d["release_start"])]
                          + [np.zeros(0, np.int64)])


def expert_segments(phases, expert_target, n_targets):
    return np.array([("reach" if p == "retreat" and k < n_targets - 1 else PHASE_TO_SEGMENT[p])
                     for p, k in zip(phases, expert_target)])


def annotate_episode(ep):
    task = ep["task"]
    return annotate(ep["states"], ep["actions"], ep["object_pos"], ep["object_bboxes"],
                    [task.names[n] for n in task.targets], task.names[task.container], ep.get("final_state"))


# ----------------------------------------------------------------------------------------------------------------
# 3. The dataset file: one .npz, plain arrays only (np.load(..., allow_pickle=False))
# ----------------------------------------------------------------------------------------------------------------
PER_STEP = ("images", "states", "actions", "phases", "expert_target", "object_pos", "container_pos", "object_bboxes",
            "container_bbox", "segment", "segment_target", "gripper", "bbox", "cot_subtask", "cot_bbox",
            "cot_reasoning")
PER_EPISODE = ("seeds", "instructions", "target_names", "container_names", "release_start")


def save_dataset(path, episodes, suite):
    arrays = {k: np.concatenate([ep[k] for ep in episodes]) for k in PER_STEP}
    arrays["episode_starts"] = np.cumsum([0] + [len(ep["actions"]) for ep in episodes])
    arrays["seeds"] = np.array([ep["seed"] for ep in episodes])
    arrays["release_start"] = np.array([ep.get("release_start", ReleaseMemory().state()) for ep in episodes],
                                       np.int64).reshape(len(episodes), 4)
    arrays["instructions"] = np.array([ep["task"].instruction for ep in episodes])
    arrays["target_names"] = np.array([[ep["task"].names[n] for n in ep["task"].targets] for ep in episodes])
    arrays["container_names"] = np.array([ep["task"].names[ep["task"].container] for ep in episodes])
    arrays["format_version"], arrays["suite"] = np.array(FORMAT_VERSION), np.array(suite)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)   # a crash while writing never leaves a half-written file under the real name


_LOADED = {}     # the last datasets loaded in this process, read-only: (path, size, mtime) of each file -> arrays


def load_dataset(path):
    """The arrays of a dataset file as a dict (plus "episode": the episode index of every step).
    Several files separated by commas ("data/single.npz,data/long.npz") are concatenated into one.
    A missing, corrupt, truncated or wrong-version file raises with what to do.
    A process that loads the same unchanged files again (Stage I fits its tokenizers on them, then builds its
    sequences; eval.py --pipeline trains a dozen stages) gets the arrays of the first load, which are read-only so
    that no caller can change them for the next."""
    paths = path.split(",")
    for p in paths:
        if not os.path.exists(p):
            raise FileNotFoundError(f"dataset {p} not found: {regenerate_hint(p)}")
    stats = [os.stat(p) for p in paths]
    key = tuple((os.path.abspath(p), st.st_size, st.st_mtime_ns) for p, st in zip(paths, stats))
    if key not in _LOADED:
        # the images of all the files are decompressed straight into one array: no second copy of them to merge, and
        # in a fifth of np.load's time (EXPERIMENTS.md, fortieth round)
        shapes = [_image_shape(p) for p in paths]
        images = np.empty((sum(s[0] for s in shapes),) + tuple(shapes[0][1:]), np.uint8)
        ds, at = [], 0
        for p in paths:
            ds.append(_load_file(p, images[at:]))
            at += len(ds[-1]["images"])
        d = merge_datasets(ds, images=images) if len(ds) > 1 else ds[0]
        for a in d.values():
            a.setflags(write=False)
        while len(_LOADED) >= 2:                      # the images are about 2 GB for the pipeline's two files
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[key] = d
    return dict(_LOADED[key])


def _image_shape(path):
    """The shape of a dataset file's images, read from their header alone; (0,) where the file has none or cannot
    be read (_load_file then says what is wrong with it)."""
    try:
        with zipfile.ZipFile(path) as zf, zf.open("images.npy") as f:
            return _npy_header(f)[0]
    except Exception:
        return (0,)


def _npy_header(f):
    """(shape, dtype) from the header of an .npy stream, which it leaves at the first byte of the data."""
    version = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read(f)
    if fortran:
        raise ValueError("a Fortran-ordered array")
    return shape, dtype


def _read_images(path, out, chunk=1 << 24):
    """Decompress the images of a dataset file into the front of out (uint8, the file's frames fit in it) in chunks
    of 16 MB, so that no temporary as large as the images is made; returns the filled part of out."""
    with zipfile.ZipFile(path) as zf, zf.open("images.npy") as f:
        shape, dtype = _npy_header(f)
        if dtype != np.uint8 or shape[1:] != out.shape[1:] or shape[0] > len(out):
            raise ValueError(f"images of shape {shape} and type {dtype}, not uint8 frames of {out.shape[1:]}")
        part = out[:shape[0]]
        flat, at = memoryview(part.reshape(-1)), 0
        while at < len(flat):
            n = f.readinto(flat[at:at + chunk])
            if not n:
                raise ValueError(f"images.npy ends after {at} of {len(flat)} bytes")
            at += n
        if f.read(1):                 # (zipfile checks the member's CRC as its last byte is read, as for np.load)
            raise ValueError(f"images.npy holds more than the {shape} of its header")
    return part


def _load_file(path, images):
    """The arrays of one dataset file that load_dataset has found to exist, checked for version and completeness;
    its images are decompressed into the front of `images` (load_dataset's array for all the files)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files if k != "images"}
            has_images = "images" in z.files      # (a file without them fails the check below)
        if has_images:
            d["images"] = _read_images(path, images)
    except Exception as e:  # zip, zlib, header and pickle errors all mean the same thing here
        raise ValueError(f"dataset {path} is corrupt or truncated ({type(e).__name__}: {e}): "
                         f"{regenerate_hint(path)}") from None
    version = d["format_version"].item() if "format_version" in d and d["format_version"].size == 1 else None
    if version != FORMAT_VERSION:
        raise ValueError(f"dataset {path} has format version {version}, this data.py reads version {FORMAT_VERSION}: "
                         f"{regenerate_hint(path)}")
    starts = d.get("episode_starts", np.zeros(1, int))
    if "release_start" not in d:      # written before takeover episodes kept it: every episode starts at 0
        d["release_start"] = np.zeros((len(starts) - 1, 4), np.int64)
    missing = [k for k in PER_STEP + PER_EPISODE + ("episode_starts", "suite") if k not in d]
    if missing or any(len(d[k]) != starts[-1] for k in PER_STEP if k in d) or \
            any(len(d[k]) != len(starts) - 1 for k in PER_EPISODE if k in d):
        raise ValueError(f"dataset {path} is inconsistent (missing {missing} or arrays of the wrong length): "
                         f"{regenerate_hint(path)}")
    d["episode"] = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    return d


def merge_datasets(ds, images=None):
    """Concatenate loaded datasets (e.g. the single and long suites) episode by episode. Per-target arrays of the
    single suite (one target) are padded to the long suite's two targets with NaN (numbers) or "" (names).
    images: the images of all of them, already in one array (load_dataset reads them into it)."""
    def cat(key):
        if key == "images" and images is not None:
            assert len(images) == sum(len(d["images"]) for d in ds)
            return images
        arrays = [d[key] for d in ds]
        if arrays[0].ndim < 2 or key in ("images", "release_start"):     # not per target
            return np.concatenate(arrays)
        width = max(a.shape[1] for a in arrays)
        fill = "" if arrays[0].dtype.kind == "U" else np.nan
        return np.concatenate([np.pad(a, [(0, 0), (0, width - a.shape[1])] + [(0, 0)] * (a.ndim - 2),
                                      constant_values=fill) for a in arrays])
    out = {k: cat(k) for k in PER_STEP + PER_EPISODE}
    offsets = np.cumsum([0] + [d["episode_starts"][-1] for d in ds])
    out["episode_starts"] = np.concatenate([[0]] + [d["episode_starts"][1:] + o for d, o in zip(ds, offsets)])
    out["suite"] = np.array(",".join(str(d["suite"]) for d in ds))
    out["format_version"] = np.array(FORMAT_VERSION)
    out["episode"] = np.repeat(np.arange(len(out["seeds"])), np.diff(out["episode_starts"]))
    return out


# ----------------------------------------------------------------------------------------------------------------
# 4. Sequences and batches (DESIGN.md, "The sequence"; the batch keys are those model.py reads)
# ----------------------------------------------------------------------------------------------------------------
def normalize_state(state, stats=STATE_STATS):
    """[ee xyz, opening] -> [-1, 1] by the workspace limits (float32, any leading shape)."""
    lo, hi = np.asarray(stats["low"]), np.asarray(stats["high"])
    return (2 * (np.asarray(state, np.float64) - lo) / (hi - lo) - 1).astype(np.float32)


def action_chunks(actions, episode_starts, horizon=HORIZON):
    """(T, 4) actions -> (T, H, 4) raw chunks a[t:t+H], padded past the episode's end by its final action with zero
    motion (the gripper command held, the arm still)."""
    out = np.empty((len(actions), horizon, actions.shape[1]), np.float32)
    for s, e in zip(episode_starts[:-1], episode_starts[1:]):
        last = actions[e - 1].copy()
        last[:3] = 0.0
        padded = np.concatenate([actions[s:e], np.repeat(last[None], horizon, 0)])
        out[s:e] = np.lib.stride_tricks.sliding_window_view(padded, horizon, axis=0)[:e - s].transpose(0, 2, 1)
    return out


def prompt_text(instruction, memory=0):
    """instruction " @ ", with " #k" before the " @ " once the hand has let go of k things (a model trained with
    --memory-prompt: ReleaseMemory's count, which the VLM and its FiLM encoder then read; not in the paper)."""
    return instruction + (f" #{memory}" if memory else "") + " @ "


def prompt_ids(tok, instruction, memory=0):
    """[BOS] instruction " @ ": the part before the CoT, the same in every stage (with a memory: prompt_text)."""
    return [tok.bos_id] + tok.encode(prompt_text(instruction, memory))


ACTION_TEXT = " Action:"


def part_texts(d):
    """The three CoT parts of every step as they are tokenised: Subtask first (no leading space, it follows " @ "),
    BBox and Reasoning with the space that separates them from what precedes them."""
    return [d["cot_subtask"], np.char.add(" ", d["cot_bbox"]), np.char.add(" ", d["cot_reasoning"])]


# ----------------------------------------------------------------------------------------------------------------
# Grounding questions on fresh scenes (co-training, as VLAs co-train on VQA)
# ----------------------------------------------------------------------------------------------------------------
QUESTIONS = ("where is the {}", "find the {}")
QA_SEED_START = 500_000     # fresh grounding scenes: training seeds, far from the demos' and below the evaluation's
QA_BLOCK = 50_000           # scenes per block of seeds (Stage I's 3000 steps use 12,000)
QA_STAGE2_BLOCK = 5         # Stage I: blocks 0.., Stage II: 5.., Stage III: 8 and 9 (shared by its torchrun processes)
QA_STAGE3_BLOCK = 8
QA_STAGE3_BLOCKS = (EVAL_SEED_START - QA_SEED_START) // QA_BLOCK - QA_STAGE3_BLOCK   # 2: the seeds up to the evaluation's
THING_NAMES = [f"{c} {s}" for c in sim.OBJECT_COLOURS for s in sim.SHAPES] + \
              [f"{c} {k}" for c in sim.CONTAINER_COLOURS for k in sim.KINDS]


def stage3_blocks(rank, world_size):
    """(first block, blocks) of Stage III's fresh scenes for one torchrun process: QA_STAGE3_BLOCKS blocks of seeds,
    split evenly over the processes (one process: both, 100,000 scenes)."""
    blocks = QA_STAGE3_BLOCKS // world_size
    if blocks == 0:
        raise SystemExit(f"Stage III draws its fresh scenes from {QA_STAGE3_BLOCKS} blocks of seeds, one per process "
                         f"at most: run it on {QA_STAGE3_BLOCKS} processes or fewer, not {world_size}")
    return QA_STAGE3_BLOCK + rank * blocks, blocks


class GroundingQuestions:
    """Batches of "where is the {thing} @ BBox: [...]." about every object and container of fresh scenes, the
    distractors included, with the gripper put at a random place first. The expert never heads for what these ask
    about, so nothing but the named thing's pixels can answer them: they break the gripper-follows-target
    correlation of the demonstrations. Rendered on the fly (about 4 ms a scene), so no scene is seen twice.
    With task=True the first sample of each scene is its task instead: "{instruction} @ Subtask: reach toward the
    {object}. BBox: [...]." with the grounding head's maps of that object and its container, so that the instruction
    itself, not only a question, is grounded where the gripper tells nothing."""

    def __init__(self, tok, block=0, seed=0, horizon=HORIZON, task=False, place_box=False, placed=0.0, pairs=0.0,
                 memory_prompt=False, skip=0, blocks=1):
        """block: which QA_BLOCK seeds to draw scenes from (Stage I rank r: block r, Stage II: QA_STAGE2_BLOCK + r),
        so that no two users of the questions see the same scenes; seed: the choice of questions.
        task: the first sample of every scene is the scene's own task (see above), the rest are questions.
        place_box: the task sample's second box is where its target goes (sim.PickPlaceEnv.place_bbox), not the
        container's (SequenceDataset's place_box).
        placed: with task, the share of batch()'s scenes that are `long` ones with the first target already in the
        container (scene(placed=True)), whose task sample names the second target: the demonstrations show that turn
        only with the hand just back from the container, which tells it (EXPERIMENTS.md, fifteenth round).
        pairs: with task, the share of batch()'s scenes that are minimal pairs (scene(pair=True)).
        memory_prompt: a task sample's prompt says that the hand has let go of one thing once the first target is
        placed (prompt_text), as the demonstrations' prompts do for a --memory-prompt model.
        skip: the scenes of the block that a run has drawn already (a resumed run: its checkpoint's qa_scenes), so
        that it goes on with scenes it has not seen; `drawn` counts them, skip included.
        blocks: how many blocks of seeds from `block` on are this user's (Stage III: data.stage3_blocks)."""
        self.tok, self.horizon, self.task, self.place_box = tok, horizon, task, place_box
        self.memory_prompt = memory_prompt
        self.placed, self.pairs = placed, pairs
        self.envs = {s: sim.PickPlaceEnv(suite=s, holdout=sim.HOLDOUT, split="train") for s in ("single", "long")}
        self.rng = np.random.default_rng([block, seed, 11])
        self.first_seed = QA_SEED_START + QA_BLOCK * block
        self.span = QA_BLOCK * blocks
        self.next_seed = self.first_seed + skip

    @property
    def drawn(self):
        return self.next_seed - self.first_seed

    def scene(self, n_questions, placed=False, pair=False):
        """One fresh scene and up to n_questions samples about different things in it. placed: a `long` scene whose
        first target already rests in the container, where the expert puts it, so that the task sample is about the
        second target. pair: a `long` scene twice, first as it is and then with its first target placed, the hand
        and everything else unmoved: two task samples, one naming the first target and one the second, that only
        the first target's place tells apart (a minimal pair); the questions are about the placed scene."""
        env = self.envs["long" if placed or pair else "single" if self.rng.random() < 0.5 else "long"]
        if self.next_seed >= self.first_seed + self.span:   # the next block is another stage's or process's scenes
            raise RuntimeError(f"the grounding questions have drawn all {self.span} scenes of their blocks of seeds "
                               f"(many resumes?): train fewer steps, or start a fresh run")
        assert self.next_seed < EVAL_SEED_START
        info = env.reset_world(seed=self.next_seed)     # it renders once things are where they go
        self.next_seed += 1
        task = info["task"]

        def place_first():   # the first target's slot (sim.slot_offset), a little off, as the expert leaves it
            c, kind = env.body_pos(task.container), task.kind(task.container)
            x, y = c[:2] + sim.slot_offset(2, 0, np.zeros(2)) + self.rng.uniform(-0.008, 0.008, 2)
            env.place(task.targets[0], [x, y, c[2] + sim.BASE_TOP[kind] + sim.HALF], self.rng.uniform(0, np.pi))
            sim.mujoco.mj_forward(env.model, env.data)

        if placed and not pair:
            place_first()
        env.data.qpos[:3] = self.rng.uniform([-0.18, -0.15, 0.05], [0.18, 0.15, 0.2])   # unrelated to the question
        sim.mujoco.mj_forward(env.model, env.data)
        state = normalize_state(np.append(env.ee_pos(), env.gripper_opening()))

        def sample(image, prefix, parts, boxes, world=NO_WORLD):   # parts: [(ids, role)], all of them CoT text
            ids = [i for p, _ in parts for i in p]
            return {"prefix": prefix, "tokens": ids, "types": [TEXT] * len(ids), "cot_mask": [True] * len(ids),
                    "act_mask": [False] * len(ids), "role": [r for p, r in parts for _ in p], "image": image,
                    "image_next": image, "state": state, "actions": np.zeros((self.horizon, 4), np.float32),
                    "boxes": np.stack(boxes).astype(np.float32), "world": world}

        def task_sample(image, k):
            # the task itself, as a demonstration's first frame would write it, but with the gripper anywhere: the
            # Subtask and BBox of target k, the first, or the second once the first is placed (the Reasoning is
            # about a motion there is none of)
            obj, cont = task.targets[k], task.container
            subtask = f"Subtask: {subtask_text('reach', task.names[obj], task.names[cont])}."
            return {**sample(image, prompt_ids(self.tok, task.instruction, k if self.memory_prompt else 0),
                             [(self.tok.encode(subtask), 1), (self.tok.encode(" " + bbox_text(env.bbox(obj))), 2)],
                             [env.bbox(obj), env.place_bbox(k) if self.place_box else env.bbox(cont)],
                             world_points(env.body_pos(obj), env.place_point(k))),
                    "memory": k}      # the first target placed: the hand has held and let go one thing

        out = []
        if pair and self.task and n_questions > 1:
            out.append(task_sample(env.render(), 0))
            place_first()
            placed = True
        image = env.render()
        if self.task and n_questions > len(out):
            out.append(task_sample(image, 1 if placed else 0))
        for name in self.rng.permutation(list(task.names))[:n_questions - len(out)]:
            question = QUESTIONS[self.rng.integers(len(QUESTIONS))].format(task.names[name])
            box = env.bbox(name)
            # the grounding head's maps: the asked thing in the first, nothing in the container's
            answer = self.tok.encode(bbox_text(box)) + [self.tok.eos_id]
            out.append(sample(image, prompt_ids(self.tok, question), [(answer, 2)], [box, np.zeros(4)]))
        return out

    def batch(self, n, per_scene=4):
        """n questions, per_scene of them about each scene (a scene costs about 4 ms to set up and render)."""
        samples = []
        while len(samples) < n:
            placed = pair = False
            if self.task and (self.placed or self.pairs):
                u = self.rng.random()
                placed, pair = u < self.placed, self.placed <= u < self.placed + self.pairs
            samples += self.scene(min(per_scene, n - len(samples)), placed=placed, pair=pair)
        return collate(samples, self.tok.pad_id)

    def task_samples(self, n, tail, placed=0.0):
        """n fresh scenes, one sample each: the scene's task prompt followed by `tail` (the rest of a sequence, e.g.
        stage3_tail's latent block) in place of its CoT text, with the boxes of the current target and its container.
        Stage III's box readout learns on these where the gripper tells nothing (stage3_flow.py --box-fresh). A
        fraction `placed` of them are `long` scenes with the first target already placed (scene(placed=True))."""
        assert self.task, "task_samples needs GroundingQuestions(task=True)"
        return [{**self.scene(1, placed=bool(placed) and self.rng.random() < placed)[0], **tail} for _ in range(n)]


def current_after_release(d, memory):
    """The dataset d with its current target (segment_target, and the BBox label of it) moved on to the next target
    as soon as ReleaseMemory has counted the last one let go (memory, per step), not only once the release segment
    ends a few steps later: a readout that reads the count (stage3_flow.py --memory) is then never taught the first
    target's box with a count of 1."""
    n_targets = (~np.isnan(d["object_pos"][:, :, 0])).sum(1)
    k = np.maximum(d["segment_target"], np.minimum(memory, n_targets - 1))
    return {**d, "segment_target": k, "bbox": np.round(d["object_bboxes"][np.arange(len(k)), k], 4)}


def _slots(d):
    """Per step of a loaded dataset: the current target (segment_target), the container's position, and the scripted
    expert's slot for that target in the container (sim.slot_offset, without its jitter), (x, y) from its centre."""
    k, c = d["segment_target"], d["container_pos"].astype(np.float64)
    single = np.isnan(d["object_pos"][:, -1, 0]) | (d["object_pos"].shape[1] == 1)    # padded, or a single-only file
    first = d["object_pos"][:, 0, :2] - c[:, :2]
    in_long = np.where((k == 0)[:, None], sim.slot_offset(2, 0, first), sim.slot_offset(2, 1, first))
    return k, c, np.where(single[:, None], sim.slot_offset(1, 0, first), in_long)


def place_bboxes(d):
    """Per step of a loaded dataset, the box of where its current target (segment_target) goes: the scripted expert's
    slot in the container (sim.slot_offset, without its jitter), as big as the target's box
    (sim.PickPlaceEnv.slot_bbox). In `long` the second target's slot lies opposite wherever the first came to rest,
    so only the image tells it."""
    k, c, slot = _slots(d)
    env = sim.PickPlaceEnv()           # only for its camera, which never moves
    sim.mujoco.mj_forward(env.model, env.data)
    out = env.slot_bbox(c, slot, d["object_bboxes"][np.arange(len(k)), k])
    env.close()
    return out.astype(np.float32)


def world_points(target, place):
    """(..., 3) and (..., 3) in metres -> the "world" label (..., 2, 3): the current target's centre and where it goes,
    each mapped to [0, 1] by the workspace limits of the state (normalize_state maps the same limits to [-1, 1]; the
    readout's sigmoid gives [0, 1]), so that the DiT reads them in the state's frame (model.world_offsets)."""
    low, high = np.array(STATE_STATS["low"][:3]), np.array(STATE_STATS["high"][:3])
    return ((np.stack([target, place], -2) - low) / (high - low)).astype(np.float32)


def world_metres(world):
    """The inverse of world_points: a world label (..., 3) normalised as the state -> metres."""
    low, high = np.array(STATE_STATS["low"][:3]), np.array(STATE_STATS["high"][:3])
    return np.asarray(world, np.float64) * (high - low) + low


def place_points(d):
    """Per step of a loaded dataset, the world label (world_points): the current target's centre, and the point
    where the expert sets it down (its slot, PLACE_Z above the container's origin), in the table's frame."""
    k, c, slot = _slots(d)
    target = d["object_pos"][np.arange(len(k)), k].astype(np.float64)
    return world_points(target, np.concatenate([c[:, :2] + slot, c[:, 2:] + sim.PLACE_Z], 1))


STEER_PHASES = ("carry", "lower", "open")   # the expert's xy goal stays where it will set the target down


def steer_frames(d, horizon=HORIZON):
    """Per step of a loaded dataset: does the chunk from here lie wholly in the carry, lowering and release of one
    target (the expert's phases), where the expert steers in x, y toward one fixed goal, the place point less where
    the target sits in the fingers? Those chunks can be relabelled for a moved goal (steer_chunks)."""
    ok = np.isin(d["phases"], STEER_PHASES)
    same = np.ones(len(ok), bool)
    for k in range(horizon):
        j = np.minimum(np.arange(len(ok)) + k, len(ok) - 1)
        same &= ok[j] & (d["episode"][j] == d["episode"]) & (d["expert_target"][j] == d["expert_target"])
    return same


def steer_chunks(chunks, to_goal, delta):
    """The chunks (B, H, 4) of steer_frames' frames as the expert would have given them for its x, y goal moved by
    delta (B, 2) metres. to_goal (B, 2): that goal from the hand at the chunk's first frame (place point - target,
    metres). The expert moves by clip((goal - hand) / MAX_DELTA) plus its noise; the relabelled chunk keeps each
    step's residual from that rule and integrates the hand along the new actions (the hand follows its setpoint, so
    it moves MAX_DELTA per unit of action). delta = 0 gives the chunks back."""
    D, out = sim.MAX_DELTA, chunks.copy()
    hand, moved = np.zeros_like(to_goal), np.zeros_like(to_goal)
    for t in range(chunks.shape[1]):
        residual = chunks[:, t, :2] - np.clip((to_goal - hand) / D, -1, 1)
        out[:, t, :2] = np.clip(np.clip((to_goal + delta - moved) / D, -1, 1) + residual, -1, 1)
        hand, moved = hand + D * chunks[:, t, :2], moved + D * out[:, t, :2]
    return out


def stage3_tail(tok, n_think=3, img_next=True):
    """What follows the prompt in a Stage III sequence: <sot> <thinking> x n_think <eot> [IMG_NEXT x 16] (without
    img_next: no IMG_NEXT, as a --no-img-next chain has), as the tokens / types / masks / roles of a sample (the same
    as SequenceDataset(mode="stage3", img_next) writes)."""
    n_next = N_IMG_NEXT if img_next else 0
    ids = [tok.start_think_id] + [tok.think_id] * n_think + [tok.end_think_id] + [tok.img_next_id] * n_next
    types = [TEXT] + [THINK] * n_think + [TEXT] + [IMG_NEXT] * n_next
    role = [0] + list(range(1, n_think + 1)) + [0] * (1 + n_next)
    return {"tokens": ids, "types": types, "cot_mask": [False] * len(ids), "act_mask": [False] * len(ids),
            "role": role}


def fresh_tail(tok, mode, img_next=True):
    """What follows the prompt in a Stage III sequence of `mode` that has no CoT text to write: "stage3"'s latent
    block (stage3_tail, with its 16 <img_next> tokens or, without img_next, the "latent text CoT" ablation, none), or
    "nocot"'s 16 <img_next> tokens (img_next, the "latent visual CoT" ablation) or nothing (the "no CoT" one), as
    SequenceDataset(mode, img_next, actions=False) writes it. A fresh scene has no expert, so no CoT text: the
    explicit "stage1" sequences get none (ValueError)."""
    if mode == "stage3":
        return stage3_tail(tok, img_next=img_next)
    if mode != "nocot":
        raise ValueError(f"mode {mode!r}: a fresh scene has no CoT text to write; only 'stage3' and 'nocot' sequences")
    ids = [tok.img_next_id] * N_IMG_NEXT if img_next else []
    return {"tokens": ids, "types": [IMG_NEXT] * len(ids), "cot_mask": [False] * len(ids),
            "act_mask": [False] * len(ids), "role": [0] * len(ids)}


def build_tokenizers(dataset, horizon=HORIZON, scale=10.0, max_vocab=256):
    """(TextTokenizer, FastTokenizer) fitted on a training dataset (a path or load_dataset's dict)."""
    d = load_dataset(dataset) if isinstance(dataset, str) else dataset
    assert d["seeds"].max() < EVAL_SEED_START, "tokenizers are fitted on training data only"
    chunks = action_chunks(d["actions"], d["episode_starts"], horizon)
    fast = FastTokenizer(scale=scale, max_vocab=max_vocab).fit(chunks)
    texts = [prompt_text(s) for s in d["instructions"]] + [ACTION_TEXT]
    texts += [prompt_text(q.format(n)) for q in QUESTIONS for n in THING_NAMES]   # the grounding questions
    texts += [s for part in part_texts(d) for s in np.unique(part)]
    return TextTokenizer(n_action=fast.vocab_size).fit(texts), fast


def _parse_mode(mode):
    """-> (number of thinking latents or None for no thinking block, indices of the explicit CoT parts)."""
    if mode == "stage1":
        return None, (0, 1, 2)
    if isinstance(mode, (tuple, list)) and len(mode) == 2 and mode[0] == "stage2" and mode[1] in (1, 2, 3):
        return mode[1], tuple(range(mode[1], 3))
    if mode == "stage3":
        return 3, ()
    if mode == "nocot":
        return None, ()
    raise ValueError(f"mode {mode!r}: use 'stage1', ('stage2', k) with k in 1..3, 'stage3' or 'nocot'")


class SequenceDataset:
    """(episode, step) samples as token sequences of one stage, pre-tokenised once.

    mode "stage1":      [BOS] instr " @ " Subtask.. BBox.. Reasoning.. [IMG_NEXT x16] " Action:" FAST [EOS]
    mode ("stage2", k): [BOS] instr " @ " <sot> <thinking> x k <eot> + the parts not yet latent + the rest
    mode "stage3":      [BOS] instr " @ " <sot> <thinking> x 3 <eot> [IMG_NEXT x16]   (the DiT acts: no action tokens)
    mode "nocot":       [BOS] instr " @ " " Action:" FAST [EOS]
    img_next (default: True, False for "nocot") puts the 16 <img_next> tokens in (nocot + img_next = the "latent
    visual only" ablation); actions (default: False for "stage3" only) puts " Action:" FAST [EOS] in. Explicit CoT
    text with neither (the text-CoT ablation's Stage III) ends with " Action:", the end of its CoT.
    future: the frame the img_next latents predict, "next" (t+1, as the paper) or "chunk_end" (t+H), clipped to the
    episode's last frame. episodes: the episode indices to use (default all). place_box: each sample's "boxes" are
    [current target, where it goes (place_bboxes)] instead of [current target, container].
    """

    def __init__(self, d, tok, fast, mode="stage1", img_next=None, actions=None, future="next", horizon=HORIZON,
                 episodes=None, place_box=False, memory_prompt=False, memory_targets=False):
        if future not in ("next", "chunk_end"):
            raise ValueError(f"future {future!r}: use 'next' or 'chunk_end'")
        self.n_think, self.explicit = _parse_mode(mode)
        self.mode, self.tok, self.horizon = mode, tok, horizon
        self.img_next = (mode != "nocot") if img_next is None else bool(img_next)
        self.actions = (mode != "stage3") if actions is None else bool(actions)
        self.data, self.images = d, d["images"]
        self.memory = release_counts(d)          # what a --memory DiT reads: the hand's releases so far
        labels = current_after_release(d, self.memory) if memory_targets else d
        self.bbox, self.container_bbox = labels["bbox"], d["container_bbox"]   # what the grounding head must find
        if place_box:          # the "boxes" label's second box: where the target goes, not the whole container
            self.container_bbox = place_bboxes(labels)
        self.world = place_points(labels)  # the DiT's world readout's label (stage3_flow.py --world-head)
        self.steer = steer_frames(d, horizon)    # chunks stage3_flow.py --place-shift may relabel
        keep = np.ones(len(d["seeds"]), bool) if episodes is None else np.isin(np.arange(len(d["seeds"])), episodes)
        self.index = np.flatnonzero(keep[d["episode"]])                    # global step of each sample
        self.episode = d["episode"]
        self.t_in_episode = (np.arange(len(self.episode)) - d["episode_starts"][self.episode])[self.index]
        ends = d["episode_starts"][1:][d["episode"]] - 1                   # last step of each step's episode
        ahead = 1 if future == "next" else horizon
        self.future = np.minimum(np.arange(len(self.episode)) + ahead, ends)
        self.states = normalize_state(d["states"])
        self.chunks = fast.normalize(action_chunks(d["actions"], d["episode_starts"], horizon))   # (T, H, 4)
        self.prefix = [prompt_ids(tok, s) for s in d["instructions"]]
        self.memory_prompt = memory_prompt     # the prompt also says how many things the hand has let go
        self.prefixes = {}
        cache = {}   # many steps share a sentence: encode each distinct one once
        for part in part_texts(d):
            for s in np.unique(part):
                cache[s] = tok.encode(str(s))
        self.parts = [[cache[s] for s in part] for part in part_texts(d)]
        self.action_text = tok.encode(ACTION_TEXT)
        self.fast_ids = [tok.encode_actions(f) for f in fast.encode_batch(self.chunks)] if self.actions else None

    def __len__(self):
        return len(self.index)

    def __getitem__(self, i, drop_cot=False):
        """One sample: the prompt ids, and the rest of the sequence with its types, masks and roles. drop_cot: leave the
        explicit CoT text out (stage1_explicit.py --cot-drop), so that the img_next and action tokens follow the " @ "."""
        t, tok = int(self.index[i]), self.tok
        ids, types, cot, act, role = [], [], [], [], []

        def add(new, typ, is_cot=False, is_act=False, r=0):
            ids.extend(new)
            types.extend([typ] * len(new))
            cot.extend([is_cot] * len(new))
            act.extend([is_act] * len(new))
            role.extend(r if isinstance(r, list) else [r] * len(new))

        if self.n_think is not None:
            add([tok.start_think_id], TEXT)
            add([tok.think_id] * self.n_think, THINK, r=list(range(1, self.n_think + 1)))  # latent j replaces part j
            add([tok.end_think_id], TEXT)
        for j in () if drop_cot else self.explicit:
            add(self.parts[j][t], TEXT, is_cot=True, r=j + 1)
        end_of_cot = len(ids)        # the first token after the explicit text is the end-of-CoT target
        if self.img_next:
            add([tok.img_next_id] * N_IMG_NEXT, IMG_NEXT)
        if self.actions:
            add(self.action_text, TEXT)
            add(self.fast_ids[t] + [tok.eos_id], ACT, is_act=True)
        elif self.explicit and not self.img_next:
            add(self.action_text, TEXT)   # the end of the CoT, where the explicit decoder stops (model.generate)
        if self.explicit and not drop_cot and end_of_cot < len(ids):
            cot[end_of_cot] = True
        return {"prefix": self.prompt(t), "tokens": ids, "types": types, "cot_mask": cot,
                "act_mask": act, "role": role, "image": self.images[t], "image_next": self.images[self.future[t]],
                "state": self.states[t], "actions": self.chunks[t],
                "boxes": np.stack([self.bbox[t], self.container_bbox[t]]).astype(np.float32), "world": self.world[t],
                "steer": bool(self.steer[t]), "memory": int(self.memory[t])}

    def prompt(self, t):
        e, m = self.episode[t], int(self.memory[t]) if self.memory_prompt else 0
        if m == 0:
            return self.prefix[e]
        if (e, m) not in self.prefixes:
            self.prefixes[e, m] = prompt_ids(self.tok, self.data["instructions"][e], m)
        return self.prefixes[e, m]

    def batch(self, idx, drop_cot=None):
        """The samples idx collated; drop_cot: a bool per sample, True for those whose CoT text is left out."""
        drop = np.zeros(len(idx), bool) if drop_cot is None else drop_cot
        return collate([self.__getitem__(int(i), bool(d)) for i, d in zip(idx, drop)], self.tok.pad_id)

    def random_indices(self, n, seed=0):
        """n distinct sample indices chosen by a seeded generator: the fixed batch of the diagnostics."""
        return np.random.default_rng(seed).choice(len(self), min(n, len(self)), replace=False)

    def random_batch(self, n, seed=0):
        return self.batch(self.random_indices(n, seed))


def collate(samples, pad_id=0):
    """Samples -> the batch dict of model.py. The prompt is LEFT-padded, so the first token after " @ " (and with it
    every thinking token) sits in the same column of every row; the rest is RIGHT-padded."""
    B = len(samples)
    P = max(len(s["prefix"]) for s in samples)
    L = P + max(len(s["tokens"]) for s in samples)
    tokens = np.full((B, L), pad_id, np.int64)
    types = np.full((B, L), PAD, np.int64)
    cot, act, role = np.zeros((B, L), bool), np.zeros((B, L), bool), np.zeros((B, L), np.int64)
    for b, s in enumerate(samples):
        p, n = len(s["prefix"]), len(s["tokens"])
        tokens[b, P - p:P], types[b, P - p:P] = s["prefix"], TEXT
        tokens[b, P:P + n], types[b, P:P + n] = s["tokens"], s["types"]
        cot[b, P:P + n], act[b, P:P + n], role[b, P:P + n] = s["cot_mask"], s["act_mask"], s["role"]
    stack = lambda k: torch.from_numpy(np.stack([s[k] for s in samples]))
    instr = np.zeros((B, P), np.int64)      # the prompt again, right-padded: the FiLM encoder's instruction
    for b, s in enumerate(samples):
        instr[b, :len(s["prefix"])] = s["prefix"]
    return {"tokens": torch.from_numpy(tokens), "types": torch.from_numpy(types), "cot_mask": torch.from_numpy(cot),
            "instr": torch.from_numpy(instr),
            "act_mask": torch.from_numpy(act), "role": torch.from_numpy(role), "image": stack("image"),
            "image_next": stack("image_next"), "state": stack("state"), "actions": stack("actions"),
            "boxes": stack("boxes"),
            "world": torch.from_numpy(np.stack([s.get("world", NO_WORLD) for s in samples])),
            "steer": torch.tensor([s.get("steer", False) for s in samples]),
            "memory": torch.tensor([s.get("memory", 0) for s in samples], dtype=torch.long)}


NO_WORLD = np.zeros((2, 3), np.float32)   # the world label of a sample without one (a grounding question)


def random_shift(image, k, generator=None, boxes=None):
    """uint8 (B, H, W, 3) -> each image moved by its own random (dy, dx) in [-k, k] pixels, the border repeated (the
    random-shift augmentation of DrQ; Diffusion Policy and RT-1 crop alike). The action labels stay right: they are
    motions of the hand, and a shift keeps where the hand is relative to every object in the picture. Image boxes
    (B, ..., 4) normalised [x1 y1 x2 y2], if given, move with their image: returns (image, boxes) then."""
    if k == 0:
        return image if boxes is None else (image, boxes)
    B, H, W, _ = image.shape
    x = torch.nn.functional.pad(image.permute(0, 3, 1, 2).float(), (k, k, k, k), mode="replicate")  # (B, 3, H+2k, W+2k)
    off = torch.randint(0, 2 * k + 1, (B, 2), generator=generator)
    out = torch.stack([x[b, :, i:i + H, j:j + W] for b, (i, j) in enumerate(off.tolist())])       # (B, 3, H, W)
    out = out.permute(0, 2, 3, 1).to(torch.uint8)
    if boxes is None:
        return out
    move = (k - off.to(boxes.device, boxes.dtype)) / torch.tensor([H, W], device=boxes.device, dtype=boxes.dtype)
    move = move[:, [1, 0, 1, 0]].view(B, *[1] * (boxes.dim() - 2), 4)             # (dx, dy, dx, dy) per image
    return out, (boxes + move).clamp(0, 1)


# ----------------------------------------------------------------------------------------------------------------
# 5. Reports and the command line
# ----------------------------------------------------------------------------------------------------------------
def fast_report(path, horizon=HORIZON):
    """FAST tokens per chunk against H x D, fitted on 90% of the episodes and measured on the other 10%."""
    d = load_dataset(path)
    E = len(d["seeds"])
    train = d["episode"] < max(1, int(0.9 * E))
    chunks = action_chunks(d["actions"], d["episode_starts"], horizon)
    for max_vocab in (128, 256, 512):
        fast = FastTokenizer(max_vocab=max_vocab).fit(chunks[train])
        held = fast.normalize(chunks[~train] if (~train).any() else chunks)
        ids = fast.encode_batch(held)
        n = np.array([len(i) for i in ids])
        err = np.stack([fast.decode(i, horizon, 4) for i in ids]) - held
        print(f"FAST vocab {fast.vocab_size} ({fast.n_base} base + {len(fast.merges)} merges): {n.mean():.1f} tokens "
              f"per chunk (median {np.median(n):.0f}, max {n.max()}) vs H x D = {horizon} x 4 = {horizon * 4}; "
              f"held-out round trip: RMS err {np.sqrt((err ** 2).mean()):.4f}, max {np.abs(err).max():.4f}, "
              f"{(np.abs(err) > 1 / fast.scale).mean():.3%} of values beyond 1/scale = {1 / fast.scale:.2f} "
              f"({len(held)} chunks)")


BATCH_TARGET_MS = 20.0     # a batch of 32 must cost far less than a training step (about 150-350 ms on 2 cores)
LOAD_MEMORY_TARGET = 1.2   # loading a dataset (several files merged) holds its arrays once, not twice over


def bench_batch(path, batch_size=32, n=200):
    import resource
    peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024      # bytes (Linux counts in KiB)
    t0, before = time.perf_counter(), peak()
    d = load_dataset(path)
    grown, size = peak() - before, sum(a.nbytes for a in d.values())
    print(f"load: {time.perf_counter() - t0:.1f} s; peak memory +{grown / 1e9:.2f} GB for {size / 1e9:.2f} GB of arrays "
          f"(target <= {LOAD_MEMORY_TARGET}x: {'met' if grown <= LOAD_MEMORY_TARGET * size else 'NOT met'})")
    tok, fast = build_tokenizers(d)
    rng = np.random.default_rng(0)
    for mode in ("stage1", ("stage2", 2), "stage3"):
        t0 = time.perf_counter()
        ds = SequenceDataset(d, tok, fast, mode=mode)
        t_init = time.perf_counter() - t0
        ds.batch(rng.integers(0, len(ds), batch_size))
        t0 = time.perf_counter()
        for _ in range(n):
            b = ds.batch(rng.integers(0, len(ds), batch_size))
        ms = 1000 * (time.perf_counter() - t0) / n
        print(f"{mode}: batch of {batch_size} in {ms:.2f} ms (target < {BATCH_TARGET_MS:.0f} ms: "
              f"{'met' if ms < BATCH_TARGET_MS else 'NOT met'}; length {b['tokens'].shape[1]}); "
              f"pre-tokenising {len(ds)} samples took {t_init:.1f}s")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="single", choices=["single", "long"], help="task suite to collect")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"successful episodes to keep (default: {DEFAULT_EPISODES['single']} single, "
                        f"{DEFAULT_EPISODES['long']} long)")
    p.add_argument("--out", default=None,
                   help="dataset file to write (default data/<suite>.npz, with --fumble data/<suite>_fumble.npz)")
    p.add_argument("--seed-start", type=int, default=None, help="first training seed (must stay below EVAL_SEED_START)")
    p.add_argument("--dart-noise", type=float, default=0.0,
                   help="DART: std of the Gaussian noise on the executed motion (the expert's action is recorded)")
    p.add_argument("--fumble", action="store_true",
                   help="recovery episodes: one grasp botched by sim.FumblingExpert (unrecorded), then the expert's "
                        f"way out of it (seeds from {FUMBLE_SEED_START} unless --seed-start says otherwise)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes that run the expert (the same episodes for any number; default: 2, or 1 on one core; "
                        f"one below {SPAWN_MIN} episodes)")
    p.add_argument("--split", default="train", choices=["train", "all"],
                   help="train: leave out sim.HOLDOUT's combinations; all: no hold-out")
    p.add_argument("--fast-report", metavar="NPZ", help="print FAST tokens per chunk for a dataset file, then exit")
    p.add_argument("--bench-batch", metavar="NPZ", help="time loading a dataset file (or several, comma-separated) and building batches of 32 from it, then exit")
    args = p.parse_args(argv)
    if args.fast_report:
        return fast_report(args.fast_report)
    if args.bench_batch:
        return bench_batch(args.bench_batch)
    out = args.out or f"data/{args.suite}{'_fumble' * args.fumble}.npz"
    t0 = time.time()
    n = args.episodes or DEFAULT_EPISODES[args.suite]
    if args.workers < 1:
        p.error(f"--workers {args.workers}: use 1 or more")
    seed_start = args.seed_start if args.seed_start is not None else FUMBLE_SEED_START if args.fumble else 0
    episodes = collect(args.suite, n, seed_start, args.split, noise=args.dart_noise, workers=args.workers,
                       fumble=args.fumble)
    if episodes[-1]["seed"] >= QA_SEED_START:   # a validation set there was twice drawn on Stage III's layouts
        print(f"note: seeds from {QA_SEED_START} (QA_SEED_START) are the stages' fresh grounding scenes, so these "
              f"layouts are training layouts too; a held-out validation set can start at 400000")
    save_dataset(out, episodes, args.suite)
    print(f"wrote {out} ({os.path.getsize(out) / 1e6:.1f} MB); total time {time.time() - t0:.1f}s")


if __name__ == "__main__":
    main()
