"""Typed training configuration (conf/config.yaml and its groups), checked before any work."""

from __future__ import annotations

import dataclasses
import datetime
import importlib.util
import math
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

import torch
from hydra.utils import get_class
from omegaconf import DictConfig, OmegaConf

from flock_torchrl.algorithms.common import Algorithm, AlgorithmConfigError, build_config
from flock_torchrl.fields import check_fields, instance_values
from flock_torchrl.policies import POLICY_NAMES
from flock_torchrl.task import TaskConfig, TaskConfigError

TRAINING_SEED_LIMIT = 1_000_000  # evaluation layouts use seeds from here up
# experiment.eval_on: with env.collision_margin | without | without, at every M of the protocol
EVAL_ON = ("training", "task", "protocol")
RESTART_SEED_STRIDE = 100_000  # attempt k of a run with seed S trains with seed S + k * stride


def attempt_seed(seed: int, restarts: int) -> int:
    """The training seed of a run with `seed` after `restarts` restarts."""
    return seed + RESTART_SEED_STRIDE * restarts


class TrainConfigError(ValueError):
    """A training setting has a value the run cannot start with."""


ENV_TASK_KEYS = ("n_agents", "n_obstacles", "crash_on_collision")  # set by env.<key>, not env.task


@dataclass
class EnvConfig:
    """conf/env/*.yaml: the training task."""

    n_agents: int = 6
    n_obstacles: int = 6
    num_envs: int = 64  # B, episodes collected at once
    history_length: int = 4  # steps of s_c in ("agents", "neighbour_history")
    neighbour_history: str = "frames"  # frames (each step's nearest) | tracks (envs/history.py)
    crash_on_collision: bool = False  # training option; evaluation always crashes
    crash_on_after_frames: int | None = None  # curriculum: crashes switch on from this frame
    # training option: training and validation collide at d1 + this and d3 + this; the final
    # evaluation and flock-eval keep the task's d1 and d3
    collision_margin: float = 0.0
    task: dict[str, Any] = field(default_factory=dict)  # other TaskConfig fields
    kind: str = "flocking"  # flocking (FlockingEnv) | pettingzoo (our ParallelEnv) | vmas
    scenario: str | None = None  # kind=vmas: the VMAS scenario, e.g. navigation
    max_steps: int = 100  # kind=vmas: episode length
    scenario_kwargs: dict[str, Any] = field(default_factory=dict)  # kind=vmas: scenario args

    def task_config(self) -> TaskConfig:
        """The task the policy is trained for: `task` with N, M and the crash setting."""
        clash = sorted(set(self.task) & set(ENV_TASK_KEYS))
        if clash:
            raise TrainConfigError(f"env.task.{clash[0]}={self.task[clash[0]]!r}: set "
                                   f"env.{clash[0]} instead (it overrides env.task)")
        try:
            return TaskConfig().replace(**{**self.task, "n_agents": self.n_agents,
                                           "n_obstacles": self.n_obstacles,
                                           "crash_on_collision": self.crash_on_collision})
        except TaskConfigError as error:
            raise TrainConfigError(f"env: {error}") from error

    def training_task(self) -> TaskConfig:
        """The task training and validation fly: `task_config()` with the collision margin."""
        task = self.task_config()
        if not self.collision_margin:
            return task
        try:
            return task.replace(d1=task.d1 + self.collision_margin,
                                d3=task.d3 + self.collision_margin)
        except TaskConfigError as error:
            raise TrainConfigError(f"env.collision_margin={self.collision_margin!r}: "
                                   f"{error}") from error


@dataclass
class ExperimentConfig:
    """conf/experiment/*.yaml: budget, optimization, evaluation and checkpoint cadence."""

    total_frames: int = 1_000_000  # env frames (one frame: one step of one episode)
    max_wall_minutes: float | None = None  # stop earlier once this much training time passed
    stop_after_frames: int | None = None  # end this invocation here; the run stays resumable
    stop_without_arrival_frames: int | None = None  # stop a run no training arrival reached by here
    restart_without_onset_frames: int | None = None  # new attempt if no onset_f1 by here
    onset_f1: float = 0.1  # the F1 of a periodic evaluation that counts as the onset of learning
    max_restarts: int = 1  # attempts after the first, at most
    frames_per_batch: int = 1024  # frames per collection, a multiple of env.num_envs
    updates_per_batch: int = 8  # optimizer updates after each collection
    warmup_frames: int = 4096  # frames collected before the first update
    batch_size: int = 500  # agent transitions per update (paper: 500)
    buffer_size: int = 100_000  # agent transitions kept (paper: 1e5)
    gamma: float = 0.9  # discount (paper: 0.9)
    actor_lr: float = 1e-3  # (paper: 1e-3)
    critic_lr: float = 5e-3  # (paper: 5e-3)
    lr_end_fraction: float = 1.0  # learning rates fall linearly to this fraction at total_frames
    tau: float = 0.01  # soft target update (paper: 0.01)
    max_grad_norm: float | None = 10.0  # gradient clipping; null: none
    collector_workers: int = 1  # > 1: torchrl MultiSyncCollector, env.num_envs episodes each
    eval_every_frames: int = 50_000  # periodic evaluation cadence
    # episodes of each periodic evaluation at M = env.n_obstacles (eval_on=protocol: in all)
    eval_episodes: int = 100
    eval_seed: int = 2_000_000  # layout seed of the periodic evaluation
    # the periodic evaluation flies the training task (env.collision_margin included), the
    # task itself as flock-eval does, or the task at every M of final_eval_obstacles (an equal
    # share of eval_episodes each); the best actor is chosen on it
    eval_on: str = "training"
    checkpoint_every_frames: int = 50_000
    keep_checkpoints: int = 3  # the newest k are kept
    final_eval: bool = True  # run flock-eval on the trained policy at the end
    select_best: bool = True  # evaluate the periodic evaluation's best actor, not the last
    # the best actor: the best F1 among periodic evaluations with F7 <= this, when any has
    # (else the best of all); null: of all
    select_best_max_f7: float | None = None
    # with it: an evaluation counts as within the F7 limit only with F1 >= this too; null: any F1
    select_best_min_f1: float | None = None
    final_eval_episodes: int = 500
    final_eval_obstacles: list[int] = field(default_factory=lambda: [5, 6, 7, 8, 9, 10])
    final_eval_compare: list[str] = field(default_factory=lambda: ["apf_tight", "apf_spread"])


@dataclass
class LoggerConfig:
    """conf/logger/*.yaml: torchrl loggers the run writes to."""

    backends: list[str] = field(default_factory=lambda: ["csv"])  # csv, tensorboard, wandb, mlflow
    project: str = "flock_torchrl"  # wandb / mlflow project name


@dataclass
class TrainConfig:
    """conf/config.yaml."""

    env: EnvConfig = field(default_factory=EnvConfig)
    algo: dict[str, Any] = field(default_factory=dict)  # _target_, name and the algorithm's fields
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    seed: int = 0
    device: str = "cpu"
    threads: int = 1
    resume: str | None = None  # a run folder or checkpoint to continue
    init_from: str | None = None  # a run folder or checkpoint whose networks a new run starts from
    ddpg_checkpoint: str | None = None  # a DDPG run to compare with in the final evaluation
    check_only: bool = False  # check the settings (every job of a sweep) and exit, training nothing

    @property
    def algo_name(self) -> str:
        return str(self.algo.get("name", self.algo.get("_target_", "algo")))

    def algorithm_class(self) -> type[Algorithm]:
        target = self.algo.get("_target_")
        if not target:
            raise TrainConfigError("algo._target_ must name an Algorithm class")
        try:
            cls = get_class(target)
        except Exception as error:
            raise TrainConfigError(f"algo._target_={target!r} cannot be imported: {error}") \
                from error
        if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
            raise TrainConfigError(f"algo._target_={target!r} is not an Algorithm subclass")
        return cls

    def algorithm_config(self):
        values = {k: v for k, v in self.algo.items() if k not in ("_target_", "name")}
        try:
            return build_config(self.algorithm_class().config_class, values)
        except AlgorithmConfigError as error:
            raise TrainConfigError(str(error)) from error

    def validate(self, run_inputs: bool = True) -> "TrainConfig":
        """Raise `TrainConfigError` naming the first bad setting; return self. `run_inputs`:
        also what starting the run needs (init_from's checkpoint, ddpg_checkpoint, the logger
        packages); false for the saved config of a trained policy, which only builds it."""
        exp, env = self.experiment, self.env
        check_fields(TrainConfig, instance_values(self), TrainConfigError)
        if not (isinstance(env.collision_margin, (int, float))
                and 0 <= env.collision_margin < math.inf):
            raise TrainConfigError(f"env.collision_margin={env.collision_margin!r} must be a "
                                   f"finite number >= 0")
        self.env.training_task()
        self.algorithm_config()
        positive = {"env.num_envs": env.num_envs, "env.history_length": env.history_length,
                    "experiment.total_frames": exp.total_frames,
                    "experiment.frames_per_batch": exp.frames_per_batch,
                    "experiment.batch_size": exp.batch_size,
                    "experiment.buffer_size": exp.buffer_size,
                    "experiment.eval_every_frames": exp.eval_every_frames,
                    "experiment.eval_episodes": exp.eval_episodes,
                    "experiment.checkpoint_every_frames": exp.checkpoint_every_frames,
                    "experiment.keep_checkpoints": exp.keep_checkpoints,
                    "experiment.final_eval_episodes": exp.final_eval_episodes, "threads": self.threads}
        for name, value in positive.items():
            if value < 1:
                raise TrainConfigError(f"{name}={value!r} must be >= 1")
        self._validate_env_kind()
        if exp.collector_workers < 1:
            raise TrainConfigError(f"experiment.collector_workers={exp.collector_workers!r} "
                                   f"must be >= 1")
        if exp.collector_workers > 1:
            if exp.frames_per_batch % (exp.collector_workers * env.num_envs):
                raise TrainConfigError(
                    f"experiment.frames_per_batch={exp.frames_per_batch} must be a multiple of "
                    f"experiment.collector_workers x env.num_envs = "
                    f"{exp.collector_workers * env.num_envs}")
            if env.crash_on_after_frames is not None:
                raise TrainConfigError("env.crash_on_after_frames needs "
                                       "experiment.collector_workers=1 (the envs live in the "
                                       "worker processes)")
        non_negative = {"experiment.updates_per_batch": exp.updates_per_batch,
                        "experiment.warmup_frames": exp.warmup_frames}
        for name, value in non_negative.items():
            if value < 0:
                raise TrainConfigError(f"{name}={value!r} must be >= 0")
        self._validate_buffer()
        if exp.warmup_frames > exp.total_frames:
            raise TrainConfigError(f"experiment.warmup_frames={exp.warmup_frames} is above "
                                   f"experiment.total_frames={exp.total_frames}: no update "
                                   f"would run")
        if exp.frames_per_batch % env.num_envs:
            raise TrainConfigError(f"experiment.frames_per_batch={exp.frames_per_batch} must be "
                                   f"a multiple of env.num_envs={env.num_envs}")
        for name in ("actor_lr", "critic_lr", "tau"):
            value = getattr(exp, name)
            if not 0 < value <= 1:
                raise TrainConfigError(f"experiment.{name}={value!r} must be in (0, 1]")
        if not 0 <= exp.lr_end_fraction <= 1:
            raise TrainConfigError(f"experiment.lr_end_fraction={exp.lr_end_fraction!r} must be "
                                   f"in [0, 1]")
        if not 0 <= exp.gamma < 1:
            raise TrainConfigError(f"experiment.gamma={exp.gamma!r} must be in [0, 1)")
        if env.crash_on_after_frames is not None and env.crash_on_after_frames < 0:
            raise TrainConfigError(f"env.crash_on_after_frames={env.crash_on_after_frames!r} "
                                   f"must be >= 0 or null")
        if self.init_from is not None and self.resume is not None:
            raise TrainConfigError(f"init_from={self.init_from!r} starts a new run and resume="
                                   f"{self.resume!r} continues one: give one of them")
        if run_inputs and self.init_from is not None and self.resume is None:
            self._validate_init_from()
        if exp.max_grad_norm is not None and not exp.max_grad_norm > 0:
            raise TrainConfigError(f"experiment.max_grad_norm={exp.max_grad_norm!r} must be > 0 "
                                   f"or null")
        if exp.stop_after_frames is not None and exp.stop_after_frames < 1:
            raise TrainConfigError(f"experiment.stop_after_frames={exp.stop_after_frames!r} "
                                   f"must be >= 1 or null")
        if exp.stop_without_arrival_frames is not None and exp.stop_without_arrival_frames < 1:
            raise TrainConfigError(f"experiment.stop_without_arrival_frames="
                                   f"{exp.stop_without_arrival_frames!r} must be >= 1 or null")
        if exp.restart_without_onset_frames is not None:
            self._validate_restarts()
        if exp.eval_on not in EVAL_ON:
            raise TrainConfigError(f"experiment.eval_on={exp.eval_on!r} must be one of "
                                   f"{', '.join(EVAL_ON)}")
        counts = exp.final_eval_obstacles
        if exp.eval_on == "protocol" and (not counts or exp.eval_episodes % len(counts)):
            raise TrainConfigError(f"experiment.eval_episodes={exp.eval_episodes} must be a "
                                   f"multiple of the {len(counts)} counts of experiment."
                                   f"final_eval_obstacles={counts!r} with experiment.eval_on="
                                   f"protocol (an equal share at each M)")
        max_f7 = exp.select_best_max_f7
        if max_f7 is not None and not 0 < max_f7 < math.inf:
            raise TrainConfigError(f"experiment.select_best_max_f7={max_f7!r} must be a finite "
                                   f"distance > 0 or null")
        if max_f7 is not None and env.kind == "vmas":
            raise TrainConfigError(f"experiment.select_best_max_f7={max_f7!r} reads the flocking "
                                   f"task's F7; env.kind=vmas has none")
        min_f1 = exp.select_best_min_f1
        if min_f1 is not None and not 0 < min_f1 <= 1:
            raise TrainConfigError(f"experiment.select_best_min_f1={min_f1!r} must be in (0, 1] "
                                   f"or null")
        if min_f1 is not None and max_f7 is None:
            raise TrainConfigError(f"experiment.select_best_min_f1={min_f1!r} qualifies "
                                   f"experiment.select_best_max_f7, which is null")
        if exp.max_wall_minutes is not None and exp.max_wall_minutes <= 0:
            raise TrainConfigError(f"experiment.max_wall_minutes={exp.max_wall_minutes!r} "
                                   f"must be > 0 or null")
        if not 0 <= self.seed < TRAINING_SEED_LIMIT:
            raise TrainConfigError(f"seed={self.seed!r} must be in [0, {TRAINING_SEED_LIMIT}): "
                                   f"evaluation layouts use the seeds above")
        if any(m < 0 for m in exp.final_eval_obstacles):
            raise TrainConfigError(f"experiment.final_eval_obstacles="
                                   f"{exp.final_eval_obstacles!r} must be counts >= 0")
        unknown = [p for p in exp.final_eval_compare if p not in POLICY_NAMES]
        if unknown:
            raise TrainConfigError(f"experiment.final_eval_compare has unknown policies "
                                   f"{unknown}; known: {list(POLICY_NAMES)}")
        known_loggers = {"csv", "tensorboard", "wandb", "mlflow"}
        if set(self.logger.backends) - known_loggers:
            raise TrainConfigError(f"logger.backends={self.logger.backends!r}: known are "
                                   f"{sorted(known_loggers)}")
        for backend, module in LOGGER_MODULES.items() if run_inputs else ():
            if backend in self.logger.backends and importlib.util.find_spec(module) is None:
                raise TrainConfigError(f"logger.backends={self.logger.backends!r}: {backend} "
                                       f"needs the package {module!r}, which is not installed")
        try:
            device = torch.device(self.device)
        except RuntimeError as error:
            raise TrainConfigError(f"device={self.device!r} is not a torch device") from error
        if device.type == "cuda" and not torch.cuda.is_available():
            raise TrainConfigError(f"device={self.device!r} but no CUDA device is available")
        if exp.final_eval and env.kind != "vmas":
            self._validate_final_eval(run_inputs)
        return self

    def _validate_buffer(self) -> None:
        exp = self.experiment
        if self.algorithm_class().on_policy:  # each batch's steps replace the buffer's content
            if exp.buffer_size < exp.frames_per_batch:
                raise TrainConfigError(f"experiment.buffer_size={exp.buffer_size} is below "
                                       f"experiment.frames_per_batch={exp.frames_per_batch}: "
                                       f"{self.algo_name} would drop part of every batch")
        elif exp.buffer_size < exp.batch_size:
            raise TrainConfigError(f"experiment.buffer_size={exp.buffer_size} is below "
                                   f"experiment.batch_size={exp.batch_size}: an update's sample "
                                   f"would not fit in the buffer")

    def _validate_init_from(self) -> None:
        from flock_torchrl.checkpoint import find_checkpoint, read_saved_config

        try:
            saved = read_saved_config(find_checkpoint(self.init_from))
        except FileNotFoundError as error:
            raise TrainConfigError(f"init_from={self.init_from!r}: {error}") from error
        theirs, ours = saved["algo"], self.algo
        pairs = [(f"algo.{key}", theirs.get(key), ours.get(key)) for key in ("_target_", "actor")]
        network, own_network = theirs.get("network") or {}, ours.get("network") or {}
        pairs += [(f"algo.network.{key}", network[key], own_network[key])
                  for key in sorted(set(network) & set(own_network))]
        for key, saved_value, value in pairs:
            if saved_value != value:
                raise TrainConfigError(f"init_from={self.init_from!r} was trained with "
                                       f"{key}={saved_value!r}, this run has {value!r}: the "
                                       f"networks must match")

    def _validate_final_eval(self, run_inputs: bool) -> None:
        """The evaluation the run ends with, checked now rather than after training."""
        from flock_torchrl.evaluate import EvalConfigError, final_eval_config, names_a_policy

        extra = self.ddpg_checkpoint
        if run_inputs and extra is not None and not names_a_policy(extra):
            raise TrainConfigError(f"ddpg_checkpoint={extra!r} names no run, checkpoint or "
                                   f"policy that exists")
        try:
            final_eval_config(self, "policy.pt").validate()
        except EvalConfigError as error:
            raise TrainConfigError(f"the final evaluation (experiment.final_eval_*, "
                                   f"env.n_agents, env.task): {error}") from error

    def _validate_restarts(self) -> None:
        exp = self.experiment
        limit = exp.restart_without_onset_frames  # at or past total_frames: never restarts
        if limit < 1:
            raise TrainConfigError(f"experiment.restart_without_onset_frames={limit!r} must be "
                                   f">= 1 or null")
        if limit < min(exp.eval_every_frames, exp.total_frames):
            raise TrainConfigError(f"experiment.restart_without_onset_frames={limit} comes before "
                                   f"the first periodic evaluation (experiment.eval_every_frames="
                                   f"{exp.eval_every_frames}), which is what sees an onset")
        if not 0 < exp.onset_f1 <= 1:
            raise TrainConfigError(f"experiment.onset_f1={exp.onset_f1!r} must be in (0, 1]")
        if exp.max_restarts < 1:
            raise TrainConfigError(f"experiment.max_restarts={exp.max_restarts!r} must be >= 1 "
                                   f"(experiment.restart_without_onset_frames=null restarts "
                                   f"never)")
        last_seed = attempt_seed(self.seed, exp.max_restarts)
        if last_seed >= TRAINING_SEED_LIMIT:
            raise TrainConfigError(f"experiment.max_restarts={exp.max_restarts!r} with seed="
                                   f"{self.seed}: attempt {exp.max_restarts} would train with "
                                   f"seed {last_seed}, not below {TRAINING_SEED_LIMIT} (experiment."
                                   f"restart_without_onset_frames=null restarts never)")
        if self.env.kind == "vmas":
            raise TrainConfigError(f"experiment.restart_without_onset_frames={limit} watches the "
                                   f"flocking task's F1; env.kind=vmas has none")

    def _validate_env_kind(self) -> None:
        from flock_torchrl.envs.factory import KINDS
        from flock_torchrl.envs.history import HISTORY_KINDS

        env = self.env
        if env.kind not in KINDS:
            raise TrainConfigError(f"env.kind={env.kind!r} is not one of {list(KINDS)}")
        if env.neighbour_history not in HISTORY_KINDS:
            raise TrainConfigError(f"env.neighbour_history={env.neighbour_history!r} is not one "
                                   f"of {list(HISTORY_KINDS)}")
        if env.kind == "vmas":
            if not env.scenario:
                raise TrainConfigError("env.kind=vmas needs env.scenario (e.g. navigation)")
            if env.max_steps < 1:
                raise TrainConfigError(f"env.max_steps={env.max_steps!r} must be >= 1")
        if env.kind == "vmas" and env.collision_margin:
            raise TrainConfigError(f"env.collision_margin={env.collision_margin!r} widens the "
                                   f"flocking task's collision distances; env.kind=vmas has its "
                                   f"scenario's own")
        if env.kind != "flocking":
            if self.algo.get("actor") == "bcddpg":
                raise TrainConfigError(
                    f"algo.actor=bcddpg reads the flocking task's observation blocks and "
                    f"neighbour history, which env.kind={env.kind!r} does not provide; use "
                    f"algo.actor=mlp")
            if env.crash_on_after_frames is not None:
                raise TrainConfigError(f"env.crash_on_after_frames applies to env.kind=flocking "
                                       f"only, not {env.kind!r}")
            if self.experiment.stop_without_arrival_frames is not None:
                raise TrainConfigError(f"experiment.stop_without_arrival_frames counts the "
                                       f"arrivals of env.kind=flocking only, not {env.kind!r}")
        slow_free = self.algo.get("action_penalty_slow_free")
        if slow_free is not None:
            mode = env.task_config().action_mode if env.kind == "flocking" else None
            if mode != "heading":
                raise TrainConfigError(
                    f"algo.action_penalty_slow_free={slow_free} treats action 0 as the speed of "
                    f"the flocking task's heading mode; here env.kind={env.kind!r}"
                    + ("" if mode is None else f", action_mode={mode!r}"))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# settings a resume may change: those of the invocation come from its command line (or their
# defaults; a resume of a run stopped without arrivals goes on); those of the run keep their
# saved values unless its command line gives them
RESUME_INVOCATION = ("experiment.stop_after_frames", "experiment.stop_without_arrival_frames",
                     "threads")
RESUME_RUN = ("experiment.max_wall_minutes", "experiment.final_eval", "experiment.select_best")
RESUME_OVERRIDABLE = (*RESUME_INVOCATION, *RESUME_RUN)
LOGGER_MODULES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def check_resume_overrides(resume: str, overrides: list[str]) -> None:
    """Name the command-line overrides a resume would ignore: it continues the run's saved config
    and takes only `RESUME_OVERRIDABLE` (and Hydra's own settings) from its command line."""
    taken = (*RESUME_OVERRIDABLE, "resume", "check_only")
    ignored = [o for o in overrides
               if (key := override_key(o)) not in taken
               and not key.startswith("hydra")]
    if ignored:
        raise TrainConfigError(f"resume={resume!r} continues the run as it was configured; "
                               f"{ignored} would be ignored. A resume may change only "
                               f"{list(RESUME_OVERRIDABLE)}")


def train_config_from_hydra(cfg: DictConfig | dict, run_inputs: bool = True) -> TrainConfig:
    """Check a composed Hydra config against the `TrainConfig` schema and validate it
    (`TrainConfig.validate`)."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(TrainConfig), cfg)
        config = OmegaConf.to_object(merged)
    except Exception as error:  # omegaconf's errors name the key and the value
        raise TrainConfigError(str(error)) from error
    return config.validate(run_inputs)


def override_key(override: str) -> str:
    """The dotted key a command-line override sets (`key=v`, `+key=v`, `~key`)."""
    return override.lstrip("+~").split("=", 1)[0]


def resumed_config(saved: dict[str, Any], requested: TrainConfig,
                   given: Collection[str] = ()) -> TrainConfig:
    """The saved config of a run, with the settings a resume may change taken from `requested`:
    the invocation's (`RESUME_INVOCATION`) always, the run's (`RESUME_RUN`) where the resume's
    command line gives them (`given`, dotted keys); everything else stays as the run started."""
    config = train_config_from_hydra(saved, run_inputs=False)
    for dotted in (*RESUME_INVOCATION, *(key for key in RESUME_RUN if key in given)):
        *parents, leaf = dotted.split(".")
        source, target = requested, config
        for name in parents:
            source, target = getattr(source, name), getattr(target, name)
        setattr(target, leaf, getattr(source, leaf))
    config.resume = requested.resume
    return config.validate()


def resume_record_dir(resume: str | None, default: str) -> str:
    """flock-train's `hydra.run.dir`: `default` for a new run; for a resume, a folder inside the
    run it continues (`<run>/resumes/<time>`), where Hydra keeps that invocation's config and
    log, rather than an empty dated folder beside the runs."""
    if not resume:
        return default
    from flock_torchrl.checkpoint import run_folder

    try:
        run_dir = run_folder(resume)
    except FileNotFoundError:  # the resume's own check names it
        return default
    return str(run_dir / "resumes" / datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S"))


OmegaConf.register_new_resolver("resume_record_dir", resume_record_dir, replace=True)
