"""The trie scorer of the grammar's phrases equals torch's ctc_loss phrase by phrase."""

import numpy as np
import pytest
import torch

from speech import neural
from speech.ctc_trie import FLOOR_NATS, PhraseTrie

SAME_NATS = 1e-9  # log-likelihoods, nats: the trie against ctc_loss on a small grammar
NETWORK_NATS = 1e-6  # nats: the whole grammar on a network's (and peaked) outputs


def _ctc_loss_ll(lp, seqs):
    """Reference: log-likelihood of each sequence by ctc_loss (float64), -inf where unalignable."""
    lp = torch.as_tensor(lp, dtype=torch.float64)
    lengths = torch.tensor([len(s) for s in seqs])
    targets = torch.tensor([s + [0] * (int(lengths.max()) - len(s)) for s in seqs])
    n_t, k = lp.shape[0], len(seqs)
    nll = torch.nn.functional.ctc_loss(
        lp.unsqueeze(1).expand(n_t, k, lp.shape[1]), targets, torch.full((k,), n_t), lengths,
        blank=0, reduction="none", zero_infinity=False,
    )
    return (-nll).numpy()


def _log_probs(rng, frames, classes, peak=3.0):
    return torch.log_softmax(torch.tensor(rng.standard_normal((frames, classes)) * peak), dim=1).numpy()


def test_equals_ctc_loss_on_shared_prefixes_repeats_and_short_utterances():
    # repeated words need a blank between them (1 1), prefixes end inside other phrases (2 / 2 3 / 2 3 1)
    seqs = [[1], [2], [2, 3], [2, 3, 1], [1, 1], [1, 1, 1], [3, 2, 1], [4, 4, 2], [2, 3, 3]]
    trie = PhraseTrie(seqs)
    assert trie.n_nodes == 1 + 13  # the root and one node per distinct prefix
    rng = np.random.default_rng(0)
    for frames in (1, 2, 3, 4, 5, 9, 40, 150):
        lp = _log_probs(rng, frames, 6)
        ref, got = _ctc_loss_ll(lp, seqs), trie.log_likelihoods(lp)
        alignable = np.isfinite(ref)
        assert np.array_equal(np.isfinite(got), alignable), frames  # "1 1 1" needs 5 frames
        np.testing.assert_allclose(got[alignable], ref[alignable], rtol=0, atol=SAME_NATS)


def test_the_grammars_phrases_on_a_networks_output(language):
    decoder = neural.NeuralDecoder.load(neural.DEFAULT_WEIGHTS, language)
    seqs = [[decoder.index[w] for w in p.split()] for p, _ in decoder.phrases]
    trie = PhraseTrie(seqs)
    rng = np.random.default_rng(1)
    with torch.no_grad():
        lp = decoder.network(neural.features(rng.standard_normal(24000).astype(np.float32) * 0.05))[0]
    np.testing.assert_allclose(trie.log_likelihoods(lp), _ctc_loss_ll(lp, seqs), rtol=0, atol=NETWORK_NATS)
    # very peaked outputs: far-off phrases underflow to -inf rather than to a wrong finite value
    peaked = _log_probs(rng, 200, len(decoder.classes), peak=12.0)
    ref, got = _ctc_loss_ll(peaked, seqs), trie.log_likelihoods(peaked)
    finite = np.isfinite(got)
    assert finite.sum() > 0 and np.argmax(got) == np.argmax(ref)
    np.testing.assert_allclose(got[finite], ref[finite], rtol=0, atol=NETWORK_NATS)
    assert np.all(ref[~finite] < ref.max() - 600)  # only phrases > 600 nats below the best vanish


def test_fused_scores_floor_a_phrase_one_network_cannot_align(language):
    decoder = neural.NeuralDecoder.load(neural.DEFAULT_WEIGHTS, language)
    lp = torch.log_softmax(torch.zeros(2, len(decoder.classes)), dim=1)  # 2 frames: 3-word phrases impossible
    ll = decoder._member_scores(lp, torch.zeros((1, 1), dtype=torch.long), torch.zeros(1, dtype=torch.long))
    assert np.all(np.isfinite(ll)) and ll.min() == pytest.approx(ll.max() - FLOOR_NATS)


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="phrase 1 is empty"):
        PhraseTrie([[1], []])
    with pytest.raises(ValueError, match="blank label 0"):
        PhraseTrie([[1, 0]])
    with pytest.raises(ValueError, match="log_probs must be"):
        PhraseTrie([[3]]).log_likelihoods(np.zeros((5, 3)))  # class 3 missing
