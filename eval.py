"""eval.py: closed-loop evaluation, latency and robustness, and the command line that runs everything, the whole
pipeline included (pipeline.py: what it runs, in which order, and the tables it writes).

Paper: section "Experiments" (success rates), "Analysis" (tables "Robustness under visual perturbations",
"Ablation study of different forms of CoT supervision", "Effect of CoT supervision and inference-time reasoning",
figure "Effect of EMA on latent text token distributions") and the latency claim (latent inference up to 90% faster
than explicit CoT). Every number here is measured by a command of this file on evaluation seeds that training never
saw (data.EVAL_SEED_START and up). What the model uses, where it looks, its latents and the model benchmark are in
diagnostics.py; this file runs them from its command line, and pipeline.py runs them in the pipeline.

    python eval.py --pipeline              # data, stage 1, 2, 3, every evaluation -> results/summary.md (~65 min)
    python eval.py --pipeline --quick      # the same end to end in about 20 seconds (what the smoke test runs)
    python eval.py --ckpt runs/stage3/ckpt.pt --suite single --episodes 100     # one success rate
    python eval.py --latency               # ms per action chunk of every inference mode, same inputs
    python eval.py --bench-model           # training steps, the parts of one action chunk, every mode (untrained)
"""
import collections
import math
import os
import platform
import sys
import time
import warnings
from dataclasses import dataclass, replace

import numpy as np
import torch

import data
import sim
from diagnostics import (FAR, ExpertPolicy, ReadoutWatch, ReleaseWatch, action_reliance, bbox_at_start, bench_model,
                         cot_agreement_scores, frame_strip, layout_bias, oracle_boxes, oracle_world, place_gain_report,
                         readout_after_first, readout_at_start, readout_scores, release_scores, subtask_after_first,
                         subtask_at_start, true_cot, write_png)
from model import ActionExpert, DiTConfig, build_model, generate, load_checkpoint, load_tokenizers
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
REGRASP = True           # the grasp check (Policy._regrasp; not in the paper): on 600 paired `long` episodes of two
                         # Stage III policies 435 successes with it, 403 without (EXPERIMENTS.md, thirty-sixth round)
REOPEN = np.array([0.0, 0.0, 1.0, -1.0], np.float32)   # its action: the hand up at full speed, the fingers opening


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
                 flow_steps=FLOW_STEPS, true_boxes=False, unstick=0.0, ensemble=0.0, true_cot=0, regrasp=REGRASP):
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
        # the grasp check (_regrasp): on or off, reopening now, and how often it has fired since this Policy was built
        self.regrasp, self.reopening, self.regrasps = regrasp, False, 0
        # what depends on the prompt alone (the FiLM parameters of the instruction, per prompt: reset) or on the weights
        # alone (the DiT's adaLN parameters of its Euler taus, per step count), computed once instead of at every query
        self.films, self.mods = {}, {}

    def reset(self, instruction):
        self.queue, self.last_state, self.reopening = [], None, False
        # the prompt per release count: " #k" in it for a --memory-prompt model, the same prompt for every count else
        self.prompts = [data.prompt_ids(self.tok, instruction, k if self.dcfg.get("memory_prompt") else 0)
                        for k in range(data.MAX_MEMORY + 1)]
        self.prompt = self.prompts[0]
        self.memory, self.memory_now = data.ReleaseMemory(), 0
        # the instruction is given once per episode: its FiLM parameters too
        self.films = {p: self.model.instruction_films(p) for p in set(map(tuple, self.prompts))}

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
        if self.prompt is None:
            raise RuntimeError("Policy.query before Policy.reset(instruction): reset it with the episode's instruction")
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
        prompt, mods = self.prompts[self.memory_now], None
        films = self.films.get(tuple(prompt))     # None (computed in generate) for a prompt not made by reset()
        with torch.inference_mode():
            if self.dit is not None:
                steps = flow_steps or self.dit.cfg.flow_steps
                if steps not in self.mods:
                    self.mods[steps] = self.dit.step_mods(steps, self.device)
                mods = self.mods[steps]
        out = generate(self.model, self.tok, image, state, prompt, self.mode, n_think=3, img_next=self.img_next,
                       dit=self.dit, action_shape=(self.dcfg["horizon"], 4), generator=self.gen,
                       noise_scale=noise_scale, flow_steps=flow_steps, boxes=boxes, world=world, memory=memory,
                       cot_ids=cot_ids, max_cot=max_cot, films=films, mods=mods)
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
        a = self._regrasp(obs) if self.regrasp else None
        if a is None:
            a = self._act(obs)
        self.remember(obs, a)
        return a

    def _regrasp(self, obs):
        """The grasp check (not in the paper; a gripper-width check, as pick-and-place robots have): fingers told to
        close data.HOLD_STEPS steps running that are shut past data.HOLD_LEVEL, where an object would have stopped
        them, missed what they went for or let it slip. The demonstrations never show a shut empty hand, and from
        one the DiT carries on with nothing in it, often standing idle to the end (EXPERIMENTS.md, thirty-fifth
        round). So the check drops the queued actions and plays REOPEN until the fingers are open (data.OPEN_LEVEL,
        about 3 steps, the hand some 6 cm higher); then the policy acts again on what it sees. It reads the robot's
        own measurements and commands only, as the release memory does, and nothing it does counts as a release.
        Returns the action to play, or None: the policy acts."""
        if not self.reopening and self.memory.shut_on_nothing():     # remember(obs) has observed this opening
            self.reopening, self.queue, self.regrasps = True, [], self.regrasps + 1
        if self.reopening and self.memory.opening >= data.OPEN_LEVEL:
            self.reopening = False
        return REOPEN.copy() if self.reopening else None

    def _act(self, obs):
        if self.ensemble:       # temporal ensembling as ACT's, but the newest chunk weighs most (ACT: the oldest)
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
LONG_CAUSES = ("2nd first", "stacked", "other container", "off table", "off table, once held",
               "idle hand", "idle hand, fingers shut")   # why `long` fails (rollout())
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
    the first: its centre STACK_DZ higher and within STACK_DXY in x, y), 'other container' (a target lay released,
    in no finger's touch, in the container the instruction does not name), 'off table' (a target left the area
    where objects are laid out, sim.TABLE_XY, by more than 5 cm: pushed, or a cylinder knocked over that rolled
    away), and of those 'off table, once held' (that target had been between both fingers before: dropped or flung,
    not pushed); 'idle hand' (the hand stayed within IDLE_RANGE in every axis over the last IDLE_STEPS steps:
    standing still, or going round the same few positions; a deterministic policy that sees the same observation
    again repeats itself), and of those 'idle hand, fingers shut' (its fingers stayed shut on nothing over those
    steps: closed past data.HOLD_LEVEL, where a held object stops them; a hand that opens and closes again is not).
    A policy with `oracle` set (a diagnostic DiT) or `true_boxes` set gets the true boxes in obs["boxes"]
    (oracle_boxes); one with `reseed` (Policy) is reseeded from the episode's seed."""
    obs, info = env.reset(seed=seed)
    policy.reset(info["instruction"])
    if hasattr(policy, "reseed"):       # a sampling Policy: this episode's noise from its seed
        policy.reseed(seed)
    targets = env.task.targets
    rest_z = [env.body_pos(n)[2] for n in targets]
    other = next(n for n in env.task.distractors if env.task.kind(n) in sim.KINDS)    # the container not named
    reached, lifted, placed = [False] * len(targets), [False] * len(targets), False
    second = {"reached 2nd": False, "lifted 2nd": False}     # the second target's marks, after the first is placed
    held = [False] * len(targets)
    closed_on = None                 # where the first close command found the hand: near the first target or not
    hand = collections.deque(maxlen=IDLE_STEPS)    # the end effector's last positions, for 'idle hand'
    fingers = collections.deque(maxlen=IDLE_STEPS)  # and the gripper's openings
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
        fingers.append(env.gripper_opening())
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
            causes["other container"] |= any(env.in_container(n, other) and not g for n, g in zip(targets, grip))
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
        causes["idle hand, fingers shut"] = causes["idle hand"] and max(fingers) < data.HOLD_LEVEL
        marks |= causes
    return info["success"], t + 1, frames, info["task"], marks


def success_rate(policy, suite="single", episodes=100, split="train", perturb=None, seed_start=None,
                 holdout=HOLDOUT, log_every=0, max_steps=None):
    """Success over `episodes` evaluation seeds; {'rate', 'ci', 'n', 'k', 'families': {family: (k, n)},
    'funnel': {mark: episodes} (the marks of rollout(), counted), 'failed': the seeds of the failed episodes,
    'regrasp': [episodes in which the grasp check fired, successes among them] (a Policy with it on; else None)}."""
    seed_start = data.check_eval_seeds(data.EVAL_SEED_START if seed_start is None else seed_start)
    env = sim.PickPlaceEnv(suite=suite, holdout=holdout, split=split, max_steps=max_steps)
    wins, fams, funnel, failed, t0 = 0, {}, {}, [], time.time()
    checks = [0, 0] if getattr(policy, "regrasp", False) else None
    for i in range(episodes):
        fired = getattr(policy, "regrasps", 0)
        ok, _, _, task, marks = rollout(policy, env, seed_start + i, perturb)
        wins += ok
        if checks is not None and policy.regrasps > fired:
            checks = [checks[0] + 1, checks[1] + ok]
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
            "funnel": funnel, "failed": failed, "regrasp": checks}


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
    # the policy alone, without the grasp check: the states it fails in are what the expert is to recover from
    episodes = data.collect(suite, episodes, seed_start=data.TAKEOVER_SEED_START,
                            policy=Policy(ckpt, seed=seed, regrasp=False), takeover=(0, 2 * sim.MAX_STEPS[suite] // 3))
    data.save_dataset(out, episodes, suite)
    print(f"wrote {out}")
    return episodes


# ----------------------------------------------------------------------------------------------------------------
# Latency: ms per action chunk, every mode on the same observations
# ----------------------------------------------------------------------------------------------------------------
LATENCY_MAX_T = 40     # latency observations: frames 0-39 of the expert's `single` episodes (they last 42 on average)


def latency_observations(n, seed=0, max_t=LATENCY_MAX_T):
    """n (obs, instruction) on evaluation seeds, the i-th at step i * 7 mod max_t of the scripted expert's episode, so
    that every phase is timed (reach, grasp, carry, release, retreat: the explicit CoT's length differs by phase) and
    not only the first frames. An episode that ends sooner gives its last frame."""
    env = sim.PickPlaceEnv(suite="single")
    out = []
    for i in range(n):
        obs, info = env.reset(seed=data.EVAL_SEED_START + seed + i)
        expert = sim.ScriptedExpert(env, seed=seed + i)
        for _ in range(i * 7 % max_t):
            obs, _, terminated, truncated, _ = env.step(expert.act(obs))
            if terminated or truncated:
                break
        out.append((obs, info["instruction"]))
    env.close()
    return out


def latency(policies, n_calls=50, seed=0, threads=None):
    """policies: name -> Policy. Each is called on the same n_calls observations (eval seeds, frames from every phase
    of the expert's episodes: latency_observations). Returns name -> {'median_ms', 'p90_ms', 'n'}."""
    obs_list = latency_observations(n_calls, seed)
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
    """The CPU (with its family and model, and the vector units torch uses: two "AMD EPYC" of other generations round
    floats apart, so the same seed trains to slightly other numbers), the cores, torch, python and the date."""
    cpu = platform.processor()
    if os.path.exists("/proc/cpuinfo"):
        first_cpu = open("/proc/cpuinfo").read().split("\n\n")[0].splitlines()
        info = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in first_cpu if ":" in line)}
        cpu = (f"{info.get('model name', cpu)} (family {info.get('cpu family', '?')}, model {info.get('model', '?')}, "
               f"{torch.backends.cpu.get_cpu_capability()})")
    return (f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} with {torch.get_num_threads()} "
            f"thread{'s' * (torch.get_num_threads() != 1)}, "
            f"python {platform.python_version()}, {time.strftime('%Y-%m-%d')}")


# ----------------------------------------------------------------------------------------------------------------
# The main run's policies, and episodes as pictures
# ----------------------------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Args:
    pipeline: bool = False
    """run everything: data, Stages I-III, every evaluation, results/summary.md, the README's results section"""
    quick: bool = False
    """with --pipeline: tiny budgets end to end (about 20 seconds); never touches the README"""
    root: str = "."
    """folder that holds data/, runs/ and results/"""
    update_readme: bool = True
    """with --pipeline (not --quick): copy the summary into README.md between the results markers"""
    stage3_steps: int = 0
    """with --pipeline: Stage III's steps instead of the budget's (pipeline.Budget.s3: 7,000; 10,000 scored `long` 6.5
    points higher over three draws and takes about 12 minutes more in a slow spell, EXPERIMENTS.md, forty-third
    round; 0: the budget's)"""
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
    """temporal ensembling after ACT: query every step and act with the mean of all chunks' predictions for this step,
    the one from k steps ago weighted exp(-ensemble * k), so the newest weighs most (ACT weighs the oldest most; 0:
    off, execute --exec-horizon actions per chunk)"""
    unstick: float = 0.0
    """a DiT policy that finds its state within this many metres (and gripper opening) of where it was at its last
    query samples that chunk (noise 1, 4 Euler steps) instead of taking the mean chunk, which would repeat itself
    (0: off)"""
    regrasp: bool = REGRASP
    """the grasp check (not in the paper): fingers told to close that shut on nothing open again, the hand rising,
    before the policy acts on (--no-regrasp: the policy alone)"""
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
    layout_bias: bool = False
    """how often the target container is the more central of the two (sim.sample_task laid it out first before
    sim.LAYOUT_VERSION 2; results played on those layouts are skipped), on
    --episodes evaluation seeds and as many training seeds of each suite, and the success of each policy whose results
    lie under --root (results/summary.json, results/ablation_*.json) on those layouts and on the others"""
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
    reliance_draws: int = 1
    """with --grounding: the image reliance's means over this many batches of 128 training samples, with the standard
    error of each loss's rise"""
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
    """train this variant of the CoT ablation (a name of pipeline.ABLATIONS, or its slug: no_cot, latent_visual_cot,
    ...) at the main run's budget on --root's data/ (--quick: the quick budget and its episodes), every stage with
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
POLICY_ARGS = ("mode", "exec_horizon", "noise_scale", "flow_steps", "true_boxes", "unstick", "ensemble", "true_cot",
               "regrasp")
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
                                "cot_loop", "layout_bias")
                    if getattr(args, f)), None)
    if command is not None:
        refuse_unread(args, f"--{command.replace('_', '-')}",
                      {"latency": ("noise_scale", "flow_steps"), "bench_model": ("flow_steps",),
                       "readout_loop": POLICY_ARGS, "placements": POLICY_ARGS}.get(command, ()))
    if args.episodes < 1:
        raise SystemExit(f"--episodes {args.episodes}: evaluate at least one episode")
    if args.ensemble and "exec_horizon" in args.given:     # the ensembling policy queries at every step
        raise SystemExit("--ensemble acts on a new chunk at every step and executes no --exec-horizon: drop one")
    if args.train_seed and not args.ablation:
        raise SystemExit("--train-seed is the training seed of an --ablation run: use it with --ablation NAME")
    if args.keep_stages and not args.ablation:
        raise SystemExit("--keep-stages keeps the finished stages of an --ablation run: use it with --ablation NAME")
    if args.stage3_steps < 0 or (args.stage3_steps and not args.pipeline):
        raise SystemExit(f"--stage3-steps {args.stage3_steps}: the pipeline's Stage III steps, > 0, with --pipeline")
    if args.summary_only and not args.pipeline:
        raise SystemExit("--summary-only writes the pipeline's summary again: use it with --pipeline")
    if args.pipeline or args.ablation or args.ablation_table:
        import pipeline as P   # here, not at the top: pipeline.py imports this file
    if args.pipeline:
        if args.quick:
            args = replace(args, update_readme=False)
        if args.summary_only:
            summary = P.write_results(args.root, args.update_readme)
            print(summary)
            return summary
        return P.pipeline(args)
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
        for k, v in image_reliance(args.ckpt, args.data, draws=args.reliance_draws).items():
            se = f", rise {v['shuffled'] - v['own']:+.4f} (s.e. {v['rise_se']:.4f})" if "rise_se" in v else ""
            print(f"{k}: own images {v['own']:.4f}, shuffled {v['shuffled']:.4f} ({v['shuffled'] / v['own']:.2f}x{se})")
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
    if args.layout_bias:
        return layout_bias(args.root, args.episodes, data.EVAL_SEED_START + args.seed)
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
        if not P.ablation_results(args.root):
            raise SystemExit(f"no results/ablation_*.json under {args.root}: run python eval.py --ablation NAME first")
        tables = "\n\n".join(P.ablation_tables(args.root))
        print(tables)
        return tables
    if args.ablation:
        return P.ablation_main_budget(args.root, args.ablation, args.quick, args.seed,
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
    if r["regrasp"] is not None:
        print(f"  the grasp check fired in {r['regrasp'][0]}/{r['n']} episodes, {r['regrasp'][1]} of them successes "
              "(--no-regrasp: without it)")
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
    # pipeline.py's `from eval import ...` then finds this module instead of loading eval.py a second time as "eval"
    sys.modules.setdefault("eval", sys.modules["__main__"])
    main()
