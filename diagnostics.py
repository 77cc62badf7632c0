"""diagnostics.py: what a trained model uses, where it looks, how its latents lie, and how fast its parts are.

eval.py asks whether the policy succeeds; this file asks why, and what it costs. A falling loss proves nothing about
what the model uses (README, "Choosing the grounding recipe"), so every measure here compares a model with itself:
its loss with each input shuffled across the batch (`action_reliance`; `stage1_explicit.image_reliance` for the
VLM's losses), its BBox at t = 0 before anything has moved (`bbox_at_start`), and the attention of the positions
that write the BBox (`bbox_attention`); a CoT that the policy writes in closed loop is compared with the true CoT
of each frame, the annotation of the expert playing on from a copy of the world (`true_cot`); and a layout that could
tell the answer is checked against the saved results (`central_target`, `success_by_layout`). The latent analysis
is the paper's figure "Effect of EMA on latent text token distributions" (effective rank) and a PCA of the thinking
latents by role. `bench_model` times the training steps and the parts of one action chunk on untrained weights. The
commands are eval.py's:

    python eval.py --grounding --ckpt runs/stage1/ckpt.pt          # image reliance per loss, BBox IoU at t = 0
    python eval.py --action-reliance --ckpt runs/stage3/ckpt.pt --data data/val.npz
    python eval.py --bench-model                                   # training steps, parts of one chunk, every mode
    python eval.py --cot-loop --ckpt <a text-CoT Stage III ckpt>   # its decoded CoT against the true one
    python eval.py --layout-bias                                   # is the target container the central one?
"""
import collections
import functools
import glob
import json
import os
import re
import struct
import time
import zlib
from dataclasses import replace

import numpy as np
import torch

import data
import sim
from model import (IMG_NEXT, LOC_WORDS, TEXT, THINK, ActionExpert, DiTConfig, Generator, ModelConfig, build_model,
                   count_params, flow_matching_loss, generate, load_checkpoint, load_tokenizers, loc_value, vlm_losses)
from stage1_explicit import cpu_has_bf16, derangement, shuffle_images
from stage3_flow import Args as Stage3Args, dit_condition, dit_config, dit_state, move_place


# ----------------------------------------------------------------------------------------------------------------
# What the acting model uses: L_act_con with each input shuffled across the batch
# ----------------------------------------------------------------------------------------------------------------
@torch.no_grad()
def action_reliance(ck, dataset, n=256, seed=0):
    """What does the DiT act on? L_act_con of a Stage III checkpoint on n samples of `dataset` (a path or a loaded
    dataset) with everything its own, with the images (current and future) shuffled across the batch, and with the
    DiT's state shuffled; the same noise and flow times in all three. A loss that rises is an input the action uses.
    ck: a path, a checkpoint dict, or a (model, dit, tok, fast, data_config, sequence mode) tuple."""
    if isinstance(ck, tuple):
        model, dit, tok, fast, dcfg, mode = ck
    else:
        ck = load_checkpoint(ck, "stage3") if isinstance(ck, str) else ck
        model, (tok, fast), dcfg, mode = build_model(ck), load_tokenizers(ck), ck["data_config"], ck["mode"]
        dit = ActionExpert(DiTConfig(**ck["dit_config"]))
        dit.load_state_dict(ck["dit"])
    model.eval(), dit.eval()
    d = data.load_dataset(dataset) if isinstance(dataset, str) else dataset
    ds = data.SequenceDataset(d, tok, fast, mode=mode, img_next=dcfg["img_next"], horizon=dcfg["horizon"],
                              memory_prompt=dcfg.get("memory_prompt", False), memory_targets=dit.cfg.memory)
    b = ds.random_batch(n, seed)
    perm = derangement(len(b["state"]), seed)

    def loss(batch, state):
        torch.manual_seed(seed)
        cond, pad = dit_condition(model, batch)
        return flow_matching_loss(dit, batch["actions"], state, cond, pad, memory=batch["memory"]).item()
    state = dit_state(b, dit)
    return {"own": loss(b, state), "shuffled images": loss(shuffle_images(b, seed), state),
            "shuffled DiT state": loss(b, state[perm])}


PLACE_GROUPS = (("1st carry", 0, "carry"), ("1st lower", 0, "lower"), ("2nd carry", 1, "carry"),
                ("2nd lower", 1, "lower"))


@torch.no_grad()
def place_gain(policy, dataset, n=64, shift=0.02, seed=0, without_vlm=False):
    """How hard does the DiT steer toward where it is told to set the target down? On n frames of each PLACE_GROUPS
    (target, expert phase) of `dataset` (a `long` file), move the place point by `shift` metres along x, then along
    y: the place box moved as its projection moves, and for a world-head DiT the world label's place point too (its
    VLM states and everything else unchanged). The gain is the mean change of the first action of the mean chunk
    (one Euler step from zero noise) along the shifted axis, in the env's action units (1: MAX_DELTA, 2 cm a step).
    The expert's gain on the same frames: its recorded action
    with the goal moved, clip(a + shift / MAX_DELTA) - clip(a) (exact where the recorded action is not saturated).
    without_vlm: the DiT sees the VLM states zeroed (as the rows of stage3_flow.py --cond-drop do), so that it has
    only the state and the readouts' values to steer by.
    policy: an eval.Policy of a --box-head --place-box Stage III checkpoint. {group: {'dit', 'expert', 'n'}}."""
    dit = policy.dit
    if dit is None or dit.boxes is None or not dit.cfg.place_box:
        raise ValueError("place_gain moves the place box: use a --box-head --place-box Stage III checkpoint")
    model, tok, fast = policy.model, policy.tok, policy.fast
    d = data.load_dataset(dataset) if isinstance(dataset, str) else dataset
    ds = data.SequenceDataset(d, tok, fast, mode="stage3", img_next=policy.dcfg["img_next"], place_box=True,
                              memory_prompt=policy.dcfg.get("memory_prompt", False), memory_targets=dit.cfg.memory)
    phase, target = d["phases"][ds.index], d["segment_target"][ds.index]
    env = sim.PickPlaceEnv()                       # its camera, to move the place box as the place point moves
    sim.mujoco.mj_forward(env.model, env.data)
    rng, out, half = np.random.default_rng(seed), {}, fast._mid_half()[1]     # normalised action -> env units
    for name, k, ph in PLACE_GROUPS:
        rows = np.flatnonzero((target == k) & (phase == ph))
        if len(rows) == 0:
            continue
        b = ds.batch(rng.choice(rows, min(n, len(rows)), replace=False))
        cond, pad = dit_condition(model, b)
        cond = cond * 0 if without_vlm else cond
        zero = torch.zeros_like(b["actions"])
        boxes, world = b["boxes"].flatten(1), b["world"].flatten(1) if dit.world is not None else None
        base = dit.sample(zero, b["state"], cond, pad, steps=1, boxes=boxes, world=world, memory=b["memory"])[:, 0]
        place = data.world_metres(b["world"][:, 1].numpy())
        rec = fast.unnormalize(b["actions"][:, 0].numpy())                           # the expert's first actions
        gains, expert = [], []
        for axis in (0, 1):
            delta = np.zeros((len(place), 3))
            delta[:, axis] = shift
            moved, w = move_place(env, boxes, world, place, delta)
            a = dit.sample(zero, b["state"], cond, pad, steps=1, boxes=moved, world=w, memory=b["memory"])[:, 0]
            gains.append((a[:, axis] - base[:, axis]).mean().item() * half[axis])        # in the env's units
            expert.append(float(np.mean(np.clip(rec[:, axis] + shift / sim.MAX_DELTA, -1, 1)
                                        - np.clip(rec[:, axis], -1, 1))))
        out[name] = {"dit": float(np.mean(gains)), "expert": float(np.mean(expert)), "n": len(b["state"])}
    env.close()
    return out


def place_gain_report(policy, dataset, label=""):
    """eval.py --place-gain: place_gain with the VLM states and without them, printed beside the expert's."""
    res = {"with": place_gain(policy, dataset), "without": place_gain(policy, dataset, without_vlm=True)}
    print(f"{label} on {dataset}: the first action's change when the place point moves 2 cm (x and y, mean), in "
          f"action units (1 = {100 * sim.MAX_DELTA:.0f} cm a step)")
    for k, v in res["with"].items():
        print(f"  {k}: DiT {v['dit']:.3f} ({res['without'][k]['dit']:.3f} with the VLM states zeroed), expert "
              f"{v['expert']:.3f} (n = {v['n']})")
    return res


# ----------------------------------------------------------------------------------------------------------------
# Layout: does where things lie tell the answer? (sim.sample_task lays out the target container first)
# ----------------------------------------------------------------------------------------------------------------
def central_target(suite, seeds, split="train"):
    """Per seed: is the target container nearer the table's centre than the other container? The container laid out
    first lands anywhere and the other one where there is room left, which tends to be farther out; until
    sim.LAYOUT_VERSION 2 the target's came first, and a policy could have picked the central container without
    reading the instruction. The same env and seeds as eval.success_rate, so that this lines up with its episodes."""
    env = sim.PickPlaceEnv(suite=suite, holdout=sim.HOLDOUT, split=split)
    out = []
    for seed in seeds:
        env.reset(seed=int(seed))
        t = env.task
        other = next(n for n in t.distractors if n.startswith("cont"))
        out.append(bool(np.hypot(*t.layout[t.container][:2]) < np.hypot(*t.layout[other][:2])))
    env.close()
    return np.array(out)


def success_by_layout(result, central, seed_start=data.EVAL_SEED_START):
    """An eval.success_rate result (its "failed" seeds, from seed_start on) split by `central` (one bool per seed of
    its n episodes): {"central": (successes, episodes), "other": (successes, episodes)}."""
    failed = set(result["failed"])
    ok = np.array([seed_start + i not in failed for i in range(result["n"])])
    central = np.asarray(central[:result["n"]], bool)
    return {"central": (int(ok[central].sum()), int(central.sum())),
            "other": (int(ok[~central].sum()), int((~central).sum()))}


def layout_bias(root, episodes, seed_start):
    """python eval.py --layout-bias: the share of layouts whose target container is the more central one (training and
    evaluation seeds of each suite), and every saved result under root split by it (success_by_layout).
    A policy that picked the central container would do worse on the other layouts."""
    central = {s: central_target(s, range(seed_start, seed_start + episodes)) for s in ("single", "long")}
    for s in central:
        train = central_target(s, range(episodes))
        print(f"{s}: the target container is the more central one in {100 * train.mean():.0f}% of {episodes} "
              f"training layouts and {100 * central[s].mean():.0f}% of {episodes} evaluation layouts (seeds from "
              f"{seed_start}; half would carry no hint)")
    runs, older = {}, []

    def current(saved, name):     # a result played on other layouts than sim's today cannot be split by them
        if saved.get("layouts", 1) == sim.LAYOUT_VERSION:
            return True
        older.append(name)
        return False

    if os.path.exists(f"{root}/results/summary.json"):
        with open(f"{root}/results/summary.json") as f:
            saved = json.load(f)
        if current(saved, "summary.json"):
            runs["main run, latent"] = {s: saved["success"][s] for s in ("single", "long") if s in saved["success"]}
    for path in sorted(glob.glob(f"{root}/results/ablation_*.json")):
        with open(path) as f:
            saved = json.load(f)
        if not current(saved, os.path.basename(path)):
            continue
        for key, r in saved["results"].items():             # "<mode> <suite>"
            mode, suite = key.split()
            tag = os.path.basename(path).removeprefix("ablation_").removesuffix(".json")
            runs.setdefault(f"{tag}, {mode}", {})[suite] = r
    if older:
        print(f"  skipped, played on the layouts before sim.LAYOUT_VERSION {sim.LAYOUT_VERSION} or saved before "
              f"results recorded it: {', '.join(older)}")
    out = {}
    for name, by_suite in runs.items():
        cells = []
        for suite, r in by_suite.items():
            if r["n"] > len(central[suite]) or min(r["failed"], default=seed_start) < seed_start:
                continue                        # played other seeds than these
            split = out.setdefault(name, {})[suite] = success_by_layout(r, central[suite], seed_start)
            cells.append(f"{suite} " + ", ".join(f"{k} {a}/{b}" for k, (a, b) in split.items()))
        if cells:
            print(f"  {name}: " + "; ".join(cells))
    for suite in ("single", "long"):           # all of them together (each policy counts once per layout it played)
        tot = {k: np.sum([r[suite][k] for r in out.values() if suite in r], axis=0) for k in ("central", "other")}
        if all(np.size(v) == 2 for v in tot.values()):
            print(f"  all of them, {suite}: " + ", ".join(f"{k} {a}/{b} = {100 * a / max(b, 1):.0f}%"
                                                         for k, (a, b) in tot.items()))
    return out


# ----------------------------------------------------------------------------------------------------------------
# Grounding: the BBox at t = 0, answers to grounding questions, where the BBox positions look
# ----------------------------------------------------------------------------------------------------------------
BBOX_RE = re.compile(r"BBox: \[(<loc\d+>)(<loc\d+>)(<loc\d+>)(<loc\d+>)\]")


def parse_bbox(cot):
    """The [x1 y1 x2 y2] of "BBox: [<loc..>x4]" in a decoded CoT, or None if the model wrote no well-formed box."""
    m = BBOX_RE.search(cot)
    return None if m is None else np.array([loc_value(w) for w in m.groups()])


def iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@torch.no_grad()
def answer(policy, obs, question, max_len=24):
    """Greedy answer of a model to a grounding question ("where is the red cube") about one observation."""
    g = Generator(policy.model, torch.as_tensor(obs["image"][None]),
                  torch.as_tensor(data.normalize_state(obs["state"], policy.state_stats)[None]),
                  data.prompt_ids(policy.tok, question))
    out = []
    for _ in range(max_len):
        nxt = int(g.logits().argmax())
        if nxt in (policy.tok.eos_id, policy.tok.img_next_id):
            break
        out.append(nxt)
        g.feed([nxt], [TEXT])
    return policy.tok.decode(out)


def box_scores(pairs):
    """[(decoded box or None, true box)] -> {'iou', 'hit' (IoU >= 0.5), 'centre_err' (image widths), 'n'}; a missing
    or malformed box counts as IoU 0 and centre error 1."""
    ious = np.array([0.0 if b is None else iou(b, t) for b, t in pairs])
    errs = [1.0 if b is None else float(np.linalg.norm((b[:2] + b[2:] - t[:2] - t[2:]) / 2)) for b, t in pairs]
    return {"iou": float(ious.mean()), "hit": float((ious >= 0.5).mean()), "centre_err": float(np.mean(errs)),
            "n": len(pairs)}


@torch.no_grad()
def bbox_at_start(policy, suite="single", episodes=100, split="train", seed_start=data.EVAL_SEED_START):
    """Grounding before anything has moved: on `episodes` evaluation seeds, decode the explicit CoT of a Stage I model
    (policy: an eval.Policy in explicit mode) at t = 0 and compare its BBox with env.bbox of the first target; and ask
    it "where is the {first distractor object}" (a grounding question, data.GroundingQuestions) and compare with that
    one's box; and ask it the same about the target ("target_asked": can the model find the target when the question
    names it alone, without the instruction's container?).
    Returns {"target": box_scores, "target_asked": box_scores, "distractor": box_scores}."""
    data.check_eval_seeds(seed_start)
    env = sim.PickPlaceEnv(suite=suite, holdout=sim.HOLDOUT, split=split)
    target, asked, distractor = [], [], []
    for i in range(episodes):
        obs, info = env.reset(seed=seed_start + i)
        task = info["task"]
        policy.reset(info["instruction"])
        target.append((parse_bbox(policy.chunk(obs)[1]), env.bbox(task.targets[0])))
        cot = answer(policy, obs, data.QUESTIONS[0].format(task.names[task.targets[0]]))
        asked.append((parse_bbox(cot), env.bbox(task.targets[0])))
        other = next(n for n in task.distractors if n.startswith("obj"))
        cot = answer(policy, obs, data.QUESTIONS[0].format(task.names[other]))
        distractor.append((parse_bbox(cot), env.bbox(other)))
    env.close()
    return {"target": box_scores(target), "target_asked": box_scores(asked), "distractor": box_scores(distractor)}


@torch.no_grad()
def readout_at_start(policy, suite="single", episodes=100, seed_start=data.EVAL_SEED_START, split="train"):
    """What the box readout of a --box-head Stage III policy (an eval.Policy) reads at t = 0 on `episodes` seeds from
    seed_start, in the Stage III sequence that the policy acts on, against env.bbox of the first target and of the
    container. Seeds from 0 are the demonstrations' layouts, from data.EVAL_SEED_START unseen ones: the gap between
    the two says how much of the readout is memorised. Returns {"target": box_scores, "container": box_scores}, or
    "place" (against env.place_bbox of the first target) for "container" when the readout reads that (--place-box)."""
    env = sim.PickPlaceEnv(suite=suite, holdout=sim.HOLDOUT, split=split)
    second = "place" if policy.dit is not None and policy.dit.cfg.place_box else "container"
    pairs = {"target": [], second: []}
    for i in range(episodes):
        obs, info = env.reset(seed=seed_start + i)
        task = info["task"]
        read = read_boxes(policy, obs, info["instruction"])
        pairs["target"].append((read[0], env.bbox(task.targets[0])))
        pairs[second].append((read[1], env.place_bbox(0) if second == "place" else env.bbox(task.container)))
    env.close()
    return {k: box_scores(v) for k, v in pairs.items()}


@torch.no_grad()
def read_boxes(policy, obs, instruction, memory=0):
    """The (2, 4) boxes [current target, container] that a --box-head Stage III policy reads off one observation;
    memory: the release count that a --memory readout reads with it (data.ReleaseMemory)."""
    if policy.dit is None or policy.dit.boxes is None:
        raise SystemExit("the box readout needs a Stage III checkpoint trained with --box-head")
    prompt = data.prompt_ids(policy.tok, instruction, memory if policy.dcfg.get("memory_prompt") else 0)
    s = {"prefix": prompt, **data.stage3_tail(policy.tok, img_next=policy.dcfg["img_next"]), "image": obs["image"],
         "image_next": obs["image"], "state": data.normalize_state(obs["state"]),
         "actions": np.zeros((data.HORIZON, 4), np.float32), "boxes": np.zeros((2, 4), np.float32)}
    return policy.dit.boxes(*dit_condition(policy.model, data.collate([s], policy.tok.pad_id)),
                            torch.tensor([memory]))[0].view(2, 4).numpy()


def named_target(task, cot):
    """Which target a decoded CoT's Subtask names: the first alone ('first'), the second alone ('second', in `long`),
    or anything else ('other': a mix such as the first's colour with the second's shape, a distractor, nothing)."""
    subtask = cot.split("BBox")[0]
    named = [task.names[n] in subtask for n in task.targets]
    return "first" if named == [True] + [False] * (len(named) - 1) else "second" if named == [False, True] else "other"


def after_first(env, seed, extra=0):
    """A `long` episode of `seed` driven by the scripted expert until it turns to the second target (the first is
    placed), then `extra` steps more: (obs, reset info), or (None, info) if it never turns."""
    obs, info = env.reset(seed=seed)
    expert, after = sim.ScriptedExpert(env, seed=seed), None
    for t in range(env.max_steps):
        a = expert.act(obs)
        after = t if after is None and expert.target_index == 1 else after
        if after is not None and t >= after + extra:
            return obs, info
        obs, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            break
    return None, info


@torch.no_grad()
def subtask_after_first(policy, episodes=100, extra=(0, 8), seed_start=data.EVAL_SEED_START, split="train"):
    """Does the CoT move on once the first object is placed? On `long` evaluation seeds, the scripted expert places
    the first target and turns to the second; there, and `extra` steps later (the hand on its way), decode the
    explicit CoT (as subtask_at_start) and read its Subtask: it names the second target alone ('second'), the first
    alone ('first': the model does not see that it is placed), or anything else ('other'). Returns {extra: {'first',
    'second', 'other' as fractions, 'n'}}."""
    data.check_eval_seeds(seed_start)
    env = sim.PickPlaceEnv(suite="long", holdout=sim.HOLDOUT, split=split)
    out = {}
    for k in extra:
        counts = dict.fromkeys(("first", "second", "other"), 0)
        for i in range(episodes):
            obs, info = after_first(env, seed_start + i, k)
            if obs is None:
                continue
            task = info["task"]
            policy.reset(info["instruction"])
            policy.memory_now = 1                  # the expert has let go of the first (a --memory-prompt model reads it)
            counts[named_target(task, policy.query(obs)["cot"])] += 1
        n = sum(counts.values())
        out[k] = {**{c: v / max(n, 1) for c, v in counts.items()}, "n": n}
    env.close()
    return out


@torch.no_grad()
def readout_after_first(policy, episodes=100, seed_start=data.EVAL_SEED_START, split="train", strip=None):
    """`long`: does the readout's current-target box move on to the second object once the first is placed? The
    scripted expert drives each episode until it turns to the second target; there the readout's target box is
    compared with both objects' boxes. Returns {"second": box_scores against the second object, "first": against the
    first, "nearer_first": the fraction of episodes whose box centre lies nearer the first object, "far": the
    fraction whose box centre lies more than FAR from the second object's, "far_seeds": their seeds, "n"}, and for a
    --place-box readout "place": its second box against where the second object goes (env.place_bbox(1)).
    strip: a PNG path that gets the first 8 of those far frames, the second object's true box in green and the
    readout's in yellow (what it binds the second object's words to)."""
    env = sim.PickPlaceEnv(suite="long", holdout=sim.HOLDOUT, split=split)
    second, first, nearer, place, far, tiles = [], [], [], [], [], []
    centre = lambda b: (np.asarray(b[:2]) + np.asarray(b[2:])) / 2
    for i in range(episodes):
        obs, info = after_first(env, seed_start + i)
        if obs is None:
            continue                       # the expert failed its first placement: nothing to ask
        task = info["task"]
        read, read_place = read_boxes(policy, obs, info["instruction"], memory=1)   # the expert let go of one
        b1, b2 = env.bbox(task.targets[0]), env.bbox(task.targets[1])
        if policy.dit.cfg.place_box:
            place.append((read_place, env.place_bbox(1)))
        second.append((read, b2))
        first.append((read, b1))
        nearer.append(np.linalg.norm(centre(read) - centre(b1)) < np.linalg.norm(centre(read) - centre(b2)))
        if np.linalg.norm(centre(read) - centre(b2)) > FAR:
            far.append(seed_start + i)
            if len(tiles) < 8:
                tile = obs["image"].repeat(4, 0).repeat(4, 1)
                draw_box(tile, b2, (0, 255, 0))
                draw_box(tile, read, (255, 255, 0))
                tiles.append(tile)
    env.close()
    if strip and tiles:
        write_png(strip, frame_strip([tiles], scale=1))
    out = {"second": box_scores(second), "first": box_scores(first), "nearer_first": float(np.mean(nearer)),
           "far": len(far) / max(len(nearer), 1), "far_seeds": far, "n": len(nearer)}
    return {**out, "place": box_scores(place)} if policy.dit.cfg.place_box else out


def current_target(env):
    """The index of the current target: the first one not yet released in the container (the last when all are)."""
    task = env.task
    free = (i for i, n in enumerate(task.targets) if not env.in_container(n) or env.held(n))
    return next(free, len(task.targets) - 1)


def oracle_boxes(env, place=False):
    """The true (2, 4) boxes of the current target and of the container, for a policy whose DiT reads them
    (stage3_flow.py --oracle-boxes, a diagnostic). place: the second box is where the current target goes
    (env.place_bbox), as a --place-box readout reads it."""
    i = current_target(env)
    second = env.place_bbox(i) if place else env.bbox(env.task.container)
    return np.array([env.bbox(env.task.targets[i]), second], np.float32)


def oracle_world(env):
    """The true world label (2, 3) of the current target, for --true-boxes on a world-head DiT
    (stage3_flow.py --world-head): its centre and where the expert would set it down (data.world_points)."""
    i = current_target(env)
    return data.world_points(env.body_pos(env.task.targets[i]), env.place_point(i))


READ_PHASES = ("reach 1st", "carry 1st", "reach 2nd", "carry 2nd")


TRUE_COT_STEPS = 60      # steps the expert plays on from a copy of the world: the current segment's end in most frames


def true_cot(env, shadow, seed=0, steps=TRUE_COT_STEPS):
    """The CoT the data would give the current frame of `env`: the scripted expert takes over a copy of the world
    (`shadow`, an env of the same suite, overwritten; sim.ScriptedExpert.resume) and plays on for `steps` steps, and
    that continuation is annotated as a demonstration is (data.annotate); its first frame's three parts, as
    data.part_texts writes them. Starting mid-episode needs three rules that a whole demonstration does not:
    - the target is the one the expert takes over (the annotator names a grasp's target where the grasp begins);
    - fingers that open with the target not in the hand (farther than sim.HOLD_DIST: a grasp that closed on air) are
      the expert letting go of nothing before it reaches again, so that "release" is named a reach;
    - with every target placed, the hand retreats.
    Near a segment's end it can differ from the demonstrations' annotation, as the expert's resume reads the phase
    off the world (a grasp that holds is lifted at once; a release under way is lifted and carried again)."""
    shadow.copy_from(env)
    expert, task = sim.ScriptedExpert(shadow, seed=seed), env.task
    expert.resume()
    k = expert.target_index
    rec = {key: [] for key in ("states", "actions", "object_pos", "object_bboxes")}
    for _ in range(steps):
        rec["states"].append(np.append(shadow.ee_pos(), shadow.gripper_opening()))
        rec["object_pos"].append([shadow.body_pos(n) for n in task.targets])
        rec["object_bboxes"].append([shadow.bbox(n) for n in task.targets])
        rec["actions"].append(expert.act())
        shadow.move(rec["actions"][-1])
    r = {key: np.asarray(v, np.float32) for key, v in rec.items()}
    names, container = [task.names[n] for n in task.targets], task.names[task.container]
    ann = data.annotate(r["states"], r["actions"], r["object_pos"], r["object_bboxes"], names, container)
    kind = str(ann["segment"][0])
    if kind == "release" and np.linalg.norm(env.body_pos(task.targets[k]) - env.ee_pos()) > sim.HOLD_DIST:
        kind = "reach"
    if all(env.in_container(n) and not env.held(n) for n in task.targets):
        kind = "retreat"
    box = np.round(r["object_bboxes"][0, k], 4)
    return [f"Subtask: {data.subtask_text(kind, names[k], container)}.", " " + data.bbox_text(box),
            " " + str(ann["cot_reasoning"][0])]


SEGMENTS = ("reach", "grasp", "carry", "release", "retreat")


def subtask_kind(cot):
    """The segment a CoT's Subtask names ("reach", ..., or "none" if it names none)."""
    text = cot.split("Subtask:", 1)[-1].strip()
    return next((k for k in SEGMENTS if text.startswith(k)), "none")


def cot_agreement_scores(log):
    """[(true parts, decoded CoT, gripper opening)] of an explicit policy's queries (Policy.cot_log) -> the confusion
    of the Subtask's segment (true -> decoded), that of the true reaches again by the hand (fingers open, or closed on
    air: opening below 0.5), the mean BBox IoU, and the share of queries whose Reasoning's global motion and gripper
    state match the true ones."""
    confusion = {t: dict.fromkeys(SEGMENTS + ("none",), 0) for t in SEGMENTS}
    by_hand = {h: dict.fromkeys(SEGMENTS + ("none",), 0) for h in ("fingers open", "fingers closed")}
    ious, motion, gripper = [], [], []
    for true, decoded, opening in log:
        kind, said_kind = subtask_kind(true[0]), subtask_kind(decoded)
        confusion[kind][said_kind] += 1
        if kind == "reach":
            by_hand["fingers open" if opening >= 0.5 else "fingers closed"][said_kind] += 1
        b, t = parse_bbox(decoded), parse_bbox(true[1])
        ious.append(0.0 if b is None or t is None else iou(b, t))
        said = decoded.split("Reasoning:", 1)[-1] if "Reasoning:" in decoded else ""
        truth = true[2].split("Reasoning:", 1)[-1]
        motion.append(said.split(",")[0].strip() == truth.split(",")[0].strip())
        gripper.append(said.split(";")[-1].strip() == truth.split(";")[-1].strip())
    def share(v):
        return float(np.mean(v)) if v else 0.0
    return {"queries": len(log), "confusion": confusion, "reach_by_hand": by_hand, "bbox_iou": share(ious),
            "motion": share(motion), "gripper": share(gripper)}


class ReadoutWatch:
    """Wraps a driver (a policy, or ExpertPolicy) for eval.rollout and, every `every` steps, reads what the box and
    world readouts of `reader` (a --box-head Stage III eval.Policy) make of the observation, against the sim's truth
    (oracle_boxes, oracle_world), in the phase the episode is in: reaching for its current target or carrying it
    (held in the fingers). With the reader as its own driver this is the readout at the states the policy reaches in
    closed loop; with the expert as driver, at the demonstrations' kind of states. Each record: the phase, the centre
    errors of the target and the place (or container) box in image widths, and for a world head the errors of its
    target and place points in metres (x, y)."""

    def __init__(self, driver, reader, env, every=4):
        if reader.dit is None or reader.dit.boxes is None:
            raise SystemExit("the readout needs a Stage III checkpoint trained with --box-head")
        self.driver, self.reader, self.env, self.every, self.records = driver, reader, env, every, []
        self.reads, self.hooks = {}, []
        for name in ("boxes", "world"):         # what the readouts return, whoever calls them
            m = getattr(reader.dit, name)
            if m is not None:
                self.hooks.append(m.register_forward_hook(
                    lambda mod, inp, out, name=name: self.reads.__setitem__(name, out[0].detach().numpy())))

    def close(self):
        for h in self.hooks:
            h.remove()

    def __getattr__(self, name):
        return getattr(self.driver, name)

    def reset(self, instruction):
        self.driver.reset(instruction)
        if self.reader is not self.driver:
            self.reader.reset(instruction)
        self.t = 0

    def act(self, obs):
        env, self.reads = self.env, {}
        watching = self.reader is not self.driver
        if watching:                     # the reader counts the driver's releases as its own (a --memory DiT)
            self.reader.remember(obs)
        if watching and self.t % self.every == 0:
            self.reader.query(obs)
        a = self.driver.act(obs)
        if watching:
            self.reader.remember(obs, a)
        self.t += 1
        if "boxes" in self.reads:       # the reader read this observation (its own query, or the one above)
            i = current_target(env)
            phase = ("carry " if env.held(env.task.targets[i]) else "reach ") + ("1st" if i == 0 else "2nd")
            true, read = oracle_boxes(env, place=self.reader.dit.cfg.place_box), self.reads["boxes"].reshape(2, 4)
            centre = lambda b: (b[..., :2] + b[..., 2:]) / 2
            err = np.linalg.norm(centre(read) - centre(true), axis=-1)
            r = {"phase": phase, "target_box": float(err[0]), "place_box": float(err[1])}
            if "world" in self.reads:
                w = np.linalg.norm((data.world_metres(self.reads["world"].reshape(2, 3)) -
                                    data.world_metres(oracle_world(env)))[:, :2], axis=-1)
                r.update(target_xy=float(w[0]), place_xy=float(w[1]))
            self.records.append(r)
        return a


FAR = 0.1   # image widths: a target box whose centre is this far off points at something else (objects are ~0.1)


def readout_scores(records):
    """Per phase (READ_PHASES, those that occur): n, the median and 90th percentile of each error of the
    ReadoutWatch records, and 'far': the share of them whose target box lies more than FAR off (another thing)."""
    out = {}
    for phase in READ_PHASES:
        rs = [r for r in records if r["phase"] == phase]
        if rs:
            out[phase] = {"n": len(rs), "far": float(np.mean([r["target_box"] > FAR for r in rs]))} | \
                {k: (float(np.median([r[k] for r in rs])), float(np.percentile([r[k] for r in rs], 90)))
                 for k in rs[0] if k != "phase"}
    return out


class ReleaseWatch:
    """Wraps a policy (anything with reset(instruction) and act(obs)) for eval.rollout in `long` and records every
    release of a target: it was in the hand (held between both fingers, and touched by a finger ever since), the last
    action opened them, and now no finger touches it; a push by one open finger is no release. Each release gives the
    target's distance in x, y from its slot (sim.slot_offset, from where the first target rests then), how high above
    its resting height it is let go ('drop'), and the hand's speed then (metres per step, over the last two steps).
    eval.rollout calls episode_end() after the last step, so a release in the step that ends the episode counts too.
    Other attributes are the wrapped policy's, so that rollout hands it what it needs."""

    def __init__(self, policy, env):
        self.policy, self.env, self.releases = policy, env, []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def reset(self, instruction):
        self.policy.reset(instruction)
        self.in_hand, self.opened = [False] * len(self.env.task.targets), False
        self.ee = collections.deque([self.env.ee_pos()] * 3, maxlen=3)

    def act(self, obs):
        self._note_releases()
        a = self.policy.act(obs)
        self.opened = bool(a[3] <= 0)
        return a

    def episode_end(self):
        self._note_releases()

    def _note_releases(self):
        env, task = self.env, self.env.task
        self.ee.append(env.ee_pos())
        for i, name in enumerate(task.targets):
            touched = env.held(name)
            if self.in_hand[i] and not touched and self.opened:
                p, c = env.body_pos(name), env.body_pos(task.container)
                rest = c[2] + sim.BASE_TOP[task.kind(task.container)] + sim.HALF
                r = {"target": i, "slot_err": float(np.linalg.norm(p[:2] - c[:2] - env.slot(i))),
                     "drop": float(p[2] - rest), "speed": float(np.linalg.norm(self.ee[-1] - self.ee[0]) / 2)}
                if i == 1:       # the room the first left: where it rests, and how far the second is let go from it
                    first = env.body_pos(task.targets[0])
                    r["first_r"] = float(np.linalg.norm(first[:2] - c[:2]))
                    r["gap"] = float(np.linalg.norm(p[:2] - first[:2]))
                self.releases.append(r)
            self.in_hand[i] = env.grasped(name) or (self.in_hand[i] and touched)


def release_scores(releases):
    """Per target index: n, the median slot error, drop and hand speed, and the shares within 1 cm of the slot,
    dropped from more than 3.5 cm (the expert: a median 1.9), and let go with the hand moving faster than 5 mm a step.
    For the second target also the median distance of the first from the container's centre (first_r; its slot is
    SLOT_FIRST out), the median distance between the two (gap), and the share let go nearer the first than an object
    is wide (no_room: 5 cm, so on it or against it)."""
    out = {}
    for i in sorted({r["target"] for r in releases}):
        r = {k: np.array([x[k] for x in releases if x["target"] == i]) for k in ("slot_err", "drop", "speed")}
        out[i] = {"n": len(r["drop"]), "slot_err": float(np.median(r["slot_err"])),
                  "within_1cm": float(np.mean(r["slot_err"] < 0.01)), "drop": float(np.median(r["drop"])),
                  "dropped_3.5cm": float(np.mean(r["drop"] > 0.035)), "speed": float(np.median(r["speed"])),
                  "moving": float(np.mean(r["speed"] > 0.005))}
        second = [x for x in releases if x["target"] == i and "gap" in x]
        if second:           # the second target: the first's distance from the centre, and the two targets' apart
            gap = np.array([x["gap"] for x in second])
            out[i].update(first_r=float(np.median([x["first_r"] for x in second])), gap=float(np.median(gap)),
                          no_room=float(np.mean(gap < 2 * sim.HALF)))
    return out


class ExpertPolicy:
    """The scripted expert as a policy (reset, act), for comparison with a trained one (eval.py --ckpt expert)."""

    def __init__(self, env):
        self.env, self.seed = env, 0

    def reset(self, instruction):
        self.expert = sim.ScriptedExpert(self.env, seed=self.seed)
        self.seed += 1

    def act(self, obs):
        return self.expert.act(obs)


@torch.no_grad()
def subtask_at_start(policy, suite="long", episodes=100, split="train", seed_start=data.EVAL_SEED_START):
    """Does the CoT start with the right object? On `episodes` evaluation seeds at t = 0, decode the explicit CoT
    (policy: an eval.Policy in explicit mode, or anything with reset(instruction) and query(obs) -> {"cot"}) and
    read its Subtask: it names the first target alone ('first'), the second alone ('second', in `long`), or
    anything else ('other': a mix such as the first's colour with the second's shape, a distractor, nothing).
    Returns {'first', 'second', 'other'} as fractions and 'n'."""
    data.check_eval_seeds(seed_start)
    env = sim.PickPlaceEnv(suite=suite, holdout=sim.HOLDOUT, split=split)
    counts = dict.fromkeys(("first", "second", "other"), 0)
    for i in range(episodes):
        obs, info = env.reset(seed=seed_start + i)
        task = info["task"]
        policy.reset(info["instruction"])
        counts[named_target(task, policy.query(obs)["cot"])] += 1
    env.close()
    return {**{k: v / episodes for k, v in counts.items()}, "n": episodes}


@torch.no_grad()
def bbox_attention(policy, seeds, suite="single"):
    """Where does the model look when it writes the BBox? For each evaluation seed at t = 0: decode the explicit CoT,
    run it once more with the attention weights kept, and average, over layers, heads and the positions that predict
    the four location words, the attention to the image tokens. Returns [(image, (g, g) attention map, decoded box,
    true box)]. policy: an eval.Policy in explicit mode."""
    model, tok = policy.model, policy.tok
    env = sim.PickPlaceEnv(suite=suite, holdout=sim.HOLDOUT)
    loc_ids = {tok.ids[w] for w in LOC_WORDS}
    g = model.vision.grid
    out = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        policy.reset(info["instruction"])
        q = policy.query(obs)
        cot, ids = q["cot"], policy.prompt + q["cot_ids"]     # the ids as generated, not re-encoded from text
        batch = {"image": torch.as_tensor(obs["image"][None]), "instr": torch.tensor([policy.prompt]),
                 "state": torch.as_tensor(data.normalize_state(obs["state"], policy.state_stats)[None]),
                 "tokens": torch.tensor([ids]), "types": torch.full((1, len(ids)), TEXT)}
        for blk in model.blocks:
            blk.keep_attn = True
        model(batch)
        n_pre = model.cfg.n_vis + 1
        queries = [n_pre + p - 1 for p, i in enumerate(ids) if i in loc_ids]   # the positions that predict them
        att = torch.stack([blk.attn[0, :, queries, :model.cfg.n_vis] for blk in model.blocks]) if queries else None
        for blk in model.blocks:
            blk.keep_attn, blk.attn = False, None
        amap = np.zeros((g, g)) if att is None else att.mean((0, 1, 2)).reshape(g, g).numpy()
        out.append((obs["image"], amap, parse_bbox(cot), env.bbox(info["task"].targets[0])))
    env.close()
    return out


def draw_box(img, box, rgb):
    """Outline a normalised [x1 y1 x2 y2] box on an image in place."""
    H, W = img.shape[:2]
    x1, y1, x2, y2 = (np.clip(np.array(box) * [W, H, W, H], 0, [W - 1, H - 1, W - 1, H - 1])).astype(int)
    img[y1, x1:x2 + 1] = img[y2, x1:x2 + 1] = rgb
    img[y1:y2 + 1, x1] = img[y1:y2 + 1, x2] = rgb


def attention_png(path, frames, scale=4):
    """bbox_attention's frames -> one PNG: each frame darkened where the BBox positions do not look (brightness =
    attention, the most attended cell at full brightness), the true box in green and the decoded box in yellow."""
    tiles = []
    for image, amap, box, true in frames:
        big = image.repeat(scale, 0).repeat(scale, 1).astype(np.float64)
        heat = np.kron(amap / max(amap.max(), 1e-9), np.ones((big.shape[0] // amap.shape[0],) * 2))
        tile = (big * (0.15 + 0.85 * heat[..., None])).clip(0, 255).astype(np.uint8)
        draw_box(tile, true, (0, 255, 0))
        if box is not None:
            draw_box(tile, box, (255, 255, 0))
        tiles.append(tile)
    write_png(path, frame_strip([tiles], scale=1))


# ----------------------------------------------------------------------------------------------------------------
# Latent analysis: effective rank of img_next latents; PCA of the thinking latents by role
# ----------------------------------------------------------------------------------------------------------------
def effective_rank(M, eps=1e-12):
    """Roy & Vetterli (2007): exp of the entropy of the normalised singular values of M (N, d)."""
    s = np.linalg.svd(np.asarray(M, np.float64), compute_uv=False)
    p = s / max(s.sum(), eps)
    p = p[p > eps]
    return float(np.exp(-(p * np.log(p)).sum()))


@torch.no_grad()
def collect_latents(ck, dataset_path, n=256, seed=0):
    """Hidden states of a Stage II/III model on n training samples: img_next latents (n * 16, d), the three
    thinking latents (n, 3, d) and the instruction tokens' states (m, d)."""
    ck = load_checkpoint(ck) if isinstance(ck, str) else ck
    model = build_model(ck).eval()
    tok, fast = load_tokenizers(ck)
    dcfg = ck["data_config"]
    mode = "stage3" if ck["stage"] in ("stage2", "stage3") and dcfg["cot"] == "explicit" else "stage1"
    ds = data.SequenceDataset(data.load_dataset(dataset_path), tok, fast, mode=mode, img_next=dcfg["img_next"],
                              actions=False, horizon=dcfg["horizon"], future=dcfg["future"],
                              memory_prompt=dcfg.get("memory_prompt", False))
    batch = ds.random_batch(n, seed)
    h, types = model(batch)
    out = {"img_next": h[types == IMG_NEXT].numpy()}
    if (types == THINK).any():
        out["thinking"] = torch.stack(model.latents, 1).numpy()           # (n, 3, d): subtask, bbox, reasoning
    n_pre = model.cfg.n_vis + 1
    text = (types[:, n_pre:] == TEXT) & ~batch["cot_mask"]
    out["instruction"] = h[:, n_pre:][text].numpy()
    return out


def pca_2d(X):
    X = X - X.mean(0)
    _, _, vt = np.linalg.svd(X, full_matrices=False)
    return X @ vt[:2].T


def latent_figure(ck_path, dataset, path, n=200):
    lat = collect_latents(ck_path, dataset, n)
    groups = {"instruction": lat["instruction"][:: max(1, len(lat["instruction"]) // (3 * n))]}
    for j, role in enumerate(("subtask", "bbox", "reasoning")):
        groups[role] = lat["thinking"][:, j]
    names = list(groups)
    xy = pca_2d(np.concatenate([groups[g] for g in names]))
    sizes = np.cumsum([0] + [len(groups[g]) for g in names])
    scatter_png(path, {g: xy[a:b] for g, a, b in zip(names, sizes[:-1], sizes[1:])})
    # how separated are the roles? nearest-centroid accuracy of the 3 roles in the full space
    X = np.concatenate([groups[r] for r in ("subtask", "bbox", "reasoning")])
    y = np.repeat(np.arange(3), len(groups["subtask"]))
    cent = np.stack([X[y == i].mean(0) for i in range(3)])
    acc = float((np.argmin(((X[:, None] - cent[None]) ** 2).sum(-1), 1) == y).mean())
    return acc


# ----------------------------------------------------------------------------------------------------------------
# Model benchmark: training steps and one action chunk per mode, untrained weights (python eval.py --bench-model)
# ----------------------------------------------------------------------------------------------------------------
def _median_ms(fn, n):
    fn()                                                       # warm-up
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return float(np.median(times))


def _interleaved_ms(fns, n):
    """{name: fn} -> {name: [ms of each of n calls]}, the fns taking turns call by call after one warm-up round, so that
    a busy machine slows all of them alike."""
    times = {name: [] for name in fns}
    for r in range(n + 1):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            if r:                                              # round 0 is the warm-up
                times[name].append(1000 * (time.perf_counter() - t0))
    return times


def chunk_parts_ms(model, dit, tok, image, state, prompt, n_cot, rounds):
    """What one action chunk at batch 1 is made of: median ms per part over `rounds` rounds (after a warm-up), every
    part timed once per round so that a busy machine slows all of them alike. The parts that eval.Policy computes
    once (the instruction's FiLM parameters per episode, the DiT's adaLN parameters of its taus per policy) are timed
    too, but they are not part of a chunk."""
    times, n_next = {}, model.cfg.n_img_next
    k = dit.cfg.flow_steps
    noise = torch.randn(1, dit.cfg.horizon, dit.cfg.action_dim)
    memory = torch.zeros(1, dtype=torch.long) if dit.cfg.memory else None     # the release count, none so far

    def timed(name, fn):
        t0 = time.perf_counter()
        out = fn()
        times.setdefault(name, []).append(1000 * (time.perf_counter() - t0))
        return out
    with torch.inference_mode():
        for r in range(rounds + 1):
            if r == 1:
                times.clear()                                  # round 0 was the warm-up
            films = timed("not per chunk: the instruction's FiLM parameters (GRU), once per episode",
                          lambda: model.instruction_films(prompt))
            mods = timed(f"not per chunk: the DiT's adaLN of its {k} tau(s), once per policy", lambda: dit.step_mods(k))
            timed("vision encoder (4 convs, projector)", lambda: model.vision(image, films=films))
            g = timed("first pass: vision encoder + image, state and prompt tokens",
                      lambda: Generator(model, image, state, list(prompt) + [tok.start_think_id], len(prompt), films))
            for _ in range(2):
                timed("one thinking pass (x2)", lambda: g.think(1))
            timed("last thinking pass + <|end_of_thinking|> + 16 img_next", lambda: g.feed(
                [tok.think_id, tok.end_think_id] + [tok.img_next_id] * n_next, [THINK, TEXT] + [IMG_NEXT] * n_next,
                latent_first=True))
            cond, pad = g.condition()
            ctx = timed("DiT context, once per chunk (box readout, state token, cond_proj, cross k/v)",
                        lambda: dit.context(state, cond, pad, memory=memory))
            for i in range(k):
                timed(f"DiT velocity, one Euler step (x{k})", lambda: dit.velocity(noise, mods[:, i:i + 1], ctx))
            g = Generator(model, image, state, prompt, films=films)
            for _ in range(n_cot):
                timed("explicit: one CoT token pass (argmax + feed)", lambda: g.feed([int(g.logits().argmax())], [TEXT]))
    return {k: float(np.median(v)) for k, v in times.items()}


def optimizer_step_ms(params, n):
    """Median ms of one AdamW step over copies of `params` with random gradients: fused (one kernel for all of them,
    as stage1_explicit.make_optimizer builds it) and the loop over the parameters that torch takes on a CPU by default,
    the two interleaved round by round."""
    opts = {}
    for fused in (True, False):
        copies = [p.detach().clone().requires_grad_() for p in params]
        for c in copies:
            c.grad = torch.randn_like(c) * 1e-3
        opts["fused" if fused else "loop"] = torch.optim.AdamW(copies, lr=1e-3, weight_decay=0.01, fused=fused)
    times = _interleaved_ms({name: opt.step for name, opt in opts.items()}, n)
    return {name: float(np.median(t)) for name, t in times.items()}


class FreeDiT:
    """A stand-in action expert that costs nothing: its "chunk" is the noise it is given. generate(dit=FreeDiT())
    times everything of the latent + DiT chunk but the DiT (the VLM passes, the condition, the noise), so
    explicit / that time is the highest ratio that any saving in the DiT could reach (bench_model)."""

    def sample(self, noise, *args, **kwargs):
        return noise


def bench_model(data_path, batch_size=32, n=10, n_calls=50, threads=2, flow_steps=1):
    """Forward+backward of a Stage I and a Stage II (k = 3) batch (in fp32 and under bf16 autocast), the AdamW step
    of a Stage III run (fused and as a loop), the parts of one action chunk, and one action chunk per inference mode
    (the modes interleaved, call by call, on the same observation).
    The untrained model never emits <img_next>, so explicit decoding runs for exactly the dataset's mean CoT length
    and FAST decoding for its mean FAST length: the real token counts of a trained model. flow_steps: the DiT's
    Euler steps per chunk (eval.FLOW_STEPS, what Policy takes). Like eval.Policy, the modes get the instruction's FiLM
    parameters and the DiT's adaLN parameters computed once; the *_per_chunk modes compute them in every chunk.
    latent_free_dit is the latent chunk with a DiT that costs nothing (FreeDiT): explicit_over_latent_free_dit is the
    ceiling of the ratio that no saving in the DiT can pass."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    tok, fast = data.build_tokenizers(data_path)
    model = build_model(ModelConfig(vocab_size=tok.vocab_size))
    # the DiT that stage3_flow.py's defaults build (its box readout and release memory included), as the policy runs it
    dit = ActionExpert(dit_config(replace(Stage3Args(), flow_steps=flow_steps), model.cfg.d_model, data.HORIZON))
    raw = data.load_dataset(data_path)
    idx = np.random.default_rng(0).integers(0, 10 ** 9, batch_size)
    res = {"params_M": count_params(model) / 1e6, "dit_params_M": count_params(dit) / 1e6, "threads": threads}
    for name, mode in (("stage1", "stage1"), ("stage2_k3", ("stage2", 3))):
        ds = data.SequenceDataset(raw, tok, fast, mode=mode)
        batch = ds.batch(idx % len(ds))
        res[f"{name}_len"] = int(batch["tokens"].shape[1]) + model.cfg.n_vis + 1

        def step(bf16=False):     # bf16: the forward under bfloat16 autocast, as training's --precision bf16
            model.zero_grad(set_to_none=True)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = vlm_losses(model, batch)
            (out["L_cot"] + 0.1 * out["L_vis"] + out["L_act_dis"]).backward()
        res[f"{name}_fwd_bwd_ms"] = _median_ms(step, n)
        res[f"{name}_fwd_bwd_bf16_ms"] = _median_ms(functools.partial(step, bf16=True), n)
        res[f"{name}_bf16_over_fp32"] = res[f"{name}_fwd_bwd_bf16_ms"] / res[f"{name}_fwd_bwd_ms"]
    res["cpu_has_bf16"] = cpu_has_bf16()     # what --precision auto reads: without it bf16 is emulated, and slow
    res["stage2_over_stage1"] = res["stage2_k3_fwd_bwd_ms"] / res["stage1_fwd_bwd_ms"]
    steps = optimizer_step_ms([*model.parameters(), *dit.parameters()], 5 * n)    # what a Stage III step updates
    res.update({f"adamw_step_{name}_ms": v for name, v in steps.items()})
    ds1 = data.SequenceDataset(raw, tok, fast, mode="stage1")
    b = ds1.batch(np.arange(min(256, len(ds1))))
    n_cot = int(b["cot_mask"].sum(1).float().mean()) - 1      # minus the end-of-CoT <img_next> target
    n_act = int(b["act_mask"].sum(1).float().mean()) - 1      # minus EOS
    res.update(mean_cot_tokens=n_cot, mean_fast_tokens=n_act)
    model.eval(), dit.eval()
    prompt = data.prompt_ids(tok, "put the red cube in the blue bowl")
    image, state = b["image"][:1], b["state"][:1]
    res.update({f"part: {k}": v for k, v in chunk_parts_ms(model, dit, tok, image, state, prompt, n_cot, n).items()})
    with torch.inference_mode():   # what eval.Policy computes once per episode (films) and once per policy (mods)
        films, mods = model.instruction_films(prompt), dit.step_mods(flow_steps)
    # the *_per_chunk modes compute the FiLM parameters and the DiT's adaLN parameters at every chunk, as the policy
    # did before it kept them (the same code otherwise): the saving, measured in the same rounds
    memory = torch.zeros(1, dtype=torch.long) if dit.cfg.memory else None
    modes = {"latent_dit": dict(mode="latent", dit=dit, mods=mods, films=films, memory=memory),
             "latent_fast": dict(mode="latent", max_act=n_act, films=films),
             "explicit_fast": dict(mode="explicit", max_cot=n_cot, max_act=n_act, films=films),
             "latent_free_dit": dict(mode="latent", dit=FreeDiT(), films=films),
             "latent_dit_per_chunk": dict(mode="latent", dit=dit, memory=memory),
             "explicit_fast_per_chunk": dict(mode="explicit", max_cot=n_cot, max_act=n_act)}
    calls = {name: functools.partial(generate, model, tok, image, state, prompt, **kw) for name, kw in modes.items()}
    out = calls["explicit_fast"]()
    if (len(out["cot_ids"]), len(out["fast"])) != (n_cot, n_act):    # else the modes would not do the work we say
        raise RuntimeError(f"the bench's explicit chunk decoded {len(out['cot_ids'])} CoT and {len(out['fast'])} FAST "
                           f"tokens, not the dataset's mean {n_cot} and {n_act}: the untrained model stopped early")
    times = _interleaved_ms(calls, n_calls)
    for name, t in times.items():
        res[f"{name}_ms"], res[f"{name}_p90_ms"] = float(np.median(t)), float(np.percentile(t, 90))
    res["explicit_over_latent_dit"] = res["explicit_fast_ms"] / res["latent_dit_ms"]
    res["explicit_over_latent_free_dit"] = res["explicit_fast_ms"] / res["latent_free_dit_ms"]   # the ceiling
    res["explicit_over_latent_dit_per_chunk"] = res["explicit_fast_per_chunk_ms"] / res["latent_dit_per_chunk_ms"]
    res["n_calls"] = n_calls
    return res


# ----------------------------------------------------------------------------------------------------------------
# PNG output without extra packages
# ----------------------------------------------------------------------------------------------------------------
def write_png(path, img):
    """uint8 (H, W, 3) -> PNG file (zlib, one filter byte per row)."""
    img = np.ascontiguousarray(img, np.uint8)
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag, payload):
        return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", zlib.crc32(tag + payload))
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def frame_strip(rows, scale=2, gap=2):
    """rows: list of lists of (H, W, 3) frames -> one image, a row per rollout."""
    H, W = rows[0][0].shape[:2]
    n = max(len(r) for r in rows)
    out = np.full((len(rows) * (H * scale + gap), n * (W * scale + gap), 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, f in enumerate(r):
            y, x = i * (H * scale + gap), j * (W * scale + gap)
            out[y:y + H * scale, x:x + W * scale] = f.repeat(scale, 0).repeat(scale, 1)
    return out


ROLE_RGB = {"subtask": (220, 50, 40), "bbox": (40, 140, 40), "reasoning": (40, 80, 220), "instruction": (170, 170, 170)}


def scatter_png(path, groups, size=320, radius=2):
    """groups: name -> (N, 2) points, drawn in ROLE_RGB colours (grey first, so the roles lie on top)."""
    pts = np.concatenate(list(groups.values()))
    lo, hi = pts.min(0), pts.max(0)
    img = np.full((size, size, 3), 255, np.uint8)
    for name in sorted(groups, key=lambda g: g != "instruction"):
        uv = (groups[name] - lo) / np.maximum(hi - lo, 1e-9) * (size - 2 * radius - 8) + radius + 4
        for u, v in uv.astype(int):
            img[size - v - radius:size - v + radius + 1, u - radius:u + radius + 1] = ROLE_RGB[name]
    write_png(path, img)
