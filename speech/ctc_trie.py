"""CTC log-likelihoods of every phrase of a grammar at once, sharing the work of common prefixes.

Why not ``torch.nn.functional.ctc_loss`` over all phrases (the baseline of rtctl/bench/decode.py): the
language has 1535 phrases of at most 3 words and ctc_loss runs the forward pass of each one from
scratch in the log domain: 9-10 ms per network on one core for a 2 s utterance, the larger part of the
decode time of a three-network ensemble (measured, speech/NOTES.md, "phrase scoring by a CTC trie").
Here the phrases form a trie ("alpha bravo three" extends "alpha bravo", which extends "alpha") and
each trie node adds only its two CTC states, its word and the blank after it, to its parent's: 1720
nodes x 2 states instead of 1535 phrases x 7 states. All nodes advance together, one frame at a time,
in the probability domain (multiply-adds, no exp / log per cell) with the frame's states scaled by
their maximum and the log of the scale accumulated: about 1.2 ms per network for 2 s.

Exact up to float64 underflow: a phrase whose forward probability falls below ~1e-300 of the frame's
best state (about 690 nats) has probability 0 here, log-likelihood -inf; its posterior among the
alternatives would be below 1e-300 anyway.  speech/neural.py floors each network's scores
(:data:`FLOOR_NATS` below its best) before the ensemble averages them.  Tested against ctc_loss.
"""

from __future__ import annotations

import numpy as np

# a network's phrase log-likelihoods are floored this far below its best alternative before fusion:
# an underflowed (or unalignable) phrase then costs one network 1000 nats instead of -inf
FLOOR_NATS = 1000.0


class PhraseTrie:
    """The phrases (label sequences without the blank) as a trie, scored by :meth:`log_likelihoods`."""

    def __init__(self, sequences: list[list[int]], blank: int = 0):
        self.blank = int(blank)
        children: list[dict[int, int]] = [{}]  # node 0 is the root, the empty prefix
        labels, parents = [self.blank], [0]
        end = []
        for i, seq in enumerate(sequences):
            if len(seq) == 0:
                raise ValueError(f"phrase {i} is empty (the blank-only path is scored apart)")
            node = 0
            for k in (int(k) for k in seq):
                if k == self.blank:
                    raise ValueError(f"phrase {i} contains the blank label {self.blank}")
                nxt = children[node].get(k)
                if nxt is None:
                    nxt = len(labels)
                    children[node][k] = nxt
                    children.append({})
                    labels.append(k)
                    parents.append(node)
                node = nxt
            end.append(node)
        self.labels = np.array(labels)
        self.parents = np.array(parents)
        self.end_node = np.array(end, dtype=np.int64)
        self._first_word = self.parents == 0
        self._first_word[0] = False
        # CTC needs a blank between two equal words ("alpha alpha"): no direct word-to-word step
        new_word = (self.labels[self.parents] != self.labels) | (self.parents == 0)
        self._word_step = new_word.astype(np.float64)
        self._word_step[0] = 0.0

    def __len__(self) -> int:
        return int(self.end_node.size)

    @property
    def n_nodes(self) -> int:
        return int(self.labels.size)

    def log_likelihoods(self, log_probs) -> np.ndarray:
        """(phrases,) float64 log P(phrase | utterance) under one network's (frames, classes) log-probs
        (numpy or torch, log-softmax over classes); -inf where the phrase cannot be aligned (more
        words than frames) or underflowed (see the module docstring)."""
        lp = np.asarray(log_probs, dtype=np.float64)
        if lp.ndim != 2 or lp.shape[0] == 0 or lp.shape[1] <= int(self.labels.max()):
            raise ValueError(
                f"log_probs must be (frames >= 1, classes > {int(self.labels.max())}), got {lp.shape}"
            )
        p = np.exp(lp)
        p_word, p_blank = p[:, self.labels], p[:, self.blank]
        par, step = self.parents, self._word_step
        # frame 0: the root's blank, or the first word of any phrase
        word = np.where(self._first_word, p_word[0], 0.0)  # alpha of each node's word state
        blank = np.zeros(self.n_nodes)  # alpha of the blank after each node's word
        blank[0] = p_blank[0]
        log_scale = 0.0
        for t in range(1, lp.shape[0]):
            # enter a node's word from its parent's trailing blank or (a different word) its parent's word
            enter = blank[par] + step * word[par]
            enter[0] = 0.0
            new_word = p_word[t] * (word + enter)
            new_word[0] = 0.0  # the root has no word
            blank = p_blank[t] * (blank + word)
            word = new_word
            s = max(word.max(), blank.max())
            if s <= 0.0:  # nothing alignable (cannot happen with finite log-probs)
                return np.full(len(self), -np.inf)
            word /= s
            blank /= s
            log_scale += np.log(s)
        total = word[self.end_node] + blank[self.end_node]
        with np.errstate(divide="ignore"):
            return np.log(total) + log_scale
