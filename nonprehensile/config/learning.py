"""PPO, the distillation, the network and the training loop (nonprehensile/train/ppo.py, nonprehensile/train/)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from nonprehensile.config.checks import (
    Checked,
    ConfigError,
    check_fraction,
    check_nonnegative,
    check_positive,
    check_range,
)
from nonprehensile.layout import ACTION_DIM, CRITIC_OBS_DIM, NUM_STAGES, OBS_DIM

CRITIC_INPUTS = {"policy": OBS_DIM, "privileged": CRITIC_OBS_DIM}
"""``ppo.critic_obs``: what the critic reads, and its input width."""


@dataclass(frozen=True, kw_only=True)
class PPOConfig(Checked):
    """PPO and the network (paper Tables II and III). The paper's PPO table is blank; the
    defaults are rsl_rl's, except γ."""

    steps_per_env: int = 24
    """Control steps each world runs per iteration (rollout length)."""
    num_epochs: int = 5
    """Passes over one rollout per iteration."""
    num_minibatches: int = 4
    """Minibatches per epoch."""
    gamma: float = 0.999
    """Discount per control step. At 250 Hz, γ = 0.99 looks only 1/(1-γ) = 100 steps = 0.4 s ahead, shorter
    than one hover (250 steps = 1 s) whose completion bonus the policy must work towards. 0.999 looks 1000 steps =
    4 s ahead: the throw-back, which carries the ball to a wind-up pose for about 3 s before it throws (the arm's
    wrist is slow under the paper's law), pays its success 4 s after TB begins, and a stage time-out can cost what
    failing at once costs with a penalty of 10/γ^B = 27 for TB's 1000 steps (0.995 would need 1,490: SPEC section 6,
    property 4). Sessions 1–5 used 0.995 (docs/results.md)."""
    lam: float = 0.95
    """GAE λ."""
    clip_ratio: float = 0.2
    """Clip range of the policy ratio and of the value change."""
    value_coef: float = 1.0
    """Weight of the value loss."""
    clip_value_loss: bool = True
    """Clip the value loss (rsl_rl's ``use_clipped_value_loss``)."""
    learning_rate: float = 1e-3
    """Initial Adam learning rate (the actor's, and the critic's unless ``critic_learning_rate`` is set)."""
    critic_learning_rate: float | None = None
    """The critic's own Adam learning rate, fixed; None: the critic follows the actor's adapted rate (rsl_rl's one
    optimizer). The actor and the critic have an Adam each either way: the critic's warm-up steps the critic alone."""
    critic_obs: str = "privileged"
    """What the critic reads: "privileged", the policy's 52 values plus the stage clocks and the true ball state
    (``layout.CRITIC_OBS``, 67 values; the env's ``critic_obs``), or "policy", the policy's 52 (the paper's, rsl_rl's
    default). The actor reads the 52 either way, so export and deployment do not change (SPEC section 8).
    Checkpoints from before this choice had the policy's critic."""
    adaptive_lr: bool = True
    """Adapt the learning rate to ``desired_kl`` (rsl_rl's "adaptive" schedule) after each minibatch."""
    desired_kl: float = 0.01
    """KL target: above 2× it the learning rate is divided by 1.5, below 1/2 of it multiplied by 1.5."""
    lr_bounds: tuple[float, float] = (1e-5, 1e-2)
    """Range of the adaptive learning rate."""
    cuda_graphs: bool = True
    """On a GPU, capture the policy's rollout step, the returns and each minibatch step as CUDA graphs (one launch
    each instead of hundreds; the same arithmetic). Off: the same operations launched one by one."""
    tf32: bool = True
    """On a GPU, the network's float32 matrix products on TF32 tensor cores (``torch.set_float32_matmul_precision``
    "high": a 10-bit mantissa in the products, float32 sums, as cuDNN's convolutions do by default); off: full
    float32 products ("highest"). It sets PyTorch's process-wide precision when PPO is made; the CPU ignores it."""
    max_grad_norm: float = 1.0
    """Gradients are clipped to this global norm."""
    normalize_advantages: bool = True
    """Normalize the advantages over the whole rollout (zero mean, unit std)."""
    init_std: float = 0.3
    """Initial action standard deviation (actions span [-1, 1]; an action a moves the joint target by
    a·k_a·Δt = 0.072 a rad per control step). Below rsl_rl's 1.0, which moves the tray too much to keep a ball on
    it: docs/results.md, "The action std", has the runs."""
    std_bounds: tuple[float, float] = (0.05, 0.4)
    """The action std is clamped to this range (its log-std parameter too): the surrogate and the entropy bonus
    widen the std early on, and under a bound of 1.0 it grew past what lets a ball rest on the tray
    (docs/results.md, "The action std")."""
    entropy_coef_min: float = 0.001
    """c_min of the dynamic entropy coefficient (paper IV-G): its value at a large std."""
    entropy_coef_max: float = 0.01
    """c_max: its value as the std approaches 0."""
    entropy_std_center: float = 0.75
    """Mean std at which the coefficient is halfway between c_min and c_max."""
    entropy_std_sharpness: float = 10.0
    """Slope of the logistic in the mean std: c = c_min + (c_max - c_min) / (1 + exp(k (std - center)))."""
    entropy_cutoff_iteration: int = 3500
    """The coefficient is 0 for iterations after this one (iterations count from 0)."""
    hidden_sizes: tuple[int, ...] = (256, 128, 64, 64)
    """Hidden layers of the actor and of the critic (ELU)."""
    stage_embedding_size: int = 9
    """Width of the linear embedding of the stage one-hot."""

    def validate(self) -> None:
        for name in ("steps_per_env", "num_epochs", "num_minibatches", "stage_embedding_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"ppo.{name}: must be >= 1, got {getattr(self, name)}")
        check_fraction("ppo.gamma", self.gamma)
        if not 0.0 <= self.lam <= 1.0:
            raise ConfigError(f"ppo.lam: must lie in [0, 1], got {self.lam}")
        for name in ("clip_ratio", "learning_rate", "desired_kl", "max_grad_norm", "init_std"):
            check_positive(f"ppo.{name}", getattr(self, name))
        check_nonnegative("ppo.value_coef", self.value_coef)
        if self.critic_learning_rate is not None:
            check_positive("ppo.critic_learning_rate", self.critic_learning_rate)
        if self.critic_obs not in CRITIC_INPUTS:
            raise ConfigError(f"ppo.critic_obs: one of {', '.join(CRITIC_INPUTS)}, got {self.critic_obs!r}")
        check_range("ppo.lr_bounds", self.lr_bounds, 0.0)
        check_range("ppo.std_bounds", self.std_bounds, 0.0)
        if self.lr_bounds[0] <= 0.0 or self.std_bounds[0] <= 0.0:
            raise ConfigError("ppo.lr_bounds / ppo.std_bounds: the lower bound must be > 0")
        if not self.std_bounds[0] <= self.init_std <= self.std_bounds[1]:
            raise ConfigError(f"ppo.init_std: {self.init_std} lies outside ppo.std_bounds {self.std_bounds}")
        check_range("ppo.entropy_coef_min/max", (self.entropy_coef_min, self.entropy_coef_max), 0.0)
        check_nonnegative("ppo.entropy_std_sharpness", self.entropy_std_sharpness)
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ConfigError(f"ppo.hidden_sizes: need at least one layer, all >= 1, got {self.hidden_sizes}")


BC_TARGETS = ("teacher", "student")
"""``distill.bc_target``: what PPO's behaviour-cloning term after a distillation pulls towards."""


@dataclass(frozen=True, kw_only=True)
class DistillConfig(Checked):
    """``train --teacher``: DAgger distillation of the scripted expert (or of students) into the actor (the student
    acts, the teacher labels every step, the actor's mean regresses on the labels), then PPO kickstarted from the
    student: the critic learns first with the actor held, the action std starts low, and a behaviour-cloning term on
    the teacher's labels is annealed away (nonprehensile/train/distill.py)."""

    iterations: int = 256
    """Iterations of distillation (each one rollout of ``ppo.steps_per_env`` steps); PPO takes over after them."""
    round_iterations: int = 32
    """Iterations of one DAgger round: the worlds run with the round's β, every step labelled, then the student is fit
    to everything labelled so far (``updates_per_round`` Adam steps)."""
    beta_rounds: int = 4
    """The teacher's share β of the executed actions halves each round (1, 1/2, 1/4, …) and is 0 from this round on
    (DAgger: plain cloning of the teacher's own rollouts compounds the student's errors)."""
    buffer_size: int = 1_000_000
    """The labelled observations kept for the regression, the most recent ones (per rank)."""
    batch_size: int = 512
    """Samples of one distillation gradient step."""
    updates_per_round: int = 12000
    """Adam steps on the buffer at the end of each round (about six passes over a full buffer; the shipped policy's
    setting: at 6000 its students threw less precisely, docs/results.md, "Where the student drops the ball")."""
    learning_rate: float = 1e-3
    """Adam's learning rate at the start of each round's fit."""
    learning_rate_final: float = 1e-4
    """… falling to this one by a cosine over the fit (at a constant 1e-3 the student stayed too imprecise to hold the
    ball: H completed from 36% of S starts, against 100% with the decay; docs/results.md, "Distillation: session 7's
    policy")."""
    stage_weights: tuple[float, ...] = (8.0, 1.0, 1.0, 1.0, 1.0, 6.0)
    """Weight of each stage's samples (C, S, H, MT, HT, TB: the stage the observation shows) in the imitation loss
    and in PPO's behaviour-cloning term after it, normalized over the minibatch. The catch pose is what the student
    clones worst; the shipped policy was distilled with these weights: more balls kept to H than with all 1, the throw
    as precise (with 3 on TB it threw less precisely; docs/results.md, "Where the student drops the ball")."""
    critic_warmup_iterations: int = 50
    """PPO's first iterations after distillation update the critic only (the actor held), so that the first policy
    gradients come from a value function fitted to the student's own returns; with ``critic_warmup_ev`` the most
    of them."""
    critic_warmup_ev: float = 0.0
    """0: the warm-up runs ``critic_warmup_iterations``. Above 0: it ends at the first iteration, once the returns'
    horizon has passed, where the critic's explained variance of its targets reaches this (logged as
    ``loss/explained_variance``). The horizon is the episode's time-out in rollouts (``env.termination.
    time_out_steps`` / ``ppo.steps_per_env``, 136 by default): each update fits targets that bootstrap on the critic
    of the update before, so a return travels one rollout back per iteration, and the explained variance alone,
    0.99 within 15 iterations in a run from scratch, ends the warm-up long before a stage's completion bonus has
    reached the stage's onset (49 iterations to TB's, 73 to H's: reference/learner.md)."""
    ppo_init_std: float = 0.1
    """The action std PPO starts from after distillation (the student's mean is already good; a wide std would
    undo it)."""
    ppo_learning_rate: float = 1e-5
    """PPO's learning rate at its first actor update (its adaptive schedule goes on from there; the critic's warm-up
    runs at ``ppo.learning_rate``). Adam's first steps move every weight by about the rate whatever the gradient: at
    PPO's own 1e-3 the first update moved the student's mean by a KL of 23 against the target of 0.01, and the student
    lost the hold (docs/results.md, "The aim judged where the ball goes"; at 1e-5 it still unlearns the throw:
    "Where the student drops the ball")."""
    bc_coef: float = 1.0
    """Weight of the behaviour-cloning term (mean squared error of the actor's mean to the teacher's label) in the
    PPO loss when PPO starts; annealed linearly to 0 over ``bc_anneal_iterations``."""
    bc_anneal_iterations: int = 500
    """PPO iterations over which the behaviour-cloning term goes to 0 (counted after the critic's warm-up)."""
    bc_target: str = "teacher"
    """What the behaviour-cloning term pulls the actor's mean towards: "teacher", the teacher's label of each
    observation; "student", the student as PPO found it (a frozen copy of the actor taken at the term's first step,
    kept in the checkpoint): an anchor on what the distillation learnt while PPO improves the rest, weighed by
    ``stage_weights`` (H above all, for instance), without the teacher in the loop. With the expert labelling every
    step PPO ran 97,000-114,000 env steps/s at 4096 worlds on one H200, without it 400,000-560,000
    (docs/results.md, "PPO at 4096 worlds")."""

    def validate(self) -> None:
        for name in ("iterations", "round_iterations", "buffer_size", "batch_size", "updates_per_round"):
            if getattr(self, name) < 1:
                raise ConfigError(f"distill.{name}: must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.critic_warmup_ev < 1.0:
            raise ConfigError(f"distill.critic_warmup_ev: must lie in [0, 1), got {self.critic_warmup_ev}")
        for name in ("beta_rounds", "critic_warmup_iterations", "bc_anneal_iterations"):
            if getattr(self, name) < 0:
                raise ConfigError(f"distill.{name}: must be >= 0, got {getattr(self, name)}")
        check_positive("distill.learning_rate", self.learning_rate)
        check_positive("distill.learning_rate_final", self.learning_rate_final)
        check_positive("distill.ppo_init_std", self.ppo_init_std)
        check_positive("distill.ppo_learning_rate", self.ppo_learning_rate)
        check_nonnegative("distill.bc_coef", self.bc_coef)
        if self.bc_target not in BC_TARGETS:
            raise ConfigError(f"distill.bc_target: use {' or '.join(BC_TARGETS)}, got {self.bc_target!r}")
        if len(self.stage_weights) != NUM_STAGES or min(self.stage_weights) < 0.0 or max(self.stage_weights) <= 0.0:
            raise ConfigError(
                f"distill.stage_weights: need {NUM_STAGES} weights >= 0, not all 0, got {self.stage_weights}"
            )


TEACHERS = ("expert",)
"""The scripted teachers ``train --teacher`` takes: the expert of all six stages (``nonprehensile.policies.expert``);
anything else it takes as student checkpoints (``policies.StudentEnsemble``)."""


@dataclass(frozen=True, kw_only=True)
class NetworkSpec:
    """What a checkpoint must match to be loaded into a network: sizes and the fixed choices of Table II."""

    obs_dim: int = OBS_DIM
    critic_obs_dim: int = OBS_DIM
    """The critic's input width (``CRITIC_INPUTS``); a record without it is from the policy-input critic."""
    action_dim: int = ACTION_DIM
    num_stages: int = NUM_STAGES
    stage_embedding_size: int = 9
    hidden_sizes: tuple[int, ...] = (256, 128, 64, 64)
    activation: str = "elu"
    actor_output: str = "softsign"

    @classmethod
    def from_config(cls, cfg: PPOConfig) -> NetworkSpec:
        return cls(stage_embedding_size=cfg.stage_embedding_size, hidden_sizes=tuple(cfg.hidden_sizes),
                   critic_obs_dim=CRITIC_INPUTS[cfg.critic_obs])  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> NetworkSpec:
        d = dict(d)
        d["hidden_sizes"] = tuple(d["hidden_sizes"])
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, kw_only=True)
class RunnerConfig(Checked):
    """The training loop around PPO: length, checkpoints, logging."""

    num_iterations: int = 5000
    """Iterations a run trains for in total (a resumed run counts the iterations it already has)."""
    save_interval: int = 100
    """A checkpoint every this many iterations, and one at the end."""
    log_root: str = "runs"
    """Folder holding one folder per run (``<log_root>/<run-name>/``)."""
    print_interval: int = 10
    """When the console is not a terminal (a log file), one progress line every this many iterations."""

    def validate(self) -> None:
        for name in ("num_iterations", "save_interval", "print_interval"):
            if getattr(self, name) < 1:
                raise ConfigError(f"runner.{name}: must be >= 1, got {getattr(self, name)}")
        if not self.log_root:
            raise ConfigError("runner.log_root: must not be empty")
