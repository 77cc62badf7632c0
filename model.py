"""model.py: the LaRA-VLA network, small enough to train on two CPU cores.

Paper: "Latent Reasoning VLA: Latent Thinking and Prediction for Vision-Language-Action Models" (LaRA-VLA),
section "Model Architecture" and "Training Procedures". This one file holds, in reading order:

  1. the token types and the LaRA attention mask (paper figure "Attention mechanism used in LaRA-VLA");
  2. the vision encoder and its EMA target copy (eq. for theta_bar, `tau_v`);
  3. the transformer ("VLM") with a KV cache and Coconut-style latent thinking
     (each <|thinking|> input is the last hidden state of the position before it);
  4. the losses L_cot, L_vis, L_act_dis (Stages I and II);
  5. the DiT action expert and flow matching, L_act_con (Stage III);
  6. generation in three modes: explicit CoT, latent thinking, no CoT;
  7. checkpoints that load with torch.load(weights_only=True).

The tokenizers (text and FAST) come first; data.py builds the batches this file consumes. This file imports nothing
of the project; `python eval.py --bench-model` times its training steps and inference on this machine.
"""
import math
import os
import re
import warnings
from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# ----------------------------------------------------------------------------------------------------------------
# Tokenizers: the text tokenizer of the synthetic instruction/CoT language, and FAST for action chunks
# ----------------------------------------------------------------------------------------------------------------
# Both save to plain Python containers (lists, dicts, str, int, float), so a checkpoint holding them loads with
# torch.load(..., weights_only=True).

SPECIALS = ["<pad>", "<bos>", "<eos>", "<img_next>", "<|start_of_thinking|>", "<|thinking|>", "<|end_of_thinking|>"]
# Pre-tokenisation: words keep their leading space, digits are split one by one (so "0.5664" needs only the ten
# digits and "."), other symbols stand alone, runs of whitespace are one piece. Concatenating the pieces gives back
# the string exactly, which is what makes decode(encode(s)) == s.
PRETOKEN = re.compile(r"<loc\d+>| ?[A-Za-z]+| ?\d| ?[^\sA-Za-z\d]|\s+")
_SPECIAL_SPLIT = re.compile("(" + "|".join(re.escape(s) for s in SPECIALS) + ")")
_CHARS = [chr(c) for c in range(32, 127)] + ["\t", "\n"]  # printable ASCII: the fallback for unseen words
# BBox coordinates as location words, one per coordinate (PaliGemma, Pix2Seq): bin i of N_LOC covers pixels
# [i, i + 1) of a 64-pixel image. A from-scratch model grounds these; it does not ground 4-decimal digits (measured).
N_LOC = 64
LOC_WORDS = [f"<loc{i}>" for i in range(N_LOC)]


def loc_word(v):
    """A normalised coordinate in [0, 1] -> its location word."""
    return LOC_WORDS[min(N_LOC - 1, max(0, int(v * N_LOC)))]


def loc_value(word):
    """A location word -> the centre of its bin in [0, 1]."""
    return (int(word[4:-1]) + 0.5) / N_LOC


class TextTokenizer:
    """Word-level tokenizer with a character fallback, plus `n_action` FAST action ids after the text vocabulary.

    ids: [0, 7) specials (pad = 0), then printable ASCII characters, the N_LOC location words, then the words seen
    by `fit`, then the action tokens [action_offset, vocab_size). Special-token strings inside a text are encoded to
    their ids.
    """

    def __init__(self, words=(), n_action=0):
        self.n_action = int(n_action)
        (self.pad_id, self.bos_id, self.eos_id, self.img_next_id,
         self.start_think_id, self.think_id, self.end_think_id) = range(len(SPECIALS))
        self._set_words(words)

    def _set_words(self, words):
        base = SPECIALS + _CHARS + LOC_WORDS
        self.vocab = base + [w for w in words if w not in set(base)]
        self.ids = {s: i for i, s in enumerate(self.vocab)}

    def fit(self, texts, min_count=1):
        """Add every multi-character piece seen at least `min_count` times (most frequent first)."""
        counts = Counter()
        for text in texts:
            for piece in _SPECIAL_SPLIT.split(text):
                if piece not in SPECIALS:
                    counts.update(p for p in PRETOKEN.findall(piece) if len(p) > 1)
        self._set_words(sorted((w for w, c in counts.items() if c >= min_count), key=lambda w: (-counts[w], w)))
        return self

    @property
    def action_offset(self):
        return len(self.vocab)

    @property
    def vocab_size(self):
        return len(self.vocab) + self.n_action

    def encode(self, text):
        out = []
        for piece in _SPECIAL_SPLIT.split(text):
            if piece in SPECIALS:
                out.append(self.ids[piece])
                continue
            for p in PRETOKEN.findall(piece):
                i = self.ids.get(p)
                if i is not None:
                    out.append(i)
                    continue
                for ch in p:  # unseen word: spell it out
                    if ch not in self.ids:
                        warnings.warn(f"character {ch!r} is not printable ASCII; encoded as '?'")
                    out.append(self.ids.get(ch, self.ids["?"]))
        return out

    def decode(self, ids):
        """Every id to its string; action ids show as <act_i> (decode_actions gives their FAST ids)."""
        off = self.action_offset
        return "".join(self.vocab[i] if i < off else f"<act_{i - off}>" for i in map(int, ids))

    def encode_actions(self, fast_ids):
        return [self.action_offset + int(i) for i in fast_ids]

    def decode_actions(self, ids):
        # Ids outside the action range land outside FAST's range; FastTokenizer.decode drops them with a warning.
        return [int(i) - self.action_offset for i in ids]

    def state_dict(self):
        return {"kind": "TextTokenizer", "vocab": list(self.vocab), "n_action": self.n_action}

    @classmethod
    def from_state(cls, d):
        base = SPECIALS + _CHARS + LOC_WORDS
        if d.get("kind") != "TextTokenizer" or d["vocab"][:len(base)] != base:
            raise ValueError("not a TextTokenizer state (or one from an incompatible version): retrain the model")
        return cls(d["vocab"][len(base):], d["n_action"])


def dct_matrix(H):
    """Orthonormal DCT-II matrix C (H, H): coefficients = C @ x, and x = C.T @ coefficients."""
    k, n = np.arange(H)[:, None], np.arange(H)[None, :]
    C = np.sqrt(2.0 / H) * np.cos(np.pi * (2 * n + 1) * k / (2 * H))
    C[0] /= np.sqrt(2.0)
    return C


def _merge_pair(x, pair, new, *extra):
    """Replace every non-overlapping (left to right) occurrence of `pair` in the flat symbol array x by `new`.
    Arrays in `extra` (same length as x) lose the same positions. Returns (x, *extra)."""
    a, b = pair
    idx = np.flatnonzero((x[:-1] == a) & (x[1:] == b))
    if a == b and len(idx) > 1:  # in a run "a a a" only the 1st, 3rd, ... pair can merge
        run_start = np.flatnonzero(np.r_[True, np.diff(idx) != 1])
        pos_in_run = np.arange(len(idx)) - np.repeat(run_start, np.diff(np.r_[run_start, len(idx)]))
        idx = idx[pos_in_run % 2 == 0]
    x = x.copy()
    x[idx] = new
    return tuple(np.delete(y, idx + 1) for y in (x, *extra))


class FastTokenizer:
    """FAST (Pertsch et al. 2025): quantile normalisation, DCT along time, scale and round, BPE.

    A normalised chunk (H, D) -> DCT-II per dimension -> round(scale * coefficients) -> flattened frequency-major
    (every dimension's coefficient 0, then coefficient 1, ...) -> integers as base symbols -> BPE merges.
    Smooth chunks have mostly zero high-frequency coefficients, which BPE packs into few tokens.
    """

    def __init__(self, scale=10.0, max_vocab=256):
        self.scale, self.max_vocab = float(scale), int(max_vocab)
        self.q01 = self.q99 = None  # (D,) 1st / 99th percentiles of the training actions
        self.qmax = 0               # base symbols stand for the integers -qmax..qmax
        self.merges = []            # [(left id, right id)], merge r creates id n_base + r

    @property
    def n_base(self):
        return 2 * self.qmax + 1

    @property
    def vocab_size(self):
        return self.n_base + len(self.merges)

    # --- normalisation (statistics from the training set only): q01 -> -1, q99 -> +1, clipped ---
    def _mid_half(self):
        return (self.q99 + self.q01) / 2, np.maximum((self.q99 - self.q01) / 2, 1e-6)  # a constant dim maps to 0

    def normalize(self, a):
        mid, half = self._mid_half()
        return np.clip((np.asarray(a, np.float64) - mid) / half, -1, 1).astype(np.float32)

    def unnormalize(self, a):
        mid, half = self._mid_half()
        return (np.asarray(a, np.float64) * half + mid).astype(np.float32)

    # --- the integer DCT sequence ---
    def _symbols(self, chunks):
        """(N, H, D) normalised -> (N, H*D) base symbol ids, frequency-major."""
        coeff = np.einsum("kh,nhd->nkd", dct_matrix(chunks.shape[1]), chunks)  # (N, H freq, D)
        q = np.clip(np.round(coeff * self.scale), -self.qmax, self.qmax).astype(np.int64)
        return q.reshape(len(chunks), -1) + self.qmax

    def fit(self, chunks):
        """chunks: raw actions (N, H, D). Sets the quantiles, then learns BPE merges up to max_vocab ids."""
        chunks = np.asarray(chunks, np.float64)
        N, H, D = chunks.shape
        flat = chunks.reshape(-1, D)
        self.q01, self.q99 = np.percentile(flat, 1, axis=0), np.percentile(flat, 99, axis=0)
        self.qmax = int(np.ceil(self.scale * np.sqrt(H)))  # |DCT coefficient| <= sqrt(H) for values in [-1, 1]
        self.merges = []
        seqs, counts = np.unique(self._symbols(self.normalize(chunks)), axis=0, return_counts=True)
        # One flat array, sequences separated by -1; w = how often each unique sequence occurs.
        x = np.c_[seqs, np.full(len(seqs), -1)].reshape(-1)
        w = np.repeat(counts, H * D + 1).astype(np.float64)
        while self.vocab_size < self.max_vocab:
            left, right = x[:-1], x[1:]
            ok = (left >= 0) & (right >= 0)
            codes = left[ok] * self.max_vocab + right[ok]
            tally = np.bincount(codes, weights=w[:-1][ok], minlength=1)
            best = int(tally.argmax())
            if tally[best] < 2:
                break
            pair = (best // self.max_vocab, best % self.max_vocab)
            x, w = _merge_pair(x, pair, self.vocab_size, w)
            self.merges.append(pair)
        return self

    def encode_batch(self, chunks):
        """chunks: normalised (N, H, D) -> list of N token lists. Merges apply in the order they were learned,
        which gives the same result as always merging the lowest-ranked pair first."""
        chunks = np.asarray(chunks, np.float64)
        x = np.c_[self._symbols(chunks), np.full(len(chunks), -1)].reshape(-1)
        for r, pair in enumerate(self.merges):
            x, = _merge_pair(x, pair, self.n_base + r)
        ends = np.flatnonzero(x == -1)
        return [s[:-1].tolist() for s in np.split(x, ends + 1)[:-1]]

    def encode(self, chunk):
        """chunk: normalised (H, D) -> token ids."""
        return self.encode_batch(np.asarray(chunk)[None])[0]

    def decode(self, ids, H, D):
        """token ids -> normalised chunk (H, D). Never raises: unknown ids are dropped and a sequence of the wrong
        length is truncated or zero-padded, each with a warning (a model's sampled tokens can be malformed)."""
        expand = [[i] for i in range(self.n_base)]
        for a, b in self.merges:
            expand.append(expand[a] + expand[b])
        syms, unknown = [], 0
        for i in ids:
            i = int(i)
            if 0 <= i < len(expand):
                syms.extend(expand[i])
            else:
                unknown += 1
        if unknown:
            warnings.warn(f"FAST decode: dropped {unknown} unknown token id(s)")
        if len(syms) != H * D:
            warnings.warn(f"FAST decode: {len(syms)} coefficients for a {H}x{D} chunk; truncated / zero-padded")
            syms = (syms + [self.qmax] * (H * D))[:H * D]  # symbol qmax is the integer 0
        coeff = (np.array(syms, np.float64) - self.qmax).reshape(H, D) / self.scale
        return np.clip(dct_matrix(H).T @ coeff, -1, 1).astype(np.float32)

    def state_dict(self):
        return {"kind": "FastTokenizer", "scale": self.scale, "max_vocab": self.max_vocab, "qmax": self.qmax,
                "q01": [float(v) for v in self.q01], "q99": [float(v) for v in self.q99],
                "merges": [[int(a), int(b)] for a, b in self.merges]}

    @classmethod
    def from_state(cls, d):
        if d.get("kind") != "FastTokenizer":
            raise ValueError("not a FastTokenizer state: retrain the model")
        tok = cls(d["scale"], d["max_vocab"])
        tok.qmax, tok.merges = int(d["qmax"]), [tuple(m) for m in d["merges"]]
        tok.q01, tok.q99 = np.array(d["q01"]), np.array(d["q99"])
        return tok


# ----------------------------------------------------------------------------------------------------------------
# 1. Token types and the LaRA attention mask
# ----------------------------------------------------------------------------------------------------------------
PAD, IMG, STATE, TEXT, THINK, IMG_NEXT, ACT = range(7)
BIDIRECTIONAL = (IMG, IMG_NEXT)  # blocks whose tokens see each other both ways


def lara_attention_mask(types):
    """(B, T) token types -> (B, 1, T, T) bool, True where query i may attend to key j.

    Causal, padding masked, except that the current-image block and the IMG_NEXT block are bidirectional
    within themselves (there is one of each per sequence, so "same type" means "same block"). Action tokens
    are causal like text, so nothing before an action token sees it. Every position sees itself, so a pad
    query never has an empty row (its output is ignored anyway).
    """
    T = types.shape[1]
    idx = torch.arange(T, device=types.device)
    causal = idx[:, None] >= idx[None, :]                                       # (T, T)
    bidir = torch.zeros_like(types, dtype=torch.bool)
    for t in BIDIRECTIONAL:
        bidir |= types == t
    same_block = (types[:, :, None] == types[:, None, :]) & bidir[:, :, None]   # (B, T, T)
    allowed = (causal[None] | same_block) & (types != PAD)[:, None, :]
    allowed |= torch.eye(T, dtype=torch.bool, device=types.device)[None]
    return allowed[:, None]                                                     # (B, 1, T, T)


# ----------------------------------------------------------------------------------------------------------------
# 2. Vision encoder and its EMA target
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class ModelConfig:
    vocab_size: int = 512
    d_model: int = 128
    n_layer: int = 4
    n_head: int = 4
    n_vis: int = 16          # Nv visual tokens per image (a 4x4 grid)
    n_img_next: int = 16     # IMG_NEXT tokens, the paper's 16 predicted visual latents
    state_dim: int = 2       # the VLM's state token: ee z and gripper opening only (VLM_STATE), never x, y
    max_len: int = 320
    tau_v: float = 0.99      # EMA decay of the target encoder (paper: tau_v)
    film: bool = True        # condition the conv net on the instruction (FiLM); False: late fusion only (ablation)
    d_instr: int = 64        # width of the instruction encoder that makes the FiLM parameters


# Columns of the normalised state [x, y, z, opening] that the VLM reads. x and y are left out: the expert heads
# straight for its target, so the end effector's x, y tell where the target is, and a model that reads them never
# learns to look (measured: image reliance exactly zero with them). z and the opening give nothing away.
VLM_STATE = (2, 3)


GROUND_GRID = 8   # the grounding head's map of the image: 8 x 8 cells of 8 x 8 pixels


def cell_coverage(boxes, g):
    """(..., 4) normalised boxes [x1 y1 x2 y2] -> (..., g, g): the share of each cell (row, column) inside the box."""
    edges = torch.arange(g + 1, device=boxes.device, dtype=boxes.dtype) / g
    lo, hi = edges[:-1], edges[1:]
    cover_x = (torch.minimum(hi, boxes[..., 2:3]) - torch.maximum(lo, boxes[..., 0:1])).clamp(min=0) * g   # (..., g)
    cover_y = (torch.minimum(hi, boxes[..., 3:4]) - torch.maximum(lo, boxes[..., 1:2])).clamp(min=0) * g
    return cover_y[..., :, None] * cover_x[..., None, :]


class InstructionFiLM(nn.Module):
    """Instruction ids (B, L) -> per conv layer a FiLM scale and shift (Perez et al. 2018; RT-1 and CLIPort condition
    their image encoders the same way). A GRU reads the words in order, so "red cube ... blue bowl" differs from
    "blue cube ... red bowl". Zero-initialised: at the start the conv net is the unconditioned one."""

    def __init__(self, cfg, widths):
        super().__init__()
        self.emb = nn.Embedding(cfg.vocab_size, cfg.d_instr)
        self.gru = nn.GRU(cfg.d_instr, cfg.d_instr, batch_first=True)
        self.heads = nn.ModuleList([nn.Linear(cfg.d_instr, 2 * c) for c in widths])   # zeroed by LaRAVLA's init

    def forward(self, instr):
        lengths = (instr != 0).sum(1).clamp(min=1)                            # pad id is 0
        x = self.emb(instr)
        if bool((lengths < instr.shape[1]).any()):   # padded rows: pack, so the GRU stops at each row's last word
            x = nn.utils.rnn.pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
        e = self.gru(x)[1][0]                                                  # (B, d_instr): the last hidden state
        return [h(e)[:, :, None, None].chunk(2, dim=1) for h in self.heads]   # [(gamma, beta) each (B, c, 1, 1)]


class VisionEncoder(nn.Module):
    """uint8 image (B, H, W, 3) [+ instruction ids (B, L)] -> (B, Nv, d) visual tokens: a small conv net down to a
    grid, FiLM-conditioned on the instruction, then a projector.

    Two coordinate channels (CoordConv) and learned strided downsampling (not average pooling) keep where things
    are: with 16 tokens for a 64 x 64 image each token covers 16 x 16 pixels, and the objects are about 6 px wide.
    FiLM lets each pixel's features say "this is the named object" (a local test of colour and shape); without it the
    transformer must bind the phrase to one of 4-5 things through attention, which a from-scratch model does not
    learn in a CPU budget (measured: no grounding in 6,000 steps)."""

    def __init__(self, cfg):
        super().__init__()
        d, self.grid = cfg.d_model, int(math.isqrt(cfg.n_vis))
        assert self.grid ** 2 == cfg.n_vis, "n_vis must be a square number"
        # GroupNorm after every conv: without it the default init shrinks the activations layer by layer until the
        # image is a rounding error next to the coordinate channels, and the transformer learns to ignore it
        chans = [5, 32, 64, d] + ([d] if self.grid < 8 else [])       # 64 -> 32 -> 16 -> 8 (-> 4)
        self.convs = nn.ModuleList([nn.Conv2d(c_in, c_out, 4 if i == 0 else 3, stride=2, padding=1)
                                    for i, (c_in, c_out) in enumerate(zip(chans[:-1], chans[1:]))])
        self.norms = nn.ModuleList([nn.GroupNorm(8, c) for c in chans[1:]])
        self.film = InstructionFiLM(cfg, chans[1:]) if cfg.film else None
        # the "projector" into the transformer's width; its LayerNorm fixes the scale of the visual tokens, so the
        # EMA targets of L_vis cannot drift to ever larger norms (they did without it: L_vis grew from 0.2 to 50)
        self.proj = nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d))
        # the grounding head: from each visual token, where in its cell (on an 8x8 grid of the image) the named
        # object and the named container lie (see grounding_loss)
        self.sub = max(1, GROUND_GRID // self.grid)
        self.ground = nn.Linear(d, 2 * self.sub ** 2)

    def ground_logits(self, tokens):
        """(B, Nv, d) visual tokens -> (B, 2, G, G) logits: is this cell covered by the object / the container?"""
        B, g, s = tokens.shape[0], self.grid, self.sub
        x = self.ground(tokens).view(B, g, g, 2, s, s)                 # token (i, j) -> its s x s sub-cells
        return x.permute(0, 3, 1, 4, 2, 5).reshape(B, 2, g * s, g * s)

    def forward(self, image, instr=None, films=None):
        """films: self.film(instr), computed before (an episode's instruction does not change, so eval.Policy computes
        them once per prompt); instr is then not read."""
        B, H, W, _ = image.shape
        x = image.permute(0, 3, 1, 2).float() / 127.5 - 1.0        # (B, 3, H, W) in [-1, 1]
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, H, device=x.device), torch.linspace(-1, 1, W, device=x.device),
                                indexing="ij")
        x = torch.cat([x, xs.expand(B, 1, H, W), ys.expand(B, 1, H, W)], 1)   # (B, 5, H, W)
        if self.film is None:
            films = [None] * len(self.convs)
        elif films is None:
            if instr is None:
                raise ValueError("this vision encoder is conditioned on the instruction (FiLM): pass its token ids")
            films = self.film(instr)
        elif len(films) != len(self.convs):
            raise ValueError(f"{len(films)} FiLM (gamma, beta) pairs for {len(self.convs)} conv layers: pass "
                             f"self.film(instr) of this encoder")
        for conv, norm, gb in zip(self.convs, self.norms, films):
            x = norm(conv(x))
            if gb is not None:
                x = x * (1 + gb[0]) + gb[1]                         # FiLM: gamma, beta from the instruction
            x = F.gelu(x)                                          # (B, c, H/2^i, W/2^i)
        if x.shape[-1] != self.grid:                               # other image sizes: pool to the grid
            x = F.adaptive_avg_pool2d(x, self.grid)
        return self.proj(x.flatten(2).transpose(1, 2))             # (B, Nv, d)


@torch.no_grad()
def ema_update(target, online, tau):
    """theta_bar <- tau * theta_bar + (1 - tau) * theta (paper, Stage I). tau = 1 leaves the target unchanged."""
    for p_bar, p in zip(target.parameters(), online.parameters()):
        p_bar.mul_(tau).add_(p.detach(), alpha=1.0 - tau)


# ----------------------------------------------------------------------------------------------------------------
# 3. The transformer with a KV cache and latent thinking
# ----------------------------------------------------------------------------------------------------------------
def attend(q, k, v, attn_mask=None):
    """F.scaled_dot_product_attention, in fp32 when bf16 inputs reach it on a CPU (under the training's bf16
    autocast): there torch's bf16 attention is slower than fp32 (its backward about 6x, measured on a Zen 5 core),
    while bf16 matrix products are 4x faster than fp32 ones."""
    if q.dtype == torch.bfloat16 and q.device.type == "cpu":
        with torch.autocast("cpu", enabled=False):
            return F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=attn_mask)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)


class Block(nn.Module):
    """Pre-norm transformer block; `kv` is this layer's cache (keys, values) of the earlier positions."""

    def __init__(self, d, n_head):
        super().__init__()
        self.n_head = n_head
        self.keep_attn, self.attn = False, None   # keep_attn: store the attention weights (for eval's figure)
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.out = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, x, mask, kv=None):
        B, T, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(d, dim=2)
        q, k, v = (t.view(B, T, self.n_head, d // self.n_head).transpose(1, 2) for t in (q, k, v))  # (B, nh, T, hs)
        if kv is not None:
            k, v = torch.cat([kv[0], k], 2), torch.cat([kv[1], v], 2)           # (B, nh, T_past + T, hs)
        if self.keep_attn:   # the same attention, written out, to keep its weights (B, nh, T, T_all)
            self.attn = (q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])).masked_fill(~mask, float("-inf")).softmax(-1)
            y = self.attn @ v
        else:
            y = attend(q, k, v, attn_mask=mask)
        x = x + self.out(y.transpose(1, 2).reshape(B, T, d))
        x = x + self.mlp(self.ln2(x))
        return x, (k, v)


class LaRAVLA(nn.Module):
    """The VLM: [IMG x Nv] [STATE] + the text part of a batch (see data.py), with the LaRA mask."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.vision = VisionEncoder(cfg)
        self.vision_ema = VisionEncoder(cfg)            # target encoder for L_vis: EMA only, never gradients
        self.vision_ema.requires_grad_(False)
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.tok_emb = nn.Embedding(cfg.vocab_size, d)
        self.pos_emb = nn.Embedding(cfg.max_len, d)
        self.blocks = nn.ModuleList([Block(d, cfg.n_head) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(d)
        self.lm_head = nn.Linear(d, cfg.vocab_size, bias=False)
        self.lm_head.weight = self.tok_emb.weight       # weight tying, as in GPT-2 / nanoGPT
        self.apply(self._init)
        if cfg.film:   # unit-scale word vectors into the GRU, and FiLM heads at zero (gamma = 1, beta = 0 at the start)
            nn.init.normal_(self.vision.film.emb.weight, std=1.0)
            for h in self.vision.film.heads:
                nn.init.zeros_(h.weight)
                nn.init.zeros_(h.bias)
        self.vision_ema.load_state_dict(self.vision.state_dict())   # after the init: the target starts equal

    @staticmethod
    def _init(m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=0.02)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)

    @torch.no_grad()
    def img_next_targets(self, image_next, instr=None):
        """z_{t+1}: the EMA encoder's tokens of the future frame pooled to the n_img_next grid, (B, 16, d)."""
        z = self.vision_ema(image_next, instr)                           # (B, Nv, d)
        g, n = self.vision_ema.grid, int(math.isqrt(self.cfg.n_img_next))
        if g != n:
            z = F.adaptive_avg_pool2d(z.transpose(1, 2).unflatten(2, (g, g)), n).flatten(2).transpose(1, 2)
        return z

    def update_ema(self, tau=None):
        ema_update(self.vision_ema, self.vision, self.cfg.tau_v if tau is None else tau)

    # -- building the input -------------------------------------------------------------------------------------
    def prefix_types(self, B, device):
        types = torch.full((B, self.cfg.n_vis + 1), IMG, dtype=torch.long, device=device)
        types[:, -1] = STATE
        return types

    def prefix(self, image, state, instr=None, films=None):
        """The Nv image tokens and the state token: (B, Nv + 1, d) embeddings and their types.
        state: the normalised (B, 4) [x, y, z, opening]; only its VLM_STATE columns enter the VLM.
        films: the FiLM parameters of instr, computed before (VisionEncoder.forward)."""
        x = torch.cat([self.vision(image, instr, films), self.state_proj(state[:, list(VLM_STATE)])[:, None]], 1)
        return x, self.prefix_types(image.shape[0], x.device)

    @torch.inference_mode()
    def instruction_films(self, prompt_ids):
        """The FiLM parameters of one instruction (a list of ids), for generate(films=): an episode's instruction does
        not change, so a policy computes them once (eval.Policy.reset). None for an encoder without FiLM."""
        if self.vision.film is None:
            return None
        return self.vision.film(torch.tensor([list(prompt_ids)], device=self.tok_emb.weight.device))

    def positions(self, types):
        """Position ids that skip padding, so a left-padded row still counts 0, 1, 2, ... over its real tokens."""
        pos = (types != PAD).long().cumsum(1) - 1
        if pos.max() >= self.cfg.max_len:
            raise ValueError(f"sequence of {pos.max().item() + 1} tokens exceeds max_len={self.cfg.max_len}")
        return pos.clamp(min=0)

    def run(self, x, types_all, cache=None):
        """One pass over the new inputs x (B, Tq, d) given all types so far (B, T_past + Tq).
        Returns the final-norm hidden states (B, Tq, d) and the updated cache."""
        Tq = x.shape[1]
        mask = lara_attention_mask(types_all)[:, :, -Tq:]                   # (B, 1, Tq, T_past + Tq)
        new_cache = []
        for i, blk in enumerate(self.blocks):
            x, kv = blk(x, mask, None if cache is None else cache[i])
            new_cache.append(kv)
        return self.ln_f(x), new_cache

    def forward(self, batch, use_cache=True):
        """Hidden states (B, Nv + 1 + L, d) and types (B, Nv + 1 + L) for a batch from data.collate.

        Latent thinking (Coconut): the input at a <|thinking|> position p is the last hidden state at p - 1,
        so k thinking tokens need k + 1 passes. With use_cache each pass runs only its new positions on the
        KV cache of the earlier ones (gradients flow through the cache); without it every pass recomputes the
        whole prefix, as Coconut's reference code does. Both give the same numbers.
        """
        pre_x, pre_types = self.prefix(batch["image"], batch["state"], batch["instr"])
        self.visual = pre_x[:, :self.cfg.n_vis]   # the visual tokens, kept for the grounding loss
        types = torch.cat([pre_types, batch["types"]], 1)                  # (B, T)
        pos = self.positions(types)
        x = torch.cat([pre_x, self.tok_emb(batch["tokens"])], 1) + self.pos_emb(pos)   # (B, T, d)
        think = (types == THINK)
        cols = think[0].nonzero().flatten().tolist()
        if not torch.equal(think, think[:1].expand_as(think)):
            raise ValueError("thinking tokens must sit in the same columns in every row (data.collate aligns them)")
        if not cols:
            return self.run(x, types)[0], types
        bounds = [0] + cols + [x.shape[1]]
        if use_cache:
            outs, cache, prev = [], None, None
            self.latents = []          # the fed-back hidden states, kept for tests and the latent analysis
            for a, b in zip(bounds[:-1], bounds[1:]):
                seg = x[:, a:b]
                if prev is not None:   # segment starts at a thinking position: feed back the previous hidden state
                    self.latents.append(prev)
                    seg = torch.cat([(prev + self.pos_emb(pos[:, a]))[:, None], seg[:, 1:]], 1)
                h, cache = self.run(seg, types[:, :b], cache)
                outs.append(h)
                prev = h[:, -1]
            return torch.cat(outs, 1), types
        for c in cols:                 # recompute the prefix each time
            h, _ = self.run(x[:, :c], types[:, :c])
            x = torch.cat([x[:, :c], (h[:, -1] + self.pos_emb(pos[:, c]))[:, None], x[:, c + 1:]], 1)
        return self.run(x, types)[0], types


# ----------------------------------------------------------------------------------------------------------------
# 4. Losses of Stages I and II
# ----------------------------------------------------------------------------------------------------------------
def next_token_loss(model, h_text, tokens, mask):
    """Cross-entropy where mask is True: position p's token is predicted from the hidden state at p - 1."""
    tgt_mask = mask[:, 1:]
    if not tgt_mask.any():
        return h_text.sum() * 0.0
    logits = model.lm_head(h_text[:, :-1][tgt_mask])                 # (N, V)
    return F.cross_entropy(logits, tokens[:, 1:][tgt_mask])


def grounding_loss(model, boxes):
    """L_ground: binary cross-entropy between the grounding head's 8x8 maps (from the visual tokens of the last
    forward) and the share of each cell that the segment's object and the target container cover; boxes (B, 2, 4).
    Not in the paper: it stands in for the grounding a pretrained VLM brings. Only the named things' pixels can
    answer it, so it keeps the encoder from collapsing to the image-blind solution (measured: without it the visual
    tokens of different images end up nearly equal, and the BBox ignores the image)."""
    logits = model.vision.ground_logits(model.visual)                    # (B, 2, G, G)
    return F.binary_cross_entropy_with_logits(logits, cell_coverage(boxes, logits.shape[-1]))


COT_PARTS = ("subtask", "bbox", "reasoning")   # role ids 1, 2, 3 in a batch (data.SequenceDataset)
N_THINK = len(COT_PARTS)   # thinking latents: one per CoT part, so Stage II's curriculum has as many sub-stages


def vlm_losses(model, batch, use_cache=True):
    """L_cot, L_vis, L_act_dis for one batch (the stage scripts weight them), and, for the logs only, L_cot of each
    CoT part still explicit (L_subtask, L_bbox, L_reasoning: which part the model finds hard, and which uses the
    image; see stage1_explicit.image_reliance)."""
    h, types = model(batch, use_cache=use_cache)
    n_pre = model.cfg.n_vis + 1
    h_text = h[:, n_pre:]                                            # (B, L, d)
    out = {
        "L_cot": next_token_loss(model, h_text, batch["tokens"], batch["cot_mask"]),
        "L_act_dis": next_token_loss(model, h_text, batch["tokens"], batch["act_mask"]),
    }
    with torch.no_grad():
        for j, name in enumerate(COT_PARTS, 1):
            part = batch["cot_mask"] & (batch["role"] == j)
            if part[:, 1:].any():
                out[f"L_{name}"] = next_token_loss(model, h_text, batch["tokens"], part)
    if "boxes" in batch:
        out["L_ground"] = grounding_loss(model, batch["boxes"])
    is_next = types == IMG_NEXT
    if is_next.any():
        B = h.shape[0]
        z_hat = h[is_next].view(B, model.cfg.n_img_next, -1)          # (B, 16, d) predicted visual latents
        z = model.img_next_targets(batch["image_next"], batch["instr"])  # (B, 16, d) EMA targets z_{t+1}
        out["L_vis"] = F.l1_loss(z_hat, z)
    else:
        out["L_vis"] = h.sum() * 0.0
    return out


# ----------------------------------------------------------------------------------------------------------------
# 5. The DiT action expert and flow matching (Stage III)
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class DiTConfig:
    d_cond: int = 128            # width of the VLM hidden states it reads
    d_model: int = 128
    n_layer: int = 8             # alternating cross- and self-attention (paper: 16 layers)
    n_head: int = 4
    action_dim: int = 4
    horizon: int = 8
    state_cols: tuple = (0, 1, 2, 3)   # columns of the normalised state the DiT reads: all 4 (GR00T style, Stage
                                       # III's default), or VLM_STATE's z and opening (no x, y; a --world-head DiT
                                       # still reads the hand's x, y in its world offsets, target minus hand)
    n_future: int = 4            # learned "future tokens" as in GR00T N1.5
    flow_steps: int = 4          # Euler steps at inference, as the official code (eval.Policy: eval.FLOW_STEPS)
    tau_dist: str = "uniform"    # "uniform" (paper) or "beta" (weighted to the noisy end, as pi0 / GR00T)
    box_head: bool = False       # read the target's and the container's boxes off the VLM states (BoxReadout) and
                                 # put them beside the state (stage3_flow.py --box-head; not in the paper)
    place_box: bool = False      # its second box is where the target goes, not the container (--place-box)
    world_head: bool = False     # also read the target's centre and where it goes in the table's frame (a BoxReadout)
                                 # and give the DiT their offsets from the hand and from each other (--world-head)
    world_span: tuple = (0.4, 0.34, 0.228)   # metres per unit of the normalised state's x, y, z (data.STATE_STATS)
    memory: bool = False         # the DiT and its readouts also read how many times the hand has held something and
                                 # let it go (data.ReleaseMemory; stage3_flow.py --memory; not in the paper)


def timestep_embedding(tau, dim):
    """Sinusoidal embedding of the flow time tau in [0, 1]: (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=tau.device) / half)
    args = 1000.0 * tau[:, None] * freqs[None]
    return torch.cat([args.sin(), args.cos()], 1)


class DiTBlock(nn.Module):
    """Adaptive-layer-norm block: attention (cross to the VLM states, or self) then MLP, gated by the timestep.

    q, k, v are plain Linear layers (not nn.MultiheadAttention) so that a cross block's keys and values of the VLM
    states can be computed once per action chunk and reused by every Euler step (ActionExpert.sample)."""

    def __init__(self, d, n_head, cross):
        super().__init__()
        self.cross, self.n_head = cross, n_head
        self.ln1 = nn.LayerNorm(d, elementwise_affine=False)
        self.ln2 = nn.LayerNorm(d, elementwise_affine=False)
        self.q, self.kv, self.out = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))
        self.ada = nn.Linear(d, 6 * d)   # scale, gate, shift for the attention, then for the MLP
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def heads(self, t):
        B, T, d = t.shape
        return t.view(B, T, self.n_head, d // self.n_head).transpose(1, 2)   # (B, nh, T, hs)

    def keys_values(self, src):
        """(B, T, d) -> keys and values (B, nh, T, hs) each: of the VLM states in a cross block, of x in a self block."""
        k, v = self.kv(src).chunk(2, dim=2)
        return self.heads(k), self.heads(v)

    def forward(self, x, mod, kv=None, mask=None):
        """x (B, N, d); mod (B or 1, 1, 6d) the timestep's adaLN parameters; kv, mask (B, 1, 1, T): a cross block's
        keys and values of the VLM states and where they are not padding (None: no padding)."""
        B, N, d = x.shape
        s1, g1, b1, s2, g2, b2 = mod.chunk(6, dim=2)          # each (B or 1, 1, d); scales and gates are 1 + ada
        h = torch.addcmul(b1, self.ln1(x), s1)                 # = ln1(x) * s1 + b1 in one op (batch 1: ops cost)
        k, v = kv if self.cross else self.keys_values(h)
        y = attend(self.heads(self.q(h)), k, v, attn_mask=mask if self.cross else None)
        x = torch.addcmul(x, g1, self.out(y.transpose(1, 2).reshape(B, N, d)))
        return torch.addcmul(x, g2, self.mlp(torch.addcmul(b2, self.ln2(x), s2)))


MAX_MEMORY = 2      # the highest release count a --memory DiT tells apart (data.ReleaseMemory; two targets at most)


def needs_memory(memory, B):
    if memory is None:
        raise ValueError("this DiT reads the release memory (stage3_flow.py --memory): pass memory, (B,) counts "
                         "(data.ReleaseMemory)")
    return memory.clamp(0, MAX_MEMORY).view(B)


class BoxReadout(nn.Module):
    """VLM hidden states (B, T, d) -> (B, 8): the boxes [x1 y1 x2 y2] in [0, 1] of the current target and of the
    container, each read by a learned query that attends to every non-padding state, then an MLP. Trained against
    the true boxes (stage3_flow.py --box-head, L_box), it turns what the VLM knows of where things are into the 8
    numbers that the eighth round's oracle DiT got from the simulator."""

    def __init__(self, d, n_head=4, n_out=4, memory=False):
        super().__init__()
        self.n_head = n_head
        self.query = nn.Parameter(torch.randn(2, d) * 0.02)        # the target, the container
        self.kv = nn.Linear(d, 2 * d)
        self.mlp = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, n_out))
        # with a memory, each count of releases moves the queries (zero-initialised: a trained readout is unchanged)
        self.memory = nn.Embedding(MAX_MEMORY + 1, 2 * d) if memory else None
        if memory:
            nn.init.zeros_(self.memory.weight)

    def forward(self, cond, cond_pad, memory=None):
        """memory (B,) long: the release counts, for a readout built with memory=True."""
        B, T, d = cond.shape
        h = self.n_head
        k, v = (x.view(B, T, h, d // h).transpose(1, 2) for x in self.kv(cond).chunk(2, -1))    # (B, h, T, dh)
        q = self.query.expand(B, 2, d)
        if self.memory is not None:
            q = q + self.memory(needs_memory(memory, B)).view(B, 2, d)
        q = q.view(B, 2, h, d // h).transpose(1, 2)                                            # (B, h, 2, dh)
        mask = ~cond_pad[:, None, None] if cond_pad.any() else None
        o = attend(q, k, v, attn_mask=mask).transpose(1, 2).reshape(B, 2, d)
        return torch.sigmoid(self.mlp(o)).flatten(1)                                            # (B, 2 n_out)


WORLD_UNIT = 0.1    # metres: the world offsets the DiT reads are in tenths of a metre (an action of 1 moves 2 cm)


def world_offsets(world, ee, span):
    """world (B, 6): the target's centre and where it goes, in [0, 1] of the workspace (data.world_points); ee (B, 3):
    the hand as the normalised state, in [-1, 1] -> (B, 6): target - hand and place - target in units of WORLD_UNIT.
    These are what the expert steers by: it reaches along the first and carries along the second (the object sits in
    the fingers where it sits)."""
    span = torch.as_tensor(span, dtype=ee.dtype, device=ee.device) / WORLD_UNIT
    hand = (ee + 1) / 2                                  # the state's [-1, 1] -> the world points' [0, 1]
    return torch.cat([(world[:, :3] - hand) * span, (world[:, 3:] - world[:, :3]) * span], 1)


class ActionExpert(nn.Module):
    """v_theta(a_tau, tau | h): inputs [state, future tokens, noised chunk] -> velocity of the chunk (B, H, D).

    The work splits by what it depends on: `context` (the VLM states and the robot state: once per action chunk),
    `timestep` (tau: once per Euler step, or once for all of them) and `velocity` (the noised chunk: every step)."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.boxes = BoxReadout(cfg.d_cond, memory=cfg.memory) if cfg.box_head else None
        self.state_in = nn.Linear(len(cfg.state_cols) + 8 * cfg.box_head, d)
        self.world = BoxReadout(cfg.d_cond, n_out=3, memory=cfg.memory) if cfg.world_head else None   # x y z each
        self.memory_in = nn.Embedding(MAX_MEMORY + 1, d) if cfg.memory else None   # into the state token
        if cfg.memory:
            nn.init.zeros_(self.memory_in.weight)
        if self.world is not None:       # zero-initialised: added to a trained DiT, it changes nothing at first
            self.world_in = nn.Linear(6, d)
            nn.init.zeros_(self.world_in.weight)
            nn.init.zeros_(self.world_in.bias)
        self.future = nn.Parameter(torch.randn(cfg.n_future, d) * 0.02)
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.pos = nn.Parameter(torch.randn(1 + cfg.n_future + cfg.horizon, d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.cond_proj = nn.Linear(cfg.d_cond, d)
        self.blocks = nn.ModuleList([DiTBlock(d, cfg.n_head, cross=(i % 2 == 0)) for i in range(cfg.n_layer)])
        self.ln_out = nn.LayerNorm(d, elementwise_affine=False)
        self.out = nn.Linear(d, cfg.action_dim)
        # adaLN's (scale, gate, shift) x 2 as (1 + ada output) for scales and gates: zero-initialised ada = identity
        one = torch.tensor([1.0, 1.0, 0.0, 1.0, 1.0, 0.0]).repeat_interleave(d)
        self.register_buffer("ada_one", one, persistent=False)

    def context(self, state, cond, cond_pad, boxes=None, world=None, memory=None):
        """What no Euler step changes: the state and future tokens (B, 1 + nf, d), each cross block's keys and values
        of the projected VLM states, and the mask (B, 1, 1, T) of their non-padding positions (None if no padding).
        boxes (B, 8): what a box-head DiT reads beside the state instead of its own readout's; world (B, 6): the same
        for a world-head DiT (training, or a diagnostic: eval.py --true-boxes); memory (B,) long: the release
        counts, which a --memory DiT needs."""
        B, n_pre = state.shape[0], 1 + self.cfg.n_future
        ee = state[:, :3]
        state = state[:, list(self.cfg.state_cols)]                           # (B, S): all 4 by default
        if self.boxes is not None:       # the boxes it reads itself; L_box alone trains them (no action gradient)
            state = torch.cat([state, self.boxes(cond, cond_pad, memory).detach() if boxes is None else boxes], 1)
        s = self.state_in(state)
        if self.world is not None:       # likewise: L_world alone trains the readout
            world = self.world(cond, cond_pad, memory).detach() if world is None else world
            s = s + self.world_in(world_offsets(world, ee, self.cfg.world_span))
        if self.memory_in is not None:
            s = s + self.memory_in(needs_memory(memory, B))
        pre = torch.cat([s[:, None], self.future.expand(B, -1, -1)], 1) + self.pos[:n_pre]
        cond = self.cond_proj(cond)                                           # (B, T, d)
        kvs = [blk.keys_values(cond) if blk.cross else None for blk in self.blocks]
        # padding of the VLM sequence is masked (the official code attends to it); without padding (one observation at
        # inference) attention needs no mask at all, which is the faster kernel
        mask = ~cond_pad[:, None, None] if cond_pad.any() else None           # (B, 1, 1, T)
        return pre, kvs, mask

    def timestep(self, tau):
        """tau (B,) -> every block's adaLN scale, gate and shift (attention, then MLP): (n_layer, B, 1, 6d)."""
        c = F.silu(self.time_mlp(timestep_embedding(tau, self.cfg.d_model)))   # (B, d)
        return torch.stack([blk.ada(c)[:, None] for blk in self.blocks]) + self.ada_one

    def velocity(self, a_tau, mods, ctx):
        pre, kvs, mask = ctx
        x = torch.cat([pre, self.action_in(a_tau) + self.pos[pre.shape[1]:]], 1)   # (B, 1 + nf + H, d)
        for blk, mod, kv in zip(self.blocks, mods, kvs):
            x = blk(x, mod, kv, mask)
        return self.out(self.ln_out(x[:, -self.cfg.horizon:]))               # (B, H, D)

    def forward(self, a_tau, tau, state, cond, cond_pad, boxes=None, world=None, memory=None):
        """a_tau (B, H, D), tau (B,), state (B, S), cond (B, T, d_cond), cond_pad (B, T) True at padding."""
        return self.velocity(a_tau, self.timestep(tau), self.context(state, cond, cond_pad, boxes, world, memory))

    def step_mods(self, steps, device=None):
        """The adaLN parameters of euler_sample's `steps` taus (n_layer, steps, 1, 6d): they depend on the weights
        alone, so a policy computes them once and passes them to every sample() (eval.Policy)."""
        dt = 1.0 / steps
        taus = torch.tensor([i * dt for i in range(steps)], device=device)   # euler_sample's taus, exactly
        return self.timestep(taus)

    def sample(self, noise, state, cond, cond_pad, steps=None, boxes=None, world=None, memory=None, mods=None):
        """The same as euler_sample(lambda a, tau: self(a, tau, state, cond, cond_pad), noise, steps), with the work
        that no step changes done once per chunk: the context, and the adaLN parameters of all the steps' taus
        (or mods = step_mods(steps), computed before). boxes (B, 8): read by a box-head DiT instead of its readout's
        (a diagnostic: eval.py --true-boxes)."""
        steps = steps or self.cfg.flow_steps
        if mods is None:
            mods = self.step_mods(steps, noise.device)                           # (n_layer, steps, 1, 6d)
        elif mods.shape[:2] != (len(self.blocks), steps):
            raise ValueError(f"mods of shape {tuple(mods.shape)}: step_mods({steps}) gives ({len(self.blocks)}, "
                             f"{steps}, 1, {6 * self.cfg.d_model})")
        ctx = self.context(state, cond, cond_pad, boxes, world, memory)
        a, dt = noise, 1.0 / steps
        for i in range(steps):
            a = a + dt * self.velocity(a, mods[:, i:i + 1], ctx)
        return a


def sample_tau(n, dist, device=None):
    if dist == "uniform":
        return torch.rand(n, device=device)
    if dist == "beta":   # s ~ Beta(1.5, 1) leans to 1, so tau = 1 - s leans to 0, the noise (GR00T: (0.999 - s)/0.999)
        return (1.0 - torch.distributions.Beta(1.5, 1.0).sample((n,))).to(device)
    raise ValueError(f"unknown tau distribution {dist!r}: use 'uniform' or 'beta'")


def flow_matching_loss(dit, actions, state, cond, cond_pad, samples=1, boxes=None, world=None, memory=None):
    """L_act_con = E || v(a_tau, tau | h) - (a - eps) ||^2 with a_tau = (1 - tau) eps + tau a (paper, Stage III).
    samples > 1 draws that many (eps, tau) per sample on the same condition h. boxes, world: see
    ActionExpert.context."""
    if samples > 1:
        actions, state, cond, cond_pad = (x.repeat_interleave(samples, 0) for x in (actions, state, cond, cond_pad))
        boxes = None if boxes is None else boxes.repeat_interleave(samples, 0)
        world = None if world is None else world.repeat_interleave(samples, 0)
        memory = None if memory is None else memory.repeat_interleave(samples, 0)
    eps = torch.randn_like(actions)
    tau = sample_tau(actions.shape[0], dit.cfg.tau_dist, actions.device)
    a_tau = (1 - tau[:, None, None]) * eps + tau[:, None, None] * actions
    return F.mse_loss(dit(a_tau, tau, state, cond, cond_pad, boxes, world, memory), actions - eps)


def euler_sample(velocity, noise, steps):
    """Integrate da/dtau = velocity(a, tau) from tau = 0 (noise) to tau = 1 (actions) in `steps` Euler steps."""
    a, dt = noise, 1.0 / steps
    for i in range(steps):
        tau = torch.full((a.shape[0],), i * dt, device=a.device)
        a = a + dt * velocity(a, tau)
    return a


# ----------------------------------------------------------------------------------------------------------------
# 6. Generation: explicit CoT, latent thinking, no CoT (all with a KV cache)
# ----------------------------------------------------------------------------------------------------------------
class Generator:
    """Incremental decoding of one policy query with a KV cache: each feed() is one pass over its new positions."""

    def __init__(self, model, image, state, prompt_ids, n_instr=None, films=None):
        """The first pass: image tokens, state token and the prompt [BOS] instruction " @ " (and what follows it).
        The first n_instr prompt ids (default all) are the instruction that the FiLM encoder reads, as in training
        (data.collate's "instr"); films, if given, are its FiLM parameters, computed before (model.vision.film)."""
        self.model, self.cache, self.hidden = model, None, []
        ids = torch.tensor([list(prompt_ids)], dtype=torch.long, device=image.device)
        x, pre_types = model.prefix(image, state, ids[:, :n_instr], films)
        self.types = pre_types[:, :0]
        self._run(torch.cat([x, model.tok_emb(ids)], 1), torch.cat([pre_types, torch.full_like(ids, TEXT)], 1))

    def _run(self, x_emb, types_new):
        m = self.model
        types_all = torch.cat([self.types, types_new], 1)
        pos = m.positions(types_all)[:, -x_emb.shape[1]:]
        h, self.cache = m.run(x_emb + m.pos_emb(pos), types_all, self.cache)
        self.types = types_all
        self.hidden.append(h)

    def feed(self, ids, types, latent_first=False):
        """Append tokens (lists of ids and types). With latent_first the first one is a thinking position whose input
        is the last hidden state so far (Coconut), so the last latent shares its pass with the tokens after it."""
        dev = self.types.device
        x = self.model.tok_emb(torch.tensor([ids], dtype=torch.long, device=dev))
        if latent_first:
            x = torch.cat([self.hidden[-1][:, -1:], x[:, 1:]], 1)
        self._run(x, torch.tensor([types], dtype=torch.long, device=dev))

    def think(self, n):
        """n latent thinking steps, one pass each: the input is the previous position's last hidden state."""
        for _ in range(n):
            self._run(self.hidden[-1][:, -1:], torch.full((1, 1), THINK, dtype=torch.long, device=self.types.device))

    def logits(self):
        return self.model.lm_head(self.hidden[-1][:, -1])   # (B, V)

    def condition(self):
        """All hidden states so far (B, T, d) and the padding mask (B, T) for the DiT."""
        return torch.cat(self.hidden, 1), self.types == PAD


@torch.inference_mode()
def generate(model, tok, image, state, prompt_ids, mode, n_think=N_THINK, img_next=True, dit=None,
             max_cot=100, max_act=64, action_shape=(8, 4), generator=None, noise_scale=1.0, flow_steps=None,
             boxes=None, world=None, memory=None, cot_ids=None, films=None, mods=None):
    """One policy query for a single observation (B = 1).

    mode "explicit": decode the CoT text until the model emits <img_next> (" Action:" without img_next), then the
                     action tokens (Stage I).
    mode "latent":   <|start_of_thinking|>, n_think latent passes, <|end_of_thinking|> (Stages II and III).
    mode "nocot":    the prompt alone, no thinking (and, with img_next=False, no img_next tokens: eval.Policy passes
                     that for a model trained with CoT, as the paper's ablation; a model trained without CoT text but
                     with img_next, the "latent visual CoT" ablation, keeps its 16).
    With a `dit` the chunk comes from flow matching on all hidden states (noise from `generator`, its std
    noise_scale: 1 samples the learned distribution, 0 integrates from its centre; flow_steps Euler steps, default
    the DiT's cfg.flow_steps; `boxes` (1, 8) and `world` (1, 6), if given, replace a box-head or world-head DiT's
    readouts; `memory` (1,) the release count that a --memory DiT reads); otherwise from greedy FAST decoding.
    cot_ids (explicit mode, a diagnostic): the CoT begins with these tokens, fed in one pass instead of decoded (parts
    of the frame's true CoT, diagnostics.true_cot); decoding goes on from there for at most max_cot tokens (0: the
    CoT is exactly cot_ids).
    films, mods: what depends on the prompt alone and on the DiT's weights alone, computed before (eval.Policy does,
    once per episode and once per sampler): the vision encoder's FiLM parameters of the instruction
    (model.vision.film(prompt ids)), and the DiT's adaLN parameters of its Euler taus (ActionExpert.step_mods).
    Returns {"fast": list of FAST ids or None, "actions": (H, D) normalised chunk or None, "cot": decoded text,
    "cot_ids": the CoT's token ids as generated}.
    """
    if mode not in ("explicit", "latent", "nocot"):
        raise ValueError(f"unknown mode {mode!r}: use 'explicit', 'latent' or 'nocot'")
    if cot_ids is not None and (mode != "explicit" or not cot_ids):
        raise ValueError("cot_ids replaces the decoded CoT: give a non-empty one, in explicit mode")
    if mode == "latent" and n_think < 1:
        raise ValueError(f"n_think {n_think}: latent mode thinks at least once (mode 'nocot' thinks not at all)")
    nxt_ids = [tok.img_next_id] * model.cfg.n_img_next if img_next else []
    nxt_types = [IMG_NEXT] * len(nxt_ids)
    if dit is None or (mode == "explicit" and not img_next):
        # FAST decoding: " Action:" comes next, in the same pass; and with a DiT it ends a CoT text that has no
        # img_next after it (the text-CoT ablation's Stage III sequence: data.SequenceDataset)
        act_text = tok.encode(" Action:")
        nxt_ids, nxt_types = nxt_ids + act_text, nxt_types + [TEXT] * len(act_text)
    cot = []
    if mode == "latent":
        g = Generator(model, image, state, list(prompt_ids) + [tok.start_think_id], n_instr=len(prompt_ids),
                      films=films)
        g.think(n_think - 1)
        g.feed([tok.think_id, tok.end_think_id] + nxt_ids, [THINK, TEXT] + nxt_types, latent_first=True)
    else:
        g = Generator(model, image, state, prompt_ids, films=films)
        stop = {tok.img_next_id} | ({nxt_ids[0]} if nxt_ids else set())
        if cot_ids is not None:
            cot = list(cot_ids)
            g.feed(cot, [TEXT] * len(cot))
        for _ in range(max_cot if mode == "explicit" else 0):
            nxt = int(g.logits().argmax())
            if nxt in stop:
                break
            cot.append(nxt)
            g.feed([nxt], [TEXT])
        if nxt_ids:
            g.feed(nxt_ids, nxt_types)
    out = {"cot": tok.decode(cot), "cot_ids": cot, "fast": None, "actions": None}
    if dit is not None:
        cond, pad = g.condition()
        noise = noise_scale * torch.randn(1, *action_shape, generator=generator).to(image.device)   # a CPU generator
        out["actions"] = dit.sample(noise, state, cond, pad, steps=flow_steps, boxes=boxes, world=world,
                                    memory=memory, mods=mods)[0]
        return out
    allowed = torch.full((model.cfg.vocab_size,), float("-inf"), device=image.device)
    allowed[tok.action_offset:tok.action_offset + tok.n_action] = 0.0
    allowed[tok.eos_id] = 0.0
    fast = []
    for _ in range(max_act):
        nxt = int((g.logits()[0] + allowed).argmax())
        if nxt == tok.eos_id:
            break
        fast.append(nxt - tok.action_offset)
        g.feed([nxt], [ACT])
    out["fast"] = fast
    return out


# ----------------------------------------------------------------------------------------------------------------
# 7. Checkpoints: tensors and plain containers only, so torch.load(weights_only=True) can read them
# ----------------------------------------------------------------------------------------------------------------
STAGES = ("stage1", "stage2", "stage3")


def save_checkpoint(path, stage, **parts):
    """parts: model / dit state dicts, configs as dicts, tokenizer states, step, metrics (plain containers)."""
    assert stage in STAGES, stage
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp"
    torch.save({"stage": stage, "format": 1, **parts}, tmp)
    os.replace(tmp, path)   # never leave a half-written checkpoint behind


def load_checkpoint(path, expect_stage=None, hint="", partial=False):
    """Load a checkpoint and refuse a missing, corrupt or wrong-stage file with a message that says what to do;
    also a Stage II one saved before its last sub-stage (a curriculum cut short), unless `partial` (its resume)."""
    scripts = dict(zip(STAGES, ("stage1_explicit.py", "stage2_curriculum.py", "stage3_flow.py")))
    hint = hint or (f"run python {scripts[expect_stage]}" if expect_stage else "")
    if not os.path.exists(path):
        todo = hint or f"train it with the stage script that writes it ({', '.join(scripts.values())})"
        raise FileNotFoundError(f"checkpoint {path} not found: {todo} first")
    hint = hint or "retrain the stage that wrote it"
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle/zip errors differ by version; the message is what matters
        raise ValueError(f"checkpoint {path} is corrupt or not a LaRA checkpoint ({type(e).__name__}): "
                         f"{hint}") from None
    if not isinstance(ck, dict) or ck.get("stage") not in STAGES:
        raise ValueError(f"checkpoint {path} is not a LaRA checkpoint: {hint}")
    if expect_stage is not None and ck["stage"] != expect_stage:
        raise ValueError(f"checkpoint {path} is from {ck['stage']}, expected {expect_stage}: {hint}")
    if ck["stage"] == "stage2" and ck.get("substage", N_THINK) < N_THINK and not partial:
        raise ValueError(f"checkpoint {path} stopped after sub-stage {ck['substage']} of {N_THINK} of the curriculum: "
                         f"finish it with python stage2_curriculum.py --resume --out {os.path.dirname(path) or '.'}")
    return ck


def build_model(ck_or_cfg):
    """A LaRAVLA from a ModelConfig, or from a checkpoint dict (weights, EMA weights and config)."""
    if isinstance(ck_or_cfg, ModelConfig):
        return LaRAVLA(ck_or_cfg)
    model = LaRAVLA(ModelConfig(**ck_or_cfg["model_config"]))
    model.load_state_dict(ck_or_cfg["model"])
    return model


def load_tokenizers(ck):
    """The text and FAST tokenizers saved in a checkpoint (FAST holds the action normalisation statistics)."""
    return TextTokenizer.from_state(ck["tokenizers"]["text"]), FastTokenizer.from_state(ck["tokenizers"]["fast"])


def count_params(module):
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
