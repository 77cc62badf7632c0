"""The network of model.py as a specification: the LaRA mask, latent thinking, the EMA target, flow matching."""
import pytest
import torch
import torch.nn.functional as F

from model import (ACT, IMG, IMG_NEXT, PAD, STATE, TEXT, THINK, WORLD_UNIT, ActionExpert, DiTConfig, LaRAVLA,
                   ModelConfig, attend, euler_sample, flow_matching_loss, lara_attention_mask, sample_tau, vlm_losses,
                   world_offsets)

N_NEXT = 4


def tiny_model(seed=0):
    torch.manual_seed(seed)
    return LaRAVLA(ModelConfig(vocab_size=40, d_model=32, n_layer=2, n_head=2, n_vis=4, n_img_next=N_NEXT,
                               max_len=64)).eval()


def synthetic_batch(B=2, n_think=3, seed=0):
    """[BOS] t t t <sot> <think> x n <eot> t [IMG_NEXT x 4] t [ACT x 4] [EOS], right-padded by 2 in row 1."""
    g = torch.Generator().manual_seed(seed)
    types = ([TEXT] * 5 + [THINK] * n_think + [TEXT] * 2 + [IMG_NEXT] * N_NEXT + [TEXT] + [ACT] * 5)
    L = len(types) + 2
    tokens = torch.randint(7, 40, (B, L), generator=g)
    ty = torch.tensor(types + [PAD, PAD]).repeat(B, 1)
    ty[0, -2:] = ACT                    # row 0 has two more action tokens instead of padding
    tokens[ty == PAD] = 0
    tokens[ty == IMG_NEXT] = 3
    return {
        "tokens": tokens, "types": ty,
        "cot_mask": ty == TEXT, "act_mask": ty == ACT,
        "image": torch.randint(0, 256, (B, 32, 32, 3), generator=g).to(torch.uint8),
        "image_next": torch.randint(0, 256, (B, 32, 32, 3), generator=g).to(torch.uint8),
        "state": torch.rand(B, 4, generator=g),
        "instr": tokens[:, :5], "role": torch.zeros_like(tokens),
    }


def test_lara_mask_exact_pattern():
    types = torch.tensor([[IMG, IMG, STATE, TEXT, IMG_NEXT, IMG_NEXT, ACT, PAD]])
    expected = torch.tensor([
        # I  I  S  T  N  N  A  P     (key)
        [1, 1, 0, 0, 0, 0, 0, 0],  # IMG sees the whole image block, nothing after it
        [1, 1, 0, 0, 0, 0, 0, 0],
        [1, 1, 1, 0, 0, 0, 0, 0],  # STATE: causal
        [1, 1, 1, 1, 0, 0, 0, 0],  # TEXT: causal
        [1, 1, 1, 1, 1, 1, 0, 0],  # IMG_NEXT: causal to the past, bidirectional in its block
        [1, 1, 1, 1, 1, 1, 0, 0],
        [1, 1, 1, 1, 1, 1, 1, 0],  # ACT: sees everything before it, never padding
        [1, 1, 1, 1, 1, 1, 1, 1],  # a PAD query's output is ignored; as a key PAD is seen by nobody else
    ], dtype=torch.bool)
    assert torch.equal(lara_attention_mask(types)[0, 0], expected)


def test_no_information_leaks_backwards_except_inside_bidirectional_blocks():
    model, batch = tiny_model(), synthetic_batch(B=1, n_think=0)
    with torch.no_grad():
        h0, types = model(batch)
    n_pre = model.cfg.n_vis + 1
    L = batch["tokens"].shape[1]
    for j in range(1, L):
        b = {k: v.clone() for k, v in batch.items()}
        b["tokens"][0, j] = (b["tokens"][0, j] + 1) % 40
        with torch.no_grad():
            h1, _ = model(b)
        col = n_pre + j
        changed = (h1[0] - h0[0]).abs().amax(-1) > 1e-6                 # (T,)
        allowed = torch.zeros_like(changed)
        allowed[col:] = True
        if types[0, col] == IMG_NEXT:
            allowed |= types[0] == IMG_NEXT                                # the block sees itself both ways
        assert not (changed & ~allowed).any(), f"changing text position {j} leaked to earlier positions"
        assert changed[col] or types[0, col] == PAD, "a token change must change its own output"


def test_image_block_is_bidirectional_and_actions_are_invisible_to_earlier_tokens():
    model, batch = tiny_model(), synthetic_batch(B=1, n_think=0)
    with torch.no_grad():
        h0, types = model(batch)
        b = {k: v.clone() for k, v in batch.items()}
        b["tokens"][b["types"] == ACT] = 7                                 # replace every action token
        h1, _ = model(b)
        img = {k: v.clone() for k, v in batch.items()}
        img["image"][0, 24:, 24:] = 255 - img["image"][0, 24:, 24:]        # change the last image cell only
        h2, _ = model(img)
    first_act = int((types[0] == ACT).nonzero()[0])
    assert torch.allclose(h0[0, :first_act], h1[0, :first_act], atol=1e-6)
    assert not torch.allclose(h0[0, first_act:], h1[0, first_act:], atol=1e-4)
    # the first image token sees the last image cell (bidirectional block)
    assert (h2[0, 0] - h0[0, 0]).abs().max() > 1e-5


def test_thinking_input_is_previous_last_hidden_state():
    model, batch = tiny_model(), synthetic_batch(B=2, n_think=3)
    inputs, outputs = [], []
    h_in = model.blocks[0].register_forward_pre_hook(lambda m, args: inputs.append(args[0]))
    h_out = model.ln_f.register_forward_hook(lambda m, args, out: outputs.append(out))
    with torch.no_grad():
        _, types = model(batch)
    h_in.remove(), h_out.remove()
    cols = (types[0] == THINK).nonzero().flatten().tolist()
    assert len(inputs) == len(cols) + 1, "k thinking tokens take k + 1 passes"
    pos = model.positions(types)
    for j, c in enumerate(cols):
        fed = inputs[j + 1][:, 0] - model.pos_emb(pos[:, c])               # input embedding at thinking col c
        assert torch.allclose(fed, outputs[j][:, -1], atol=1e-6), f"thinking token {j} is not the previous hidden state"


def test_cached_and_recomputed_latent_passes_agree():
    model, batch = tiny_model(), synthetic_batch(B=2, n_think=3)
    with torch.no_grad():
        h_cache, _ = model(batch, use_cache=True)
        h_full, _ = model(batch, use_cache=False)
    assert torch.allclose(h_cache, h_full, atol=1e-5)


def test_gradients_flow_through_every_latent_pass():
    model, batch = tiny_model(), synthetic_batch(B=2, n_think=3)
    model.train()
    h, types = model(batch)
    for z in model.latents:
        z.retain_grad()
    h[:, types[0] == ACT].pow(2).sum().backward()                      # a loss on the last pass only
    assert len(model.latents) == 3
    for i, z in enumerate(model.latents):
        assert z.grad is not None and z.grad.abs().sum() > 0, f"no gradient through latent pass {i}"
    assert all(p.grad is not None for p in model.blocks.parameters())


def test_losses_are_finite_and_ema_target_gets_no_gradient():
    model = tiny_model().train()
    out = vlm_losses(model, synthetic_batch())
    assert set(out) == {"L_cot", "L_vis", "L_act_dis"} and all(torch.isfinite(v) for v in out.values())
    sum(out.values()).backward()
    assert all(p.grad is None for p in model.vision_ema.parameters())
    assert all(not p.requires_grad for p in model.vision_ema.parameters())
    assert model.vision.convs[0].weight.grad is not None


def test_ema_update_matches_formula_and_tau_one_is_identity():
    model = tiny_model()
    with torch.no_grad():
        for p in model.vision.parameters():
            p.add_(torch.randn_like(p))
    before = [p.clone() for p in model.vision_ema.parameters()]
    online = [p.clone() for p in model.vision.parameters()]
    model.update_ema(tau=1.0)
    assert all(torch.equal(a, b) for a, b in zip(before, model.vision_ema.parameters()))
    model.update_ema(tau=0.9)
    for b, o, p in zip(before, online, model.vision_ema.parameters()):
        assert torch.allclose(p, 0.9 * b + 0.1 * o, atol=1e-7)


def test_attention_runs_in_fp32_under_the_training_bf16_autocast():
    """model.attend: bf16 queries, keys and values on a CPU are attended in fp32 (torch's bf16 attention there is
    the slow part of a bf16 step), so the result is fp32 and as close to fp32 attention as bf16 inputs allow."""
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 4, 10, 16) for _ in range(3))
    mask = torch.ones(10, 10, dtype=torch.bool).tril()
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = attend(q.bfloat16(), k.bfloat16(), v.bfloat16(), attn_mask=mask)
        plain = F.scaled_dot_product_attention(q.bfloat16(), k.bfloat16(), v.bfloat16(), attn_mask=mask)
    assert plain.dtype == torch.bfloat16 and out.dtype == torch.float32
    assert (out - ref).abs().max() < 0.03
    assert torch.equal(attend(q, k, v, attn_mask=mask), ref)          # fp32 in, the plain attention


def test_euler_sampler_with_exact_velocity_reaches_target():
    target = torch.tensor([[[0.5, -0.25], [1.0, 0.0]]])                   # (1, H=2, D=2)
    noise = torch.randn(1, 2, 2)
    exact = lambda a, tau: (target - a) / (1 - tau[:, None, None])      # velocity of the linear path to `target`
    for steps in (1, 4, 10):
        assert torch.allclose(euler_sample(exact, noise, steps), target, atol=1e-5)


def test_dit_learns_a_toy_conditional_distribution():
    """Two conditions, each with its own action chunk: the DiT's loss falls and samples land near the right mode."""
    torch.manual_seed(0)
    cfg = DiTConfig(d_cond=8, d_model=32, n_layer=2, n_head=2, action_dim=2, horizon=4, state_cols=(0, 1), n_future=1)
    dit = ActionExpert(cfg)
    modes = torch.tensor([[0.8, -0.6], [-0.7, 0.5]])
    opt = torch.optim.AdamW(dit.parameters(), lr=3e-3)

    def batch(n):
        c = torch.randint(0, 2, (n,))
        cond = F.one_hot(c, 8).float()[:, None].repeat(1, 3, 1)              # (n, 3, 8)
        pad = torch.zeros(n, 3, dtype=torch.bool)
        pad[:, 2] = True
        cond[:, 2] = 5.0                                                     # padding holds garbage: must be masked
        return c, cond, pad, modes[c][:, None].repeat(1, 4, 1)
    losses = []
    for _ in range(300):
        c, cond, pad, a = batch(64)
        loss = flow_matching_loss(dit, a, torch.zeros(64, 2), cond, pad)
        opt.zero_grad(), loss.backward(), opt.step()
        losses.append(loss.item())
    assert sum(losses[-30:]) / 30 < 0.5 * sum(losses[:30]) / 30
    c, cond, pad, a = batch(200)
    with torch.no_grad():
        samples = euler_sample(lambda x, t: dit(x, t, torch.zeros(200, 2), cond, pad), torch.randn(200, 4, 2), 4)
    err_right = (samples - a).norm(dim=-1).mean()
    err_wrong = (samples - modes[1 - c][:, None]).norm(dim=-1).mean()
    assert err_right < 0.3 and err_right < 0.25 * err_wrong


def test_beta_flow_times_lean_to_the_noisy_end_as_gr00t_draws_them():
    """--tau-dist beta: 1 - s with s ~ Beta(1.5, 1) (GR00T's, but for its 0.999), a density 1.5 (1 - tau)^0.5 that is
    highest at tau = 0, the pure noise a_tau = (1 - tau) eps + tau a starts from (the one step the policy takes is
    there). Beta(1.5, 1) itself would lean to the clean end, the mirror image."""
    torch.manual_seed(0)
    tau = sample_tau(100000, "beta")
    assert 0.0 <= tau.min() and tau.max() <= 1.0
    assert tau.mean().item() == pytest.approx(0.4, abs=0.01)                 # 1 - 0.6, the mean of Beta(1.5, 1)
    assert (tau < 0.1).float().mean().item() == pytest.approx(1 - 0.9 ** 1.5, abs=0.01)   # 14.6%; uniform: 10%
    assert sample_tau(100000, "uniform").mean().item() == pytest.approx(0.5, abs=0.01)
    with pytest.raises(ValueError, match="unknown tau distribution"):
        sample_tau(4, "gamma")


def test_flow_samples_pair_each_condition_with_its_own_actions():
    """flow_matching_loss(samples=k) trains on k (eps, tau) draws per sample: B * k rows, in which row j holds
    sample j // k's actions, state, condition, padding, boxes, world values and release count (a mix-up would teach
    the wrong chunk)."""
    seen = {}

    class Recorder(torch.nn.Module):
        cfg = DiTConfig(d_cond=4, horizon=2, action_dim=2)

        def forward(self, a_tau, tau, state, cond, pad, boxes, world, memory):
            seen.update(a_tau=a_tau, tau=tau, state=state, cond=cond, pad=pad, boxes=boxes, world=world, memory=memory)
            return torch.zeros_like(a_tau)
    B, k = 3, 4
    actions = torch.arange(B, dtype=torch.float)[:, None, None].expand(B, 2, 2)
    state, cond = actions[:, 0].clone(), actions[:, :1, :1].expand(B, 5, 4).clone()
    pad = torch.tensor([[False] * 5, [False] * 4 + [True], [False] * 3 + [True] * 2])
    flow_matching_loss(Recorder(), actions, state, cond, pad, samples=k, boxes=state * 10, world=state * 100,
                       memory=torch.arange(B))
    owner = torch.arange(B).repeat_interleave(k).float()
    assert torch.equal(seen["boxes"][:, 0], owner * 10) and torch.equal(seen["world"][:, 0], owner * 100)
    assert torch.equal(seen["memory"], owner.long())
    assert seen["a_tau"].shape == (B * k, 2, 2) and seen["tau"].unique().numel() == B * k   # fresh draws
    assert torch.equal(seen["state"][:, 0], owner) and torch.equal(seen["cond"][:, 0, 0], owner)
    assert torch.equal(seen["pad"].sum(1), torch.tensor([0, 1, 2]).repeat_interleave(k))


def test_dit_sampler_with_per_chunk_caches_matches_plain_euler_steps():
    """ActionExpert.sample computes the cross-attention keys/values of the VLM states and the adaLN parameters of
    the Euler taus once per chunk: it must give what calling the full DiT at every step gives, and padding (here
    holding garbage, and different per row) must not matter."""
    torch.manual_seed(0)
    dit = ActionExpert(DiTConfig(d_cond=8, d_model=32, n_layer=4, n_head=2, action_dim=2, horizon=4, state_cols=(0, 1),
                                 n_future=2)).eval()
    with torch.no_grad():
        for blk in dit.blocks:                        # adaLN starts at zero: make the timestep matter
            blk.ada.weight.normal_(0, 0.1)
        cond, state, noise = torch.randn(3, 6, 8), torch.randn(3, 2), torch.randn(3, 4, 2)
        pad = torch.zeros(3, 6, dtype=torch.bool)
        pad[1, 4:], pad[2, 1:] = True, True
        for steps in (1, 3, 4):
            plain = euler_sample(lambda a, t: dit(a, t, state, cond, pad), noise, steps)
            assert torch.allclose(dit.sample(noise, state, cond, pad, steps), plain, atol=1e-6)
        garbage = cond.masked_fill(pad[:, :, None], 100.0)
        assert torch.allclose(dit.sample(noise, state, garbage, pad), dit.sample(noise, state, cond, pad), atol=1e-6)
        one = dit.sample(noise[1:2], state[1:2], cond[1:2, :4], pad[1:2, :4])   # row 1 without its padding
        assert torch.allclose(one, dit.sample(noise, state, cond, pad)[1:2], atol=1e-6)
        zero = torch.zeros_like(noise)      # eval's default: one step from zero noise is the velocity at tau = 0,
        assert torch.allclose(dit.sample(zero, state, cond, pad, 1),      # the DiT's estimate of E[a - eps] = E[a]
                              dit(zero, torch.zeros(3), state, cond, pad), atol=1e-6)
        for steps in (1, 3):                # the adaLN parameters computed once (eval.Policy) give the same chunk
            mods = dit.step_mods(steps)
            assert torch.equal(dit.sample(noise, state, cond, pad, steps, mods=mods),
                               dit.sample(noise, state, cond, pad, steps))
        assert not torch.allclose(dit.sample(noise, state, cond, pad, 3, mods=dit.step_mods(3) * 0.5),
                                  dit.sample(noise, state, cond, pad, 3), atol=1e-3)   # and they are what it reads
        with pytest.raises(ValueError, match="step_mods"):
            dit.sample(noise, state, cond, pad, 3, mods=dit.step_mods(1))


def test_kv_cached_generation_matches_the_training_forward():
    """Inference (one token or block per pass, KV cache, latents fed back) sees exactly what training computes."""
    from model import Generator
    model = tiny_model()
    prompt, sot, think, eot, nxt = [1, 9, 10, 11], 4, 5, 6, 3
    rest = [think, eot] + [nxt] * N_NEXT
    types = [TEXT] * 5 + [THINK] * 3 + [TEXT] + [IMG_NEXT] * N_NEXT
    batch = {"tokens": torch.tensor([prompt + [sot, think, think] + rest]), "types": torch.tensor([types]),
             "image": torch.randint(0, 256, (1, 32, 32, 3), dtype=torch.uint8), "state": torch.rand(1, 4),
             "instr": torch.tensor([prompt])}
    with torch.no_grad():
        h_train, _ = model(batch)
        g = Generator(model, batch["image"], batch["state"], prompt + [sot], n_instr=len(prompt))
        g.think(2)
        g.feed(rest, [THINK, TEXT] + [IMG_NEXT] * N_NEXT, latent_first=True)
        h_gen, pad = g.condition()
    assert h_gen.shape == h_train.shape and not pad.any()
    assert torch.allclose(h_gen, h_train, atol=1e-5)


def test_vlm_reads_no_end_effector_xy():
    """The shortcut of issue 9: the expert heads straight for its target, so x, y in the VLM would tell the answer.
    Changing the state's x, y must change no hidden state; changing z or the gripper opening must."""
    model, batch = tiny_model(), synthetic_batch(B=2, n_think=3)
    with torch.no_grad():
        h0, _ = model(batch)
        moved = {**batch, "state": batch["state"].clone()}
        moved["state"][:, :2] = torch.tensor([[-1.0, 1.0], [1.0, -1.0]])
        h1, _ = model(moved)
        lifted = {**batch, "state": batch["state"].clone()}
        lifted["state"][:, 2:] = -batch["state"][:, 2:]
        h2, _ = model(lifted)
    assert torch.equal(h0, h1), "the VLM's output depends on the end effector's x, y"
    assert not torch.allclose(h0, h2), "the VLM ignores z and the gripper opening"


def test_film_makes_the_visual_tokens_depend_on_the_instruction_in_order():
    """FiLM starts as the identity (zero heads), and once trained the same image gives different visual tokens for
    'red ... blue' and 'blue ... red' (the GRU reads word order)."""
    model = tiny_model()
    image = torch.randint(0, 256, (1, 32, 32, 3), dtype=torch.uint8)
    a, b = torch.tensor([[1, 9, 10, 11, 12]]), torch.tensor([[1, 11, 10, 9, 12]])    # the same words, swapped
    with torch.no_grad():
        assert torch.equal(model.vision(image, a), model.vision(image, b))        # identity at init
        for h in model.vision.film.heads:
            h.weight.normal_(0, 0.5)
        assert not torch.allclose(model.vision(image, a), model.vision(image, b), atol=1e-4)
        padded = torch.cat([a, torch.zeros(1, 3, dtype=torch.long)], 1)           # right padding is ignored
        assert torch.allclose(model.vision(image, a), model.vision(image, padded), atol=1e-6)
        # the FiLM parameters computed once per episode (eval.Policy) stand in for the instruction
        assert torch.equal(model.vision(image, films=model.vision.film(a)), model.vision(image, a))
        assert torch.equal(model.vision(image, b, films=model.vision.film(a)), model.vision(image, a))
        with pytest.raises(ValueError, match="FiLM"):     # zip() would drop the conv layers past the last pair
            model.vision(image, films=model.vision.film(a)[:-1])


def test_cell_coverage_is_the_share_of_each_cell_inside_the_box():
    from model import cell_coverage
    c = cell_coverage(torch.tensor([[0.1, 0.3, 0.2, 0.35], [0.0, 0.0, 1.0, 1.0]]), 8)
    assert c.shape == (2, 8, 8) and torch.allclose(c[1], torch.ones(8, 8))
    assert torch.isclose(c[0].sum() / 64, torch.tensor(0.1 * 0.05))             # areas add up
    assert torch.isclose(c[0, 2, 0], torch.tensor(0.2 * 0.4)) and torch.isclose(c[0, 2, 1], torch.tensor(0.6 * 0.4))
    assert c[0, 3].sum() == 0 and c[0, :, 2:].sum() == 0                         # row 3, columns 2+: outside


def test_grounding_head_maps_each_visual_token_to_its_own_cells():
    """Token (i, j) of a 4x4 grid speaks for the 2x2 cells (2i.., 2j..) of the 8x8 map, nowhere else."""
    model = tiny_model()                                     # n_vis = 4: a 2x2 grid, each token 4x4 cells
    tokens = torch.zeros(1, 4, model.cfg.d_model)
    tokens[0, 1] = torch.randn(model.cfg.d_model)            # token (0, 1): top right
    with torch.no_grad():
        model.vision.ground.bias.zero_()
        m = model.vision.ground_logits(tokens)[0]            # (2, 8, 8)
    assert m.shape == (2, 8, 8) and m[:, :4, 4:].abs().sum() > 0
    assert m[:, 4:].abs().sum() == 0 and m[:, :, :4].abs().sum() == 0


def test_dit_reads_only_its_state_columns():
    torch.manual_seed(0)
    dit = ActionExpert(DiTConfig(d_cond=8, d_model=16, n_layer=2, n_head=2, horizon=4, n_future=1,
                                 state_cols=(2, 3))).eval()
    a, tau, cond, pad = torch.randn(2, 4, 4), torch.rand(2), torch.randn(2, 3, 8), torch.zeros(2, 3, dtype=torch.bool)
    state = torch.rand(2, 4)
    moved, lifted = state.clone(), state.clone()
    moved[:, :2] += 0.5                                   # x, y: not read by a DiT of z and opening only
    lifted[:, 2] += 0.5
    with torch.no_grad():
        v = dit(a, tau, state, cond, pad)
        assert torch.equal(v, dit(a, tau, moved, cond, pad))
        assert not torch.allclose(v, dit(a, tau, lifted, cond, pad))


def test_world_offsets_are_hand_to_target_and_target_to_place_in_tenths_of_a_metre():
    """model.world_offsets: what a --world-head DiT reads, from the labels it is trained on (data.world_points, in
    [0, 1]) and the hand as the state gives it (data.normalize_state, in [-1, 1]): target - hand, then place -
    target, each axis in metres over WORLD_UNIT. A hand right at its target reads zero."""
    import numpy as np
    import data
    hand = np.array([0.05, -0.02, 0.12])
    target, place = hand + [0.04, 0.0, -0.057], hand + [0.04, 0.085, -0.057]     # metres
    world = torch.from_numpy(data.world_points(target, place).reshape(1, 6))
    ee = torch.from_numpy(data.normalize_state(np.r_[hand, 0.0])[None, :3])
    span = tuple(np.subtract(data.STATE_STATS["high"][:3], data.STATE_STATS["low"][:3]))
    out = world_offsets(world, ee, span)[0]
    expect = torch.tensor([0.04, 0.0, -0.057, 0.0, 0.085, 0.0]) / WORLD_UNIT
    assert torch.allclose(out, expect, atol=1e-5), out
    at = torch.from_numpy(data.world_points(hand, place).reshape(1, 6))
    assert torch.allclose(world_offsets(at, ee, span)[0, :3], torch.zeros(3), atol=1e-6)
    assert np.allclose(span, DiTConfig().world_span)                 # the DiT's default span is the workspace's


def test_a_world_readout_added_to_a_trained_dit_changes_nothing_until_it_trains():
    """ActionExpert with world_head: its world_in starts at zero, so a trained DiT that gains the readout
    (stage3_flow.py --init-stage stage3 --world-head) gives the same velocity as before; once world_in has weights,
    the velocity depends on the world values it is handed, and on nothing else new."""
    torch.manual_seed(0)
    cfg = DiTConfig(d_cond=8, d_model=16, n_layer=2, n_head=2, horizon=4, n_future=1, box_head=True)
    old = ActionExpert(cfg).eval()
    new = ActionExpert(DiTConfig(**{**cfg.__dict__, "world_head": True})).eval()
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    assert missing and all(k.startswith("world") for k in missing) and not unexpected
    a, tau, cond, pad = torch.randn(2, 4, 4), torch.rand(2), torch.randn(2, 3, 8), torch.zeros(2, 3, dtype=torch.bool)
    state, world = torch.rand(2, 4), torch.rand(2, 6)
    with torch.no_grad():
        v = old(a, tau, state, cond, pad)
        assert torch.allclose(v, new(a, tau, state, cond, pad, world=world), atol=1e-6)
        new.world_in.weight.normal_()
        assert not torch.allclose(v, new(a, tau, state, cond, pad, world=world), atol=1e-3)
        assert not torch.allclose(new(a, tau, state, cond, pad, world=world), new(a, tau, state, cond, pad))


def test_the_release_memory_added_to_a_trained_dit_changes_nothing_until_it_trains():
    """DiTConfig(memory=True): the release count enters the state token and moves each readout's queries through
    zero-initialised embeddings, so a trained DiT that gains it (stage3_flow.py --init-stage stage3 --memory) acts
    and reads as before; once they have weights, the velocity and the boxes depend on the count. Without a count the
    DiT refuses to guess one."""
    torch.manual_seed(0)
    cfg = DiTConfig(d_cond=8, d_model=16, n_layer=2, n_head=2, horizon=4, n_future=1, box_head=True, world_head=True)
    old = ActionExpert(cfg).eval()
    new = ActionExpert(DiTConfig(**{**cfg.__dict__, "memory": True})).eval()
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    assert sorted(missing) == ["boxes.memory.weight", "memory_in.weight", "world.memory.weight"] and not unexpected
    a, tau, cond, pad = torch.randn(2, 4, 4), torch.rand(2), torch.randn(2, 3, 8), torch.zeros(2, 3, dtype=torch.bool)
    state, none, one = torch.rand(2, 4), torch.zeros(2, dtype=torch.long), torch.ones(2, dtype=torch.long)
    with torch.no_grad():
        v = old(a, tau, state, cond, pad)
        assert torch.allclose(v, new(a, tau, state, cond, pad, memory=one), atol=1e-6)
        with pytest.raises(ValueError, match="release memory"):
            new(a, tau, state, cond, pad)
        new.memory_in.weight.normal_()
        assert not torch.allclose(new(a, tau, state, cond, pad, memory=none), new(a, tau, state, cond, pad, memory=one))
        assert torch.equal(new.boxes(cond, pad, none), new.boxes(cond, pad, one))
        new.boxes.memory.weight.normal_()
        assert not torch.allclose(new.boxes(cond, pad, none), new.boxes(cond, pad, one))


def test_latent_generation_thinks_at_least_once():
    """n_think 0 in latent mode used to feed one thinking latent anyway; it is refused (nocot thinks not at all)."""
    from model import generate
    with pytest.raises(ValueError, match="n_think 0"):
        generate(tiny_model(), None, None, None, [1], "latent", n_think=0)
