"""pipeline.py: the whole pipeline (data, Stages I-III, every evaluation) and the report it writes, and the CoT
ablation at the main run's budget.

eval.py runs it from its command line, which stays the one way in (this file has no command line of its own):

    python eval.py --pipeline              # data, stage 1, 2, 3, every evaluation -> results/summary.md (~65 min)
    python eval.py --pipeline --quick      # the same end to end in about 20 seconds (what the smoke test runs)
    python eval.py --pipeline --summary-only           # the summary and the README's results again, from results/
    python eval.py --ablation "latent visual CoT"      # one CoT-ablation variant at the main run's budget

What each number means and how it is measured (the policy, rollouts, success rates, latency, robustness) is in
eval.py and diagnostics.py; this file decides what runs, in which order and at which budget, and writes the tables.
eval.py imports this file only inside its main(), so the two never import each other at load time."""
import functools
import json
import os
import re
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, fields, replace

import torch

import data
import sim
from diagnostics import attention_png, bbox_at_start, bbox_attention, collect_latents, effective_rank, latent_figure
from eval import (EXEC_HORIZON, FLOW_STEPS, GRASP_TOL, LATENCY_MAX_T, LIFT_Z, LONG_CAUSES, LONG_MARKS, MARKS,
                  NOISE_SCALE, PAPER_IMAGE, REGRASP, Policy, first_episodes, latency, machine_line, main_policies,
                  md_table, pct, perturbations, rollout_strip, success_rate, trained_mode)
from model import N_THINK, STAGES, load_checkpoint
from stage1_explicit import NO_COT_TEXT, image_reliance


# ----------------------------------------------------------------------------------------------------------------
# The whole pipeline: data, stage 1, 2, 3, then every evaluation, into results/summary.md
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Budget:
    single_episodes: int = 2400     # demonstrations (data.py's defaults)
    long_episodes: int = 600
    fumble_single: int = 0          # recovery episodes after a botched grasp (data.py --fumble) for Stage III
    fumble_long: int = 0            # alone (off: 300 + 300 cost `long` 14, `single` 24 of 200; EXPERIMENTS.md, 35th)
    s1: int = 3000                  # main run: Stage I steps (stage1_explicit.py's default)
    b1: int = 16                    # Stage I's global batch, and as many grounding questions a step (its default)
    s2: int = 300                   # Stage II steps per sub-stage
    s3: int = 7000                  # Stage III steps (7,500 until the 35th round: no better, 77 s longer)
    b3: int = 32                    # Stage III's global batch (stage3_flow.py's default: 16)
    box_fresh3: int = 8             # Stage III's fresh box-readout scenes per step (its default: 4)
    procs1: int = 2                 # Stage I's torchrun processes of one torch thread (1: this process)
    procs2: int = 2                 # Stage II's
    procs3: int = 2                 # Stage III's
    erank_side_by_side: bool = True # the latent analysis's two Stage I runs at once, one thread each
    eval_single: int = 100          # evaluation episodes
    eval_long: int = 100
    eval_holdout: int = 50
    eval_modes: int = 50            # episodes for the other modes (explicit CoT, Stage II FAST, no CoT)
    erank_s1: int = 400             # Stage I steps of the with- and without-EMA models of the latent analysis
    robust_eval: int = 50
    latency_calls: int = 50
    bbox_eval: int = 100            # evaluation seeds for the t = 0 BBox IoU
    reliance_samples: int = 128     # training samples for the image reliance of the Stage I model
    reliance_draws: int = 8         # batches of them it averages, with the standard error of each rise
    max_steps: int = 0              # episode step limit (0: the suite's own, sim.MAX_STEPS)
    quick: bool = False


QUICK_BUDGET = Budget(single_episodes=6, long_episodes=3, s1=8, b1=8, s2=3, s3=8, b3=8, box_fresh3=4, procs1=1,
                      procs2=1, procs3=1, erank_side_by_side=False,
                      eval_single=2, eval_long=1, eval_holdout=1, eval_modes=1, erank_s1=4, robust_eval=1,
                      latency_calls=3, bbox_eval=2, reliance_samples=16, reliance_draws=2, max_steps=16,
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


def train_data(root):
    """The --data of every stage: the two suites' demonstrations that the pipeline collects under root."""
    return f"{root}/data/single.npz,{root}/data/long.npz"


def recovery_data(root, B):
    """The files of recovery episodes (data.py --fumble) that B collects under root, for Stage III's --data."""
    return [f"{root}/data/{suite}_fumble.npz" for suite, n in (("single", B.fumble_single), ("long", B.fumble_long))
            if n]


def collect_data(root, B, timer):
    """The demonstrations of both suites, then the recovery episodes of the budget, under root/data."""
    for suite, n in (("single", B.single_episodes), ("long", B.long_episodes)):
        timer.run(f"data: {suite}", data.main, ["--suite", suite, "--episodes", str(n), "--out",
                                                 f"{root}/data/{suite}.npz"])
    for suite, n in (("single", B.fumble_single), ("long", B.fumble_long)):
        if n:
            timer.run(f"data: {suite}, recoveries from a botched grasp", data.main, [
                "--suite", suite, "--fumble", "--episodes", str(n), "--out", f"{root}/data/{suite}_fumble.npz"])


def train_main(root, B, runs, flags1=(), flags2=None, flags3=(), s1=None, s2=None, s3=None, batch=None, threads=None,
               keep=False, seed=0):
    """Stage I into runs/stage1, optionally Stage II, then Stage III (flags3=None skips it), each with `threads` torch
    threads (None: the stage's default) and training seed `seed`; a stage whose B.procs1, B.procs2 or B.procs3 is
    above 1 runs under torchrun instead, in that many processes of one thread each (run_stage). Stage I takes B.b1
    samples and as many grounding questions a step, Stage III B.b3 samples and B.box_fresh3 fresh scenes, unless the
    flags say otherwise (`batch`: Stage I's instead of B.b1). keep: a stage whose checkpoint is there already,
    trained to its full step count, is kept instead of trained again (its seconds: None). Returns {stage: seconds}."""
    import stage1_explicit
    import stage2_curriculum
    import stage3_flow
    common = ["--quick"] * B.quick + \
        ([] if threads is None else ["--threads", str(threads)]) + (["--seed", str(seed)] if seed else [])
    b1 = str(B.b1 if batch is None else batch)
    out = {}

    def stage(name, main, steps, argv, procs=1):
        path = f"{runs}/{name}/ckpt.pt"
        if keep and os.path.exists(path) and load_checkpoint(path, name, partial=True)["step"] == steps:
            print(f"{name}: kept {path}, trained to its {steps} steps before", flush=True)
            out[name] = None
            return
        t0 = time.time()
        files = [train_data(root), *(recovery_data(root, B) if name == "stage3" else [])]
        run_stage(main, [*common, "--data", ",".join(files), "--out", f"{runs}/{name}", *argv], procs)
        out[name] = time.time() - t0

    stage("stage1", stage1_explicit.main, s1, ["--steps", str(s1), "--batch-size", b1, "--qa-batch", b1, *flags1],
          B.procs1)
    init, init_stage = f"{runs}/stage1/ckpt.pt", "stage1"
    if flags2 is not None:
        stage("stage2", stage2_curriculum.main, N_THINK * s2,
              ["--init", init, "--steps-per-substage", str(s2), *flags2], B.procs2)
        init, init_stage = f"{runs}/stage2/ckpt.pt", "stage2"
    if flags3 is not None:
        stage("stage3", stage3_flow.main, s3, ["--init", init, "--init-stage", init_stage, "--steps", str(s3),
                                                "--batch-size", str(B.b3), "--box-fresh", str(B.box_fresh3),
                                                *flags3], B.procs3)
    return out


def run_stage(main, argv, procs=1):
    """A stage script's main(argv) in this process or, with procs > 1, the same script under torchrun (`python -m
    torch.distributed.run --standalone`) in procs processes of one torch thread each, each with its share of the
    global batch. Whether that is faster than one two-thread process depends on the CPU and the batch: on a Zen 5
    EPYC's two cores, at a global batch of 16, a Stage I step took 132 ms against 154 and a Stage II step 118 against
    135; on a Zen 3 one Stage I took 314 against 283, and 1.3x the samples a second at 32 (EXPERIMENTS.md,
    thirty-third and thirty-fourth rounds). A process that fails stops the pipeline."""
    if procs <= 1:
        return main(argv)
    script = sys.modules[main.__module__].__file__
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs), script,
           *argv, "--threads", "1"]
    print("$ " + " ".join(["torchrun", *cmd[3:]]), flush=True)
    done = subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if done.returncode:
        raise SystemExit(f"{os.path.basename(script)} under torchrun exited with code {done.returncode}; its "
                         "output is above")


def pipeline(args):
    """Data, the three stages, and every evaluation; writes results/summary.json (all that the summary is written
    from), results/summary.md (and the figures beside it) and, unless quick, the README's results block."""
    B = QUICK_BUDGET if args.quick else Budget()
    if args.stage3_steps:                      # eval.py --stage3-steps; the summary records the budget it ran
        B = replace(B, s3=args.stage3_steps)
    root, timer = args.root, Timer()
    res_dir, runs = f"{root}/results", f"{root}/runs"
    os.makedirs(res_dir, exist_ok=True)
    torch.set_num_threads(args.threads)
    seed0 = data.EVAL_SEED_START + args.seed
    collect_data(root, B, timer)
    stage_times = timer.run("train: stages I, II, III", train_main, root, B, runs, flags2=[], s1=B.s1, s2=B.s2,
                            s3=B.s3, threads=args.threads)
    pols = main_policies(runs)
    lara = pols["LaRA: latent thinking + DiT (Stage III)"]
    evaluate = functools.partial(success_rate, seed_start=seed0, max_steps=B.max_steps or None)
    S = {"single": timer.run("eval: LaRA on single", evaluate, lara, "single", B.eval_single, log_every=25),
         "long": timer.run("eval: LaRA on long", evaluate, lara, "long", B.eval_long, log_every=25),
         "holdout": timer.run("eval: LaRA on held-out combinations", evaluate, lara, "single", B.eval_holdout,
                              split="holdout")}
    # the same policy without the grasp check (eval.Policy._regrasp, not in the paper), on the same seeds
    bare = Policy(f"{runs}/stage3/ckpt.pt", regrasp=False)
    no_check = {k: timer.run(f"eval: LaRA without the grasp check on {k}", evaluate, bare, k, n)
                for k, n in (("single", B.eval_single), ("long", B.eval_long))}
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
    train_path = train_data(root)
    erank = {name: effective_rank(collect_latents(ck, train_path, 64)["img_next"])
             for name, ck in ema_stage1s(root, B, timer, args.threads).items()}
    reliance = image_reliance(f"{runs}/stage1/ckpt.pt", train_path, B.reliance_samples, draws=B.reliance_draws)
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
              "captions": captions, "reliance": reliance, "grounding": grounding, "layouts": sim.LAYOUT_VERSION,
              "no_check": no_check}
    with open(f"{res_dir}/summary.json", "w") as f:
        json.dump(record, f, indent=1, default=plain)
    write_results(root, args.update_readme)
    print(f"\nwrote {res_dir}/summary.md in {time.time() - timer.t0:.0f} s")
    return S


def ema_stage1s(root, B, timer, threads=None):
    """The two Stage I models of the effective-rank analysis, with and without the EMA target, at a reduced budget
    (B.erank_s1 steps, batch 16); with B.erank_side_by_side both at once, one process of one torch thread each (each
    logs to its train.log). Returns {label: checkpoint path}."""
    base = f"{root}/runs/erank"
    runs = {"with EMA (tau_v = 0.99)": ("ema", []), "without EMA (tau_v = 0)": ("no_ema", ["--no-ema"])}
    if B.erank_side_by_side:
        import stage1_explicit
        argvs = [["--quick"] * B.quick + ["--data", train_data(root), "--steps", str(B.erank_s1), "--batch-size", "16",
                  "--out", f"{base}/{sub}/stage1", *flags]
                 for sub, flags in runs.values()]
        timer.run("latent analysis: train Stage I with and without EMA, side by side", side_by_side,
                  stage1_explicit.__file__, argvs)
    else:
        for label, (sub, flags) in runs.items():
            timer.run(f"latent analysis: train Stage I {label}", train_main, root, B, f"{base}/{sub}", flags1=flags,
                      flags3=None, s1=B.erank_s1, batch=16, threads=threads)
    return {label: f"{base}/{sub}/stage1/ckpt.pt" for label, (sub, _) in runs.items()}


def side_by_side(script, argvs):
    """script with each argv at once, one process of one torch thread each, each writing its output to train.log in
    its --out folder; waits for all, and stops the pipeline if one fails. On two cores the latent analysis's two
    Stage I runs took 227 s so, against 251 one after the other (EXPERIMENTS.md, thirty-third round)."""
    env, running = {**os.environ, "OMP_NUM_THREADS": "1"}, []
    for argv in argvs:
        out = argv[argv.index("--out") + 1]
        os.makedirs(out, exist_ok=True)
        log = open(f"{out}/train.log", "w")
        running.append((subprocess.Popen([sys.executable, script, *argv, "--threads", "1"], stdout=log,
                                         stderr=subprocess.STDOUT, env=env), log))
        print(f"$ python {os.path.basename(script)} {' '.join(argv)} --threads 1 > {out}/train.log", flush=True)
    for proc, log in running:
        proc.wait()
        log.close()
    for proc, log in running:
        if proc.returncode:
            raise SystemExit(f"{' '.join(proc.args[1:])} exited with code {proc.returncode}: see {log.name}")


def trained_stages(runs):
    """{stage: {"step", "metrics"}} of the main run's checkpoints, for the summary's training table."""
    cks = {st: load_checkpoint(f"{runs}/{st}/ckpt.pt", st) for st in STAGES}
    return {st: {"step": ck["step"], "batch": ck["args"]["batch_size"], "metrics": ck["metrics"],
                 "precision": logged_precision(f"{runs}/{st}/metrics.jsonl")} for st, ck in cks.items()}


def logged_precision(path):
    """The precision a run trained in, from the last line of its metrics.jsonl ('fp32' before it was logged)."""
    with open(path) as f:
        lines = f.read().splitlines()
    return json.loads(lines[-1]).get("precision", "fp32") if lines else "fp32"


def sampler():
    """How the evaluated policies act (the module's defaults), as the summary states it."""
    return {"exec_horizon": EXEC_HORIZON, "horizon": data.HORIZON, "noise_scale": NOISE_SCALE,
            "flow_steps": FLOW_STEPS, "regrasp": REGRASP}


def plain(x):
    """json.dump's fallback for numpy numbers and arrays."""
    return x.tolist() if hasattr(x, "tolist") else str(x)


# ----------------------------------------------------------------------------------------------------------------
# The CoT ablation at the main run's budget (python eval.py --ablation NAME), and its tables
# ----------------------------------------------------------------------------------------------------------------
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
    out = {"name": name, "budget": {"s1": B.s1, "s2": B.s2 if f2 is not None else 0, "s3": B.s3, "b1": B.b1,
                                        "b3": B.b3, "procs1": B.procs1, "procs2": B.procs2, "procs3": B.procs3},
           "machine": machine_line() + "".join(f"; Stage {st} under torchrun, {n} processes of 1 thread"
                                               for st, n in (("I", B.procs1), ("II", B.procs2), ("III", B.procs3))
                                               if n > 1),
           "train_s": times, "train_seed": train_seed, "layouts": sim.LAYOUT_VERSION,
           "results": {}}
    ck3 = load_checkpoint(f"{runs}/stage3/ckpt.pt", "stage3")
    trained, out["dit_layers"] = trained_mode(ck3), ck3["dit_config"]["n_layer"]
    for mode in (trained,) + (("nocot",) if trained != "nocot" else ()):
        # without the grasp check, as every ablation cell before it was evaluated, so that the cells compare
        pol = Policy(f"{runs}/stage3/ckpt.pt", mode=mode, regrasp=False)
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
        b1, b3 = b.get("b1", 16), b.get("b3", 16)     # the runs before the thirty-third round: batch 16
        layers = run.get("dit_layers", 4)              # the runs before the forty-first round: a DiT of 4 layers
        steps = {"stage1": f"{b['s1']}" + f" @ {b1}" * (b1 != 16), "stage2": f"3 x {b['s2']}",
                 "stage3": f"{b['s3']}" + f" @ {b3}" * (b3 != 16)}
        training = " + ".join(f"{steps[st]} ({'kept' if sec is None else f'{sec / 60:.0f}'})"
                              for st, sec in t.items()) + f"; DiT of {layers} layers"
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
                      "steps (@ global batch where not 16; minutes; kept: trained by an earlier run): "
                      "I + II + III, the DiT's depth",
                      "machine"], rows),
            md_table(["setting", "single", "long"],
                     [("train w/o CoT, infer w/o CoT", *cell("no CoT", "nocot")),
                      ("train w/ CoT (LaRA), infer w/o CoT", *cell(LARA_ABL, "nocot")),
                      ("train w/ CoT (LaRA), infer w/ CoT", *cell(LARA_ABL, "latent"))]))


# ----------------------------------------------------------------------------------------------------------------
# The report: results/summary.md from results/summary.json, and the README's results block
# ----------------------------------------------------------------------------------------------------------------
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
    before = {"fumble_single": 0, "fumble_long": 0,     # a record from before the recovery episodes had none
              "reliance_draws": 1}                      # or from before the reliance averaged over draws
    B = Budget(**{**before, **{f.name: rec["budget"][f.name] for f in fields(Budget) if f.name in rec["budget"]}})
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
           "Euler step(s)" + (", with the grasp check (`eval.Policy._regrasp`, not in the paper) on but where a table "
                              "says otherwise" if how.get("regrasp", "no_check" in rec) else "") + ". "
           f"Budget: {asdict(B)}.", ""]
    rows = []
    for st, ck in rec["training"].items():
        losses = ", ".join(f"{k} {v:.3f}" for k, v in ck["metrics"].items() if k.startswith("L_"))
        rows.append((st, ck["step"] if st != "stage2" else f"3 x {ck['step'] // 3}", ck.get("batch", "-"),
                     ck.get("precision", "fp32"), f"{stage_times[st]:.0f} s", losses))
    b = rec["budget"]
    old = b.get("procs", 1)        # before the thirty-fourth round: one "procs" for Stages I and III, Stage II in one
    procs = {"I": b.get("procs1", old), "II": b.get("procs2", 1), "III": b.get("procs3", old)}
    under = [st for st, n in procs.items() if n > 1]
    rest = [st for st in procs if st not in under]

    def stages(sts):            # "Stage I", "Stages I and III", "Stages I, II and III"
        return f"Stage{'s' * (len(sts) > 1)} " + " and ".join(filter(None, [", ".join(sts[:-1]), sts[-1]]))
    how_run = "; ".join(([f"{stages(under)} under torchrun, {procs[under[0]]} processes of 1 torch thread"]
                         if under else []) + ([f"{stages(rest)} in one process of {rec['threads']} torch threads"]
                                              if rest else []))
    out += [f"## Training (main run: {how_run})", "", md_table(["stage", "steps", "global batch", "precision",
                                                                "wall time",
                                                                "final losses (mean of the last log interval)"], rows),
            ""]
    where, rows = {"single": "single", "long": "long", "holdout": "single, held-out combinations"}, []
    for name, r in S.items():
        t = TARGETS.get(name)
        rows.append((where[name], pct(r), f"{100 * t:.0f}%" if t else "-",
                     ("met" if r["rate"] >= t else "not met") if t else "-"))
    out += ["## Closed-loop success of the LaRA policy (Stage III: latent thinking + DiT)", "",
            md_table(["suite", "success % [95% CI] (n)", "target", ""], rows), ""]
    bare = rec.get("no_check", {})       # a record from before the grasp check: none
    if bare:
        out += ["The grasp check (`eval.Policy._regrasp`, not in the paper): fingers told to close that shut on "
                "nothing open again while the hand rises, and then the policy acts on. The same policy with and "
                "without it, on the same seeds:", "",
                md_table(["suite", "with the check", "without", "episodes where it fired (successes)"],
                         [(where[k], pct(S[k]), pct(r),
                           f"{S[k]['regrasp'][0]}/{S[k]['n']} ({S[k]['regrasp'][1]})" if S[k].get("regrasp") else "-")
                          for k, r in bare.items()]), ""]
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
    titles = {"2nd first": "took the 2nd first", "stacked": "stacked the 2nd on the 1st",
              "other container": "in the other container", "off table": "a target off the table",
              "off table, once held": "off the table, once held", "idle hand": "idle hand at the end",
              "idle hand, fingers shut": "of those, fingers shut on nothing"}
    causes = [c for c in LONG_CAUSES if all(c in S[k]["funnel"] for k in two)]   # a record from before a cause: none
    if two:
        out += ["With two targets: placed = the first lay released in the container; then the same marks for the "
                "second, counted once the first is placed.", "",
                md_table(["suite", "placed the first", "reached the 2nd", "lifted the 2nd", "success"],
                         [(where[k], *(f"{S[k]['funnel'][m]}/{S[k]['n']}" for m in LONG_MARKS[3:])) for k in two]),
                "", "Why they fail, failed episodes in which each happened at some step (`eval.rollout`): the second "
                "target lifted before the first; the second lying on the first, released; "
                + "a target released in the container the instruction does not name; " * ("other container" in causes)
                + "a target pushed or rolled more than 5 cm out of the area where objects are laid out; of those, one "
                "that had been between both fingers before (dropped or flung, not pushed); the hand idle (within 2 "
                "cm) over the last 40 steps" + "; of those, with its fingers shut on nothing over those steps" *
                ("idle hand, fingers shut" in causes) + ".", "",
                md_table(["suite"] + [titles[c] for c in causes],
                         [(where[k], *(f"{S[k]['funnel'][m]}/{S[k]['n']}" for m in causes)) for k in two]), ""]
    explicit = lat["explicit CoT text + FAST tokens (Stage I)"]["median_ms"]
    out += ["## Inference modes and latency (same checkpoints, same observations, `single`)", "",
            md_table(["mode", "success % [95% CI] (n)", "median ms / chunk", "p90 ms", "vs explicit CoT"],
                     [(name, pct(modes[name]), f"{lat[name]['median_ms']:.1f}", f"{lat[name]['p90_ms']:.1f}",
                       f"{explicit / lat[name]['median_ms']:.1f}x faster" if lat[name]["median_ms"] < explicit
                       else "-") for name in modes]), "",
            f"Latency: {B.latency_calls} calls per mode after one warm-up, batch 1, torch threads: {rec['threads']}, "
            f"KV cache in every mode, on frames 0-{LATENCY_MAX_T - 1} of the expert's episodes (every phase; "
            "`eval.latency_observations`). Target: latent inference at least 10x faster than explicit CoT: "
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
            "Each variant is trained by `python eval.py --ablation NAME`, not by the pipeline (20 to 35 minutes "
            "each on the Zen 5 in bf16, an hour on the Zen 3 in fp32): the main run's steps, Stage II for the latent "
            "text variants only, and Stage III with `--box-fresh 0`, so that all have the same Stage III (the "
            "main run has fresh scenes, and its DiT may be deeper: each row gives its own); all act through "
            "the DiT, without the grasp check. The text-CoT variant, which writes its CoT at inference, keeps "
            "`L_cot` on its explicit sequences in Stage III (`stage3_flow.py --cot-loss`; without it, it forgets "
            "the CoT), and those sequences end its CoT with \" Action:\", where its decoder stops. The pipeline "
            "tabulates the results/ablation_*.json that it finds under its root, each row "
            "with the steps and the machine of its run (a variant trained again with another seed, `--ablation NAME "
            "--train-seed k`, has a row for that run below its own); success % [95% CI] (n), evaluation seeds from "
            f"{data.EVAL_SEED_START}.", "", abl[0], "",
            "## CoT supervision vs inference-time reasoning (the same runs)", "", abl[1], ""]
    draws = B.reliance_draws if all("rise_se" in v for v in rec["reliance"].values()) else 1
    out += ["## Does the policy look at the image?", "",
            f"The main Stage I model's losses on {B.reliance_samples} training samples with their own images and "
            "with the images shuffled across the batch (instruction, state and CoT text kept); L_subtask, L_bbox and "
            "L_reasoning are L_cot's parts" + (f", and {NO_COT_TEXT} is L_act_dis on the same samples with their CoT "
                                               "text left out" if NO_COT_TEXT in rec["reliance"] else "") +
            (f"; the means over {draws} batches of them, with the standard error of each rise over the batches"
             if draws > 1 else "") + ". A loss that rises with shuffled images is one that the image answers "
            "(`stage1_explicit.image_reliance`, also printed at the end of every Stage I run):", "",
            md_table(["loss", "own images", "shuffled images", "shuffled / own"] + ["rise (s.e.)"] * (draws > 1),
                     [(k, f"{v['own']:.4f}", f"{v['shuffled']:.4f}", f"{v['shuffled'] / max(v['own'], 1e-9):.2f}")
                      + ((f"{v['shuffled'] - v['own']:+.4f} ({v['rise_se']:.4f})",) if draws > 1 else ())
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
