"""Stage III: action generation by flow matching (paper, "Training Procedures", Stage III).

The discrete action tokens are dropped. A DiT action expert (alternating cross-attention to the VLM's last
hidden states and self-attention, adaptive layer norm on the flow time) learns the velocity field that carries
Gaussian noise to the continuous action chunk:

    a_tau = (1 - tau) * eps + tau * a,   tau ~ U(0, 1)
    L_act_con = || v(a_tau, tau | h) - (a - eps) ||^2          (paper, eq. for L_act-con)

h is every hidden state of the Stage III sequence
[image] [state] instruction " @ " <|start_of_thinking|> <|thinking|> x 3 <|end_of_thinking|> [img_next x 16],
which has no action tokens, in training and at inference alike (the official code conditions on ground-truth action
positions in training only). Padding is masked in the cross-attention. Two parameter groups: the VLM, and the DiT
at a higher learning rate (here 6e-4 and 2e-3; the paper: 1e-5 and 1e-4); --freeze-vlm trains the DiT alone. A
variant that writes its CoT text at inference (the text-CoT ablation, --init-stage stage1) keeps L_cot on its
sequences (--cot-loss).

    python stage3_flow.py                # loads runs/stage2/ckpt.pt, writes runs/stage3/ckpt.pt
    python stage3_flow.py --quick
"""
import os
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

import data
import sim
from model import (PAD, ActionExpert, DiTConfig, build_model, count_params, flow_matching_loss, load_checkpoint,
                   load_tokenizers, next_token_loss)
from stage1_explicit import (Progress, Sampler, TrainArgs, build_dataset, cleanup, cot_mode, data_parts, make_optimizer,
                             parse_config, question_loss, rank, save_on_rank0, scenes_drawn, setup, to_device,
                             train_steps, world_size)


@dataclass
class Args(TrainArgs):
    init: str = "runs/stage2/ckpt.pt"
    """the checkpoint to start from: Stage II (default); a Stage I one with --init-stage stage1 (ablations)"""
    init_stage: str = "stage2"
    """which stage wrote --init: 'stage2', 'stage1' for the ablation variants that skip the curriculum, or 'stage3'
    to go on training a Stage III model (its VLM and DiT, a fresh optimizer and schedule), e.g. on recovery data"""
    out: str = "runs/stage3"
    """output folder: ckpt.pt and metrics.jsonl"""
    steps: int = 12000
    """optimizer steps (the paper: 40k on LIBERO, its longest stage; single success here, on 200 evaluation seeds
    with the eval defaults: 56% at 6000 steps, 66% at 12000)"""
    batch_size: int = 16
    """samples per step, summed over the torchrun processes (the paper: 16)"""
    lr: float = 6e-4
    """peak learning rate of the VLM group (2e-4: 34% single success, 6e-4: 64%, 1.5e-3: 26%, 6000 steps each)"""
    dit_lr: float = 2e-3
    """peak learning rate of the DiT group (the paper: 1e-4, 10x its VLM's 1e-5; here 10x, 6e-3, scored `long` 54%
    against 78% and 1e-3 76.5%, one draw each: "Forty-fourth round")"""
    freeze_vlm: bool = False
    """train the DiT alone on frozen VLM states"""
    vlm_layers: int = 0
    """train only the VLM's top this many transformer blocks and its final norm with the DiT: the vision encoder, the
    embeddings and the blocks below stay as Stage II left them, and the backward pass stops at them, a cheaper step
    (0: the whole VLM trains, the paper's; 4, the vision encoder frozen: single 74 and long 49 against 93 and 81,
    at 0.74x the step; EXPERIMENTS.md, eighteenth round)"""
    dit_d_model: int = 128
    """DiT width"""
    dit_layers: int = 8
    """DiT depth, alternating cross- and self-attention (paper: 16; 4 before the forty-first round: long 72.0%
    against 76.6% over three draws of 400 episodes, EXPERIMENTS.md)"""
    dit_heads: int = 4
    """DiT attention heads"""
    n_future: int = 4
    """learned future tokens in the DiT input (GR00T N1.5)"""
    flow_steps: int = 4
    """Euler steps per chunk that the checkpoint records (official code: 4); eval.py's policies take
    eval.FLOW_STEPS (1) unless told --flow-steps"""
    tau_dist: str = "uniform"
    """flow time distribution in training: 'uniform' (paper) or 'beta' (1 - s with s ~ Beta(1.5, 1), as GR00T:
    weighted to the noisy end, tau = 0; three draws each: long 73.2% against 72.0% over 1200 episodes, level;
    EXPERIMENTS.md, fortieth round)"""
    flow_samples: int = 1
    """(noise, tau) draws per sample and step: the DiT trains on each VLM condition this many times (the VLM
    pass, the dear part, runs once)"""
    qa_batch: int = 0
    """grounding questions per step on fresh scenes, as in Stages I and II: their L_qa + L_ground join the loss, so
    that the VLM keeps its grounding while it learns to condition the DiT (not in the paper; 0: off)"""
    w_ground: float = 1.0
    """weight of L_ground on the questions' visual tokens (with --qa-batch)"""
    shift: int = 0
    """random-shift augmentation: move each current image by up to this many pixels, the border repeated (DrQ; not in
    the paper). 3: single 123-141 of 200 in four runs (mean 129.5), against 108-130 in four without it (mean 118);
    long no better (EXPERIMENTS.md, seventh round, before the box labels moved with the image)"""
    oracle_boxes: bool = False
    """a diagnostic, not a policy: the DiT also reads the true boxes of the current target and the container (8 more
    state numbers; eval.rollout hands them over from the sim). It measures what perfect perception would give the
    same VLM and DiT (EXPERIMENTS.md, eighth round)"""
    box_head: bool = True
    """the DiT reads the boxes of the current target and the container off the VLM states itself (model.BoxReadout,
    trained by L_box against the true boxes) and puts them beside the state, as --oracle-boxes does with the true
    ones (not in the paper; EXPERIMENTS.md, ninth and tenth rounds)"""
    w_box: float = 1.0
    """weight of the readouts' losses: L_box, the L1 error of the box readout (with --box-head), and L_world (with
    --world-head), each also on the fresh scenes (L_box_fresh, L_world_fresh)"""
    box_fresh: int = 4
    """with --box-head: this many fresh scenes per step (data.GroundingQuestions.task_samples, the gripper anywhere)
    also train the readout by L_box, in the same VLM pass, so that it learns where things are on more layouts than
    the demonstrations' (not in the paper; 0: off)"""
    box_placed: float = 0.5
    """the fraction of the --box-fresh scenes that are `long` ones with the first object already in the container,
    so that the readout learns to move on to the second (0: off; 0.5 with --place-box: long 39% against 18;
    EXPERIMENTS.md, eleventh round)"""
    place_box: bool = True
    """with --box-head: the readout's second box is where the current target goes (the expert's slot in the
    container, data.place_bboxes), not the container's box: in `long` it tells the free spot for the second object
    (--no-place-box: the container's box; off without a box readout)"""
    box_teacher: float = 0.5
    """with --box-head: the fraction of samples whose DiT reads the true boxes, each number moved by Gaussian noise
    of std --box-noise, instead of its readout's, so that it learns to trust boxes that are about right (0: off)"""
    box_noise: float = 0.03
    """std of the noise on the true boxes of --box-teacher, in image widths"""
    world_head: bool = False
    """the DiT also reads, off the VLM states, the current target's centre and where it goes in the table's frame
    (a model.BoxReadout of 3 numbers per query, trained by L_world, the L1 error against the sim's positions), and
    gets their offsets from the hand and from each other, which the expert steers by; with --init-stage stage3 it is
    added to the trained DiT (zero-initialised). It shares --box-teacher, --box-noise and --box-fresh with the box
    readout (not in the paper; EXPERIMENTS.md, fourteenth round)"""
    cond_drop: float = 0.0
    """the fraction of rows whose DiT sees the VLM states zeroed (the readouts still read them): those rows must act on
    the state and the boxes (and world offsets) alone, so that the DiT learns to steer by them (condition dropout,
    as classifier-free guidance trains its unconditional model; not in the paper; 0: off; EXPERIMENTS.md, fourteenth
    round)"""
    place_shift: float = 0.0
    """teach the DiT to steer by its place input: on --place-shift-frac of the rows whose chunk lies in the carry,
    lowering and release of a target (data.steer_frames), move the place point it reads (the place box, and the world
    label's with --world-head) by up to this many metres in x and y, and relabel the chunk as the expert would have
    steered for the moved goal (data.steer_chunks); the image stays as it is (not in the paper; 0: off; EXPERIMENTS.md,
    fourteenth round)"""
    place_shift_frac: float = 0.5
    """with --place-shift: the share of those rows that are moved"""
    memory: bool = True
    """the DiT and its readouts also read how many times the hand has held something and let it go, counted from
    the robot's own opening and gripper commands (data.ReleaseMemory), so that in `long` they know which named target
    is current, which the VLM does not see (EXPERIMENTS.md, fifteenth and sixteenth rounds); with --init-stage stage3
    it is added to the trained DiT (zero-initialised). Not in the paper, whose policy acts on the current frame alone
    (--no-memory: off)"""
    memory_prompt: bool = False
    """the VLM's prompt says how many things the hand has let go (stage1_explicit.py --memory-prompt), from here on
    even for a VLM trained without it; on by itself for a VLM trained with it"""
    cot_loss: bool = True
    """in the explicit-CoT mode (the text-CoT ablation, whose policy writes its CoT at inference and acts on it),
    L_cot on the same sequences and VLM pass joins the loss, so that the VLM goes on writing that CoT: with the flow
    loss alone it forgot it, and decoded 100 tokens of "reach reach ..." (EXPERIMENTS.md, twenty-fourth round; not in
    the paper, which does not say; the other modes write no text, and have no L_cot)"""
    weight_ema: float = 0.0
    """also keep an exponential moving average of the VLM's and the DiT's weights, with this decay per step, and write
    it as a second checkpoint, ckpt_ema.pt, beside ckpt.pt (Polyak averaging, as Diffusion Policy and openpi evaluate
    their policies; not in the paper; 0: off)"""
    dit_state: str = "full"
    """what the DiT reads of the state: 'full' (GR00T style; measured 4/30 single successes) or 'z_opening' (no x, y,
    as the VLM; 1/30), from the same Stage II model"""


QUICK = dict(steps=20, batch_size=8, dit_d_model=64, dit_layers=2, log_every=5)


def stage3_mode(source_stage, dcfg):
    """The Stage III sequence for a model trained so far with data config dcfg (ablations keep their format)."""
    return "stage3" if source_stage == "stage2" else cot_mode(dcfg)


def dit_state_cols(name):
    if name not in DIT_STATE:
        raise SystemExit(f"--dit-state {name!r}: use one of {', '.join(DIT_STATE)}")
    return DIT_STATE[name]


DIT_STATE = {"z_opening": (2, 3), "full": (0, 1, 2, 3)}


ORACLE_COLS = tuple(range(4, 12))   # state columns 4-11 of an --oracle-boxes DiT: [target box, container box]


def dit_config(args, d_cond, horizon):
    """The DiT that these Args build (a new one, not a warm start) on VLM states of width d_cond."""
    return DiTConfig(
        d_cond=d_cond, d_model=args.dit_d_model, n_layer=args.dit_layers, n_head=args.dit_heads, horizon=horizon,
        n_future=args.n_future, flow_steps=args.flow_steps, tau_dist=args.tau_dist,
        state_cols=dit_state_cols(args.dit_state) + (ORACLE_COLS if args.oracle_boxes else ()),
        box_head=args.box_head, place_box=args.place_box and args.box_head, world_head=args.world_head,
        memory=args.memory)


def reads_boxes(dit):
    """Whether a DiT was trained with --oracle-boxes (its state columns go past the robot's 4)."""
    return max(dit.cfg.state_cols) >= 4


def dit_state(batch, dit):
    """The state the DiT reads: the normalised robot state (B, 4), and for an --oracle-boxes DiT the true boxes
    (B, 2, 4) flattened after it. The VLM reads only its VLM_STATE columns of it either way."""
    if not reads_boxes(dit):
        return batch["state"]
    return torch.cat([batch["state"], batch["boxes"].flatten(1)], 1)


def move_place(cam, boxes, world, place, delta):
    """What a DiT reads when told of a place point moved from `place` (B, 3) by `delta` (B, 3), both in metres: the
    place box of `boxes` (B, 8) moved as the point's projection on cam's image moves, and the place point of `world`
    (B, 6; None: no world readout) moved by delta. Returns new tensors (boxes, world)."""
    du = torch.as_tensor((cam.project(place + delta) - cam.project(place)) / cam.image_size, dtype=boxes.dtype,
                         device=boxes.device)
    boxes = boxes.clone()
    boxes[:, 4::2] += du[:, :1]                 # the place box: x1, x2 by the projection's u, y1, y2 by its v
    boxes[:, 5::2] += du[:, 1:]
    if world is not None:
        span = np.array(data.STATE_STATS["high"][:3]) - np.array(data.STATE_STATS["low"][:3])
        world = world.clone()
        world[:, 3:] += torch.as_tensor(delta / span, dtype=world.dtype, device=world.device)
    return boxes, world


def shift_place(dit, fast, cam, cond, pad, demo, boxes, world, rows, scale):
    """--place-shift on the rows `rows` (n,) of the demonstrations' part: the place point moved by delta ~ U(-scale,
    scale) metres in x, y, in the boxes (n, 8) and world values (n, 6) the DiT reads (its readouts' own when None),
    and the chunks relabelled for the moved goal. Returns (boxes, world, actions)."""
    boxes = dit.boxes(cond, pad, demo["memory"]).detach() if boxes is None else boxes.clone()
    if dit.world is not None:
        world = dit.world(cond, pad, demo["memory"]).detach() if world is None else world.clone()
    true = data.world_metres(demo["world"][rows].cpu().numpy())                         # (m, 2, 3)
    delta = np.zeros((len(true), 3))
    delta[:, :2] = (torch.rand(len(true), 2).numpy() * 2 - 1) * scale
    boxes[rows], moved_world = move_place(cam, boxes[rows], None if world is None else world[rows], true[:, 1], delta)
    if world is not None:
        world[rows] = moved_world
    raw = fast.unnormalize(demo["actions"][rows].cpu().numpy())
    moved = data.steer_chunks(raw, true[:, 1, :2] - true[:, 0, :2], delta[:, :2])
    actions = demo["actions"].clone()
    actions[rows] = torch.as_tensor(fast.normalize(moved), dtype=actions.dtype, device=actions.device)
    return boxes, world, actions


def dit_condition(model, batch):
    """The DiT's condition: all last hidden states (B, T, d) and the padding mask (B, T) of a Stage III batch."""
    h, types = model(batch)
    return h, types == PAD


def main(argv=None):
    args = parse_config(Args, argv, QUICK)
    device = setup(args)
    ckpt_path = os.path.join(args.out, "ckpt.pt")
    if args.resume:
        ck = load_checkpoint(ckpt_path, "stage3", hint="run python stage3_flow.py without --resume")
    else:
        if args.init_stage not in ("stage1", "stage2", "stage3"):
            raise SystemExit(f"--init-stage {args.init_stage!r}: use 'stage2', 'stage1' or 'stage3'")
        if args.init_stage != "stage2" and "init" not in getattr(args, "given", ()):
            raise SystemExit(f"--init-stage {args.init_stage} starts from a {args.init_stage} checkpoint: name it, "
                             f"e.g. --init runs/{args.init_stage}/ckpt.pt (the default --init is Stage II's)")
        ck = load_checkpoint(args.init, args.init_stage)
    if args.box_head and args.oracle_boxes:
        raise SystemExit("--box-head reads the boxes off the VLM, --oracle-boxes gets the true ones: use one of them "
                         "(--oracle-boxes --no-box-head)")
    if not 0 <= args.box_teacher <= 1:
        raise SystemExit(f"--box-teacher {args.box_teacher}: a fraction, in [0, 1]")
    if not 0 <= args.weight_ema < 1:
        raise SystemExit(f"--weight-ema {args.weight_ema}: a decay in [0, 1) (0: off)")
    if args.weight_ema and args.resume:
        raise SystemExit("--weight-ema starts its average with the run: train without --resume")
    warm = args.resume or args.init_stage == "stage3"      # the VLM and the DiT both come from a Stage III run
    source = ck["source_stage"] if warm else args.init_stage
    model = build_model(ck).to(device)
    tok, fast = load_tokenizers(ck)
    dcfg = dict(ck["data_config"])
    dcfg["memory_prompt"] = dcfg.get("memory_prompt", False) or args.memory_prompt
    dit_cfg = DiTConfig(**ck["dit_config"]) if warm else dit_config(args, model.cfg.d_model, dcfg["horizon"])
    loaded = ckpt_path if args.resume else args.init
    fixed = {"dit_d_model": "d_model", "dit_layers": "n_layer", "dit_heads": "n_head", "n_future": "n_future",
             "tau_dist": "tau_dist", "flow_steps": "flow_steps", "box_head": "box_head"}
    given = getattr(args, "given", ())
    clash = [f"--{a.replace('_', '-')} {getattr(args, a)} (it has {getattr(dit_cfg, f)})" for a, f in fixed.items()
             if warm and a in given and getattr(args, a) != getattr(dit_cfg, f)]
    cols = dit_config(args, model.cfg.d_model, dcfg["horizon"]).state_cols     # what these flags would read
    if warm and {"dit_state", "oracle_boxes"} & given and cols != tuple(dit_cfg.state_cols):
        clash.append(f"--dit-state {args.dit_state}{' --oracle-boxes' if args.oracle_boxes else ''} (it reads state "
                     f"columns {tuple(dit_cfg.state_cols)})")
    if warm and "place_box" in given and args.place_box != dit_cfg.place_box:
        clash.append(f"--{'' if args.place_box else 'no-'}place-box (it has place_box={dit_cfg.place_box})")
    if clash:                            # a trained DiT keeps its shape and sampler: say so instead of ignoring them
        raise SystemExit(f"{loaded} has a trained DiT, which keeps its own settings: drop {', '.join(clash)}")
    grow = {}                            # parts added to a trained DiT: a world readout, the release memory
    for flag, part in (("world_head", "world readout"), ("memory", "release memory")):
        opt = flag.replace("_", "-")
        if warm and getattr(args, flag) and not getattr(dit_cfg, flag):
            if args.resume:              # its optimizer state has no slots for the new parameters
                off = f"--no-{opt}" if getattr(Args(), flag) else f"without --{opt}"
                raise SystemExit(f"--resume: {loaded} has no {part}; add it with --init {loaded} "
                                 f"--init-stage stage3 --out <new folder>, or resume {off}")
            grow[flag] = True
        if warm and not getattr(args, flag) and getattr(dit_cfg, flag):
            raise SystemExit(f"{loaded} has a {part}: go on with --{opt}")
    dit_cfg = replace(dit_cfg, **grow)
    dit = ActionExpert(dit_cfg).to(device)
    if warm:
        missing, unexpected = dit.load_state_dict(ck["dit"], strict=not grow)
        lost = [k for k in missing if not (k.startswith("world") or "memory" in k)] + list(unexpected)
        if lost:                         # only the parts that `grow` adds may start fresh
            raise SystemExit(f"{loaded}: its DiT does not fit the one built from it (missing or unexpected: "
                             f"{', '.join(lost[:6])}): retrain it with python stage3_flow.py")
    mode = stage3_mode(source, dcfg)
    if args.world_head and dit.boxes is None:
        raise SystemExit("--world-head goes with the box readout (--box-head), whose --box-fresh scenes it shares")
    if (args.box_fresh or args.box_teacher) and dit.boxes is None:
        print("stage3: no box readout (--no-box-head), so --box-fresh, --box-teacher and --place-box are off")
        args = replace(args, box_fresh=0, box_teacher=0.0)
    if args.box_fresh and mode == "stage1":     # the ablation variants that write their CoT text
        print("stage3: --box-fresh off: a fresh scene has no CoT text, and this model writes one (explicit sequences)")
        args = replace(args, box_fresh=0)
    keep_cot = args.cot_loss and mode == "stage1" and not args.freeze_vlm
    # no action tokens in any mode: the DiT attends to every hidden state, and a FAST chunk in them would hand it the
    # answer in training that inference (eval.generate) never has (the ablations' "stage1" and "nocot" modes had it);
    # memory_targets: a memory readout moves on as the count does
    dataset = build_dataset(args.data, mode, tok, fast, dcfg, place_box=dit_cfg.place_box,
                            memory_targets=dit_cfg.memory, actions=False)
    start = ck["step"] if args.resume else 0
    if start:    # a resumed run draws new flow-matching noise (and tau), not the first run's again from --seed
        torch.manual_seed(args.seed + rank() + 1_000_003 * start)
    sample = Sampler(dataset, args.batch_size, args.seed + start, first_frac=args.first_frac)
    if not 0 <= args.vlm_layers <= model.cfg.n_layer:
        raise SystemExit(f"--vlm-layers {args.vlm_layers}: between 1 and the VLM's {model.cfg.n_layer} blocks (0: all)")
    if args.freeze_vlm or args.vlm_layers:
        model.requires_grad_(False)
        trained = [] if args.freeze_vlm else [*model.blocks[model.cfg.n_layer - args.vlm_layers:], model.ln_f]
        for part in trained:
            part.requires_grad_(True)
    asks = bool(args.qa_batch) and not args.freeze_vlm      # go on co-training on the grounding questions
    if not asks:
        # the grounding head serves only L_ground of the questions: nothing reaches it here, and DDP (torchrun)
        # stops at a trained parameter that no loss reaches
        model.vision.ground.requires_grad_(False)
    vlm_params = [p for p in model.parameters() if p.requires_grad]
    groups = [(list(dit.parameters()), args.dit_lr)] + ([(vlm_params, args.lr)] if vlm_params else [])
    opt = make_optimizer(groups, args.weight_decay)
    if args.resume:
        opt.load_state_dict(ck["optimizer"])
    print(f"stage3: {len(dataset)} samples ({mode} sequences), DiT {count_params(dit) / 1e6:.2f}M, "
          f"VLM {sum(p.numel() for p in vlm_params) / 1e6:.2f}M trainable, device {device}")

    skip = ck.get("qa_scenes", 0) if args.resume else 0     # the scenes of the block this run has drawn already
    block, blocks = data.stage3_blocks(rank(), world_size())
    questions = data.GroundingQuestions(tok, block=block, blocks=blocks, seed=args.seed + start, skip=skip) \
        if asks else None

    # --box-fresh draws its scenes from the same seed block as --qa-batch (the same layouts, other grippers)
    fresh = data.GroundingQuestions(tok, block=block, blocks=blocks, seed=args.seed + start + 1, task=True,
                                    place_box=dit_cfg.place_box, memory_prompt=dcfg["memory_prompt"], skip=skip) \
        if args.box_fresh else None
    if fresh is not None and skip + (args.steps - start) * max(1, args.box_fresh // world_size()) > fresh.span:
        raise SystemExit(f"--box-fresh {args.box_fresh} x {args.steps - start} steps needs more fresh scenes than "
                         f"Stage III's seeds hold ({fresh.span} per process, {skip} of them drawn before a resume): "
                         f"fewer of them, or fewer steps")
    tail = data.fresh_tail(tok, mode, dcfg["img_next"]) if args.box_fresh else None
    cam = None
    if args.place_shift:
        if dit.boxes is None or not dit_cfg.place_box:
            raise SystemExit("--place-shift moves the place box: use it with --box-head --place-box")
        cam = sim.PickPlaceEnv()       # only for its camera, to move the place box as the place point moves
        sim.mujoco.mj_forward(cam.model, cam.data)

    def loss_fn(step):
        samples = [dataset[int(i)] for i in sample.indices()]
        n = len(samples)      # the demonstrations' rows; --box-fresh's scenes follow them in the same VLM pass
        extra = [] if fresh is None else \
            fresh.task_samples(max(1, args.box_fresh // world_size()), tail, args.box_placed)
        batch = to_device(data.collate(samples + extra, tok.pad_id), device)
        # k = 0: the images as they are; the box labels move with their image
        batch["image"], batch["boxes"] = data.random_shift(batch["image"], args.shift, boxes=batch["boxes"])
        cond, pad = dit_condition(model, batch)
        cot = next_token_loss(model, cond[:n, model.cfg.n_vis + 1:], batch["tokens"][:n], batch["cot_mask"][:n]) \
            if keep_cot else None                  # the CoT text, after the image and the state token
        terms, boxes, world, teach, own = {}, None, None, None, {}
        for name, head, key in (("box", dit.boxes, "boxes"), ("world", dit.world, "world")):
            if head is None:                 # L_box, and L_world for a world readout: L1 against the sim's truth
                continue
            read, true = head(cond, pad, batch["memory"]), batch[key].flatten(1)
            terms[f"L_{name}"] = torch.nn.functional.l1_loss(read[:n], true[:n])
            if extra:
                terms[f"L_{name}_fresh"] = torch.nn.functional.l1_loss(read[n:], true[n:])
            read, true = read[:n], true[:n]
            own[key] = read.detach()      # what the DiT reads (the action loss does not train the readout)
            if args.box_teacher:          # some rows read the true values, a little off, instead of the readout's
                noisy = (true + args.box_noise * torch.randn_like(true)).clamp(0, 1)
                if teach is None:         # the same rows for both readouts
                    teach = torch.rand(len(true), 1, device=device) < args.box_teacher
                read = torch.where(teach, noisy, read.detach())
                boxes, world = (read, world) if name == "box" else (boxes, read)
        cond, pad = cond[:n], pad[:n]
        demo = {k: batch[k][:n] for k in ("actions", "state", "boxes", "world", "steer", "memory")}
        if cam is not None:
            rows = demo["steer"] & (torch.rand(n, device=device) < args.place_shift_frac)
            if rows.any():
                boxes, world, demo["actions"] = shift_place(dit, fast, cam, cond, pad, demo, boxes, world, rows,
                                                            args.place_shift)
        if args.cond_drop:               # these rows act without the VLM states: on the state and the readouts alone,
            # which read the states before they are zeroed (else the DiT would run its readouts on the zeros)
            boxes = own.get("boxes") if boxes is None else boxes
            world = own.get("world") if world is None else world
            drop = torch.rand(n, 1, 1, device=device) < args.cond_drop
            cond = cond.masked_fill(drop, 0.0)
        loss = flow_matching_loss(dit, demo["actions"], dit_state(demo, dit), cond, pad, samples=args.flow_samples,
                                  boxes=boxes, world=world, memory=demo["memory"])
        readouts, terms = terms, {"L_act_con": loss, **terms}
        for l_read in readouts.values():
            loss = loss + args.w_box * l_read
        if cot is not None:
            terms["L_cot"] = cot
            loss = loss + cot
        loss = loss + question_loss(model, questions, args, device, terms)
        return loss, {k: v.item() for k, v in terms.items()}

    averages = [AveragedModel(m, multi_avg_fn=get_ema_multi_avg_fn(args.weight_ema)) for m in (model, dit)] \
        if args.weight_ema else []

    def update_averages(step):
        for avg, m in zip(averages, (model, dit)):
            avg.update_parameters(m)

    progress = Progress(args.out, args.steps, args.log_every, start, "stage3 ")
    model.train(not args.freeze_vlm)
    dit.train()
    train_steps(opt, loss_fn, [model, dit], args.steps, args, progress, start=start,    # frozen VLM: DDP skips it
                after_step=update_averages if averages else None)
    # the optimizer state belongs to the last weights, which --resume goes on from: ckpt.pt alone keeps it
    weights = [("ckpt.pt", model, dit, {"optimizer": opt.state_dict()})] + \
        ([("ckpt_ema.pt", *(a.module for a in averages), {})] if averages else [])
    for name, vlm, expert, resumable in weights:
        path = os.path.join(args.out, name)
        save_on_rank0(path, "stage3", model=vlm.state_dict(), model_config=asdict(model.cfg),
                      dit=expert.state_dict(), dit_config=asdict(dit_cfg), **data_parts(tok, fast),
                      data_config=dcfg, source_stage=source, mode=mode, args=asdict(args), step=args.steps,
                      metrics=progress.last, qa_scenes=scenes_drawn(questions, fresh), **resumable)
        print(f"stage3: saved {path} at step {args.steps}")
    return progress.last


if __name__ == "__main__":
    main()
    cleanup()
