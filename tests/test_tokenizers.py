"""The text tokenizer and the FAST action tokenizer (model.py, "Tokenizers") as a specification.

The round trips on a real dataset (every annotation, held-out expert chunks) are in test_data.py; here the
properties are checked on hand-made strings and on synthetic expert-like chunks (piecewise-constant velocities
and a binary gripper command, as the scripted expert produces).
"""
import warnings

import numpy as np
import pytest
import torch

from model import LOC_WORDS, SPECIALS, FastTokenizer, TextTokenizer, loc_value, loc_word

SENTENCES = [
    "Put the red cube in the blue bowl. @ ",
    "Subtask: carry the red cube toward the blue bowl.",
    " BBox: [<loc36><loc37><loc44><loc42>].",
    " Reasoning: globally the gripper should progress forward-left and lower, locally it is moving backward-right;"
    " the gripper is closing.",
]


def fitted_text(n_action=0):
    return TextTokenizer(n_action=n_action).fit(SENTENCES)


def expert_like_chunks(n_episodes, seed, T=100, H=8):
    """(N, H, 4) chunks from trajectories of constant-velocity segments and a +-1 gripper command."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_episodes):
        a, t = np.zeros((T + H, 4)), 0
        while t < T + H:
            n = rng.integers(4, 25)
            a[t:t + n, :3] = np.clip(rng.normal(0, 0.5, 3), -1, 1) * (rng.random() < 0.8)
            a[t:t + n, 3] = rng.choice([-1.0, 1.0])
            t += n
        out += [a[t:t + H] for t in range(T)]
    return np.stack(out)


# ---- text ------------------------------------------------------------------------------------------------------
def test_text_round_trip_is_exact_on_seen_and_unseen_text():
    tok = fitted_text()
    for s in SENTENCES + ["Unseen words, digits 0123456789 and  double  spaces\tand ~!#$%^&*()_+{}|:\"<>?"]:
        assert tok.decode(tok.encode(s)) == s


def test_digits_are_split_so_numbers_add_no_vocabulary():
    tok = fitted_text()
    assert not any(any(c.isdigit() for c in w) and len(w.strip()) > 1 for w in tok.vocab if w not in LOC_WORDS)
    assert len(tok.encode("0.5664")) == 6


def test_a_bbox_coordinate_is_one_location_word_whose_bin_holds_it():
    tok = TextTokenizer()                      # the 64 location words are in every vocabulary, fitted or not
    ids = tok.encode(" BBox: [<loc0><loc17><loc40><loc63>].")
    assert [tok.vocab[i] for i in ids[-6:-2]] == ["<loc0>", "<loc17>", "<loc40>", "<loc63>"]
    for v in np.linspace(0, 1, 257):
        assert abs(loc_value(loc_word(v)) - min(v, 1 - 1e-9)) <= 0.5 / len(LOC_WORDS) + 1e-9
    assert loc_word(-0.1) == "<loc0>" and loc_word(1.3) == "<loc63>"


def test_seen_words_are_single_tokens_with_their_leading_space():
    tok = fitted_text()
    ids = tok.encode(" carry the red cube")
    assert [tok.vocab[i] for i in ids] == [" carry", " the", " red", " cube"]


def test_specials_have_fixed_ids_and_are_encoded_inside_text():
    tok = fitted_text()
    assert tok.vocab[:len(SPECIALS)] == SPECIALS and tok.pad_id == 0
    s = "go @ <|start_of_thinking|><|thinking|><|thinking|><|end_of_thinking|><img_next><eos>"
    ids = tok.encode(s)
    assert ids[-6:] == [tok.start_think_id, tok.think_id, tok.think_id, tok.end_think_id, tok.img_next_id, tok.eos_id]
    assert tok.decode(ids) == s


def test_action_ids_follow_the_text_vocabulary():
    tok = fitted_text(n_action=300)
    assert tok.action_offset == len(tok.vocab) and tok.vocab_size == len(tok.vocab) + 300
    ids = tok.encode_actions([0, 5, 299])
    assert ids == [tok.action_offset, tok.action_offset + 5, tok.vocab_size - 1]
    assert tok.decode_actions(ids) == [0, 5, 299]


def test_text_state_is_plain_containers_and_loads_with_weights_only(tmp_path):
    tok = fitted_text(n_action=17)
    torch.save({"tok": tok.state_dict()}, tmp_path / "t.pt")
    back = TextTokenizer.from_state(torch.load(tmp_path / "t.pt", weights_only=True)["tok"])
    assert back.vocab == tok.vocab and back.vocab_size == tok.vocab_size
    assert back.encode(SENTENCES[1]) == tok.encode(SENTENCES[1])


# ---- FAST ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fast():
    return FastTokenizer(scale=10, max_vocab=256).fit(expert_like_chunks(60, seed=0))


def test_fast_normalisation_maps_training_quantiles_to_minus_one_and_one(fast):
    chunks = expert_like_chunks(60, seed=0)
    flat = chunks.reshape(-1, 4)
    lo, hi = np.percentile(flat, 1, axis=0), np.percentile(flat, 99, axis=0)
    assert np.allclose(fast.normalize(lo), -1, atol=1e-5) and np.allclose(fast.normalize(hi), 1, atol=1e-5)
    x = fast.normalize(chunks)
    assert x.min() >= -1 and x.max() <= 1
    inside = (flat >= lo) & (flat <= hi)
    assert np.allclose(fast.unnormalize(x).reshape(-1, 4)[inside], flat[inside], atol=1e-5)


def test_fast_round_trip_within_one_over_scale_on_held_out_chunks(fast):
    """Rounding moves each orthonormal DCT coefficient by at most 0.5/scale, so (Parseval) the RMS error of every
    chunk is at most 0.5/scale; a single entry can reach sqrt(H)-ish multiples of that, but almost never 1/scale."""
    held_out = fast.normalize(expert_like_chunks(20, seed=1))
    err = np.stack([fast.decode(ids, 8, 4) - chunk for ids, chunk in zip(fast.encode_batch(held_out), held_out)])
    assert np.sqrt((err ** 2).mean(axis=(1, 2))).max() <= 0.5 / fast.scale
    assert (np.abs(err) > 1 / fast.scale).mean() <= 1e-3
    assert np.abs(err).max() <= 1.5 / fast.scale


def test_fast_is_dct_of_the_chunk_frequency_major():
    """Without merges the tokens are the rounded scaled DCT coefficients: all dims' coefficient 0 first."""
    tok = FastTokenizer(scale=10, max_vocab=1).fit(expert_like_chunks(5, seed=0))
    H, D = 8, 4
    chunk = tok.normalize(expert_like_chunks(1, seed=3)[0])
    assert chunk.shape == (H, D)
    n = np.arange(H)
    C = np.array([np.cos(np.pi * (2 * n + 1) * k / (2 * H)) for k in range(H)]) * np.sqrt(2 / H)
    C[0] /= np.sqrt(2)
    expected = np.round(10 * (C @ chunk)).astype(int).reshape(-1)  # (H freq, D) row-major = frequency-major
    assert tok.encode(chunk) == list(expected + tok.qmax)


def test_fast_bpe_compresses_and_batch_encoding_matches_single(fast):
    assert 200 <= fast.vocab_size <= 256
    held_out = fast.normalize(expert_like_chunks(5, seed=2))
    batch = fast.encode_batch(held_out)
    assert batch[:10] == [fast.encode(c) for c in held_out[:10]]
    assert np.mean([len(ids) for ids in batch]) < 0.5 * 8 * 4


@pytest.mark.parametrize("ids", [[], [3], "too_long", [10 ** 6, -5, 7]])
def test_malformed_fast_sequences_decode_to_the_right_shape_with_a_warning(fast, ids):
    if ids == "too_long":
        ids = fast.encode(np.zeros((8, 4))) * 40
    with pytest.warns(UserWarning):
        out = fast.decode(ids, 8, 4)
    assert out.shape == (8, 4) and np.isfinite(out).all() and np.abs(out).max() <= 1


def test_well_formed_fast_sequence_decodes_without_warning(fast):
    ids = fast.encode(fast.normalize(expert_like_chunks(1, seed=4)[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fast.decode(ids, 8, 4)


def test_fast_state_is_plain_containers_and_loads_with_weights_only(fast, tmp_path):
    torch.save({"fast": fast.state_dict()}, tmp_path / "f.pt")
    back = FastTokenizer.from_state(torch.load(tmp_path / "f.pt", weights_only=True)["fast"])
    chunk = fast.normalize(expert_like_chunks(1, seed=5)[0])
    assert back.encode(chunk) == fast.encode(chunk) and back.vocab_size == fast.vocab_size
    assert np.allclose(back.unnormalize(chunk), fast.unnormalize(chunk))
