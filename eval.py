"""eval.py: closed-loop evaluation, latency, robustness, ablations, and the whole pipeline.

Paper: section "Experiments" (success rates), "Analysis" (tables "Robustness under visual perturbations",
"Ablation study of different forms of CoT supervision", "Effect of CoT supervision and inference-time reasoning",
figure "Effect of EMA on latent text token distributions") and the latency claim (latent inference up to 90% faster
than explicit CoT). Every number here is measured by a command of this file on evaluation seeds that training never
saw (data.EVAL_SEED_START and up). What the model uses, where it looks, its latents and the model benchmark are in
diagnostics.py; this file runs them from its command line and in the pipeline.

    python eval.py --pipeline              # data, stage 1, 2, 3, every evaluation -> results/summary.md (~90 min)
    python eval.py --pipeline --quick      # the same end to end in about 20 seconds (what the smoke test runs)
    python eval.py --ckpt runs/stage3/ckpt.pt --suite single --episodes 100     # one success rate
    python eval.py --latency               # ms per action chunk of every inference mode, same inputs
    python eval.py --bench-model           # training steps, the parts of one action chunk, every mode (untrained)
"""
import collections
import functools
import json
import math
import os
import platform
import re
import time
import warnings
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch

import data
import sim
from diagnostics import (FAR, ExpertPolicy, ReadoutWatch, ReleaseWatch, action_reliance, attention_png, bbox_at_start,
                         bbox_attention, bench_model, collect_latents, cot_agreement_scores, effective_rank,
                         frame_strip, latent_figure, oracle_boxes, oracle_world, place_gain_report,
                         readout_after_first, readout_at_start, readout_scores, release_scores, subtask_after_first,
                         subtask_at_start, true_cot, write_png)
from model import N_THINK, STAGES, ActionExpert, DiTConfig, build_model, generate, load_checkpoint, load_tokenizers
from stage1_explicit import image_reliance, parse_config
from stage3_flow import dit_state, reads_boxes

HOLDOUT = sim.HOLDOUT
EXEC_HORIZON = 4         # actions executed from each predicted chunk of 8 before the policy is queried again
NOISE_SCALE = 0.0        # std of the DiT's starting noise at inference: 0 (the centre) succeeded in 56% of single
                         # episodes where 1 (the trained distribution) did in 48.5%, on the same 200 seeds
FLOW_STEPS = 1           # the DiT's Euler steps at inference (trained checkpoints say 4, the official code's): from
                         # zero noise one step returns the velocity at tau = 0, the DiT's estimate of the mean chunk;
                         # it succeeded in 144 of 200 single episodes where 4 steps did in 132 (EXPERIMENTS.md, third
                         # round)


# ----------------------------------------------------------------------------------------------------------------
# The policy: a checkpoint and an inference mode -> actions
# ----------------------------------------------------------------------------------------------------------------
def trained_mode(ck):
    """The inference mode a checkpoint was trained for (Stage III ablation variants keep their sequence format)."""
    if ck["stage"] == "stage2":
        return "latent"
    if ck["stage"] == "stage3":
        return {"stage3": "latent", "stage1": "explicit", "nocot": "nocot"}[ck["mode"]]
    return "explicit" if ck["data_config"]["cot"] == "explicit" else "nocot"


class Policy:
    """Wraps a checkpoint of any stage. Modes:
      "explicit": decode the textual CoT, then act (a Stage I model; or a Stage III DiT trained on explicit CoT);
      "latent":   three thinking latents, then act (Stage II with FAST tokens, Stage III with the DiT: LaRA);
      "nocot":    the prompt alone, no thinking and no img_next tokens (the paper's "infer w/o CoT").
    Acts with the first `exec_horizon` actions of each chunk, then queries again (receding horizon)."""

    def __init__(self, ck, mode="auto", exec_horizon=None, device="cpu", seed=0, noise_scale=NOISE_SCALE,
                 flow_steps=FLOW_STEPS, true_boxes=False, unstick=0.0, ensemble=0.0, true_cot=0):
        ck = load_checkpoint(ck) if isinstance(ck, str) else ck
        self.stage, self.dcfg = ck["stage"], ck["data_config"]
        self.model = build_model(ck).to(device).eval()
        self.tok, self.fast = load_tokenizers(ck)
        self.state_stats = ck["state_stats"]
        self.dit = None
        if self.stage == "stage3":
            self.dit = ActionExpert(DiTConfig(**ck["dit_config"])).to(device).eval()
            self.dit.load_state_dict(ck["dit"])
        trained = trained_mode(ck)
        self.mode = trained if mode == "auto" else mode
        if self.mode not in ("explicit", "latent", "nocot"):
            raise ValueError(f"mode {mode!r}: use auto, explicit, latent or nocot")
        # "nocot" at inference drops img_next too (paper); a model trained without CoT keeps its own format
        self.img_next = self.dcfg["img_next"] and not (self.mode == "nocot" and trained != "nocot")
        self.exec_horizon, self.device = EXEC_HORIZON if exec_horizon is None else exec_horizon, device
        if not 1 <= self.exec_horizon <= self.dcfg["horizon"]:
            raise ValueError(f"exec_horizon {self.exec_horizon}: use 1 .. {self.dcfg['horizon']} (the chunk length)")
        self.seed, self.noise_scale = seed, noise_scale
        self.gen = torch.Generator(device="cpu").manual_seed(seed)
        if flow_steps is not None and flow_steps < 1:
            raise ValueError(f"flow_steps {flow_steps}: use at least 1 (None: the checkpoint's own)")
        self.flow_steps = flow_steps
        self.queue, self.prompt = [], None
        # a diagnostic DiT (stage3_flow.py --oracle-boxes) reads the true boxes, which rollout() puts in obs["boxes"]
        self.oracle = self.dit is not None and reads_boxes(self.dit)
        # true_boxes (a diagnostic): a box-head DiT reads the true boxes instead of its readout's, which measures
        # what a perfect readout would give this policy
        if true_boxes and (self.dit is None or self.dit.boxes is None):
            raise ValueError("true_boxes replaces a box readout: this checkpoint has none (a Stage III --box-head one)")
        self.true_boxes = true_boxes
        # true_cot (a diagnostic): an explicit policy's CoT begins with the first `true_cot` parts (1 Subtask, 2 and
        # the BBox, 3 all) of the frame's true CoT (diagnostics.true_cot, which rollout() puts in obs["cot"]) and
        # decodes the rest; cot_log, a list, collects (true parts, decoded CoT, gripper opening) per query of an
        # evaluation that only compares (cot_in_loop)
        if true_cot not in (0, 1, 2, 3) or (true_cot and self.mode != "explicit"):
            raise ValueError(f"true_cot {true_cot}: the number of true CoT parts (0-3) that replace decoded ones, in "
                             f"explicit mode (this policy's: {self.mode})")
        self.true_cot, self.cot_log = true_cot, None
        self.unstick, self.last_state, self.ensemble = unstick, None, ensemble
        # a --memory DiT reads how often its hand has held something and let it go: counted in act() (or, for a
        # policy that only watches another act, by diagnostics.ReadoutWatch through remember())
        self.reads_memory = self.dit is not None and self.dit.cfg.memory
        self.memory, self.memory_now = data.ReleaseMemory(), 0

    def reset(self, instruction):
        self.queue, self.last_state = [], None
        # the prompt per release count: " #k" in it for a --memory-prompt model, the same prompt for every count else
        self.prompts = [data.prompt_ids(self.tok, instruction, k if self.dcfg.get("memory_prompt") else 0)
                        for k in range(data.MAX_MEMORY + 1)]
        self.prompt = self.prompts[0]
        self.memory, self.memory_now = data.ReleaseMemory(), 0

    def reseed(self, episode):
        """The DiT's noise for an episode from its seed alone (rollout calls it), so that a sampling policy
        (noise_scale > 0, unstick) plays a seed the same whatever it played before."""
        self.gen.manual_seed(int(np.random.SeedSequence([self.seed, episode]).generate_state(1)[0]))   # 32 bits

    def remember(self, obs, action=None):
        """Count this step into the release memory: its observation before the query (action None), then the action
        taken after it."""
        if action is None:
            self.memory_now = self.memory.observe(obs["state"][3])
        else:
            self.memory.command(bool(action[3] > 0))

    def query(self, obs):
        """One call of model.generate on this observation: its whole output dict."""
        image = torch.as_tensor(obs["image"][None]).to(self.device)
        state = torch.as_tensor(data.normalize_state(obs["state"], self.state_stats)[None]).to(self.device)
        boxes = None
        if self.oracle or self.true_boxes:      # the diagnostics that act on the true boxes (oracle_boxes)
            if "boxes" not in obs:
                raise ValueError("this policy acts on the true boxes (a diagnostic: stage3_flow.py --oracle-boxes, or "
                                 "true_boxes): evaluate it with eval.rollout, which puts them in obs['boxes']")
            boxes = torch.as_tensor(obs["boxes"], dtype=torch.float32).reshape(1, 8).to(self.device)
        world = None
        if self.true_boxes and self.dit.world is not None:     # a world readout: its true values too
            world = torch.as_tensor(obs["world"], dtype=torch.float32).reshape(1, 6).to(self.device)
        if self.oracle:
            state = dit_state({"state": state, "boxes": boxes.reshape(1, 2, 4)}, self.dit)
            boxes = None                        # an oracle DiT reads them as state, not in place of a readout
        noise_scale, flow_steps = self.noise_scale, self.flow_steps
        if self.unstick and self.dit is not None:
            # the mean chunk is deterministic: a hand that is back where it was at the last query (within `unstick`
            # metres, the fingers too) would do the same again forever; sample this chunk instead (the paper's sampler)
            s = np.asarray(obs["state"], np.float64)
            if self.last_state is not None and np.abs(s - self.last_state).max() < self.unstick:
                noise_scale, flow_steps = 1.0, 4
            self.last_state = s
        memory = torch.tensor([self.memory_now], device=self.device) if self.reads_memory else None
        cot_ids, max_cot = None, 100
        if self.true_cot or self.cot_log is not None:
            if "cot" not in obs:
                raise ValueError("this policy reads the true CoT (true_cot, or a cot_log): evaluate it with "
                                 "eval.rollout, which puts it in obs['cot']")
            if self.true_cot:    # each part tokenised on its own, as data.SequenceDataset does
                cot_ids = [i for part in obs["cot"][:self.true_cot] for i in self.tok.encode(part)]
                max_cot = 0 if self.true_cot == 3 else max_cot - len(cot_ids)
        out = generate(self.model, self.tok, image, state, self.prompts[self.memory_now], self.mode, n_think=3,
                       img_next=self.img_next, dit=self.dit, action_shape=(self.dcfg["horizon"], 4),
                       generator=self.gen, noise_scale=noise_scale, flow_steps=flow_steps, boxes=boxes, world=world,
                       memory=memory, cot_ids=cot_ids, max_cot=max_cot)
        if self.cot_log is not None:
            self.cot_log.append((obs["cot"], out["cot"], float(obs["state"][3])))
        return out

    def chunk(self, obs):
        """One query: the (H, 4) action chunk in env units, and the decoded CoT text ('' when latent)."""
        out, H = self.query(obs), self.dcfg["horizon"]
        if out["actions"] is not None:
            a = out["actions"].cpu().numpy()
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")   # a malformed FAST sequence is truncated or padded, never fatal
                a = self.fast.decode(out["fast"], H, 4)
        return np.clip(self.fast.unnormalize(a), -1, 1), out["cot"]

    def act(self, obs):
        self.remember(obs)
        a = self._act(obs)
        self.remember(obs, a)
        return a

    def _act(self, obs):
        if self.ensemble:       # ACT's temporal ensembling: a chunk every step, the overlapping predictions averaged
            chunk, _ = self.chunk(obs)
            self.queue = [c[1:] for c in self.queue if len(c) > 1] + [chunk]
            pred = np.stack([c[0] for c in self.queue[::-1]])              # newest first
            w = np.exp(-self.ensemble * np.arange(len(pred)))
            a = (w[:, None] * pred).sum(0) / w.sum()
            return a.astype(np.float32)
        if not self.queue:
            chunk, _ = self.chunk(obs)
            self.queue = list(chunk[:self.exec_horizon])
        return self.queue.pop(0)


# ----------------------------------------------------------------------------------------------------------------
# Perturbations (paper, "Robustness of latent representations"), scaled from the paper's image size to ours
# ----------------------------------------------------------------------------------------------------------------
PAPER_IMAGE = 224        # the VLM input size the paper's kernels refer to (Qwen3-VL at 224 x 224)


def gaussian_kernel(size, sigma):
    x = np.arange(size) - (size - 1) / 2
    k = np.exp(-x ** 2 / (2 * sigma ** 2))
    return k / k.sum()


def gaussian_blur(img, size, sigma):
    """Separable Gaussian blur of a uint8 (H, W, 3) image, reflect padding, like cv2.GaussianBlur."""
    k, r = gaussian_kernel(size, sigma), size // 2
    x = np.pad(img.astype(np.float64), ((r, r), (r, r), (0, 0)), mode="reflect")
    x = sum(k[i] * x[:, i:i + img.shape[1]] for i in range(size))
    x = sum(k[i] * x[i:i + img.shape[0]] for i in range(size))
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def gaussian_noise(img, std, rng):
    return np.clip(img + rng.normal(0, std, img.shape), 0, 255).astype(np.uint8)


def scaled_blur(size, sigma, image_size):
    """The paper's kernel at PAPER_IMAGE pixels scaled to image_size: sigma * s and the nearest odd size >= 3."""
    s = image_size / PAPER_IMAGE
    k = int(round(size * s))
    return max(3, k + (k % 2 == 0)), sigma * s


def perturbations(image_size):
    """name -> function(img, rng): the table's four columns plus the clean run."""
    (kh, sh), (kl, sl) = scaled_blur(15, 5.0, image_size), scaled_blur(9, 3.0, image_size)
    return {
        "clean": lambda img, rng: img,
        f"blur-H ({kh}x{kh}, sigma {sh:.2f})": lambda img, rng: gaussian_blur(img, kh, sh),
        f"blur-L ({kl}x{kl}, sigma {sl:.2f})": lambda img, rng: gaussian_blur(img, kl, sl),
        "noise-H (std 50)": lambda img, rng: gaussian_noise(img, 50.0, rng),
        "noise-L (std 30)": lambda img, rng: gaussian_noise(img, 30.0, rng),
    }


# ----------------------------------------------------------------------------------------------------------------
# Closed-loop success
# ----------------------------------------------------------------------------------------------------------------
def wilson(k, n, z=1.96):
    """95% Wilson score interval of a success rate k / n."""
    if n == 0:
        return 0.0, 0.0
    p, d = k / n, 1 + z ** 2 / n
    c, h = (p + z ** 2 / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z ** 2 / (4 * n ** 2)) / d
    return max(0.0, c - h), min(1.0, c + h)


def family(task):
    """A task family: the first target's shape and the container's kind, e.g. 'cube -> bowl'."""
    return f"{task.names[task.targets[0]].split()[1]} -> {task.names[task.container].split()[1]}"


GRASP_TOL = sim.HOLD_DIST   # "reached": the end effector within 2.5 cm of the target, where the expert holds it
LIFT_Z = 0.03            # "lifted": the first target at least 3 cm above its resting height
MARKS = ("reached", "closed on it", "lifted", "success")   # rollout()'s marks ("closed on it": at the first try)
LONG_MARKS = MARKS[:3] + ("placed", "reached 2nd", "lifted 2nd") + MARKS[3:]   # the same, with two targets
LONG_CAUSES = ("2nd first", "stacked", "off table", "off table, once held", "idle hand")   # why `long` fails (rollout())
IDLE_STEPS, IDLE_RANGE = 40, 0.02   # "idle hand": over the last 40 steps of a failed episode the hand stayed in 2 cm
STACK_DZ, STACK_DXY = 0.03, 0.04   # "stacked": the 2nd's centre this much above the 1st's, and this near it in x, y


def rollout(policy, env, seed, perturb=None, frames_every=0):
    """One episode; returns (success, steps, frames, task, marks). marks: how far the targets got, from the ground
    truth: 'reached' (the end effector came within GRASP_TOL of the first target: where the expert's grasp holds
    it), 'closed on it' (the first time the policy closed the fingers, the end effector was that near it: the grasp
    was aimed well at the first try), 'lifted' (it rose LIFT_Z above its rest), 'success'. They say where the
    failures happen. With two targets (`long`) also 'placed' (the first one lay released in the container at some
    step) and 'reached 2nd' and 'lifted 2nd' (the same marks for the second target, counted only once the first is
    placed), in LONG_MARKS order, and then
    the causes of failure (LONG_CAUSES), each true if the episode failed and it happened at some step: '2nd first'
    (the second target rose LIFT_Z before the first ever had), 'stacked' (the second, in no finger's grip, lay on
    the first: its centre STACK_DZ higher and within STACK_DXY in x, y) and 'off table' (a target left the area
    where objects are laid out, sim.TABLE_XY, by more than 5 cm: pushed, or a cylinder knocked over that rolled
    away), and of those 'off table, once held' (that target had been between both fingers before: dropped or flung,
    not pushed); 'idle hand' (the hand stayed within IDLE_RANGE in every axis over the last IDLE_STEPS steps:
    standing still, or going round the same few positions; a deterministic policy that sees the same observation
    again repeats itself). A policy with `oracle` set (a diagnostic DiT) or `true_boxes` set gets the true boxes in
    obs["boxes"] (oracle_boxes); one with `reseed` (Policy) is reseeded from the episode's seed."""
    obs, info = env.reset(seed=seed)
    policy.reset(info["instruction"])
    if hasattr(policy, "reseed"):       # a sampling Policy: this episode's noise from its seed
        policy.reseed(seed)
    targets = env.task.targets
    rest_z = [env.body_pos(n)[2] for n in targets]
    reached, lifted, placed = [False] * len(targets), [False] * len(targets), False
    second = {"reached 2nd": False, "lifted 2nd": False}     # the second target's marks, after the first is placed
    held = [False] * len(targets)
    closed_on = None                 # where the first close command found the hand: near the first target or not
    hand = collections.deque(maxlen=IDLE_STEPS)    # the end effector's last positions, for 'idle hand'
    causes = dict.fromkeys(LONG_CAUSES, False)
    rng, frames = np.random.default_rng(seed), []
    reads_cot = getattr(policy, "true_cot", False) or getattr(policy, "cot_log", None) is not None
    shadow = sim.PickPlaceEnv(env.suite) if reads_cot else None       # where the expert plays on (true_cot)
    for t in range(env.max_steps):
        if perturb is not None:
            obs = {**obs, "image": perturb(obs["image"], rng)}
        if frames_every and t % frames_every == 0:
            frames.append(obs["image"])
        if getattr(policy, "oracle", False):
            obs = {**obs, "boxes": oracle_boxes(env)}
        elif getattr(policy, "true_boxes", False):
            obs = {**obs, "boxes": oracle_boxes(env, place=policy.dit.cfg.place_box)}
            if policy.dit.world is not None:
                obs["world"] = oracle_world(env)
        if reads_cot and not policy.queue:      # a step where the policy queries its model
            obs = {**obs, "cot": true_cot(env, shadow, seed + t)}
        action = policy.act(obs)
        if closed_on is None and action[3] > 0:
            closed_on = bool(np.linalg.norm(env.ee_pos() - env.body_pos(targets[0])) < GRASP_TOL)
        obs, _, terminated, truncated, info = env.step(action)
        hand.append(env.ee_pos())
        for i, name in enumerate(targets):
            p = env.body_pos(name)
            reached[i] = reached[i] or bool(np.linalg.norm(hand[-1] - p) < GRASP_TOL)
            lifted[i] = lifted[i] or bool(p[2] > rest_z[i] + LIFT_Z)
            off = bool(np.any(np.abs(p[:2]) > sim.TABLE_XY + 0.05))
            causes["off table"] |= off
            causes["off table, once held"] |= off and held[i]
        if len(targets) > 1:
            grip = [env.held(n) for n in targets]          # touched by a finger now
            held = [h or env.grasped(n) for h, n in zip(held, targets)]    # between both fingers, now or before
            placed = placed or (env.in_container(targets[0]) and not grip[0])
            causes["2nd first"] |= lifted[1] and not lifted[0]     # lifted marks never reset
            d = env.body_pos(targets[1]) - env.body_pos(targets[0])
            causes["stacked"] |= bool(d[2] > STACK_DZ and np.linalg.norm(d[:2]) < STACK_DXY and not grip[1])
            if placed:
                second["reached 2nd"] |= bool(np.linalg.norm(hand[-1] - env.body_pos(targets[1])) < GRASP_TOL)
                second["lifted 2nd"] |= bool(env.body_pos(targets[1])[2] > rest_z[1] + LIFT_Z)
        if terminated or truncated:
            break
    if shadow is not None:
        shadow.close()
    if hasattr(policy, "episode_end"):      # a watch (diagnostics.ReleaseWatch) that reads the last step too
        policy.episode_end()
    marks = {"reached": reached[0], "closed on it": bool(closed_on), "lifted": lifted[0]}
    if len(targets) > 1:
        marks |= {"placed": placed, **second}
    marks["success"] = ok = bool(info["success"])
    if len(targets) > 1:
        last = np.array(hand)
        causes = {c: v and not ok for c, v in causes.items()}       # causes of failure: marked in failures only
        still = len(last) == IDLE_STEPS and bool(np.all(last.max(0) - last.min(0) < IDLE_RANGE))
        causes["idle hand"] = not ok and still
        marks |= causes
    return info["success"], t + 1, frames, info["task"], marks


def success_rate(policy, suite="single", episodes=100, split="train", perturb=None, seed_start=None,
                 holdout=HOLDOUT, log_every=0, max_steps=None):
    """Success over `episodes` evaluation seeds; {'rate', 'ci', 'n', 'k', 'families': {family: (k, n)},
    'funnel': {mark: episodes} (the marks of rollout(), counted), 'failed': the seeds of the failed episodes}."""
    seed_start = data.check_eval_seeds(data.EVAL_SEED_START if seed_start is None else seed_start)
    env = sim.PickPlaceEnv(suite=suite, holdout=holdout, split=split, max_steps=max_steps)
    wins, fams, funnel, failed, t0 = 0, {}, {}, [], time.time()
    for i in range(episodes):
        ok, _, _, task, marks = rollout(policy, env, seed_start + i, perturb)
        wins += ok
        if not ok:
            failed.append(seed_start + i)
        k, n = fams.get(family(task), (0, 0))
        fams[family(task)] = (k + ok, n + 1)
        for m, v in marks.items():
            funnel[m] = funnel.get(m, 0) + v
        if log_every and (i + 1) % log_every == 0:
            print(f"  {suite}/{split}: {i + 1}/{episodes} episodes, {wins} successes, "
                  f"{(time.time() - t0) / (i + 1):.2f} s/episode", flush=True)
    env.close()
    return {"rate": wins / episodes, "ci": wilson(wins, episodes), "n": episodes, "k": wins, "families": fams,
            "funnel": funnel, "failed": failed}


def placements(policy, episodes=100, seed_start=None, split="train"):
    """`long`: how the policy lets its targets go (diagnostics.ReleaseWatch: slot error, drop height, hand speed), on
    `episodes` evaluation seeds; policy "expert": the scripted expert. {'k': successes, 'n', 'releases':
    release_scores per target index}."""
    seed_start = data.check_eval_seeds(data.EVAL_SEED_START if seed_start is None else seed_start)
    env = sim.PickPlaceEnv(suite="long", holdout=HOLDOUT, split=split)
    watch = ReleaseWatch(ExpertPolicy(env) if policy == "expert" else policy, env)
    wins = sum(rollout(watch, env, seed_start + i)[0] for i in range(episodes))
    env.close()
    return {"k": wins, "n": episodes, "releases": release_scores(watch.releases)}


def readout_in_loop(ckpt, driver="policy", suite="long", episodes=50, seed_start=None, split="train", **policy_kw):
    """How right the box (and world) readouts of a --box-head Stage III ckpt are at the states an episode reaches,
    per phase (diagnostics.ReadoutWatch): driver "policy" lets the policy act on its own readouts (closed loop),
    "expert" lets the scripted expert act and only reads. policy_kw: Policy's settings (exec_horizon, noise_scale,
    ...). Returns {"scores": readout_scores, "k": successes, "n"}."""
    start = data.check_eval_seeds(data.EVAL_SEED_START if seed_start is None else seed_start)
    reader, env = Policy(ckpt, **policy_kw), sim.PickPlaceEnv(suite=suite, holdout=HOLDOUT, split=split)
    watch = ReadoutWatch(reader if driver == "policy" else ExpertPolicy(env), reader, env,
                         every=reader.exec_horizon)
    k = sum(rollout(watch, env, start + i)[0] for i in range(episodes))
    watch.close()
    env.close()
    return {"scores": readout_scores(watch.records), "k": int(k), "n": episodes}


def cot_in_loop(ckpt, suite="single", episodes=50, seed_start=None, split="train"):
    """An explicit policy's decoded CoT along its own rollouts against the true CoT of each frame it queried on
    (diagnostics.cot_agreement_scores), with its successes."""
    policy = Policy(ckpt, mode="explicit")
    policy.cot_log = []
    r = success_rate(policy, suite, episodes, split=split, seed_start=seed_start, log_every=10)
    return {**r, **cot_agreement_scores(policy.cot_log)}


def collect_takeovers(ckpt, suite, episodes, out, seed=0):
    """Recovery data, DAgger-style: the policy of ckpt drives each training episode for a number of steps drawn from
    [0, 2/3 of the step limit), then the scripted expert takes over from the state the policy left (a missed grasp,
    an empty hand over the container, the wrong object) and finishes; only the expert's part is recorded."""
    episodes = data.collect(suite, episodes, seed_start=data.TAKEOVER_SEED_START, policy=Policy(ckpt, seed=seed),
                            takeover=(0, 2 * sim.MAX_STEPS[suite] // 3))
    data.save_dataset(out, episodes, suite)
    print(f"wrote {out}")
    return episodes


# ----------------------------------------------------------------------------------------------------------------
# Latency: ms per action chunk, every mode on the same observations
# ----------------------------------------------------------------------------------------------------------------
def latency(policies, n_calls=50, seed=0, threads=None):
    """policies: name -> Policy. Each is called on the same n_calls observations (from the env, eval seeds).
    Returns name -> {'median_ms', 'p90_ms', 'n'}."""
    env = sim.PickPlaceEnv(suite="single")
    obs_list = []
    for i in range(n_calls):
        obs, info = env.reset(seed=data.EVAL_SEED_START + seed + i)
        obs_list.append((obs, info["instruction"]))
    env.close()
    for pol in policies.values():                     # warm-up, not timed
        pol.reset(obs_list[0][1])
        pol.chunk(obs_list[0][0])
    # the modes take turns on each observation, so that a load on the machine that comes and goes slows them alike
    # (timed one mode after the other, a busy spell slowed one mode and not the others: EXPERIMENTS.md, seventh
    # round)
    times = {name: [] for name in policies}
    for obs, instr in obs_list:
        for name, pol in policies.items():
            pol.reset(instr)
            t0 = time.perf_counter()
            pol.chunk(obs)
            times[name].append(1000 * (time.perf_counter() - t0))
    return {name: {"median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)), "n": len(t),
                   "threads": threads or torch.get_num_threads()} for name, t in times.items()}


# ----------------------------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------------------------
def first_episodes(r, n, seed_start):
    """A success_rate result cut to its first n episodes (seeds seed_start .. seed_start + n - 1): the clean cell
    of a table whose other cells played those n, so that each row compares the same episodes."""
    if n >= r["n"]:
        return r
    failed = [s for s in r["failed"] if s < seed_start + n]
    return {"rate": (n - len(failed)) / n, "ci": wilson(n - len(failed), n), "n": n, "k": n - len(failed),
            "failed": failed}


def pct(r):
    return f"{100 * r['rate']:.1f} [{100 * r['ci'][0]:.0f}, {100 * r['ci'][1]:.0f}] (n={r['n']})"


def md_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def machine_line():
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")),
               platform.processor()) if os.path.exists("/proc/cpuinfo") else platform.processor()
    return (f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} with {torch.get_num_threads()} "
            f"thread{'s' * (torch.get_num_threads() != 1)}, "
            f"python {platform.python_version()}, {time.strftime('%Y-%m-%d')}")


# ----------------------------------------------------------------------------------------------------------------
# The whole pipeline: data, stage 1, 2, 3, then every evaluation, into results/summary.md
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Budget:
    single_episodes: int = 2400     # demonstrations (data.py's defaults)
    long_episodes: int = 600
    s1: int = 3000                  # main run: Stage I steps (the stage scripts' defaults)
    s2: int = 300                   # Stage II steps per sub-stage
    s3: int = 12000                 # Stage III steps
    eval_single: int = 100          # evaluation episodes
    eval_long: int = 100
    eval_holdout: int = 50
    eval_modes: int = 50            # episodes for the other modes (explicit CoT, Stage II FAST, no CoT)
    erank_s1: int = 400             # Stage I steps of the with- and without-EMA models of the latent analysis
    robust_eval: int = 50
    latency_calls: int = 50
    bbox_eval: int = 100            # evaluation seeds for the t = 0 BBox IoU
    reliance_samples: int = 128     # training samples for the image reliance of the Stage I model
    max_steps: int = 0              # episode step limit (0: the suite's own, sim.MAX_STEPS)
    quick: bool = False


QUICK_BUDGET = Budget(single_episodes=6, long_episodes=3, s1=8, s2=3, s3=8, eval_single=2, eval_long=1,
                      eval_holdout=1, eval_modes=1, erank_s1=4, robust_eval=1,
                      latency_calls=3, bbox_eval=2, reliance_samples=16, max_steps=16,
                      quick=True)


class Timer:
    def __init__(self):
        self.times, self.t0 = {}, time.time()

    def run(self, name, fn, *a, **kw):
        print(f"\n=== {name} ===", flush=True)
        t0 = time.time()
        out = fn(*a, **kw)
        self.times[name] = time.time() - t0
        total = time.time() - self.t0
        print(f"=== {name}: {self.times[name]:.0f} s (total {total / 60:.1f} min, "
              f"{max(0, 60 - total / 60):.1f} min left of the 60-minute budget) ===", flush=True)
        return out


def train_main(root, B, runs, flags1=(), flags2=None, flags3=(), s1=None, s2=None, s3=None, batch=None, threads=None,
               keep=False, seed=0):
    """Stage I into runs/stage1, optionally Stage II, then Stage III (flags3=None skips it), each with `threads` torch
    threads (None: the stage's default) and training seed `seed`. keep: a stage whose checkpoint is there already,
    trained to its full step count, is kept instead of trained again (its seconds: None). Returns {stage: seconds}."""
    import stage1_explicit
    import stage2_curriculum
    import stage3_flow
    train = f"{root}/data/single.npz,{root}/data/long.npz"
    common = ["--quick"] * B.quick + ["--data", train] + ([] if batch is None else ["--batch-size", str(batch)]) + \
        ([] if threads is None else ["--threads", str(threads)]) + (["--seed", str(seed)] if seed else [])
    out = {}

    def stage(name, main, steps, argv):
        path = f"{runs}/{name}/ckpt.pt"
        if keep and os.path.exists(path) and load_checkpoint(path, name, partial=True)["step"] == steps:
            print(f"{name}: kept {path}, trained to its {steps} steps before", flush=True)
            out[name] = None
            return
        t0 = time.time()
        main([*common, "--out", f"{runs}/{name}", *argv])
        out[name] = time.time() - t0

    stage("stage1", stage1_explicit.main, s1, ["--steps", str(s1), *flags1])
    init, init_stage = f"{runs}/stage1/ckpt.pt", "stage1"
    if flags2 is not None:
        stage("stage2", stage2_curriculum.main, N_THINK * s2,
              ["--init", init, "--steps-per-substage", str(s2), *flags2])
        init, init_stage = f"{runs}/stage2/ckpt.pt", "stage2"
    if flags3 is not None:
        stage("stage3", stage3_flow.main, s3, ["--init", init, "--init-stage", init_stage, "--steps", str(s3), *flags3])
    return out


ABLATIONS = {   # name: (Stage I flags, Stage II flags or None to skip the curriculum, the paper's table row)
    "no CoT": (["--cot", "none", "--no-img-next"], None, ("x", "x", "x")),
    "text CoT (explicit)": (["--no-img-next"], None, ("v", "x", "x")),
    "latent text CoT": (["--no-img-next"], [], ("x", "v", "x")),
    "latent visual CoT": (["--cot", "none"], None, ("x", "x", "v")),
    "latent text + visual CoT (LaRA)": ([], [], ("x", "v", "v")),
}
LARA_ABL = "latent text + visual CoT (LaRA)"


def slug(name):
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def ema_stage1s(root, B, timer, threads=None):
    """The two Stage I models of the effective-rank analysis, with and without the EMA target, at a reduced budget
    (B.erank_s1 steps, batch 16). Returns {label: checkpoint path}."""
    base, out = f"{root}/runs/erank", {}
    for label, sub, flags in (("with EMA (tau_v = 0.99)", "ema", []), ("without EMA (tau_v = 0)", "no_ema",
                                                                        ["--no-ema"])):
        timer.run(f"latent analysis: train Stage I {label}", train_main, root, B, f"{base}/{sub}", flags1=flags,
                  flags3=None, s1=B.erank_s1, batch=16, threads=threads)
        out[label] = f"{base}/{sub}/stage1/ckpt.pt"
    return out


def ablation_main_budget(root, name, quick=False, seed=0, episodes=None, threads=2, keep=False, train_seed=0):
    """One variant of ABLATIONS trained as long as the main run (Budget's s1, s2 and s3; the quick budget with quick),
    with --box-fresh 0 in Stage III (no fresh scenes, so that every variant has the same Stage III),
    into runs/ablations_main/<slug>; then evaluated on `single` and `long` (Budget's eval_single and eval_long
    episodes, or `episodes` each) in the mode it was trained for and, unless that is nocot, without CoT at inference.
    Every stage trains with `threads` torch threads; with keep, a stage already trained there to its full step count
    is kept (train_main). Writes results/ablation_<slug>.json and returns what it holds; with a train_seed other
    than 0 (every stage's --seed), runs/ablations_main/<slug>__seed<k> and results/ablation_<slug>__seed<k>.json,
    a row of its own in the first ablation table (a second training seed of a variant: how far one run is from the
    next)."""
    names = {slug(n): n for n in ABLATIONS}
    if slug(name) not in names:
        raise SystemExit(f"--ablation {name!r}: use one of " + ", ".join(repr(n) for n in ABLATIONS))
    name = names[slug(name)]
    B = QUICK_BUDGET if quick else Budget()
    f1, f2, _ = ABLATIONS[name]
    tag = slug(name) + (f"__seed{train_seed}" if train_seed else "")
    runs = f"{root}/runs/ablations_main/{tag}"
    times = train_main(root, B, runs, flags1=f1, flags2=f2, flags3=["--box-fresh", "0"], s1=B.s1, s2=B.s2, s3=B.s3,
                       threads=threads, keep=keep, seed=train_seed)
    evaluate = functools.partial(success_rate, seed_start=data.EVAL_SEED_START + seed, max_steps=B.max_steps or None,
                                 log_every=25)
    out = {"name": name, "budget": {"s1": B.s1, "s2": B.s2 if f2 is not None else 0, "s3": B.s3},
           "machine": machine_line(), "train_s": times, "train_seed": train_seed, "results": {}}
    trained = trained_mode(load_checkpoint(f"{runs}/stage3/ckpt.pt", "stage3"))
    for mode in (trained,) + (("nocot",) if trained != "nocot" else ()):
        pol = Policy(f"{runs}/stage3/ckpt.pt", mode=mode)
        for suite, n in (("single", B.eval_single), ("long", B.eval_long)):
            r = out["results"][f"{mode} {suite}"] = evaluate(pol, suite, episodes or n)
            print(f"ablation {name!r} at the main budget, inference {mode}, {suite}: {pct(r)}; " +
                  ", ".join(f"{m} {v}/{r['n']}" for m, v in r["funnel"].items()), flush=True)
    os.makedirs(f"{root}/results", exist_ok=True)
    with open(f"{root}/results/ablation_{tag}.json", "w") as f:
        json.dump(out, f, indent=1, default=plain)
    return out


def ablation_results(root, seeds=False):
    """{name: what results/ablation_<slug>.json under root holds} for each variant of ABLATIONS that --ablation
    has trained there; with seeds, {name: [those of its other training seeds (ablation_<slug>__seed<k>.json), by k]}."""
    out, results = {}, f"{root}/results"
    files = os.listdir(results) if os.path.isdir(results) else []
    for name in ABLATIONS:
        if seeds:
            pattern = re.compile(rf"ablation_{slug(name)}__seed(\d+)\.json")
            paths = [f for _, f in sorted((int(m[1]), m[0]) for m in map(pattern.fullmatch, files) if m)]
        else:
            paths = [f"ablation_{slug(name)}.json"] * (f"ablation_{slug(name)}.json" in files)
        runs = []
        for path in paths:
            with open(f"{results}/{path}") as f:
                runs.append(json.load(f))
        if runs:
            out[name] = runs if seeds else runs[0]
    return out


def ablation_tables(root):
    """The CoT ablation of results/ablation_<slug>.json under root as two markdown tables: every variant in its
    trained mode and without CoT at inference (a row more for each other training seed it was run with), and the
    paper's CoT-at-inference table (the seed-0 runs). A variant without a file reads "not run" and names the command
    that runs it."""
    found, other_seeds, rows = ablation_results(root), ablation_results(root, seeds=True), []

    def row(marks, label, run):
        res = run["results"]
        trained = next(k.split()[0] for k in res)          # the keys are "<mode> <suite>", the trained mode first
        second = "nocot" if trained != "nocot" else None    # a variant trained without CoT has no second pair
        cells = [pct(res[f"{m} {s}"]) if m else "-" for m in (trained, second) for s in ("single", "long")]
        b, t = run["budget"], run["train_s"]
        steps = {"stage1": b["s1"], "stage2": f"3 x {b['s2']}", "stage3": b["s3"]}
        training = " + ".join(f"{steps[st]} ({'kept' if sec is None else f'{sec / 60:.0f}'})"
                              for st, sec in t.items())
        return (*marks, label, trained, *cells, training, run["machine"])

    for name, (_, _, marks) in ABLATIONS.items():
        if name not in found:
            rows.append((*marks, name, f"not run: `python eval.py --ablation {slug(name)}`", *["-"] * 6))
        else:
            rows.append(row(marks, name, found[name]))
        rows += [row(marks, f"{name}, training seed {run['train_seed']}", run) for run in other_seeds.get(name, [])]

    def cell(name, mode):
        res = found.get(name, {}).get("results", {})
        return [pct(res[f"{mode} {s}"]) if f"{mode} {s}" in res else "not run" for s in ("single", "long")]
    return (md_table(["Text-CoT", "Latent Text-CoT", "Latent Vis-CoT", "variant", "inference", "single", "long",
                      "single, no CoT at inference", "long, no CoT at inference",
                      "steps (minutes; kept: trained by an earlier run): I + II + III", "machine"], rows),
            md_table(["setting", "single", "long"],
                     [("train w/o CoT, infer w/o CoT", *cell("no CoT", "nocot")),
                      ("train w/ CoT (LaRA), infer w/o CoT", *cell(LARA_ABL, "nocot")),
                      ("train w/ CoT (LaRA), infer w/ CoT", *cell(LARA_ABL, "latent"))]))


def main_policies(runs, **dit_kw):
    """The main run's policies, one per inference mode, for the modes table and the latency benchmark. dit_kw: the
    DiT's sampler (noise_scale, flow_steps) for the two Stage III modes."""
    return {"LaRA: latent thinking + DiT (Stage III)": Policy(f"{runs}/stage3/ckpt.pt", **dit_kw),
            "latent thinking + FAST tokens (Stage II)": Policy(f"{runs}/stage2/ckpt.pt"),
            "explicit CoT text + FAST tokens (Stage I)": Policy(f"{runs}/stage1/ckpt.pt"),
            "no CoT at inference + DiT (Stage III)": Policy(f"{runs}/stage3/ckpt.pt", mode="nocot", **dit_kw)}


def rollout_strip(policy, path, seeds, suites, every=6, max_frames=12, max_steps=None, split="train", perturb=None):
    """Every `every`-th frame of the episode of each seed (the same task as success_rate gives that seed), a row
    each, into the PNG at path (the frames as the policy saw them, perturbed or not); returns a caption per row."""
    rows, captions = [], []
    for seed, suite in zip(seeds, suites):
        env = sim.PickPlaceEnv(suite=suite, holdout=HOLDOUT, split=split, max_steps=max_steps)
        ok, steps, frames, task, _ = rollout(policy, env, seed, perturb, frames_every=every)
        env.close()
        rows.append(frames[:max_frames])
        captions.append(f"{suite}, seed {seed}: \"{task.instruction}\" -> {'success' if ok else 'failure'} "
                        f"in {steps} steps")
    write_png(path, frame_strip(rows))
    return captions


def pipeline(args):
    """Data, the three stages, and every evaluation; writes results/summary.json (all that the summary is written
    from), results/summary.md (and the figures beside it) and, unless quick, the README's results block."""
    B = QUICK_BUDGET if args.quick else Budget()
    root, timer = args.root, Timer()
    res_dir, runs = f"{root}/results", f"{root}/runs"
    os.makedirs(res_dir, exist_ok=True)
    torch.set_num_threads(args.threads)
    seed0 = data.EVAL_SEED_START + args.seed
    for suite, n in (("single", B.single_episodes), ("long", B.long_episodes)):
        timer.run(f"data: {suite}", data.main, ["--suite", suite, "--episodes", str(n), "--out",
                                                 f"{root}/data/{suite}.npz"])
    stage_times = timer.run("train: stages I, II, III", train_main, root, B, runs, flags2=[], s1=B.s1, s2=B.s2,
                            s3=B.s3, threads=args.threads)
    pols = main_policies(runs)
    lara = pols["LaRA: latent thinking + DiT (Stage III)"]
    evaluate = functools.partial(success_rate, seed_start=seed0, max_steps=B.max_steps or None)
    S = {"single": timer.run("eval: LaRA on single", evaluate, lara, "single", B.eval_single, log_every=25),
         "long": timer.run("eval: LaRA on long", evaluate, lara, "long", B.eval_long, log_every=25),
         "holdout": timer.run("eval: LaRA on held-out combinations", evaluate, lara, "single", B.eval_holdout,
                              split="holdout")}
    modes = {name: S["single"] if p is lara else timer.run(f"eval: {name}", evaluate, p, "single", B.eval_modes)
             for name, p in pols.items()}
    lat = timer.run("latency", latency, pols, B.latency_calls, threads=args.threads)
    # the main run's model with and without thinking
    nocot = "no CoT at inference + DiT (Stage III)"
    robust_pols = {"LaRA (main run)": (lara, first_episodes(S["single"], B.robust_eval, seed0)),
                   "no CoT at inference + DiT (main run)": (pols[nocot], first_episodes(modes[nocot], B.robust_eval,
                                                                                         seed0))}
    robust = {}
    for pname, (p, clean) in robust_pols.items():
        for qname, fn in perturbations(64).items():
            robust[pname, qname] = clean if qname == "clean" else timer.run(
                f"robustness: {pname}, {qname}", evaluate, p, "single", B.robust_eval, perturb=fn)
    train_path = f"{root}/data/single.npz,{root}/data/long.npz"
    erank = {name: effective_rank(collect_latents(ck, train_path, 64)["img_next"])
             for name, ck in ema_stage1s(root, B, timer, args.threads).items()}
    reliance = image_reliance(f"{runs}/stage1/ckpt.pt", train_path, B.reliance_samples)
    explicit = Policy(f"{runs}/stage1/ckpt.pt", mode="explicit")
    grounding = timer.run("grounding: BBox at t = 0", bbox_at_start, explicit, "single", B.bbox_eval,
                          seed_start=seed0)
    timer.run("grounding: attention figure", lambda: attention_png(
        f"{res_dir}/bbox_attention.png", bbox_attention(explicit, range(seed0, seed0 + 6))))
    role_acc = timer.run("latent analysis", latent_figure, f"{runs}/stage3/ckpt.pt", train_path,
                         f"{res_dir}/latents_pca.png", 8 if B.quick else 200)
    captions = timer.run("rollout strip", rollout_strip, lara, f"{res_dir}/rollouts.png",
                         [seed0, seed0 + 1, seed0 + 2, seed0], ["single", "single", "single", "long"],
                         max_steps=B.max_steps or None)
    record = {"success": S, "latency": lat, "times": timer.times, "machine": machine_line(), "seed": args.seed,
              "threads": args.threads, "budget": asdict(B), "stage_times": stage_times, "modes": modes,
              "training": trained_stages(runs), "sampler": sampler(),
              "robust": [[p, q, r] for (p, q), r in robust.items()], "erank": erank, "role_acc": role_acc,
              "captions": captions, "reliance": reliance, "grounding": grounding}
    with open(f"{res_dir}/summary.json", "w") as f:
        json.dump(record, f, indent=1, default=plain)
    write_results(root, args.update_readme)
    print(f"\nwrote {res_dir}/summary.md in {time.time() - timer.t0:.0f} s")
    return S


def trained_stages(runs):
    """{stage: {"step", "metrics"}} of the main run's checkpoints, for the summary's training table."""
    cks = {st: load_checkpoint(f"{runs}/{st}/ckpt.pt", st) for st in STAGES}
    return {st: {"step": ck["step"], "metrics": ck["metrics"]} for st, ck in cks.items()}


def sampler():
    """How the evaluated policies act (the module's defaults), as the summary states it."""
    return {"exec_horizon": EXEC_HORIZON, "horizon": data.HORIZON, "noise_scale": NOISE_SCALE,
            "flow_steps": FLOW_STEPS}


def plain(x):
    """json.dump's fallback for numpy numbers and arrays."""
    return x.tolist() if hasattr(x, "tolist") else str(x)


def write_results(root, update=True):
    """results/summary.md (and, with update, the results block of the README.md beside results/) from what the
    pipeline saved in results/summary.json and the results/ablation_*.json that --ablation wrote: results/ alone
    (`--pipeline --summary-only` runs this by itself: after an ablation has finished, say). A quick pipeline's summary
    never goes into the README."""
    path = f"{root}/results/summary.json"
    if not os.path.exists(path):
        raise SystemExit(f"{path} not found: run python eval.py --pipeline --root {root} first")
    with open(path) as f:
        rec = json.load(f)
    missing = {"budget", "training", "sampler", "robust", "grounding"} - set(rec)
    if missing:
        raise SystemExit(f"{path} was written by an older pipeline, without {', '.join(sorted(missing))}: run python "
                         "eval.py --pipeline again")
    robust = {(p, q): r for p, q, r in rec["robust"]}
    B = Budget(**{f.name: rec["budget"][f.name] for f in fields(Budget) if f.name in rec["budget"]})
    summary = write_summary(rec, B, root, robust)
    with open(f"{root}/results/summary.md", "w") as f:
        f.write(summary)
    if update and not B.quick:                                    # a quick run never touches the README
        update_readme(os.path.join(root, "README.md"), summary)   # the README beside results/, whose figures it links
    return summary


TARGETS = {"single": 0.9, "long": 0.7, "holdout": 0.6}   # the targets for the LaRA policy


def write_summary(rec, B, root, robust):
    """The markdown of results/summary.md from the pipeline's record (results/summary.json; robust with its
    (policy, perturbation) keys)."""
    S, modes, lat, stage_times, how = rec["success"], rec["modes"], rec["latency"], rec["stage_times"], rec["sampler"]
    cmd = "python eval.py --pipeline" + (" --quick" if B.quick else "")
    out = ["# LaRA-VLA-small: results", "",
           f"Written by `{cmd}` on {rec['machine']}; total {sum(rec['times'].values()) / 60:.1f} min."
           f" Evaluation seeds from {data.EVAL_SEED_START + rec['seed']} (training seeds are below "
           f"{data.EVAL_SEED_START}); policies act with the first {how['exec_horizon']} actions of each chunk of "
           f"{how['horizon']}, the DiT integrating from noise of std {how['noise_scale']} in {how['flow_steps']} "
           "Euler step(s). "
           f"Budget: {asdict(B)}.", ""]
    rows = []
    for st, ck in rec["training"].items():
        losses = ", ".join(f"{k} {v:.3f}" for k, v in ck["metrics"].items() if k.startswith("L_"))
        rows.append((st, ck["step"] if st != "stage2" else f"3 x {ck['step'] // 3}", f"{stage_times[st]:.0f} s",
                     losses))
    out += ["## Training (main run, default configs)", "", md_table(["stage", "steps", "wall time", "final losses "
            "(mean of the last log interval)"], rows), ""]
    where, rows = {"single": "single", "long": "long", "holdout": "single, held-out combinations"}, []
    for name, r in S.items():
        t = TARGETS.get(name)
        rows.append((where[name], pct(r), f"{100 * t:.0f}%" if t else "-",
                     ("met" if r["rate"] >= t else "not met") if t else "-"))
    out += ["## Closed-loop success of the LaRA policy (Stage III: latent thinking + DiT)", "",
            md_table(["suite", "success % [95% CI] (n)", "target", ""], rows), ""]
    fam = sorted(set(f for r in S.values() for f in r["families"]))
    out += ["Per task family (first target's shape -> container kind), successes / episodes:", "",
            md_table(["family"] + list(S), [(f, *(f"{S[k]['families'].get(f, (0, 0))[0]}/"
                                                 f"{S[k]['families'].get(f, (0, 0))[1]}" for k in S)) for f in fam]), ""]
    out += [f"Where the episodes fail (first target, from the ground truth): reached = the gripper came within "
            f"{100 * GRASP_TOL:.1f} cm of its centre, where a grasp holds it; closed on it = it was that near when the "
            f"policy first closed the fingers; lifted = it rose {100 * LIFT_Z:.0f} cm.", "",
            md_table(["suite", "reached the target", "closed on it at the first try", "lifted it", "success"],
                     [(where[k], *(f"{r['funnel'][m]}/{r['n']}" for m in MARKS))
                      for k, r in S.items()]), ""]
    two = [k for k, r in S.items() if "placed" in r["funnel"]]
    if two:
        out += ["With two targets: placed = the first lay released in the container; then the same marks for the "
                "second, counted once the first is placed.", "",
                md_table(["suite", "placed the first", "reached the 2nd", "lifted the 2nd", "success"],
                         [(where[k], *(f"{S[k]['funnel'][m]}/{S[k]['n']}" for m in LONG_MARKS[3:])) for k in two]),
                "", "Why they fail, failed episodes in which each happened at some step (`eval.rollout`): the second "
                "target lifted before the first; the second lying on the first, released; a target pushed or rolled "
                "more than 5 cm out of the area where objects are laid out; of those, one that had been between both "
                "fingers before (dropped or flung, not pushed); the hand idle (within 2 cm) over the last 40 steps.",
                "",
                md_table(["suite", "took the 2nd first", "stacked the 2nd on the 1st", "a target off the table",
                          "off the table, once held", "idle hand at the end"],
                         [(where[k], *(f"{S[k]['funnel'][m]}/{S[k]['n']}" for m in LONG_CAUSES)) for k in two]),
                ""]
    explicit = lat["explicit CoT text + FAST tokens (Stage I)"]["median_ms"]
    out += ["## Inference modes and latency (same checkpoints, same observations, `single`)", "",
            md_table(["mode", "success % [95% CI] (n)", "median ms / chunk", "p90 ms", "vs explicit CoT"],
                     [(name, pct(modes[name]), f"{lat[name]['median_ms']:.1f}", f"{lat[name]['p90_ms']:.1f}",
                       f"{explicit / lat[name]['median_ms']:.1f}x faster" if lat[name]["median_ms"] < explicit
                       else "-") for name in modes]), "",
            f"Latency: {B.latency_calls} calls per mode after one warm-up, batch 1, torch threads: {rec['threads']}, "
            "KV cache in every mode. Target: latent inference at least 10x faster than explicit CoT: "
            f"{'met' if explicit / lat['LaRA: latent thinking + DiT (Stage III)']['median_ms'] >= 10 else 'not met'}"
            f" ({100 * (1 - lat['LaRA: latent thinking + DiT (Stage III)']['median_ms'] / explicit):.0f}% less time;"
            " the paper: up to 90%).", ""]
    qs = list(perturbations(64))
    out += ["## Robustness under visual perturbations (`single`)", "",
            f"Kernels scaled from the paper's {PAPER_IMAGE} px to our 64 px (sigma x 64/{PAPER_IMAGE}, nearest odd "
            "size); noise std on 0-255 as in the paper.", "",
            md_table(["method"] + qs, [(p, *(pct(robust[p, q]) for q in qs)) for p in
                                       dict.fromkeys(k[0] for k in robust)]), ""]
    abl = ablation_tables(root)
    out += ["## Ablation: forms of CoT supervision (the main run's budget)", "",
            "Each variant is trained by `python eval.py --ablation NAME`, not by the pipeline (about an hour each "
            "here): the main run's steps, Stage II for the latent text variants only, and Stage III with "
            "`--box-fresh 0`, so that all have the same Stage III (the main run has fresh scenes); all act through "
            "the DiT. The text-CoT variant, which writes its CoT at inference, keeps `L_cot` on its explicit "
            "sequences in Stage III (`stage3_flow.py --cot-loss`; without it, it forgets the CoT), and those "
            "sequences end its CoT with \" Action:\", where its decoder stops. The pipeline tabulates the "
            "results/ablation_*.json that it finds under its root, each row "
            "with the steps and the machine of its run (a variant trained again with another seed, `--ablation NAME "
            "--train-seed k`, has a row for that run below its own); success % [95% CI] (n), evaluation seeds from "
            f"{data.EVAL_SEED_START}.", "", abl[0], "",
            "## CoT supervision vs inference-time reasoning (the same runs)", "", abl[1], ""]
    out += ["## Does the policy look at the image?", "",
            f"The main Stage I model's losses on {B.reliance_samples} training samples with their own images and "
            "with the images shuffled across the batch (instruction, state and CoT text kept); L_subtask, L_bbox and "
            "L_reasoning are L_cot's parts. A loss that rises with shuffled images is one that the image answers "
            "(`eval.image_reliance`, also printed at the end of every Stage I run):", "",
            md_table(["loss", "own images", "shuffled images", "shuffled / own"],
                     [(k, f"{v['own']:.3f}", f"{v['shuffled']:.3f}", f"{v['shuffled'] / max(v['own'], 1e-9):.2f}")
                      for k, v in rec['reliance'].items()]), "",
            "Grounding before anything has moved (`diagnostics.bbox_at_start`): on "
            f"{rec['grounding']['target']['n']} evaluation "
            "seeds at t = 0, the BBox that the Stage I model writes in its CoT (explicit decoding) against `env.bbox` "
            "of the target, and its answers to \"where is the {target}\" and \"where is the {first distractor "
            "object}\" against those objects' boxes (a missing or malformed box counts as IoU 0). Target: mean IoU "
            "at least 0.5.", "",
            md_table(["what", "mean IoU", "IoU >= 0.5", "mean centre error (image widths)"],
                     [(w, f"{g['iou']:.2f}", f"{100 * g['hit']:.0f}%", f"{g['centre_err']:.3f}")
                      for w, g in (("target, in the CoT", rec["grounding"]["target"]),
                                   ("target, asked", rec["grounding"]["target_asked"]),
                                   ("a distractor, asked", rec["grounding"]["distractor"]))]), "",
            "![attention of the BBox positions](bbox_attention.png)", "",
            "Where the model looks while it writes the BBox: the attention of the positions that predict the four "
            "location words to the 4x4 image tokens, averaged over layers and heads (red), on the first evaluation "
            "seeds at t = 0; the true box in green, the decoded one in yellow.", ""]
    out += ["## Latent analysis", "",
            md_table(["img_next latents (Stage I, reduced budget)", "effective rank"],
                     [(k, f"{v:.1f}") for k, v in rec['erank'].items()]), "",
            "![thinking latents](latents_pca.png)", "",
            "PCA of the three thinking latents of the main Stage III model on training samples: subtask (red), bbox "
            f"(green), reasoning (blue), instruction tokens' states (grey). Nearest-centroid accuracy of the role in "
            f"the full space: {100 * rec['role_acc']:.1f}%.", "",
            "## Rollouts", "", "![rollouts](rollouts.png)", "",
            "Rows, top to bottom (every 6th frame):", ""] + [f"{i + 1}. {c}" for i, c in enumerate(rec['captions'])]
    out += ["", "## Wall time of each step of this run", "",
            md_table(["step", "seconds"], [(k, f"{v:.0f}") for k, v in rec['times'].items()]), ""]
    return "\n".join(out)


README_START, README_END = "<!-- results:start -->", "<!-- results:end -->"


def update_readme(path, summary):
    """Put the summary's tables between the README's results markers (figures point into results/)."""
    if not os.path.exists(path):
        return
    text = open(path).read()
    if README_START not in text or README_END not in text:
        print(f"{path} has no {README_START} ... {README_END} markers: not updated")
        return
    body = summary.split("\n", 1)[1].replace("](latents_pca.png)", "](results/latents_pca.png)") \
        .replace("](rollouts.png)", "](results/rollouts.png)") \
        .replace("](bbox_attention.png)", "](results/bbox_attention.png)").replace("\n## ", "\n### ")
    a, b = text.index(README_START) + len(README_START), text.index(README_END)
    with open(path, "w") as f:
        f.write(text[:a] + "\n" + body.strip() + "\n" + text[b:])
    print(f"updated the results section of {path}")


# ----------------------------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Args:
    pipeline: bool = False
    """run everything: data, Stages I-III, every evaluation, results/summary.md, the README's results section"""
    quick: bool = False
    """with --pipeline: tiny budgets end to end (about 2 minutes); never touches the README"""
    root: str = "."
    """folder that holds data/, runs/ and results/"""
    update_readme: bool = True
    """with --pipeline (not --quick): copy the summary into README.md between the results markers"""
    summary_only: bool = False
    """with --pipeline: write the summary (and the README's results) again from the results/summary.json of the last
    pipeline under --root and the results/ablation_*.json there, without training or evaluating anything"""
    ckpt: str = "runs/stage3/ckpt.pt"
    """checkpoint to evaluate (any stage)"""
    mode: str = "auto"
    """inference mode: auto (what the checkpoint was trained for), latent, explicit or nocot"""
    suite: str = "single"
    """task suite: single or long"""
    split: str = "train"
    """train: the combinations seen in training; holdout: the held-out ones (sim.HOLDOUT)"""
    episodes: int = 100
    """evaluation episodes (seeds from data.EVAL_SEED_START + seed)"""
    exec_horizon: int = EXEC_HORIZON
    """actions executed from each predicted chunk before the policy is queried again"""
    noise_scale: float = NOISE_SCALE
    """std of the DiT's starting noise (0: integrate from its centre, the default; 1: sample the trained
    distribution, as the paper)"""
    flow_steps: int = FLOW_STEPS
    """the DiT's Euler steps per chunk (1, the default: the mean chunk from zero noise; 4: the paper's sampler, with
    --noise-scale 1)"""
    perturb: str = "clean"
    """observation perturbation: clean, blur-H, blur-L, noise-H or noise-L (the paper's robustness table)"""
    ensemble: float = 0.0
    """temporal ensembling (ACT): query every step and act with the mean of all chunks' predictions for this step,
    the one from k steps ago weighted exp(-ensemble * k) (0: off, execute --exec-horizon actions per chunk)"""
    unstick: float = 0.0
    """a DiT policy that finds its state within this many metres (and gripper opening) of where it was at its last
    query samples that chunk (noise 1, 4 Euler steps) instead of taking the mean chunk, which would repeat itself
    (0: off)"""
    true_boxes: bool = False
    """a diagnostic: a --box-head Stage III policy acts on the true boxes from the simulator instead of its readout's
    (what a perfect readout would give it)"""
    true_cot: int = 0
    """a diagnostic: an explicit-CoT policy's CoT begins with this many parts (1: the Subtask, 2: and the BBox, 3: all)
    of each frame's true CoT (the annotation of the scripted expert playing on from a copy of the world,
    diagnostics.true_cot), and it decodes the rest (0: off)"""
    cot_loop: bool = False
    """for an explicit-CoT --ckpt: its decoded CoT along its own rollouts (--episodes of --suite) against the true CoT
    of each frame: which segment its Subtask names when the truth is each one, the BBox IoU, the Reasoning's parts"""
    failures: str = ""
    """write every 4th frame of the first 6 failed episodes of the evaluation to this PNG, a row each (look at how
    they fail, not only at the numbers; the episodes are replayed, the same ones: rollout reseeds a sampling
    policy's noise from each episode's seed)"""
    latency: bool = False
    """time every inference mode of the checkpoints in runs/ (stage1, stage2, stage3) on the same inputs"""
    latency_calls: int = 50
    """calls per mode for --latency and --bench-model"""
    action_reliance: bool = False
    """for a Stage III --ckpt: its L_act_con on --data with own inputs, shuffled images and shuffled DiT state"""
    box_readout: bool = False
    """for a --box-head Stage III --ckpt: its box readout at t = 0 on --episodes seeds of --suite, the demonstrations'
    layouts (seeds from 0) against unseen ones (the evaluation seeds); with --suite long also once the first object
    is placed"""
    readout_strip: str = ""
    """with --box-readout --suite long: write the frames where the readout's target box, at the turn to the second
    object, lies more than 0.1 image widths from it to this PNG (true box green, read box yellow)"""
    readout_loop: bool = False
    """for a --box-head Stage III --ckpt: its readouts' errors per phase on --episodes evaluation seeds of --suite,
    while the scripted expert acts and while the policy acts on them itself (closed loop; eval.readout_in_loop)"""
    grounding: bool = False
    """for a Stage I --ckpt: image reliance per loss on --data, and on --episodes evaluation seeds of --suite the t = 0
    BBox IoU and which target the t = 0 Subtask names"""
    data: str = "data/single.npz,data/long.npz"
    """dataset file(s) for --grounding's image reliance"""
    place_gain: bool = False
    """for a --box-head --place-box Stage III --ckpt: how hard its DiT steers toward where it is told to set the
    target down, against the expert, on frames of the carry and the lowering in the `long` file of --data
    (diagnostics.place_gain)"""
    placements: bool = False
    """`long`: how --ckpt (or "expert", the scripted expert) lets its targets go, per target: the slot error, the drop
    height and the hand's speed at each release (diagnostics.ReleaseWatch)"""
    takeover: str = ""
    """write recovery data to this .npz: the --ckpt policy drives --episodes training episodes of --suite (seeds from
    data.TAKEOVER_SEED_START) for a random number of steps, then the scripted expert takes over and finishes; only
    the expert's part is recorded (train on it with stage3_flow.py --init-stage stage3)"""
    ablation: str = ""
    """train this variant of the CoT ablation (a name of eval.ABLATIONS, or its slug: no_cot, latent_visual_cot, ...)
    at the main run's budget on --root's data/ (--quick: the quick budget and its episodes), every stage with
    --threads, then evaluate it on single and long (--episodes each, 100 by default) with and without CoT at
    inference; writes results/ablation_<slug>.json"""
    train_seed: int = 0
    """with --ablation: the training seed of every stage (0, the default, is the variant's own row of the tables;
    another writes runs/ablations_main/<slug>__seed<k> and results/ablation_<slug>__seed<k>.json beside it, a row
    below that one)"""
    keep_stages: bool = False
    """with --ablation: keep each stage already trained to its full step count under runs/ablations_main/<slug> (a
    run cut short goes on from its last finished stage)"""
    ablation_table: bool = False
    """print the markdown tables of the results/ablation_<slug>.json files under --root (written by --ablation)"""
    bench_model: bool = False
    """time the model on this machine, untrained weights on real sequences of --bench-data: forward + backward of a
    Stage I and a Stage II (k = 3) batch of 32, the parts of one action chunk, one chunk per inference mode"""
    bench_data: str = "data/single.npz"
    """dataset file from data.py for --bench-model"""
    seed: int = 0
    """offset of the evaluation seeds"""
    threads: int = 2
    """torch CPU threads (with --pipeline or --ablation also those of every stage it trains)"""


# The policy's settings. Each command says which of them it reads; one set away from its default that the command
# does not read stops it, instead of being ignored.
POLICY_ARGS = ("mode", "exec_horizon", "noise_scale", "flow_steps", "true_boxes", "unstick", "ensemble", "true_cot")
POLICY_FLAGS = POLICY_ARGS + ("perturb",)     # perturb acts on the observations, not in the Policy


def policy_kwargs(args):
    """The Policy settings of the command line."""
    return {k: getattr(args, k) for k in POLICY_ARGS}


def refuse_unread(args, command, reads=()):
    flag, default = (lambda k: "--" + k.replace("_", "-")), Args()
    unread = [flag(k) for k in POLICY_FLAGS if k not in reads and getattr(args, k) != getattr(default, k)]
    if unread:
        raise SystemExit(f"{command} does not read {', '.join(unread)}" +
                         (f" (of the policy's settings it reads {', '.join(map(flag, reads))})" if reads else ""))


def main(argv=None):
    args = parse_config(Args, argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    command = next((f for f in ("pipeline", "latency", "action_reliance", "grounding", "box_readout", "readout_loop",
                                "place_gain", "placements", "takeover", "bench_model", "ablation", "ablation_table",
                                "cot_loop")
                    if getattr(args, f)), None)
    if command is not None:
        refuse_unread(args, f"--{command.replace('_', '-')}",
                      {"latency": ("noise_scale", "flow_steps"), "bench_model": ("flow_steps",),
                       "readout_loop": POLICY_ARGS, "placements": POLICY_ARGS}.get(command, ()))
    if args.train_seed and not args.ablation:
        raise SystemExit("--train-seed is the training seed of an --ablation run: use it with --ablation NAME")
    if args.keep_stages and not args.ablation:
        raise SystemExit("--keep-stages keeps the finished stages of an --ablation run: use it with --ablation NAME")
    if args.summary_only and not args.pipeline:
        raise SystemExit("--summary-only writes the pipeline's summary again: use it with --pipeline")
    if args.pipeline:
        if args.quick:
            args = replace(args, update_readme=False)
        if args.summary_only:
            summary = write_results(args.root, args.update_readme)
            print(summary)
            return summary
        return pipeline(args)
    if args.latency:
        lat = latency(main_policies(f"{args.root}/runs", noise_scale=args.noise_scale, flow_steps=args.flow_steps),
                      args.latency_calls, threads=args.threads)
        for name, r in lat.items():
            print(f"{name}: median {r['median_ms']:.1f} ms, p90 {r['p90_ms']:.1f} ms over {r['n']} calls")
        return lat
    if args.action_reliance:
        res = action_reliance(args.ckpt, args.data)
        print(f"{args.ckpt}: L_act_con " + ", ".join(f"{k} {v:.3f}" for k, v in res.items()))
        return res
    if args.grounding:
        for k, v in image_reliance(args.ckpt, args.data).items():
            print(f"{k}: own images {v['own']:.3f}, shuffled {v['shuffled']:.3f} ({v['shuffled'] / v['own']:.2f}x)")
        explicit = Policy(args.ckpt, mode="explicit")
        start = data.EVAL_SEED_START + args.seed
        for k, v in bbox_at_start(explicit, args.suite, args.episodes, args.split, start).items():
            print(f"t = 0 BBox of the {k}: mean IoU {v['iou']:.3f}, IoU >= 0.5 in {100 * v['hit']:.0f}%, "
                  f"centre error {v['centre_err']:.3f} (n = {v['n']})")
        v = subtask_at_start(explicit, args.suite, args.episodes, args.split, start)
        print(f"t = 0 Subtask names the first target in {100 * v['first']:.0f}%, the second in "
              f"{100 * v['second']:.0f}%, something else in {100 * v['other']:.0f}% (n = {v['n']})")
        if args.suite == "long":
            for k, v in subtask_after_first(explicit, args.episodes, seed_start=start, split=args.split).items():
                print(f"the expert has placed the first target (+{k} steps): the Subtask names the second in "
                      f"{100 * v['second']:.0f}%, the first again in {100 * v['first']:.0f}%, something else in "
                      f"{100 * v['other']:.0f}% (n = {v['n']})")
        return
    if args.box_readout:
        policy, res = Policy(args.ckpt), {}
        for name, start in (("demonstration layouts", 0), ("evaluation layouts", data.EVAL_SEED_START + args.seed)):
            res[name] = readout_at_start(policy, args.suite, args.episodes, start, args.split)
            print(f"{name}: " + "; ".join(f"{k} IoU {v['iou']:.3f}, centre error {v['centre_err']:.3f}"
                                          for k, v in res[name].items()) + f" (n = {args.episodes})")
        if args.suite == "long":
            r = res["after the first placement"] = readout_after_first(policy, args.episodes,
                                                                      data.EVAL_SEED_START + args.seed, args.split,
                                                                      strip=args.readout_strip)
            print(f"long, evaluation layouts, once the expert turns to the second object: the target box has IoU "
                  f"{r['second']['iou']:.3f} with the second object, {r['first']['iou']:.3f} with the first (placed) "
                  f"one, and lies nearer the first in {100 * r['nearer_first']:.0f}% (n = {r['n']}); more than {FAR} "
                  f"from the second in {100 * r['far']:.0f}%, seeds {r['far_seeds'][:12]}")
            if args.readout_strip and r["far_seeds"]:
                print(f"  wrote {args.readout_strip}: the first 8 of those frames, the second object's box in green, "
                      f"the readout's in yellow")
            if "place" in r:
                print(f"  and its place box (where the second object goes) has IoU {r['place']['iou']:.3f}, centre "
                      f"error {r['place']['centre_err']:.3f}")
        return res
    if args.readout_loop:
        res = {}
        for driver in ("expert", "policy"):
            r = res[driver] = readout_in_loop(args.ckpt, driver, args.suite, args.episodes,
                                              data.EVAL_SEED_START + args.seed, args.split, **policy_kwargs(args))
            print(f"{args.ckpt} readouts while the {driver} acts ({r['k']}/{r['n']} successes); median (90th "
                  f"percentile) centre errors of the boxes in image widths, of the world points in cm (x, y):")
            for phase, v in r["scores"].items():
                errs = [(k, mp, 100 if k.endswith("_xy") else 1) for k, mp in v.items() if k not in ("n", "far")]
                print(f"  {phase:9s} n {v['n']:5d}, target box off by > {FAR}: {100 * v['far']:3.0f}%; " +
                      ", ".join(f"{k} {s * m:.3f} ({s * p:.3f})" for k, (m, p), s in errs))
        return res
    if args.cot_loop:
        r = cot_in_loop(args.ckpt, args.suite, args.episodes, data.EVAL_SEED_START + args.seed, args.split)
        print(f"{args.ckpt} (explicit) on {args.suite}/{args.split}: {pct(r)}; {r['queries']} queries, its decoded CoT "
              f"against the true CoT of the frame:")
        print("  Subtask, true segment -> the segment the decoded one names:")
        for true, row in r["confusion"].items():
            print(f"    {true:8s} " + ", ".join(f"{k} {v}" for k, v in row.items()))
        for hand, row in r["reach_by_hand"].items():
            print(f"    reach, {hand:15s} " + ", ".join(f"{k} {v}" for k, v in row.items()))
        print(f"  BBox: mean IoU {r['bbox_iou']:.3f}; Reasoning: its global motion right in {100 * r['motion']:.0f}%, "
              f"its gripper state in {100 * r['gripper']:.0f}%")
        return r
    if args.place_gain:
        path = next((p for p in args.data.split(",") if "long" in os.path.basename(p)), args.data)
        return place_gain_report(Policy(args.ckpt), path, label=args.ckpt)
    if args.placements:
        policy = "expert" if args.ckpt == "expert" else Policy(args.ckpt, **policy_kwargs(args))
        r = placements(policy, args.episodes, data.EVAL_SEED_START + args.seed, args.split)
        print(f"{args.ckpt}{' (true boxes)' if args.true_boxes else ''} on long: {r['k']}/{r['n']} successes")
        for i, v in r["releases"].items():
            print(f"  target {i + 1}: {v['n']} releases; from its slot median {100 * v['slot_err']:.1f} cm, within 1 cm "
                  f"{100 * v['within_1cm']:.0f}%; dropped from median {100 * v['drop']:.1f} cm, from > 3.5 cm "
                  f"{100 * v['dropped_3.5cm']:.0f}%; hand speed median {1000 * v['speed']:.1f} mm/step, > 5 mm/step "
                  f"{100 * v['moving']:.0f}%")
            if "gap" in v:
                print(f"    the first lies a median {100 * v['first_r']:.1f} cm from the container's centre (its slot: "
                      f"{100 * sim.SLOT_FIRST:.1f}); the second is let go a median {100 * v['gap']:.1f} cm from it, "
                      f"nearer than an object is wide in {100 * v['no_room']:.0f}%")
        return r
    if args.ablation_table:
        if not ablation_results(args.root):
            raise SystemExit(f"no results/ablation_*.json under {args.root}: run python eval.py --ablation NAME first")
        tables = "\n\n".join(ablation_tables(args.root))
        print(tables)
        return tables
    if args.ablation:
        return ablation_main_budget(args.root, args.ablation, args.quick, args.seed,
                                    None if args.quick else args.episodes, args.threads, args.keep_stages,
                                    args.train_seed)
    if args.takeover:
        return collect_takeovers(args.ckpt, args.suite, args.episodes, args.takeover, args.seed)
    if args.bench_model:
        print(f"python eval.py --bench-model --bench-data {args.bench_data} --threads {args.threads}  ({machine_line()})")
        res = bench_model(args.bench_data, n_calls=args.latency_calls, threads=args.threads, flow_steps=args.flow_steps)
        for k, v in res.items():
            print(f"  {k}: {v:.2f}" if isinstance(v, float) else f"  {k}: {v}")
        return res
    perturb = {k.split(" ")[0]: fn for k, fn in perturbations(64).items()}
    if args.perturb not in perturb:
        raise SystemExit(f"--perturb {args.perturb!r}: use one of {', '.join(perturb)}")
    policy = Policy(args.ckpt, **policy_kwargs(args))
    r = success_rate(policy, args.suite, args.episodes, split=args.split, perturb=perturb[args.perturb],
                     seed_start=data.EVAL_SEED_START + args.seed, log_every=10)
    print(f"{args.ckpt} ({policy.mode}) on {args.suite}/{args.split}, {args.perturb}: {pct(r)}")
    print("  where it fails: " + ", ".join(f"{m} {v}/{r['n']}" for m, v in r["funnel"].items()))
    for f, (k, n) in sorted(r["families"].items()):
        print(f"  {f}: {k}/{n}")
    if args.failures and r["failed"]:
        seeds = r["failed"][:6]
        captions = rollout_strip(policy, args.failures, seeds, [args.suite] * len(seeds), every=4, max_frames=40,
                                 split=args.split, perturb=perturb[args.perturb])
        print(f"wrote {args.failures}, every 4th frame of the first {len(seeds)} failed episodes, top to bottom:")
        print("\n".join(f"  {c}" for c in captions))
    return r


if __name__ == "__main__":
    main()
