"""Config section of the speech node ([speech]) and its sub-sections.

Every value has a unit in its name and a validated range; the defaults are
the ones the voice benchmark (``rtctl bench voice``) led to, see speech/NOTES.md.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from rtctl.protocol.section import Section


class AudioSettings(Section):
    """Audio input: everything is converted to ``sample_rate_hz`` mono before processing."""

    sample_rate_hz: int = Field(16000, ge=8000, le=48000)  # the acoustic model is 16 kHz
    # the paper's anti-aliasing low-pass in preprocessing (Butterworth, zero phase on files)
    antialias_cutoff_hz: float = Field(7000.0, ge=1000.0, le=23000.0)
    antialias_order: int = Field(8, ge=2, le=16)
    # a low noise floor so digital silence never reaches pocketsphinx (its noise removal and CMN break on
    # zeros); measured on 240 clean commands, 12 voices: -80 dBFS 55 % exact, -50 dBFS 71 %;
    # on 98 others: -50 dBFS 64 %, -40 dBFS 56 %
    noise_floor_dbfs: float = Field(-50.0, ge=-120.0, le=-30.0)
    block_ms: float = Field(20.0, ge=5.0, le=200.0)  # microphone callback block
    device: str = ""  # sounddevice input device name or index; "" = system default

    @model_validator(mode="after")
    def _cutoff_below_nyquist(self) -> "AudioSettings":
        if self.antialias_cutoff_hz >= self.sample_rate_hz / 2:
            raise ValueError(
                f"antialias_cutoff_hz ({self.antialias_cutoff_hz}) must be below the Nyquist frequency "
                f"({self.sample_rate_hz / 2} Hz)"
            )
        return self


class EndpointSettings(Section):
    """Energy endpointer that cuts utterances out of continuous audio."""

    frame_ms: float = Field(10.0, ge=5.0, le=50.0)
    threshold_db: float = Field(8.0, ge=3.0, le=30.0)  # speech = frame energy this far above the noise floor
    min_speech_ms: float = Field(150.0, ge=20.0, le=2000.0)  # shorter bursts (clicks) are not utterances
    # silence that ends an utterance: longer than the gaps inside "alpha alpha three" (<= ~150 ms for
    # espeak-ng and careful speakers) and short enough to keep end-of-speech -> command under 300 ms
    hangover_ms: float = Field(200.0, ge=50.0, le=2000.0)
    pre_roll_ms: float = Field(300.0, ge=0.0, le=2000.0)  # audio kept before onset (leading noise for Eq 13)
    max_utterance_s: float = Field(4.0, ge=0.5, le=30.0)
    noise_adapt_s: float = Field(0.5, ge=0.05, le=10.0)  # time constant of the noise-floor tracker
    # the speech node: an utterance that starts within this long of a rejected one is also decoded
    # together with it (audio between them included), since noise splits commands; 0 = off
    merge_gap_ms: float = Field(600.0, ge=0.0, le=3000.0)
    join_context_ms: float = Field(800.0, ge=0.0, le=3000.0)  # and with this much stream audio before it
    # a command from such a joined decode needs at least this confidence (stop excepted: a missed stop
    # is worse than a false one); 0 = the recognizer's own thresholds
    join_min_confidence: float = Field(0.0, ge=0.0, le=1.0)
    # a piece decided alone within merge_gap_ms after a rejected piece that was speech (not noise) gives
    # only stop: it is most likely the tail of a longer utterance, and a control word taken from the
    # tail of a split coordinate is a false command
    after_speech_stop_only: bool = True
    # feed pocketsphinx's grammar decode while a piece is spoken (the embedding engine on raw audio), so
    # that a coordinate is not decoded whole after the end of speech
    decode_while_speaking: bool = True
    # early stop (the embedding engine): while an utterance is still open, its audio so far is
    # classified every early_stop_check_ms (from its first voiced frame); after early_stop_checks
    # checks in a row with P(stop) >= [speech.recognizer.embedding] min_confidence_early_stop, stop is
    # published at once and the rest of that utterance is not decoded.  Noise that keeps the utterance
    # open no longer delays a stop (up to 1 s at 10 dB room noise); one check costs about 27 ms of one
    # core.  Three checks in a row: one or two gave false stops inside other words on the validation
    # speakers (speech/NOTES.md "Early stop").  0 = off
    early_stop_check_ms: float = Field(100.0, ge=0.0, le=1000.0)
    early_stop_checks: int = Field(3, ge=1, le=20)

    @model_validator(mode="after")
    def _early_stop_keeps_up(self) -> "EndpointSettings":
        if 0.0 < self.early_stop_check_ms < 50.0:  # ~27 ms a check: more often would take a whole core
            raise ValueError(
                f"early_stop_check_ms ({self.early_stop_check_ms:g}) must be 0 (off) or at least 50 ms: "
                "one check takes about 27 ms of a core"
            )
        return self


class SpectralSubtractionSettings(Section):
    """The paper's spectral subtraction (Eq 13-16) plus noise tracking during non-speech."""

    frame_ms: float = Field(32.0, ge=8.0, le=128.0)
    hop_ms: float = Field(16.0, ge=2.0, le=64.0)
    leading_noise_ms: float = Field(200.0, ge=20.0, le=2000.0)  # fnT frames of Eq 13
    over_subtraction_a: float = Field(2.0, ge=1.0, le=10.0)  # a >= 1 (paper)
    # 0 < b <= 1 (paper).  Eq 15 as printed subtracts b*E below a*E, so a small b leaves that noise in;
    # measured on a tone in white noise: b = 0.02 +1.6 dB SNR, b = 0.5 +4.1 dB, b = 1 +6.4 dB (a = 2)
    gain_b: float = Field(1.0, gt=0.0, le=1.0)
    track_noise: bool = True
    noise_update_alpha: float = Field(0.9, ge=0.0, lt=1.0)  # recursive average per non-speech frame
    speech_snr_db: float = Field(6.0, ge=0.0, le=30.0)  # a frame this far above the noise is speech
    # noise that starts during an utterance looks like speech to the rule above; a per-bin minimum of
    # the smoothed power over this window catches it (minimum statistics); 0 disables
    min_window_ms: float = Field(800.0, ge=0.0, le=5000.0)

    @model_validator(mode="after")
    def _hop_within_frame(self) -> "SpectralSubtractionSettings":
        if self.hop_ms > self.frame_ms:
            raise ValueError(f"hop_ms ({self.hop_ms}) must not exceed frame_ms ({self.frame_ms})")
        return self


class DenoiseSettings(Section):
    """Which front end runs before the recognizer, and where the learned weights are."""

    # raw | spectral | bp | fusion | enhancer
    front_end: str = Field("raw", pattern=r"^(raw|spectral|bp|fusion|enhancer)$")
    weights_dir: str = ""  # "" = speech/weights in the package
    spectral: SpectralSubtractionSettings = Field(default_factory=SpectralSubtractionSettings)


class NeuralRecognizerSettings(Section):
    """The neural recognizer (speech/neural.py): weights and its asymmetric acceptance thresholds.

    confidence = posterior of the best command among every command of the grammar, the free word-loop
    path and the blank (noise) path; thresholds chosen on the tuning voices (speech/NOTES.md).
    """

    # "" = speech/weights/recognizer.pt (written by `rtctl train-denoiser --only recognizer`)
    weights: str = ""
    # chosen on the validation voices (never trained on; seeds 2043 and 2044, 1200 commands + 320
    # out-of-grammar per SNR, `python -m speech.training.sweep --search`): the most exact at 0 dB under
    # <= 0.67 % false at every SNR and <= 1.5 % out-of-grammar accepts pooled, motion >= targets >= stop;
    # motion also waits for the read-back confirm (the runs behind it: speech/NOTES.md)
    min_confidence: float = Field(0.6, ge=0.0, le=1.0)  # targets (guide-plate holes and depths)
    # arm, disarm, confirm, cancel, next, show / hide path; unset = min_confidence
    min_confidence_control: float | None = Field(0.75, ge=0.0, le=1.0)
    min_confidence_motion: float = Field(0.75, ge=0.0, le=1.0)  # go / jogs (also need read-back confirm)
    min_confidence_stop: float = Field(0.6, ge=0.0, le=1.0)  # a missed stop is worse than a false one
    # also score every proper prefix of a target and every lone non-command word ("show", "alpha bravo")
    # as "no command" (speech.neural.partial_phrases; speech/NOTES.md)
    partial_alternatives: bool = False
    # an ensemble: these networks (file names in speech/weights, or paths; the classes of `weights`) also
    # score every alternative and the log-likelihoods are averaged (recognizer_wide.pt and
    # recognizer_wide_s6.pt: `rtctl train-denoiser --only recognizer_wide [--seed 6]`; the low-SNR
    # recognizer_wide_s7.pt: `--seed 7 --config config/examples/train-wide-low-snr.toml`; the
    # confusable-word recognizer_wide_s8.pt: `--seed 8 --config config/examples/train-wide-confusable.toml`;
    # the control-word recognizer_wide_s9.pt: `--seed 9 --config config/examples/train-wide-controls.toml`);
    # [] = one network
    ensemble_weights: list[str] = Field(
        default_factory=lambda: [
            "recognizer_wide.pt",
            "recognizer_wide_s6.pt",
            "recognizer_wide_s7.pt",
            "recognizer_wide_s8.pt",
            "recognizer_wide_s9.pt",
        ],
        max_length=5,
    )
    # test-time frame phases: every network also scores the log-mel frames shifted by 1 .. phases-1
    # 10-ms frames (its first convolution has stride 3, so a shift is another 30-ms framing of the
    # same audio) and the log-likelihoods of all of them are averaged; 1 = off (NOTES: 3 phases
    # gave 3 more exact clips of 1000 on validation for 1.6x the decode time)
    frame_phases: int = Field(1, ge=1, le=3)
    # threads the ensemble's networks run on (the same scores as one after another; NOTES):
    # the speech node may take the second core, the control loop and simulator run at real-time
    # priority above it (SCHED_FIFO, [bus] realtime_priority and the loop's own)
    decode_threads: int = Field(2, ge=1, le=8)
    # a command other than stop is also rejected when one network of the ensemble, on its own, gives it
    # less posterior than this (reason "networks_disagree"); 0 = off (NOTES)
    min_member_agreement: float = Field(0.0, ge=0.0, le=1.0)
    # confusable twins (NOTES): a command whose phrase holds the first word of a pair is
    # rejected (reason "confusable_twin") when the command with that word replaced by the second one
    # has at least max_twin_ratio of its posterior.  In loud noise a depth "nine" loses its nasals and
    # is heard as "five" with confidence 0.75-0.97 (never the other way round on validation), while a
    # true "five" leaves almost no posterior on "nine"; [] = off
    confusable_twins: list[tuple[str, str]] = Field(default_factory=lambda: [("five", "nine")], max_length=32)
    max_twin_ratio: float = Field(0.1, gt=0.0, le=1.0)


class PhoneLoopSettings(Section):
    """pocketsphinx's rejection by a free phone loop (``[speech.recognizer] rejection = "phone_loop"``).

    Every hypothesised word's acoustic score is compared with the best free phone sequence over the
    same frames (pocketsphinx's allphone search with en-us-phone.lm.bin): the ratio is in nats per
    10 ms frame, <= 0 in practice, near 0 when the grammar word fits the audio as well as any phones
    do.  A command is accepted when its worst word's ratio reaches the threshold of its class
    (asymmetric: stop lowest).  The defaults are python -m speech.training.real_sweep's choice on the real
    validation speakers at 3 % false / 5 % OOG / 5 % noise (at 1 % / 2 % / 0.5 % it kept 1.5 % of
    the commands: the ratio does not separate right from wrong words on real voices; speech/NOTES.md).
    """

    min_ratio_target: float = Field(-3.77, ge=-50.0, le=0.0)
    min_ratio_control: float = Field(-3.98, ge=-50.0, le=0.0)  # arm, disarm, cancel, next, back, show / hide
    min_ratio_motion: float = Field(-3.98, ge=-50.0, le=0.0)  # go / confirm, jogs
    min_ratio_stop: float = Field(-4.0, ge=-50.0, le=0.0)  # a missed stop is worse than a false one
    min_word_ms: float = Field(0.0, ge=0.0, le=1000.0)  # a shorter word (not stop) is rejected; 0 = off


class EmbeddingRecognizerSettings(Section):
    """The embedding engine (speech/embedding.py): a classifier on Google's speech embedding.

    Thresholds on the classifier's posterior of the command (go + confirm add up); stop is accepted at
    its threshold whatever else the classifier prefers (a missed stop is worse than a false one).
    Chosen on the validation speakers of the real set (speech/NOTES.md "Embedding engine").
    """

    weights: str = ""  # "" = speech/weights/embedding_classifier.pt (train-denoiser --only embedding)
    # chosen on the validation speakers (python -m speech.training.embedding_sweep, clean and 10 dB room
    # noise): the most exact commands with <= 1 % false commands, <= 2 % out-of-grammar and <= 0.5 % noise
    # accepts at both conditions; of the sets within 1 % of the best, the one with stop strictly lowest
    min_confidence_control: float = Field(0.4, ge=0.0, le=1.0)  # arm, disarm, cancel, next, back, show / hide
    min_confidence_motion: float = Field(0.8, ge=0.0, le=1.0)  # jogs (they shift the pending goal)
    # go / confirm, the one command that starts the arm, has its own threshold: lowering the jogs' does not
    # lower it.  Not chosen by the whole-clip sweep: false go's come from the listen path's pieces (the
    # first word "golf" of a coordinate cut off as a piece), which whole clips do not have (speech/NOTES.md)
    min_confidence_go: float = Field(0.8, ge=0.0, le=1.0)
    min_confidence_target: float = Field(0.4, ge=0.0, le=1.0)  # P(coordinate) before pocketsphinx's decode
    # a coordinate: the word verifier's smallest posterior of the decoded words at their places (chosen
    # with the first-pass coordinate decode below, by the same rule)
    min_word_agreement: float = Field(0.2, ge=0.0, le=1.0)
    # the coordinate reader (speech/coordinate_reader.py: CTC over the embedding, a posterior over every
    # coordinate of the template) decides a coordinate instead of the word verifier; "" = off (pocketsphinx
    # + the word verifier).  Its coordinate is accepted at min_confidence_reader_agreed when pocketsphinx
    # heard the same one, else at min_confidence_reader (1.0: never alone).  Off by default: on whole
    # clips it reads more noisy coordinates, but through the speech node the validation speakers got more
    # false coordinates with it (speech/NOTES.md "Coordinate reader"); "coordinate_reader.pt" = the
    # shipped reader (config/examples/coordinate-reader.toml)
    reader: str = ""
    min_confidence_reader_agreed: float = Field(0.5, ge=0.0, le=1.0)
    min_confidence_reader: float = Field(1.0, ge=0.0, le=1.0)
    min_confidence_stop: float = Field(0.3, ge=0.0, le=1.0)  # accepted whatever else the classifier prefers
    # the speech node's early stop ([speech.endpoint] early_stop_check_ms): P(stop) of the open utterance
    # at each of early_stop_checks checks in a row
    min_confidence_early_stop: float = Field(0.5, ge=0.0, le=1.0)
    # < 1: a control word or jog below its own threshold but at least this is accepted when pocketsphinx's
    # grammar decode of the same audio (a second acoustic model, trained on other real speech) names
    # the same command; never go / confirm (it starts the arm).  Off (1.0): at 0.5 the held-out speakers
    # got 5-6 points more control words but twice the out-of-grammar accepts ("off" -> up, "no" -> left:
    # both models confuse the same words; speech/NOTES.md "Agreement with pocketsphinx")
    min_confidence_agreed: float = Field(1.0, ge=0.0, le=1.0)
    # pocketsphinx's second pass over the word lattice (its "bestpath") for the coordinate decode; off:
    # the first pass's hypothesis, right more often on the validation speakers (speech/NOTES.md)
    coordinate_lattice_rescoring: bool = False
    # a shorter utterance is centred in its own background up to this long before it is decoded: the
    # classifier learnt words of about 1 s with 0.15-0.45 s of floor on each side, and the endpointer's
    # cut of a short word (pre-roll + word + hangover, 0.6-0.9 s) leaves the embedding one or two windows
    min_utterance_s: float = Field(2.0, ge=1.0, le=4.0)


class RecognizerSettings(Section):
    """Recognition engine and the rejection policy (asymmetric: stop is easier to accept).

    ``engine``: ``embedding`` (the default; speech/embedding.py: a classifier on Google's speech
    embedding trained on real speakers, thresholds in [speech.recognizer.embedding]), ``neural``
    (speech/neural.py: CTC networks trained on espeak-ng voices), ``pocketsphinx`` (grammar decoding +
    word verifier), or ``both`` (neural first; pocketsphinx must decode the same command, except for
    stop, which either engine may accept alone).  The min_confidence* keys below are pocketsphinx's
    verifier thresholds; the other engines' are in their own sections.
    """

    engine: str = Field("embedding", pattern=r"^(neural|pocketsphinx|both|embedding)$")
    neural: NeuralRecognizerSettings = Field(default_factory=NeuralRecognizerSettings)
    embedding: EmbeddingRecognizerSettings = Field(default_factory=EmbeddingRecognizerSettings)

    # confidence: the word verifier's smallest posterior of the hypothesised words (speech/verifier.py)
    # chosen on the tuning voices (bench voice --tuning, raw front end): 0.15 was the lowest threshold
    # with no false command at 0..20 dB and no out-of-grammar accept at any SNR (speech/NOTES.md)
    min_confidence: float = Field(0.15, ge=0.0, le=1.0)  # targets, display and control words
    min_confidence_motion: float = Field(0.2, ge=0.0, le=1.0)  # go / jogs (also need read-back confirm)
    # a missed stop is worse than a false one: every "stop" pocketsphinx hears is accepted (the verifier
    # scored real stops 0.0 in 4 of 5 noisy held-out cases; pocketsphinx heard "stop" in 3 of 1080
    # non-stop clips, all at 0 / -5 dB)
    min_confidence_stop: float = Field(0.0, ge=0.0, le=1.0)
    min_frames: int = Field(15, ge=1, le=500)  # 10 ms frames; shorter utterances are rejected
    # pocketsphinx's rejection: "verifier" (the torch word verifier, trained on espeak-ng voices) or
    # "phone_loop" (grammar words against a free phone loop, [speech.recognizer.phone_loop])
    rejection: str = Field("verifier", pattern=r"^(verifier|phone_loop)$")
    # engine "both": pocketsphinx must accept the neural command ("accepted"), or its grammar decode must only
    # name it ("hypothesis": its own rejection ignored; the neural thresholds decide)
    agreement: str = Field("accepted", pattern=r"^(accepted|hypothesis)$")
    phone_loop: PhoneLoopSettings = Field(default_factory=PhoneLoopSettings)


class WideRecognizerTraining(Section):
    """The second ensemble member (`rtctl train-denoiser --only recognizer_wide`, writes
    recognizer_wide.pt): the recognizer's training with these values in place of the ``recognizer_*``
    ones of [speech.training] (speech/NOTES.md); everything else as for recognizer.pt."""

    utterances: int = Field(10000, ge=1, le=1_000_000)
    steps: int = Field(10000, ge=1, le=10_000_000)
    hidden: int = Field(128, ge=4, le=1024)  # GRU units per direction: 580 k parameters
    channels: int = Field(128, ge=4, le=1024)
    # the 420 dialect x variant voices of speech.training.synthesis.variant_voices
    espeak_variants: bool = True
    # the range of the training mix's SNR (uniform, dB); the low-SNR ensemble member's: -10..15
    snr_min_db: float = Field(-8.0, ge=-30.0, le=60.0)
    snr_max_db: float = Field(25.0, ge=-30.0, le=60.0)
    # confusable-word emphasis (the ensemble's confusable-word member): see [speech.training]
    # recognizer_emphasis_*
    emphasis_words: list[str] = Field(default_factory=list, max_length=64)
    emphasis_fraction: float = Field(0.0, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _snr_range(self):
        if self.snr_min_db >= self.snr_max_db:
            raise ValueError(
                f"snr_min_db ({self.snr_min_db:g}) must be below snr_max_db ({self.snr_max_db:g})"
            )
        return self


class RealTraining(Section):
    """Fine-tuning on real people (`rtctl train-denoiser --only recognizer_real --real-data DIR`,
    speech/training/real_train.py, writes recognizer_real.pt): the mixture of each batch and its schedule."""

    start_from: str = "recognizer.pt"  # a network in speech/weights (or a path) to start from
    steps: int = Field(1500, ge=1, le=1_000_000)
    learning_rate: float = Field(1e-3, gt=0.0, le=1.0)
    real_fraction: float = Field(0.55, ge=0.0, le=1.0)  # real train-part recordings
    spliced_fraction: float = Field(0.2, ge=0.0, le=1.0)  # synthetic letters + a real digit
    synthetic_utterances: int = Field(1500, ge=4, le=1_000_000)  # the rest: synthetic utterances
    letter_takes: int = Field(6, ge=1, le=1000)  # synthetic takes of each NATO word for the splices
    snr_min_db: float = Field(0.0, ge=-30.0, le=60.0)
    snr_max_db: float = Field(30.0, ge=-30.0, le=60.0)

    @model_validator(mode="after")
    def _fractions(self):
        if self.real_fraction + self.spliced_fraction > 1.0:
            raise ValueError("real_fraction + spliced_fraction must not exceed 1")
        if self.snr_min_db >= self.snr_max_db:
            raise ValueError(
                f"snr_min_db ({self.snr_min_db:g}) must be below snr_max_db ({self.snr_max_db:g})"
            )
        return self


class TrainingSettings(Section):
    """`rtctl train-denoiser`: data building and the paper's BP training parameters."""

    seed: int = Field(5, ge=0, le=2**31 - 1)
    n_utterances: int = Field(240, ge=4, le=100000)
    hidden_neurons: int = Field(10, ge=1, le=1000)  # the paper: H1..H10
    learning_rate: float = Field(0.002, gt=0.0, le=1.0)  # the paper
    momentum: float = Field(0.8, ge=0.0, lt=1.0)  # the paper
    max_epochs: int = Field(600, ge=1, le=10000)  # the paper
    error_goal: float = Field(0.001, gt=0.0, le=1.0)  # the paper (mean squared error)
    batch_size: int = Field(256, ge=1, le=1 << 20)
    max_samples: int = Field(40000, ge=100, le=10_000_000)  # time-frequency cells per network
    enhancer_epochs: int = Field(60, ge=1, le=10000)
    verifier_utterances: int = Field(600, ge=4, le=100000)
    verifier_epochs: int = Field(25, ge=1, le=1000)
    # the neural recognizer (speech/training/neural_train.py): clean utterances synthesised once, mixed on
    # the fly
    recognizer_utterances: int = Field(6000, ge=4, le=1_000_000)
    recognizer_steps: int = Field(8500, ge=1, le=10_000_000)  # optimiser steps (one batch each)
    recognizer_batch: int = Field(32, ge=1, le=4096)
    recognizer_hidden: int = Field(64, ge=4, le=1024)  # GRU units per direction
    recognizer_channels: int = Field(128, ge=4, le=1024)  # conv channels
    recognizer_learning_rate: float = Field(2e-3, gt=0.0, le=1.0)
    # each training mix's SNR is drawn uniformly from this range (dB; the shipped rounds 2-5: -8..25)
    recognizer_snr_min_db: float = Field(-8.0, ge=-30.0, le=60.0)
    recognizer_snr_max_db: float = Field(25.0, ge=-30.0, le=60.0)
    # confusable-word emphasis: this fraction of the command draws is drawn instead from the commands
    # that contain one of these vocabulary words (targets for a depth or letter word, control phrases
    # for a control word), so the network hears more of the pairs it confuses in noise ("five" /
    # "nine", "up" / "arm"); none (the default) gives the shipped networks' draws exactly
    recognizer_emphasis_words: list[str] = Field(default_factory=list, max_length=64)
    recognizer_emphasis_fraction: float = Field(0.0, ge=0.0, le=1.0)
    # synthesisers whose voices make the training pool (speech.training.synthesis.voices_of): espeak-ng's
    # tuning voices, flite's and festival's voices (Debian packages; training only, never the benchmark)
    # (the shipped recognizer.pt: espeak-ng only; a pool with flite and festival validated worse)
    recognizer_synthesisers: list[Literal["espeak-ng", "flite", "festival"]] = Field(
        default_factory=lambda: ["espeak-ng"], min_length=1
    )
    # 5 % near misses of the control words ("shop", "top" for stop) as <garbage>; false with only
    # espeak-ng above gives the shipped recognizer.pt's data exactly
    recognizer_near_misses: bool = False
    # espeak-ng's pool also has every training dialect x variant (speech.training.synthesis.variant_voices,
    # 420 voices; never a held-out or validation variant or dialect): speech/NOTES.md
    recognizer_espeak_variants: bool = False
    # the embedding engine's classifiers (speech/training/embedding_train.py): this many (seeds seed,
    # seed + 1 ...) fitted on each of embedding_example_draws draws of the augmented examples (draw d:
    # seed + d); the engine averages all their posteriors.  1 and 1: the shipped classifier (10 averaged
    # were measured and not shipped: speech/NOTES.md "Ten classifiers averaged")
    embedding_members: int = Field(1, ge=1, le=32)
    embedding_example_draws: int = Field(1, ge=1, le=8)
    # the coordinate reader (speech/training/reader_train.py): spoken coordinates rendered, readers fitted
    # on them (seeds seed, seed + 1 ...; their posteriors averaged), epochs over the examples
    reader_sequences: int = Field(8000, ge=10, le=100000)
    reader_members: int = Field(1, ge=1, le=16)
    reader_epochs: int = Field(25, ge=1, le=500)
    wide_recognizer: WideRecognizerTraining = Field(default_factory=WideRecognizerTraining)
    real: RealTraining = Field(default_factory=RealTraining)

    @model_validator(mode="after")
    def _recognizer_snr_range(self):
        if self.recognizer_snr_min_db >= self.recognizer_snr_max_db:
            raise ValueError(
                f"recognizer_snr_min_db ({self.recognizer_snr_min_db:g}) must be below "
                f"recognizer_snr_max_db ({self.recognizer_snr_max_db:g})"
            )
        return self


class NodeSettings(Section):
    """The speech node on Zenoh."""

    node_name: str = Field("speech", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    # `rtctl listen` waits this long for the service's liveliness token before its first audio block
    wait_for_service_s: float = Field(10.0, ge=0.0, le=600.0)


class SpeechSettings(Section):
    """Speech node settings ([speech] and its sub-tables)."""

    audio: AudioSettings = Field(default_factory=AudioSettings)
    endpoint: EndpointSettings = Field(default_factory=EndpointSettings)
    denoise: DenoiseSettings = Field(default_factory=DenoiseSettings)
    recognizer: RecognizerSettings = Field(default_factory=RecognizerSettings)
    training: TrainingSettings = Field(default_factory=TrainingSettings)
    node: NodeSettings = Field(default_factory=NodeSettings)
