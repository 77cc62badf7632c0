"""Stage II: curriculum replacement of the explicit CoT by thinking latents (paper, "Training Procedures", Stage II).

Starting from the Stage I model, three sub-stages replace one CoT component each by one continuous
<|thinking|> latent, in the paper's order: sub-stage k = 1 makes the Subtask latent, k = 2 also the BBox,
k = 3 also the Reasoning (the paper's 2k/2k/2k steps, scaled to our budget). Each latent is the last hidden state of
the position before it (Coconut), so a sequence with k latents takes k + 1 passes. The loss is

    L = w_cot * L_cot + 0.2 * L_vis + L_act_dis      (paper, appendix table "Hyperparameter settings")

where L_cot covers only the CoT parts still written as text and w_cot is annealed linearly from 1 to 0 over the
stage, so the model ends on 0.2 L_vis + L_act_dis (plus the grounding terms it keeps from Stage I, L_ground and the
questions' loss). In sub-stage 3 no text is left for w_cot to weigh: the Reasoning text goes at weight 1/3 when its
latent replaces it. The optimizer is reset at each sub-stage (as Coconut does);
`mix_prob` mixes in batches of earlier sub-stages.

    python stage2_curriculum.py               # loads runs/stage1/ckpt.pt, writes runs/stage2/ckpt.pt
    python stage2_curriculum.py --quick
"""
import os
from dataclasses import asdict, dataclass

import numpy as np

import data
from model import N_THINK, build_model, load_checkpoint, load_tokenizers, vlm_losses
from stage1_explicit import (Progress, Sampler, TrainArgs, build_dataset, cleanup, data_parts, make_optimizer,
                             parse_config, question_loss, rank, save_on_rank0, scenes_drawn, setup, to_device,
                             train_steps)


@dataclass
class Args(TrainArgs):
    init: str = "runs/stage1/ckpt.pt"
    """the Stage I checkpoint to start from"""
    out: str = "runs/stage2"
    """output folder: ckpt.pt and metrics.jsonl"""
    steps_per_substage: int = 300
    """steps of each of the three sub-stages (the paper: 2k/2k/2k on LIBERO)"""
    batch_size: int = 16
    """samples per step, summed over the torchrun processes (the paper: 16)"""
    lr: float = 1e-3
    """peak learning rate of each sub-stage (each restarts the cosine schedule with a fresh AdamW)"""
    w_vis: float = 0.2
    """weight of L_vis (paper: 0.2 in Stage II)"""
    w_ground: float = 1.0
    """weight of L_ground, the grounding head's loss on the visual tokens (not in the paper; 0 switches it off)"""
    qa_batch: int = 16
    """grounding questions per step on fresh scenes, as in Stage I (the BBox they answer stays explicit text)"""
    anneal_cot: bool = True
    """anneal the weight of L_cot linearly from 1 to 0 over the stage (--no-anneal-cot keeps it at 1)"""
    mix_prob: float = 0.0
    """probability that a batch comes from an earlier sub-stage (k' < k, k' = 0 is the Stage I format)"""
    ema: bool = True
    """EMA target for L_vis; --no-ema uses the online encoder under a stop-gradient (ablation)"""
    ema_every: int = 1
    """update the EMA target every this many steps"""


QUICK = dict(steps_per_substage=8, batch_size=8, log_every=4, qa_batch=4)
N_SUB = N_THINK  # one thinking latent per CoT component: Subtask, BBox, Reasoning


def cot_weight(global_step, total, anneal):
    return max(0.0, 1.0 - global_step / total) if anneal else 1.0


def main(argv=None):
    args = parse_config(Args, argv, QUICK)
    device = setup(args)
    ckpt_path = os.path.join(args.out, "ckpt.pt")
    if args.resume:
        ck = load_checkpoint(ckpt_path, "stage2", hint="run python stage2_curriculum.py without --resume",
                             partial=True)
        done = ck["substage"]
    else:
        ck = load_checkpoint(args.init, "stage1")
        done = 0
    model = build_model(ck).to(device)
    tok, fast = load_tokenizers(ck)
    dcfg = dict(ck["data_config"])
    if dcfg["cot"] != "explicit":
        raise SystemExit(f"{args.init} was trained without CoT (--cot {dcfg['cot']}): Stage II needs a CoT model")
    datasets = {k: build_dataset(args.data, "stage1" if k == 0 else ("stage2", k), tok, fast, dcfg)
                for k in range(N_SUB + 1)}
    rng = np.random.default_rng(args.seed)
    questions = data.GroundingQuestions(tok, block=data.QA_STAGE2_BLOCK + rank(), seed=args.seed + done,
                                        skip=ck.get("qa_scenes", 0) if args.resume else 0) if args.qa_batch else None
    total = N_SUB * args.steps_per_substage
    progress = Progress(args.out, total, args.log_every, done * args.steps_per_substage, "stage2 ")
    model.train()
    for k in range(done + 1, N_SUB + 1):
        samplers = {j: Sampler(datasets[j], args.batch_size, args.seed + 100 * k + j, first_frac=args.first_frac)
                    for j in range(k + 1)}
        params = [p for p in model.parameters() if p.requires_grad]
        opt = make_optimizer([(params, args.lr)], args.weight_decay)       # reset per sub-stage, as Coconut
        offset = (k - 1) * args.steps_per_substage
        print(f"stage2: sub-stage {k}/{N_SUB}: {k} thinking latent(s), explicit CoT left: "
              f"{['Subtask, BBox, Reasoning', 'BBox, Reasoning', 'Reasoning', 'none'][k]}")

        def loss_fn(step, k=k, samplers=samplers, offset=offset):
            j = k if rng.random() >= args.mix_prob else int(rng.integers(0, k))
            terms = vlm_losses(model, to_device(samplers[j](), device))
            w_cot = cot_weight(offset + step, total, args.anneal_cot)
            loss = w_cot * terms["L_cot"] + args.w_vis * terms["L_vis"] + terms["L_act_dis"] + \
                args.w_ground * terms["L_ground"]
            loss = loss + question_loss(model, questions, args, device, terms)   # keeps the encoder grounded
            return loss, {**{n: v.item() for n, v in terms.items()}, "w_cot": w_cot, "n_think": j}

        def after_step(step):
            if (step + 1) % args.ema_every == 0:
                model.update_ema(None if args.ema else 0.0)   # None: the model's tau_v

        train_steps(opt, loss_fn, [model], args.steps_per_substage, args, progress, offset=offset,
                    after_step=after_step)
        save_on_rank0(ckpt_path, "stage2", model=model.state_dict(), model_config=asdict(model.cfg),
                      data_config=dcfg, args=asdict(args), **data_parts(tok, fast),
                      stage1_args=ck.get("stage1_args", ck["args"]), substage=k,
                      step=k * args.steps_per_substage, metrics=progress.last, qa_scenes=scenes_drawn(questions))
        print(f"stage2: saved {ckpt_path} after sub-stage {k} (step {k * args.steps_per_substage})")
    return progress.last


if __name__ == "__main__":
    main()
    cleanup()
