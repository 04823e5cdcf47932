"""Offline speech work: the synthetic and real corpora, robot noise, training of the networks and the
threshold sweeps.  The runtime path (audio, front ends, recognizers, pipeline, node) imports nothing
from here; programs (``rtctl train-denoiser``, the benchmarks, the demo service) and the tests do."""
