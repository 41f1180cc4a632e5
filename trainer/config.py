"""``TrainConfig``: every setting of a training run, in one frozen, validated dataclass.

Defaults follow the paper where it gives a value (SAC learning rate 2e-4, 500 expert
demonstrations, 3,000 curious-exploration episodes of which the first 1,000 go to the
temporary buffer B, 10,000 training episodes) and CleanRL / Stable-Baselines3 elsewhere.
The SAC hyper-parameters are nested as :class:`trainer.sac.SACConfig` (``sac``) and the
scripted expert's as :class:`trainer.expert.ExpertConfig` (``expert``).

Validation happens at construction: a bad value raises ``ValueError`` whose message starts
with the field's name (``TrainConfig.episodes must be ...``); ``fapl train`` turns that into
exit code 2 before anything is simulated. :meth:`TrainConfig.to_dict` /
:meth:`TrainConfig.from_dict` give the JSON form saved in every run directory
(``config.json``) and in checkpoints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from trainer.expert import ExpertConfig
from trainer.flags import HYBRID, OUTPUT, PREFERENCE, REPLAY, RUN, default_of, flag, sizes
from trainer.sac_config import SACConfig

__all__ = [
    "REWARDS",
    "ALGOS",
    "SELECTIONS",
    "RATERS",
    "RATER_WEIGHTS",
    "RESUMABLE_FIELDS",
    "TrainConfig",
]

#: ``--reward`` choices: the env's Eq. 1, the k-NN state entropy alone (Algorithm 1), or
#: the reward learnt from preferences (``algo`` "fapl" / "apl" only, and always theirs).
REWARDS = ("handcrafted", "entropy", "learnt")
#: ``--algo`` choices: plain SAC on ``reward``, FAPL (Algorithm 3: hybrid experience, then
#: preference rounds) and APL (the preference rounds from a random policy).
ALGOS = ("sac", "fapl", "apl")
#: ``--selection`` choices (trainer.preference.selection).
SELECTIONS = ("uniform", "disagreement", "entropy")
#: ``--reward-inputs`` choices: what the reward model reads of a step (docs/preference.md).
REWARD_INPUTS = ("events", "observation+events", "observation")
#: ``--reward-output`` choices: the reward model's output layer.
REWARD_OUTPUTS = ("linear", "tanh")
#: ``--entropy-ends`` choices: how curious exploration's updates treat a collision or goal end.
ENTROPY_ENDS = ("bootstrap", "terminal")
#: ``--rater`` choices: the in-process synthetic rater (trainer.preference.synthetic), or
#: the labelling service -- people, or ``fapl rate`` -- through its HTTP API
#: (trainer.preference.service).
RATERS = ("synthetic", "service")
#: ``--rater-weights`` choices: how a pair's judgements make its label (rater "service").
RATER_WEIGHTS = ("equal", "gold")
#: Fields that may differ between a checkpoint and the run resuming it: the length of the
#: run, and what only decides when checkpoints are written and what is displayed (neither
#: changes the trajectory or the metrics).
RESUMABLE_FIELDS = frozenset(
    {
        "episodes",
        "out",
        "checkpoint_every",
        "checkpoint_minutes",
        "progress",
        "progress_every",
        "tensorboard",
        # where the labelling service is (a takeover worker may reach another replica)
        # and how often it is asked; the judgements themselves are in the checkpoint
        "service_url",
        "service_store",
        "poll_every",
    }
)
#: Values that reproduce an older trainer's behaviour for fields its config.json lacks
#: (see :meth:`TrainConfig.from_saved`); fields not listed take their defaults.
_OLD_BEHAVIOUR = {"first_eval_at": 0}
#: Training episodes when ``episodes`` is None: the paper's training length (FAPL: after
#: its exploration).
TRAINING_EPISODES = 10_000


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Counts are episodes unless a field says otherwise."""

    # --- what to train -----------------------------------------------------------------
    algo: str = field(
        default="sac",
        metadata=flag(
            "sac (SAC on --reward) | fapl (Algorithm 3: demonstrations and curious exploration, then preference rounds) | apl (preference rounds from a random policy)",
            RUN,
        ),
    )
    """"sac": SAC (the paper's Eq. 2-4) on ``reward``; "fapl": Algorithm 3 -- demonstrations
    and ``exploration_episodes`` of curious exploration, then SAC on the reward learnt in
    preference rounds; "apl": the preference rounds from a random policy, without
    demonstrations or exploration (trainer.preference.loop)."""
    reward: str | None = field(
        default=None,
        metadata=flag(
            "handcrafted (the preset's env reward: Eq. 1 on fapl) | entropy (k-NN state "
            "entropy) with sac; learnt with fapl / apl",
            RUN,
            default="handcrafted; fapl / apl: learnt",
        ),
    )
    """Training reward: "handcrafted" (the env's own reward: on the fapl preset Eq. 1,
    collision -0.25, discomfort -0.1 + d/2 below 0.2 m, goal +1; on crowdnav CrowdNav's) or "entropy" (k-NN state entropy, Eq. 6: Algorithm 1's
    curious exploration) with ``algo="sac"``; "learnt" (the only choice, and the default,
    with "fapl" / "apl"). None: "handcrafted" for "sac"."""
    preset: str = field(default="fapl", metadata=flag("scenario preset: fapl | crowdnav", RUN))
    """envsim scenario preset: "fapl" (the paper's arena) or "crowdnav"."""
    humans: int = field(default=5, metadata=flag("humans per episode", RUN))
    """Number of humans N in every episode (the paper: 5, 10, 15)."""
    episodes: int | None = field(
        default=None,
        metadata=flag(
            "training episodes",
            RUN,
            default=f"{TRAINING_EPISODES}; entropy: --exploration-episodes; fapl: that + {TRAINING_EPISODES}",
        ),
    )
    """Training episodes to run (summed over the vector env's worlds). None: 10,000 with
    the handcrafted reward and APL (the paper's training length), ``exploration_episodes``
    with the entropy reward (of which it may be at most ``exploration_episodes``),
    ``exploration_episodes`` + 10,000 with FAPL (whose episodes count its exploration; it
    must be more than ``exploration_episodes``)."""
    seed: int = field(default=0, metadata=flag("seed of everything random", RUN))
    """Seed of everything random in the run: networks, noise, minibatches, environments,
    demonstrations. The same seed and config give the same run bit for bit."""

    # --- environments --------------------------------------------------------------------
    num_envs: int = field(default=8, metadata=flag("worlds stepped together", RUN))
    """Worlds of the vector env stepped together (one batched ORCA call per step)."""

    # --- replay and updates --------------------------------------------------------------
    buffer_capacity: int = field(default=1_000_000, metadata=flag("EB rows", REPLAY))
    """Capacity of the experience buffer EB in transitions (oldest rows are overwritten
    when full). Also bounds B, which never holds more than EB."""
    batch_size: int = field(default=256, metadata=flag("minibatch size", REPLAY))
    """Minibatch size of every SAC update (sampled uniformly from EB U B)."""
    learning_starts: int = field(
        default=5_000, metadata=flag("transitions before the first update", REPLAY)
    )
    """Environment transitions collected (with uniformly random actions) before the first
    update; 0 starts updating at once (sensible when demonstrations fill EB)."""
    random_steps: int | None = field(
        default=None,
        metadata=flag("transitions with random actions", REPLAY, default="--learning-starts"),
    )
    """Transitions with uniformly random actions at the start; None means
    ``learning_starts`` (CleanRL's convention: random until learning starts)."""
    updates_per_step: float = field(
        default=1.0, metadata=flag("SAC updates per collected transition", REPLAY)
    )
    """Gradient updates per collected environment transition (the replay ratio): each
    vector step collecting ``num_envs`` transitions runs ``num_envs * updates_per_step``
    updates (fractions carry over to the next step)."""

    # --- hybrid experience (Algorithm 1) ---------------------------------------------------
    demos: int = field(default=0, metadata=flag("scripted-expert demonstration episodes", HYBRID))
    """Scripted-expert demonstration episodes put into EB before training (the paper:
    500 human demonstrations). 0: none."""
    demos_from: str | None = field(
        default=None,
        metadata=flag(
            "recorded demonstrations: segment store dir or JSONL file/dir", HYBRID, metavar="DIR"
        ),
    )
    """Load recorded demonstrations instead: a segment-store directory (source "expert")
    or a JSONL file / directory (trainer.demos). With ``demos`` > 0 at most that many."""
    exploration_episodes: int = field(
        default=3_000, metadata=flag("curious exploration length", HYBRID)
    )
    """Length of curious exploration (Algorithm 1) in episodes (the paper: 3,000)."""
    temporary_episodes: int = field(
        default=1_000, metadata=flag("first episodes stored in B", HYBRID)
    )
    """The first this-many online episodes are stored in the temporary buffer B, the rest
    in EB (the paper: 1,000 of 3,000)."""
    entropy_k: int = field(default=5, metadata=flag("k of the k-NN entropy", HYBRID))
    """k of the k-NN state-entropy reward (Eq. 6; PEBBLE's 5)."""
    entropy_reference: int = field(
        default=16_384, metadata=flag("reference states per k-NN search", HYBRID)
    )
    """Reference states of the k-NN search per update: all of EB U B while it holds at most
    this many, else a uniform sample of this many (bounds the cost of an update)."""
    entropy_ends: str = field(
        default="bootstrap",
        metadata=flag("entropy reward at collision / goal ends: bootstrap | terminal", HYBRID),
    )
    """How an update on the entropy reward treats a step that ended its episode by a
    collision or at the goal: "bootstrap" (as a time-out: the value of the state reached
    counts; the reward is >= 0, so "terminal" makes every end cost the novelty still to
    come and pushes curious exploration towards time-outs) or "terminal" (no bootstrap, as
    the env reward has it). The learnt and handcrafted rewards always end there
    (docs/trainer.md, "The entropy reward")."""

    # --- preference learning (Algorithms 2-3; algo "fapl" / "apl") --------------------------
    labels: int = field(default=1_500, metadata=flag("total queries M over the run", PREFERENCE))
    """Total queries M asked over the run (the paper: 1,500); rounds stop when used."""
    labels_per_round: int = field(default=50, metadata=flag("queries per round", PREFERENCE))
    """Queries asked in each preference round (the last one may ask fewer)."""
    round_every: int = field(
        default=5_000, metadata=flag("transitions between preference rounds", PREFERENCE)
    )
    """Environment transitions between preference rounds. The first round: FAPL when its
    exploration ends, APL once ``learning_starts`` transitions were collected."""
    segment_length: int = field(default=35, metadata=flag("steps per segment", PREFERENCE))
    """Steps per segment to label (the paper: 35)."""
    segment_pool: int = field(
        default=1_000, metadata=flag("recent segments kept as query candidates", PREFERENCE)
    )
    """Candidate segments kept: the most recent ones cut from finished online episodes."""
    selection: str = field(
        default="disagreement",
        metadata=flag("query selection: disagreement | uniform | entropy", PREFERENCE),
    )
    """Query selection: "disagreement" (ensemble std of P(A > B); FAPL's), "uniform" or
    "entropy"; the first round is always uniform."""
    oversample: int = field(
        default=10, metadata=flag("candidate pairs drawn per query kept", PREFERENCE)
    )
    """Candidate pairs drawn per query kept (the selection's pool factor)."""
    rater: str = field(
        default="synthetic",
        metadata=flag(
            "judgement source: synthetic | service, the labelling service's raters with the operator token in FAPL_TOKEN",
            PREFERENCE,
        ),
    )
    """Judgement source: "synthetic" (an in-process B-Pref rater on the ground-truth social
    score of the rater view, trainer.preference) or "service" (the labelling service's
    raters, through its HTTP API with the operator token in the environment variable
    FAPL_TOKEN: ``service_url``, ``service_run`` and ``service_store`` say where; a
    ``fapl worker`` fills them in for its jobs)."""
    service_url: str | None = field(
        default=None, metadata=flag("--rater service: the service's URL", PREFERENCE)
    )
    """rater "service": the service's base URL (e.g. http://127.0.0.1:8000)."""
    service_run: int | None = field(
        default=None,
        metadata=flag(
            "--rater service: the run (job id) its pairs and judgements belong to", PREFERENCE
        ),
    )
    """rater "service": the run (job id) the segments, queries and judgements belong to."""
    service_store: str | None = field(
        default=None,
        metadata=flag(
            "--rater service: the segment store (directory or URL) the service replays from",
            PREFERENCE,
        ),
    )
    """rater "service": the segment store the service replays segments from: a directory or
    an fsspec URL (``s3://…``), as the worker's ``--store``."""
    raters_per_pair: int = field(
        default=1,
        metadata=flag("--rater service: judgements each pair needs, averaged", PREFERENCE),
    )
    """rater "service": judgements each pair needs (K raters; averaged)."""
    rater_weights: str = field(
        default="equal",
        metadata=flag(
            "--rater service: a pair's judgements averaged with equal | gold weights", PREFERENCE
        ),
    )
    """rater "service": how a pair's judgements make its label: "equal" (their mean) or
    "gold" (their mean weighted by each rater's reliability on the service's gold pairs,
    ``(agreements + 1) / (gold judgements + 2)`` with agreement ``1 - |preference - gold|``,
    0.5 for a rater without one; read as of the run's cursor whenever a round closes, and
    every label so far is weighted anew)."""
    round_timeout: float = field(
        default=600.0,
        metadata=flag(
            "--rater service: seconds before a round closes with the pairs answered", PREFERENCE
        ),
    )
    """rater "service": seconds after which a round closes with the pairs answered so far
    (at least ``round_min_labels``; the rest are withdrawn). Until then training goes on."""
    round_min_labels: int = field(
        default=1,
        metadata=flag(
            "--rater service: answered pairs a timed-out round needs to close", PREFERENCE
        ),
    )
    """rater "service": pairs that must have a judgement before a timed-out round closes."""
    end_wait: float = field(
        default=0.0,
        metadata=flag(
            "--rater service: seconds a run whose episodes are done waits for its open round",
            PREFERENCE,
        ),
    )
    """rater "service": when the episode budget ends while a round's pairs are out, wait up
    to this many seconds for them to be judged (the round then closes as any other: refit,
    relabel, the summary counts its labels); what is still open after it is withdrawn. 0:
    withdraw at once (nobody labels for a finished run either way)."""
    wait_for_rounds: bool = field(
        default=False,
        metadata=flag(
            "--rater service: no step while a round is out: the run depends on the judgements only",
            PREFERENCE,
            default="off",
        ),
    )
    """rater "service": while a round's pairs are out, do not step the environment or train
    SAC: wait (polling every ``poll_every`` s) until the round closes, at the start of the
    step after the one that asked it, also when the episodes are done (``end_wait`` is then
    not used). The run then depends on the judgements only, not on when they came: with
    deterministic raters and every round closing complete (not by ``round_timeout``) it is
    the same run bit for bit however fast they are, and however often its worker was killed
    and the job resumed. Off: training goes on while people label."""
    poll_every: float = field(
        default=2.0,
        metadata=flag("--rater service: seconds between polls for judgements", PREFERENCE),
    )
    """rater "service": seconds between polls of the service for new judgements."""
    rater_beta: float = field(
        default=math.inf, metadata=flag("rater rationality, inf: exact", PREFERENCE)
    )
    """Synthetic rater's rationality beta (inf: deterministic)."""
    rater_gamma: float = field(default=1.0, metadata=flag("rater myopic discount", PREFERENCE))
    """Synthetic rater's myopic discount (1: none)."""
    rater_mistake: float = field(default=0.0, metadata=flag("rater mistake rate", PREFERENCE))
    """Synthetic rater's probability of flipping a label."""
    rater_tie: float = field(default=0.0, metadata=flag("rater tie threshold", PREFERENCE))
    """Synthetic rater's tie threshold: returns closer than this are labelled 0.5."""
    reward_members: int = field(default=3, metadata=flag("reward ensemble size", PREFERENCE))
    """Reward-ensemble members (the paper / PEBBLE: 3)."""
    reward_hidden: int = field(default=256, metadata=flag("reward model width", PREFERENCE))
    """Hidden width of each of the reward model's 3 hidden layers (the paper: 256)."""
    reward_epochs: int = field(default=50, metadata=flag("most epochs per refit", PREFERENCE))
    """Most epochs of each warm-started refit (early stopping on held-out judgements)."""
    reward_inputs: str = field(
        default="observation+events",
        metadata=flag("reward model inputs: events | observation+events | observation", PREFERENCE),
    )
    """What the reward model reads of a step besides the action: "events" (what a replay
    shows of the step, from the buffer row: collision, goal, closest distance to any human,
    intrusion into the comfort margin, speed towards the goal, speed change;
    ``segments.EVENT_FEATURES``), "observation+events" (the flat observation, masked to the
    field of view, and those: the default, so people's judgements may depend on more than
    the six events) or "observation" (the flat observation only)."""
    reward_output: str = field(
        default="linear", metadata=flag("reward model output: linear | tanh", PREFERENCE)
    )
    """The reward model's output: "linear" or "tanh" (PEBBLE's, rewards in (-1, 1))."""
    heldout_segments: int = field(
        default=20,
        metadata=flag(
            "held-out segments per scripted behaviour for the Spearman, 0: none", PREFERENCE
        ),
    )
    """Held-out segments per scripted behaviour (8 behaviours) the per-round Spearman and
    collision AUC are measured on (0: not measured)."""
    snapshot_labels: tuple[int, ...] | None = field(
        default=None,
        metadata=flag(
            "label counts M whose policy is saved to DIR/snapshots/labels-M.pt, e.g. 250,500",
            PREFERENCE,
            parse=sizes,
            metavar="M,M,...",
        ),
    )
    """Label milestones (increasing, each in 1 .. ``labels``): for each M, the policy at the
    last step the run had used at most M labels -- just before the round that asks past M,
    or the end of the run for M = ``labels`` -- is saved to ``out/snapshots/labels-M.pt``
    (loadable like ``best_agent.pt``; summary.json lists them). None: no snapshots."""

    # --- evaluation ------------------------------------------------------------------------
    eval_every: int = field(default=500, metadata=flag("episodes between evaluations", OUTPUT))
    """Evaluate the deterministic policy every this many training episodes (0: never;
    a final evaluation runs at the end whenever this is > 0)."""
    first_eval_at: int = field(
        default=100, metadata=flag("also evaluate once this many episodes finished, 0: not", OUTPUT)
    )
    """Also evaluate once this many episodes have finished (0: no early evaluation), so a
    success figure comes within minutes; then every ``eval_every``. Counted in episodes,
    never in wall-clock time, so evaluations (and a resumed run) are reproducible."""
    eval_episodes: int = field(default=100, metadata=flag("test cases per evaluation", OUTPUT))
    """Test cases per evaluation (the paper tests on 500 unseen cases)."""
    eval_first_case: int = field(default=0, metadata=flag("first test case", OUTPUT))
    """First test case index: evaluation runs cases eval_first_case .. + eval_episodes - 1,
    fixed episodes no training reset can produce (envsim.scenarios.fapl_case_rng)."""

    # --- output ----------------------------------------------------------------------------
    out: str = field(default="runs/train", metadata=flag("run directory", RUN))
    """Run directory: config.json, metrics.csv, tb/, checkpoint/, best_agent.pt, summary.json."""
    checkpoint_every: int = field(
        default=1_000, metadata=flag("episodes between checkpoints, 0: not by episodes", OUTPUT)
    )
    """Write a resumable checkpoint every this many episodes (0: not by episodes)."""
    checkpoint_minutes: float = field(
        default=5.0, metadata=flag("minutes between checkpoints, 0: not by time", OUTPUT)
    )
    """Also write one whenever this many minutes have passed since the last (0: not by
    time). A checkpoint is also written at the end and on Ctrl-C / SIGTERM."""
    log_every: int = field(default=1_000, metadata=flag("updates between loss logs", OUTPUT))
    """Log losses/... (the latest update's values) every this many updates."""
    tensorboard: bool = field(
        default=True,
        metadata=flag("do not write TensorBoard events", OUTPUT, default="written by default"),
    )
    """Also write TensorBoard event files under out/tb."""
    progress: bool = field(
        default=True,
        metadata=flag(
            "no progress output (bar, summary and phase lines)", OUTPUT, default="shown by default"
        ),
    )
    """Show progress on stderr: a tqdm bar (episodes/s, rolling success rate) on a terminal;
    otherwise (a log file, a job runner) a summary line every ``progress_every`` seconds.
    Either way a line announces each phase (demonstrations, warm-up, training, each
    evaluation and its result, checkpoints)."""
    progress_every: float = field(
        default=30.0,
        metadata=flag(
            "seconds between summary lines when stderr is not a terminal", OUTPUT, metavar="SECONDS"
        ),
    )
    """Seconds between summary lines when stderr is not a terminal (0: at every episode)."""
    torch_threads: int = field(default=1, metadata=flag("torch threads", RUN))
    """torch intra-op threads. Fixed, because results are only bit-identical for the same
    thread count; 1 is fastest for these small networks on a shared 2-core CPU."""

    # --- nested -----------------------------------------------------------------------------
    sac: SACConfig = field(default_factory=lambda: SACConfig(tau=0.02, init_alpha=1e-3))
    """SAC hyper-parameters (trainer.sac.SACConfig). Two differ from SACConfig's own
    defaults, measured on the learning test (docs/trainer.md): ``init_alpha`` 1e-3, because
    with gamma = 0.99 an entropy bonus alpha * H per step is worth alpha * H / (1 - gamma)
    ~ 10 at alpha = 0.1 -- ten times the goal's +1 -- and SAC learns to avoid the goal
    (reaching it ends the bonus); ``tau`` 0.02, so the sparse goal value propagates back
    along the ~75-step route in a few thousand updates instead of tens of thousands."""
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    """Scripted expert settings (trainer.expert.ExpertConfig)."""

    def __post_init__(self) -> None:
        def fail(name: str, expected: str) -> ValueError:
            return ValueError(f"TrainConfig.{name} must be {expected}, got {getattr(self, name)!r}")

        def integer(name: str, minimum: int) -> int:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
                raise fail(name, f"an integer >= {minimum}")
            return v

        # here, not at the top: envsim.scenarios loads numba, and the command line reads
        # this module's fields to build fapl train's options
        from envsim.scenarios import PRESETS

        preference = self.algo in ("fapl", "apl")
        if self.reward is None and self.algo in ALGOS:
            object.__setattr__(self, "reward", "learnt" if preference else "handcrafted")
        for name, choices in (
            ("algo", ALGOS),
            ("reward", REWARDS),
            ("preset", PRESETS),
            ("selection", SELECTIONS),
            ("rater", RATERS),
            ("rater_weights", RATER_WEIGHTS),
            ("reward_inputs", REWARD_INPUTS),
            ("reward_output", REWARD_OUTPUTS),
            ("entropy_ends", ENTROPY_ENDS),
        ):
            if getattr(self, name) not in choices:
                raise fail(name, f"one of {list(choices)}")
        if preference != (self.reward == "learnt"):
            raise ValueError(
                f"TrainConfig.reward must be 'learnt' with algo {self.algo!r} and only then, "
                f"got {self.reward!r}"
            )
        integer("humans", 0)
        integer("exploration_episodes", 1)
        if self.episodes is None:
            default = self.exploration_episodes if self.reward == "entropy" else TRAINING_EPISODES
            if self.algo == "fapl":
                default = self.exploration_episodes + TRAINING_EPISODES
            object.__setattr__(self, "episodes", default)
        integer("episodes", 1)
        if self.algo == "fapl" and self.episodes <= self.exploration_episodes:
            raise ValueError(
                f"TrainConfig.episodes ({self.episodes}) must be more than exploration_episodes "
                f"({self.exploration_episodes}) with algo='fapl': its episodes count the "
                f"exploration, and the preference rounds come after it"
            )
        if self.algo == "apl" and (self.demos or self.demos_from is not None):
            raise ValueError(
                "TrainConfig.demos must be 0 (and demos_from None) with algo='apl': APL learns "
                "from a random policy without demonstrations"
            )
        for name, minimum in (
            ("labels", 1),
            ("labels_per_round", 1),
            ("round_every", 1),
            ("segment_length", 2),
            ("segment_pool", 2),
            ("oversample", 1),
            ("reward_members", 1),
            ("reward_hidden", 1),
            ("reward_epochs", 1),
            ("heldout_segments", 0),
            ("raters_per_pair", 1),
            ("round_min_labels", 1),
        ):
            integer(name, minimum)
        if self.snapshot_labels is not None:
            m = self.snapshot_labels
            if isinstance(m, list):  # from JSON
                m = tuple(m)
                object.__setattr__(self, "snapshot_labels", m)
            if (
                not preference
                or not isinstance(m, tuple)
                or not m
                or any(isinstance(v, bool) or not isinstance(v, int) for v in m)
                or any(not 1 <= v <= self.labels for v in m)
                or any(a >= b for a, b in zip(m, m[1:], strict=False))
            ):
                raise fail(
                    "snapshot_labels",
                    f"None or increasing label counts in 1 .. labels ({self.labels}), with "
                    f"algo 'fapl' or 'apl'",
                )
        for name in ("round_timeout", "poll_every", "end_wait"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not math.isfinite(v)
                or v < 0
            ):
                raise fail(name, "a finite number >= 0")
        if self.rater == "service":
            if preference:
                for name in ("service_url", "service_store"):
                    v = getattr(self, name)
                    if not isinstance(v, str) or not v:
                        raise ValueError(
                            f"TrainConfig.{name} must be given with rater 'service' (a fapl worker "
                            f"sets it for its jobs), got {v!r}"
                        )
                integer("service_run", 1)
        else:
            if self.wait_for_rounds is True:
                raise ValueError(
                    f"TrainConfig.wait_for_rounds is for rater 'service' only (the synthetic "
                    f"rater answers at once), got True with rater {self.rater!r}"
                )
            for name in ("service_url", "service_run", "service_store"):
                if getattr(self, name) is not None:
                    raise ValueError(
                        f"TrainConfig.{name} is for rater 'service' only, got {getattr(self, name)!r} "
                        f"with rater {self.rater!r}"
                    )
            if self.rater_weights != "equal":
                raise ValueError(
                    f"TrainConfig.rater_weights {self.rater_weights!r} is for rater 'service' "
                    f"only (the gold pairs are the service's), got rater {self.rater!r}"
                )
        for name, ok, expected in (
            ("rater_beta", lambda v: v > 0, "a number > 0 (inf: deterministic)"),
            ("rater_gamma", lambda v: 0 < v <= 1, "a number in (0, 1]"),
            ("rater_mistake", lambda v: 0 <= v <= 1, "a number in [0, 1]"),
            ("rater_tie", lambda v: 0 <= v < math.inf, "a finite number >= 0"),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v) or not ok(v):
                raise fail(name, expected)
        integer("seed", 0)
        integer("num_envs", 1)
        integer("buffer_capacity", 1)
        integer("batch_size", 1)
        integer("learning_starts", 0)
        if self.random_steps is not None:
            integer("random_steps", 0)
        u = self.updates_per_step
        if isinstance(u, bool) or not isinstance(u, int | float) or not math.isfinite(u) or u < 0:
            raise fail("updates_per_step", "a finite number >= 0")
        integer("demos", 0)
        if self.demos_from is not None and (
            not isinstance(self.demos_from, str) or not self.demos_from
        ):
            raise fail("demos_from", "a non-empty path or None")
        integer("temporary_episodes", 0)
        if self.temporary_episodes > self.exploration_episodes:
            raise ValueError(
                f"TrainConfig.temporary_episodes ({self.temporary_episodes}) must be <= "
                f"exploration_episodes ({self.exploration_episodes})"
            )
        integer("entropy_k", 1)
        if self.entropy_k >= self.buffer_capacity:
            raise ValueError(
                f"TrainConfig.entropy_k ({self.entropy_k}) must be smaller than buffer_capacity "
                f"({self.buffer_capacity}): the k nearest neighbours are searched in the buffer"
            )
        integer("entropy_reference", 2)
        if self.entropy_reference <= self.entropy_k:
            raise ValueError(
                f"TrainConfig.entropy_reference ({self.entropy_reference}) must be larger than "
                f"entropy_k ({self.entropy_k})"
            )
        if self.reward == "entropy" or self.algo == "fapl":
            if self.reward == "entropy" and self.episodes > self.exploration_episodes:
                raise ValueError(
                    f"TrainConfig.episodes ({self.episodes}) must be <= exploration_episodes "
                    f"({self.exploration_episodes}) with reward='entropy': curious exploration "
                    f"is Algorithm 1's pre-training phase; the preference rounds after it are "
                    f"algo='fapl'"
                )
            if self.entropy_k >= self.batch_size:
                raise ValueError(
                    f"TrainConfig.entropy_k ({self.entropy_k}) must be smaller than batch_size "
                    f"({self.batch_size})"
                )
        if self.batch_size > self.buffer_capacity:
            raise ValueError(
                f"TrainConfig.batch_size ({self.batch_size}) must be <= buffer_capacity "
                f"({self.buffer_capacity})"
            )
        integer("eval_every", 0)
        integer("first_eval_at", 0)
        integer("eval_episodes", 1)
        integer("eval_first_case", 0)
        if not isinstance(self.out, str) or not self.out:
            raise fail("out", "a non-empty path")
        integer("checkpoint_every", 0)
        for name in ("checkpoint_minutes", "progress_every"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not math.isfinite(v)
                or v < 0
            ):
                raise fail(name, "a finite number >= 0")
        integer("log_every", 1)
        for name in ("tensorboard", "progress", "wait_for_rounds"):
            if not isinstance(getattr(self, name), bool):
                raise fail(name, "a bool")
        integer("torch_threads", 1)
        if not isinstance(self.sac, SACConfig):
            raise fail("sac", "a trainer.sac.SACConfig")
        if not isinstance(self.expert, ExpertConfig):
            raise fail("expert", "a trainer.expert.ExpertConfig")

    # ---------------------------------------------------------------------------------------
    @property
    def initial_random_steps(self) -> int:
        """Transitions collected with uniform random actions (``random_steps`` resolved)."""
        return self.learning_starts if self.random_steps is None else self.random_steps

    def replace(self, **changes: Any) -> TrainConfig:
        """A validated copy with ``changes``; unknown field names raise ValueError."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"TrainConfig: unknown field(s) {unknown}")
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (nested configs as dicts, tuples as lists)."""
        d = asdict(self)
        d["sac"]["hidden_sizes"] = list(self.sac.hidden_sizes)
        if self.snapshot_labels is not None:
            d["snapshot_labels"] = list(self.snapshot_labels)
        return d

    @classmethod
    def from_saved(cls, values: Mapping[str, Any]) -> TrainConfig:
        """A run directory's saved config (``config.json``, a checkpoint's): like
        :meth:`from_dict`, but a field an older trainer did not have takes the value that
        keeps that run's behaviour (no early evaluation) rather than today's default."""
        return cls.from_dict({**_OLD_BEHAVIOUR, **values})

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"TrainConfig: unknown field(s) {unknown}")
        kw = dict(values)
        if "sac" in kw and isinstance(kw["sac"], Mapping):
            # a partial table (a job's config) fills in TrainConfig's SAC, not SACConfig's
            # own defaults (tau and init_alpha differ: what fapl train --help shows)
            default = default_of(next(f for f in fields(cls) if f.name == "sac"))
            kw["sac"] = SACConfig.from_dict({**asdict(default), **kw["sac"]})
        if "expert" in kw and isinstance(kw["expert"], Mapping):
            ek = {f.name for f in fields(ExpertConfig)}
            bad = sorted(set(kw["expert"]) - ek)
            if bad:
                raise ValueError(f"TrainConfig.expert: unknown field(s) {bad}")
            kw["expert"] = ExpertConfig(**kw["expert"])
        return cls(**kw)
