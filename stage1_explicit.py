"""Stage I: explicit CoT fine-tuning (paper, section "Training Procedures", Stage I).

The model reads [image] [state] instruction " @ " and learns, by teacher forcing, to write the textual CoT
("Subtask: ... BBox: [...]. Reasoning: ..."), to predict the 16 visual latents of a future frame at the
<img_next> positions, and to emit the FAST tokens of the action chunk:

    L = L_cot + 0.1 * L_vis + L_act_dis          (paper, appendix table "Hyperparameter settings")
        + L_ground + L_qa + L_ground(questions)  (not in the paper: the grounding signal, see below)

The VLM sees no end-effector x, y (its state token is height and gripper opening only): the expert heads straight
for its target, so x, y would tell the answer and the model would never learn to look. What takes the place of a
pretrained VLM's grounding: L_ground, a head on the visual tokens that marks the cells of the named object and
container (model.grounding_loss), and 16 grounding questions per step about any thing of a fresh scene
(data.GroundingQuestions; their CoT loss is L_qa). At the end the run prints its image reliance (each loss with own
and with shuffled images; image_reliance below) and writes it to image_reliance.json.

L_vis is the L1 distance to the EMA target encoder's latents of the future frame; the target is updated every
`ema_every` steps by theta_bar = tau_v * theta_bar + (1 - tau_v) * theta. AdamW, cosine schedule with 10% warm-up.

    python data.py --suite single && python data.py --suite long       # once
    python stage1_explicit.py                  # writes runs/stage1/ckpt.pt and runs/stage1/metrics.jsonl
    python stage1_explicit.py --quick          # a smoke run in seconds
    torchrun --standalone --nproc_per_node 2 stage1_explicit.py   # 2 processes (DDP), the same global batch

This file also holds the training loop that Stages II and III import (config parsing, the schedule, progress
lines, metrics, checkpoints, and DDP under torchrun), so the three stages share one copy of it.
"""
import ast
import argparse
import inspect
import json
import math
import os
import random
import re
import sys
import time
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP

import data
from model import (LaRAVLA, ModelConfig, build_model, count_params, load_checkpoint, load_tokenizers, save_checkpoint,
                   vlm_losses)


@dataclass
class TrainArgs:
    """The knobs every stage has; each stage's Args adds its own."""
    data: str = "data/single.npz,data/long.npz"
    """dataset file(s) written by data.py, comma-separated (the training split)"""
    weight_decay: float = 0.01
    """AdamW weight decay"""
    warmup: float = 0.1
    """fraction of the steps spent in linear warm-up before the cosine decay (paper: 0.1)"""
    grad_clip: float = 1.0
    """clip the global gradient norm to this value"""
    seed: int = 0
    """seed for torch, numpy and the batch sampler"""
    device: str = "auto"
    """'auto' (cuda if available), 'cpu' or 'cuda'"""
    threads: int = 2
    """torch CPU threads"""
    precision: str = "auto"
    """'bf16': the forward passes under bfloat16 autocast (matrix products in bf16; the weights, the optimizer and the
    attention in fp32; the paper does not state its precision); 'fp32'; 'auto': bf16 on a CUDA device that has it and
    on a CPU with native bf16 arithmetic (AVX512-BF16 or AMX), where a step takes about two-thirds of the fp32 time
    (eval.py --bench-model), fp32 elsewhere"""
    log_every: int = 50
    """print a progress line and append metrics every this many steps"""
    resume: bool = False
    """continue from out/ckpt.pt at its step (Stage II: after its last finished sub-stage)"""
    quick: bool = False
    """smoke-run preset: a few steps (and, in Stage I and III, a small network)"""
    first_frac: float = 0.0
    """share of each batch drawn from the frames of two-target (long) episodes spent on their first target. In long
    the hand works on the second, last-named object in more frames, and in single the one object is always named
    last, so without it a model names the last-named object (EXPERIMENTS.md, sixth round; 0: off)"""


@dataclass
class Args(TrainArgs):
    out: str = "runs/stage1"
    """output folder: ckpt.pt and metrics.jsonl"""
    steps: int = 3000
    """optimizer steps (the paper: 5k on LIBERO with a 2B VLM; scaled to two CPU cores)"""
    batch_size: int = 16
    """samples per step, summed over the torchrun processes (the paper: 12)"""
    lr: float = 2e-3
    """peak learning rate (the paper's 1e-5 is for fine-tuning a pretrained VLM; this one trains from scratch)"""
    w_vis: float = 0.1
    """weight of L_vis (paper: 0.1 in Stage I)"""
    w_ground: float = 1.0
    """weight of L_ground, the grounding head's loss on the visual tokens (not in the paper; 0 switches it off)"""
    qa_batch: int = 16
    """grounding questions per step on fresh scenes ("where is the red cube @ BBox: [...]."), about distractors too;
    their L_cot (logged as L_qa) and L_ground join the loss (not in the paper; 0 switches them off)"""
    qa_task: bool = True
    """the first of every 4 grounding samples is the fresh scene's own task instead of a question: its instruction,
    then the Subtask and BBox of its first target, and the grounding head's maps of it and its container, with the
    gripper anywhere (--no-qa-task: questions only)"""
    qa_placed: float = 0.33
    """with --qa-task: the share of the fresh scenes that are `long` ones with the first target already in the
    container, whose task sample names the second (data.GroundingQuestions' placed; 0: off; EXPERIMENTS.md,
    fifteenth and sixteenth rounds)"""
    qa_pairs: float = 0.0
    """with --qa-task: the share of the fresh scenes that are minimal pairs, a `long` scene as it is and with its first
    target placed, the one task sample naming the first target and the other the second (0: off)"""
    memory_prompt: bool = True
    """the prompt says how many things the hand has let go so far (" #1" before the " @ ", data.prompt_text; counted
    from the robot's own opening and commands, data.ReleaseMemory), in the demonstrations and in the fresh scenes
    whose first target is placed, so that in `long` the VLM can tell which named target is current (not in the
    paper; EXPERIMENTS.md, sixteenth round); Stages II and III keep it (--no-memory-prompt: the instruction alone)"""
    cot_drop: float = 0.25
    """each sample's chance of coming without its CoT text: the img_next and action tokens follow the prompt, so on
    those samples only the image tells the action tokens where to go; without it the Reasoning text ("it is moving
    left") tells them, and their loss does not rise with shuffled images (not in the paper; EXPERIMENTS.md,
    thirty-eighth round; 0: off; no effect with --cot none)"""
    early_frac: float = 0.0
    """share of each batch drawn from the first early_steps frames of an episode, before the gripper has moved"""
    early_steps: int = 4
    """what counts as an early frame for early_frac"""
    tau_v: float = 0.99
    """EMA decay of the img_next target encoder (paper: tau_v)"""
    ema_every: int = 1
    """update the EMA target every this many steps"""
    ema: bool = True
    """EMA target for L_vis; --no-ema uses the online encoder itself under a stop-gradient (tau_v = 0, ablation)"""
    img_next: bool = True
    """put the 16 <img_next> tokens in the sequence and train L_vis (--no-img-next: ablation)"""
    cot: str = "explicit"
    """'explicit': textual CoT in the sequence; 'none': no CoT at all (the no-CoT baseline)"""
    future: str = "next"
    """which frame the img_next latents predict: 'next' (t+1, as in the paper) or 'chunk_end' (t+horizon)"""
    horizon: int = 8
    """action chunk length H (paper: 8 on LIBERO)"""
    d_model: int = 128
    """transformer width"""
    n_layer: int = 4
    """transformer depth"""
    n_head: int = 4
    """attention heads"""
    n_vis: int = 16
    """visual tokens per image, a square grid (16 = 4x4, 64 = 8x8)"""
    film: bool = True
    """condition the conv net on the instruction (FiLM); --no-film: late fusion in the transformer only (ablation)"""


QUICK = dict(steps=20, batch_size=8, d_model=64, n_layer=2, log_every=5, qa_batch=4)


# ----------------------------------------------------------------------------------------------------------------
# Config parsing: every dataclass field becomes a flag whose --help is the docstring under the field
# ----------------------------------------------------------------------------------------------------------------
def field_docs(cls):
    """{field name: the docstring written under it} read from the source of the class and its bases."""
    docs = {}
    for klass in reversed([k for k in cls.__mro__ if k is not object]):
        body = ast.parse(inspect.getsource(klass)).body[0].body
        for node, nxt in zip(body, body[1:]):
            if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
                docs[node.target.id] = nxt.value.value
    return docs


def parse_config(cls, argv=None, quick=None):
    """Build an argparse parser from the dataclass `cls`; `--quick` applies the `quick` preset (explicit flags win)."""
    p = argparse.ArgumentParser(description=sys.modules[cls.__module__].__doc__.split("\n\n")[0])
    docs = {k: v.replace("%", "%%") for k, v in field_docs(cls).items()}   # argparse reads % as a format
    for f in fields(cls):
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=None,
                           help=f"{docs.get(f.name, '')} (default: {f.default})")
        else:
            typ = {"int": int, "float": float, "str": str}.get(f.type, f.type)
            p.add_argument(flag, type=typ, default=None, help=f"{docs.get(f.name, '')} (default: {f.default})")
    given = {k: v for k, v in vars(p.parse_args(argv)).items() if v is not None}
    base = cls(**(quick or {})) if given.get("quick") else cls()
    args = cls(**{**asdict(base), **given})
    args.given = frozenset(given)          # the flags on the command line (a warm Stage III refuses DiT ones)
    return args


# ----------------------------------------------------------------------------------------------------------------
# The shared loop pieces
# ----------------------------------------------------------------------------------------------------------------
def setup(args):
    """Seeds, threads, the device and, under torchrun, the process group; returns the torch device."""
    world = int(os.environ.get("WORLD_SIZE", 1))
    if args.batch_size % world:
        raise SystemExit(f"--batch-size {args.batch_size} is the global batch, split over {world} processes: "
                         f"use a multiple of {world}")
    if getattr(args, "qa_batch", 0) % world:      # the grounding questions' batch is global too
        raise SystemExit(f"--qa-batch {args.qa_batch} is the global batch, split over {world} processes: "
                         f"use 0 or a multiple of {world}")
    random.seed(args.seed)
    np.random.seed(args.seed)
    # torch's seed differs per rank (different flow-matching noise in Stage III); the initial weights still agree,
    # because DDP copies rank 0's weights to every rank when train_steps wraps the model (as in nanoGPT)
    torch.manual_seed(args.seed + int(os.environ.get("RANK", 0)))
    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda asked for, but torch sees no CUDA device: use --device cpu")
    if args.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(args.device)
    resolve_precision(args.precision, device)      # a wrong --precision stops here, before the data load
    if "RANK" in os.environ:   # started by torchrun, which sets RANK, LOCAL_RANK and WORLD_SIZE
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))   # one GPU per process
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        if rank() > 0:
            sys.stdout = open(os.devnull, "w")   # every rank runs the whole script: rank 0's lines are enough
        print(f"torchrun: {world} processes, backend {dist.get_backend()}, global batch {args.batch_size} = "
              f"{world} x {args.batch_size // world} per process")
    return device


def rank():
    return dist.get_rank() if dist.is_initialized() else 0


def world_size():
    return dist.get_world_size() if dist.is_initialized() else 1


def collective_device():
    """Where a collective's tensor must live: the GPU under nccl, the CPU under gloo."""
    return torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else "cpu"


def mean_over_ranks(values):
    """{name: float} averaged over the processes, so rank 0 logs the mean over the global batch."""
    if world_size() == 1:
        return values
    t = torch.tensor(list(values.values()), dtype=torch.float64, device=collective_device())
    dist.all_reduce(t)
    return dict(zip(values, (t / world_size()).tolist()))


def scenes_drawn(*sources):
    """The most fresh scenes that any process has drawn from its block of seeds (data.GroundingQuestions.drawn;
    None: no source), saved in the checkpoint as qa_scenes: a resumed run skips that many instead of showing the
    same scenes again. Every process must call it (an all-reduce under torchrun)."""
    n = max([s.drawn for s in sources if s is not None], default=0)
    if world_size() == 1:
        return n
    t = torch.tensor([n], dtype=torch.int64, device=collective_device())
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return int(t.item())


def cleanup():
    """End of a torchrun run: leave the process group (nothing to do in a single process)."""
    if dist.is_initialized():
        dist.destroy_process_group()


def cosine_lr(step, total, warmup):
    """Multiplier of the peak learning rate: linear warm-up over `warmup` of the steps, then cosine to zero."""
    n_warm = max(1, int(warmup * total))
    if step < n_warm:
        return (step + 1) / n_warm
    return 0.5 * (1 + math.cos(math.pi * (step - n_warm) / max(1, total - n_warm)))


def make_optimizer(groups, weight_decay):
    """AdamW over parameter groups [(params, peak_lr), ...]; each group remembers its peak as 'base_lr'. fused: one
    kernel for all the parameters instead of torch's loop over them on a CPU (eval.py --bench-model times both)."""
    return torch.optim.AdamW([{"params": [p for p in ps if p.requires_grad], "lr": lr, "base_lr": lr}
                              for ps, lr in groups], weight_decay=weight_decay, fused=True)


def cpu_has_bf16():
    """Whether this CPU multiplies bfloat16 natively (the avx512_bf16 or amx_bf16 flag of /proc/cpuinfo, Linux):
    elsewhere oneDNN emulates bf16, and a bf16 step is slower than an fp32 one."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        return False
    return bool(re.search(r"\b(avx512_bf16|amx_bf16)\b", flags))


def resolve_precision(name, device):
    """'auto' -> 'bf16' or 'fp32' for this device (see TrainArgs.precision); 'bf16' and 'fp32' stay."""
    if name not in ("auto", "bf16", "fp32"):
        raise SystemExit(f"--precision {name!r}: use 'auto', 'bf16' or 'fp32'")
    if name != "auto":
        return name
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if device.type == "cpu" and cpu_has_bf16() else "fp32"


def to_device(batch, device):
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


class Sampler:
    """Random batches of a data.SequenceDataset from a seeded generator (the same seed gives the same batches).

    batch_size is the global batch: under torchrun every rank draws the same indices and keeps its own slice of
    batch_size / world_size of them, so N processes together see the samples one process would. cot_drop: each
    sample's chance of coming without its CoT text (Stage I's --cot-drop)."""

    def __init__(self, dataset, batch_size, seed, early_frac=0.0, early_steps=4, first_frac=0.0, cot_drop=0.0):
        if not 0.0 <= cot_drop < 1.0:
            raise ValueError(f"cot_drop {cot_drop}: a share in [0, 1)")
        self.dataset, self.batch_size, self.cot_drop = dataset, batch_size, cot_drop
        self.rng = np.random.default_rng(seed)
        self.pools = []      # (rows, frames): the first rows of every batch are drawn from these frames only
        n_early, n_first = int(round(early_frac * batch_size)), int(round(first_frac * batch_size))
        if n_early:          # the frames where the gripper has not moved yet: only the image tells
            self.pools.append((n_early, np.flatnonzero(dataset.t_in_episode < early_steps)))
        if n_first:          # frames of two-target episodes spent on the first target (single pads its names with "")
            d, t = dataset.data, dataset.index
            names = d["target_names"][d["episode"][t]]
            first = np.flatnonzero((names.shape[1] > 1) & (names[:, -1] != "") & (d["segment_target"][t] == 0))
            if not len(first):
                raise ValueError("first_frac > 0 needs two-target (long) episodes in the data")
            self.pools.append((n_first, first))

    def indices(self):
        """The dataset indices of this rank's next batch."""
        return self.draw()[0]

    def draw(self):
        """This rank's next batch: its dataset indices, and which of them drop their CoT text (None: none do)."""
        idx = self.rng.integers(0, len(self.dataset), self.batch_size)     # the same on every rank
        row = 0
        for n_rows, frames in self.pools:
            idx[row:row + n_rows] = frames[self.rng.integers(0, len(frames), n_rows)]
            row += n_rows
        drop = self.rng.random(self.batch_size) < self.cot_drop if self.cot_drop else None
        n = self.batch_size // world_size()
        mine = slice(rank() * n, (rank() + 1) * n)
        return idx[mine], None if drop is None else drop[mine]

    def __call__(self):
        return self.dataset.batch(*self.draw())


class Progress:
    """One line per interval, `step 100/1500: L_cot 1.23, ... 45 ms/step, 1m03s left`, and metrics.jsonl."""

    def __init__(self, out_dir, total, every, start=0, name=""):
        os.makedirs(out_dir, exist_ok=True)
        self.path, self.total, self.every, self.name = os.path.join(out_dir, "metrics.jsonl"), total, every, name
        self.sums, self.n, self.t0, self.last = {}, 0, time.time(), {}
        if start == 0 and os.path.exists(self.path) and rank() == 0:
            os.remove(self.path)  # a fresh run starts a fresh log; a resumed one appends

    def log(self, step, terms, **extra):
        for k, v in terms.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
        self.n += 1
        if (step + 1) % self.every and step + 1 != self.total:
            return
        ms = 1000 * (time.time() - self.t0) / self.n
        self.last = mean_over_ranks({k: v / self.n for k, v in self.sums.items()})   # every rank must get here
        left = ms * (self.total - step - 1) / 1000
        terms_s = ", ".join(f"{k} {v:.4f}" for k, v in self.last.items())
        print(f"{self.name}step {step + 1}/{self.total}: {terms_s}, {ms:.0f} ms/step, "
              f"{int(left // 60)}m{int(left % 60):02d}s left", flush=True)
        if rank() == 0:
            with open(self.path, "a") as f:
                f.write(json.dumps({"step": step + 1, **self.last, "ms_per_step": ms, "world_size": world_size(),
                                    **extra}) + "\n")
        self.sums, self.n, self.t0 = {}, 0, time.time()


class LossModule(nn.Module):
    """The stage's loss_fn as the forward of a module that owns the networks it trains. DDP averages the gradients
    of the parameters a forward uses, and vlm_losses / flow_matching_loss reach past model.forward (lm_head, the
    EMA targets, the DiT), so the whole loss, not model.forward, has to run inside the DDP forward."""

    def __init__(self, modules, loss_fn):
        super().__init__()
        self.nets, self.loss_fn = nn.ModuleList(modules), loss_fn

    def forward(self, step):
        return self.loss_fn(step)


def distributed(loss_fn, modules):
    """Under torchrun: loss_fn wrapped in DDP, which copies rank 0's weights (EMA and frozen ones too) to every
    rank now and averages the gradients over the ranks in each backward. In a single process: loss_fn itself."""
    if world_size() == 1:
        return loss_fn
    device_ids = [torch.cuda.current_device()] if dist.get_backend() == "nccl" else None
    return DDP(LossModule(modules, loss_fn), device_ids=device_ids)


def train_steps(opt, loss_fn, modules, n_steps, args, progress, start=0, offset=0, after_step=None):
    """The inner loop shared by the stages: loss_fn(step) -> (loss, {term: value}) trains `modules` (a list of
    nn.Module); AdamW, cosine, clipping. `offset` shifts the printed/logged step (a sub-stage inside a longer stage).
    after_step (the EMA update) runs on every rank from the same synchronized weights, so it agrees too."""
    params = [p for g in opt.param_groups for p in g["params"]]
    device = params[0].device
    precision = resolve_precision(args.precision, device)
    loss_fn = distributed(loss_fn, modules)
    print(f"precision: {precision}" + (" (bfloat16 autocast: matrix products in bf16; weights, optimizer and "
                                       "attention in fp32)" if precision == "bf16" else ""), flush=True)
    progress.t0 = time.time()   # time per step excludes the set-up before the loop
    for step in range(start, n_steps):
        mult = cosine_lr(step, n_steps, args.warmup)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * mult
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            loss, terms = loss_fn(step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, args.grad_clip)
        opt.step()
        if after_step is not None:
            after_step(step)
        progress.log(offset + step, terms, lr=opt.param_groups[0]["lr"], precision=precision)
    if os.environ.get("LARA_DUMP_RANKS"):   # tests only: every rank saves its weights to check that they agree
        torch.save([m.state_dict() for m in modules], os.path.join(os.environ["LARA_DUMP_RANKS"], f"rank{rank()}.pt"))


def save_on_rank0(path, stage, **parts):
    """model.save_checkpoint (a temporary file, then a rename) by rank 0 alone: every rank holds the same weights."""
    if rank() == 0:
        save_checkpoint(path, stage, **parts)


def build_dataset(path, mode, tok, fast, dcfg, place_box=False, memory_targets=False, actions=None):
    """The sequences of one stage/variant of a dataset file (see data.SequenceDataset); dcfg = data_config(...).
    actions: put " Action:" FAST [EOS] in (None: in every mode but "stage3")."""
    return data.SequenceDataset(data.load_dataset(path), tok, fast, mode=mode, img_next=dcfg["img_next"],
                                actions=actions, horizon=dcfg["horizon"], future=dcfg["future"],
                                place_box=place_box, memory_prompt=dcfg.get("memory_prompt", False),
                                memory_targets=memory_targets)


def data_parts(tok, fast):
    """What a checkpoint needs to turn observations into tokens and tokens into actions."""
    return {"tokenizers": {"text": tok.state_dict(), "fast": fast.state_dict()}, "state_stats": data.STATE_STATS}


def cot_mode(dcfg):
    """The sequence format of a model trained with data config dcfg, before any curriculum: explicit CoT or none."""
    return "stage1" if dcfg.get("cot", "explicit") == "explicit" else "nocot"


def data_config(args):
    return {"img_next": args.img_next, "horizon": args.horizon, "future": args.future, "cot": args.cot,
            "memory_prompt": args.memory_prompt}


# ----------------------------------------------------------------------------------------------------------------
# The shortcut check: does the model look at its image?
# ----------------------------------------------------------------------------------------------------------------
def derangement(n, seed=0):
    """A permutation of 0 .. n-1 without fixed points (a cyclic shift by 1 .. n-1): every sample gets another's."""
    if n < 2:
        raise ValueError(f"a shuffle across the batch needs at least 2 samples, got {n}: one would keep its own")
    shift = 1 + torch.randint(0, max(n - 1, 1), (1,), generator=torch.Generator().manual_seed(seed))
    return (torch.arange(n) + shift) % n


def shuffle_images(batch, seed=0):
    """The batch with its images (current and future) given to other samples."""
    perm = derangement(batch["image"].shape[0], seed)
    return {**batch, "image": batch["image"][perm], "image_next": batch["image_next"][perm]}


NO_COT_TEXT = "L_act_dis without CoT text"     # image_reliance's key: the action tokens with the CoT text left out


@torch.no_grad()
def image_reliance(ck, dataset, n=128, seed=0, draws=1):
    """Does the model look at the image? Its Stage I losses on n samples with their own images and with the images
    shuffled across the batch (instruction, state and CoT text kept): L_cot, each CoT part's share (L_subtask, L_bbox,
    L_reasoning) and L_act_dis; and L_act_dis on the same samples with their CoT text left out (NO_COT_TEXT, as
    --cot-drop trains them), where no Reasoning text tells the action tokens the motion. Equal numbers mean the image
    is ignored; a loss that rises with shuffled images is one the image answers. ck: a checkpoint path or dict, or a
    (model, tok, fast, data_config) tuple (Stage I's log); dataset: a path, a loaded dataset, or a
    data.GroundingQuestions (then n questions about fresh scenes). A model trained without CoT (--cot none) is scored
    on its own sequences, by L_act_dis alone. draws > 1: the means over that many batches (seeds seed, seed + 1, ...),
    each value with "rise_se", the standard error of its rise (shuffled - own) over the draws."""
    if isinstance(ck, tuple):
        model, tok, fast, dcfg = ck
    else:
        ck = load_checkpoint(ck) if isinstance(ck, str) else ck
        model, (tok, fast), dcfg = build_model(ck), load_tokenizers(ck), ck["data_config"]
    mode = cot_mode(dcfg)          # a --cot none model is measured on its own sequences
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    questions = isinstance(dataset, data.GroundingQuestions)
    if not questions:
        d = data.load_dataset(dataset) if isinstance(dataset, str) else dataset
        ds = data.SequenceDataset(d, tok, fast, mode=mode, img_next=dcfg["img_next"],
                                  horizon=dcfg["horizon"], memory_prompt=dcfg.get("memory_prompt", False))
    keys = ("L_cot", "L_subtask", "L_bbox", "L_reasoning", "L_act_dis") if mode == "stage1" else ("L_act_dis",)
    rows = []
    for s in range(seed, seed + draws):
        # (batch, {loss: the name it is reported under}) pairs of this draw
        if questions:             # questions about fresh scenes: nothing to memorise
            batches = [(dataset.batch(n), {k: k for k in keys})]
        else:
            idx = ds.random_indices(n, s)
            batches = [(ds.batch(idx), {k: k for k in keys})]
            if mode == "stage1":
                batches.append((ds.batch(idx, np.ones(len(idx), bool)), {"L_act_dis": NO_COT_TEXT}))
        row = {}
        for b, names in batches:
            b = {k: v.to(device) for k, v in b.items()}
            own, shuf = vlm_losses(model, b), vlm_losses(model, shuffle_images(b, s))
            row.update({name: (own[k].item(), shuf[k].item()) for k, name in names.items() if k in own})
        rows.append(row)
    model.train(was_training)
    out = {}
    for k in rows[0]:
        v = np.array([r[k] for r in rows])                  # (draws, 2): own, shuffled
        out[k] = {"own": float(v[:, 0].mean()), "shuffled": float(v[:, 1].mean())}
        if draws > 1:
            out[k]["rise_se"] = float((v[:, 1] - v[:, 0]).std(ddof=1) / np.sqrt(draws))
    return out


# ----------------------------------------------------------------------------------------------------------------
# Stage I
# ----------------------------------------------------------------------------------------------------------------
def question_loss(model, questions, args, device, terms):
    """L_qa + w_ground * L_ground on a batch of grounding questions (Stages I and II co-train on them, as VLAs on VQA);
    puts L_qa into `terms` for the log. 0 when the questions are switched off (--qa-batch 0)."""
    if questions is None:
        return 0.0
    qa = vlm_losses(model, to_device(questions.batch(args.qa_batch // world_size()), device))
    terms["L_qa"] = qa["L_cot"]
    return qa["L_cot"] + args.w_ground * qa["L_ground"]


def stage1_mode(args):
    if args.cot not in ("explicit", "none"):
        raise SystemExit(f"--cot {args.cot!r}: use 'explicit' or 'none'")
    return cot_mode(data_config(args))


def main(argv=None):
    args = parse_config(Args, argv, QUICK)
    device = setup(args)
    ckpt_path = os.path.join(args.out, "ckpt.pt")
    start, opt_state = 0, None
    if args.resume:
        ck = load_checkpoint(ckpt_path, "stage1", hint="run python stage1_explicit.py without --resume")
        tok, fast = load_tokenizers(ck)
        model = build_model(ck).to(device)
        start, opt_state = ck["step"], ck["optimizer"]
    else:
        tok, fast = data.build_tokenizers(args.data, horizon=args.horizon)
        model = LaRAVLA(ModelConfig(vocab_size=tok.vocab_size, d_model=args.d_model, n_layer=args.n_layer,
                                    n_head=args.n_head, n_vis=args.n_vis, tau_v=args.tau_v,
                                    film=args.film)).to(device)
    differ = {k: v for k, v in ck["data_config"].items() if data_config(args).get(k) != v} if args.resume else {}
    if differ:                   # a resumed run must go on with the sequences it trained on
        raise SystemExit(f"--resume: {ckpt_path} was trained with {differ}; resume with the same data flags")
    dataset = build_dataset(args.data, stage1_mode(args), tok, fast, data_config(args))
    sample = Sampler(dataset, args.batch_size, args.seed + start, args.early_frac, args.early_steps, args.first_frac,
                     args.cot_drop if args.cot == "explicit" else 0.0)     # --cot none: no text to drop
    questions = data.GroundingQuestions(tok, block=rank(), seed=args.seed + start, task=args.qa_task,
                                        placed=args.qa_placed, pairs=args.qa_pairs,
                                        memory_prompt=args.memory_prompt,
                                        skip=ck.get("qa_scenes", 0) if args.resume else 0) if args.qa_batch else None
    print(f"stage1: {len(dataset)} samples, {count_params(model) / 1e6:.2f}M trainable parameters, device {device}")
    params = [p for p in model.parameters() if p.requires_grad]
    opt = make_optimizer([(params, args.lr)], args.weight_decay)
    if opt_state is not None:
        opt.load_state_dict(opt_state)

    def loss_fn(step):
        terms = vlm_losses(model, to_device(sample(), device))
        loss = terms["L_cot"] + args.w_vis * terms["L_vis"] + terms["L_act_dis"] + args.w_ground * terms["L_ground"]
        loss = loss + question_loss(model, questions, args, device, terms)
        return loss, {k: v.item() for k, v in terms.items()}

    def after_step(step):
        if (step + 1) % args.ema_every == 0:
            model.update_ema(None if args.ema else 0.0)   # None: the model's tau_v

    progress = Progress(args.out, args.steps, args.log_every, start, "stage1 ")
    model.train()
    train_steps(opt, loss_fn, [model], args.steps, args, progress, start=start, after_step=after_step)
    save_on_rank0(ckpt_path, "stage1", model=model.state_dict(), model_config=asdict(model.cfg),
                  data_config=data_config(args), args=asdict(args), **data_parts(tok, fast),
                  step=args.steps, metrics=progress.last, optimizer=opt.state_dict(), qa_scenes=scenes_drawn(questions))
    print(f"stage1: saved {ckpt_path} at step {args.steps}")
    reliance = image_reliance((model, tok, fast, data_config(args)), dataset.data, n=64 if args.quick else 128)
    print("stage1: image reliance (loss with own images -> with images shuffled across the batch): " +
          ", ".join(f"{k} {v['own']:.3f} -> {v['shuffled']:.3f}" for k, v in reliance.items()))
    if rank() == 0:
        with open(os.path.join(args.out, "image_reliance.json"), "w") as f:
            json.dump(reliance, f, indent=1)
    return progress.last


if __name__ == "__main__":
    main()
    cleanup()
