"""The training loop shared by every algorithm: collect, store, update, evaluate, checkpoint."""

from __future__ import annotations

import functools
import math
import signal
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from tqdm import tqdm

from flock_torchrl.algorithms.common import TrainingHyperparameters
from flock_torchrl.config import TrainConfig, TrainConfigError, attempt_seed
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.envs.factory import env_info_for, make_training_env
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.rollout import fly_episodes, layouts_td, mixed_layouts_td
from flock_torchrl.run_logger import RunLogger


BEST_POLICY = "policy_best.pt"  # the periodic evaluation's highest F1 (within select_best_max_f7)
BEST_F1_POLICY = "policy_best_f1.pt"  # with experiment.select_best_max_f7: the highest F1 of all
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # checkpoint and stop the run


class TrainingDivergedError(RuntimeError):
    """A loss became NaN or infinite; the run stopped and its last good checkpoint is kept."""


class Experiment:
    """One training run of `cfg` writing into `run_dir` (logs, checkpoints, policy, report)."""

    def __init__(self, cfg: TrainConfig, run_dir: Path):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.device = torch.device(cfg.device)
        self.task = cfg.env.training_task()
        exp = cfg.experiment
        self.flocking = cfg.env.kind == "flocking"  # FlockingEnv itself, not a foreign env
        self.workers = exp.collector_workers
        # exact resume needs the env's episodes in this process
        self.exact_resume = self.flocking and self.workers == 1
        self._build_learner(cfg.seed, exp.total_frames)
        validated = self.task if exp.eval_on == "training" else cfg.env.task_config()
        self.eval_task = validated.replace(crash_on_collision=True)
        if exp.eval_on == "protocol":
            self.eval_task = self.eval_task.replace(n_obstacles=max(exp.final_eval_obstacles))
            self.eval_layouts = mixed_layouts_td(self.eval_task, exp.final_eval_obstacles,
                                                 exp.eval_episodes, exp.eval_seed, self.device)
        else:
            self.eval_layouts = layouts_td(self.eval_task, exp.eval_episodes, exp.eval_seed,
                                           self.device)
        self.counters = {"frames": 0, "updates": 0, "batches": 0, "train_seconds": 0.0,
                         "last_eval_frames": 0, "last_checkpoint_frames": 0, "train_arrivals": 0,
                         "restarts": 0, "attempt_start_frames": 0, "attempt_onset": False}
        self.logger = RunLogger(self.run_dir / "logs", cfg.logger,
                                None if cfg.resume else cfg.to_dict())
        self._stop_signal: str | None = None

    def _build_learner(self, seed: int, total_frames: int) -> None:
        """The env, algorithm, collector and replay buffer of one attempt, as a new run with
        `seed` and `total_frames` builds them (torch's global RNG seeded with `seed` before)."""
        cfg, exp = self.cfg, self.cfg.experiment
        self.env = make_training_env(cfg.env, self.task, seed, self.device)
        env_info = env_info_for(cfg, self.env)
        hparams = TrainingHyperparameters(gamma=exp.gamma, actor_lr=exp.actor_lr,
                                          critic_lr=exp.critic_lr, tau=exp.tau,
                                          total_frames=total_frames,
                                          max_grad_norm=exp.max_grad_norm)
        self.algorithm = cfg.algorithm_class()(cfg.algorithm_config(), env_info, hparams,
                                               self.device)
        if exp.lr_end_fraction != 1.0:
            try:
                self.algorithm.set_learning_rate_scale(1.0)
            except NotImplementedError as error:
                raise TrainConfigError(f"experiment.lr_end_fraction={exp.lr_end_fraction}: "
                                       f"{error}") from error
        if self.workers == 1:
            self.collector = Collector(self.env, self.algorithm.exploration_policy,
                                       frames_per_batch=exp.frames_per_batch, total_frames=-1,
                                       device=self.device,
                                       # the neighbour window is the env's (CatFrames); no primer
                                       auto_register_policy_transforms=False)
        else:
            make_env = functools.partial(make_training_env, cfg.env, self.task, seed,
                                         cfg.device)
            self.collector = MultiSyncCollector(
                [make_env] * self.workers, self.algorithm.exploration_policy,
                frames_per_batch=exp.frames_per_batch, total_frames=-1, device=self.device,
                cat_results=0)  # batch [workers x num_envs, T]
            self.collector.set_seed(seed)
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(exp.buffer_size, device=self.device),
            sampler=SamplerWithoutReplacement() if self.algorithm.on_policy else None,
            batch_size=exp.batch_size)
        self.running_return = torch.zeros(self.workers * cfg.env.num_envs, device=self.device)

    def start_attempt(self, restarts: int, start_frames: int) -> None:
        """Replace the learner by a new one, as `flock-train seed=<attempt_seed(seed, restarts)>
        experiment.total_frames=<total - start_frames>` would start it: new networks,
        optimizers, noise, buffer, env episodes, evaluation cadence and best policy; the run's
        frame count, logs and wall budget go on."""
        self.collector.shutdown()
        seed = attempt_seed(self.cfg.seed, restarts)
        torch.manual_seed(seed)
        self._build_learner(seed, self.cfg.experiment.total_frames - start_frames)
        self.counters.update(restarts=restarts, attempt_start_frames=start_frames,
                             attempt_onset=False, train_arrivals=0,
                             last_eval_frames=start_frames)  # evaluations at its own cadence
        for key in ("best_eval_score", "best_eval_tight", "best_eval_frames", "best_f1_score",
                    "best_f1_frames"):  # the best policies are the attempt's
            self.counters.pop(key, None)

    def attempt_frames(self) -> int:
        """Frames of the current attempt (all of the run's when it never restarted)."""
        return self.counters["frames"] - self.counters["attempt_start_frames"]

    # ------------------------------------------------------------------ loop
    def train(self, stop_after_frames: int | None = None) -> dict:
        """Train until the frame or wall budget is spent (or a signal); checkpoint; return stats."""
        from flock_torchrl.checkpoint import RunCheckpointer

        exp, counters = self.cfg.experiment, self.counters
        checkpointer = RunCheckpointer(self)
        budget_s = math.inf if exp.max_wall_minutes is None else 60 * exp.max_wall_minutes
        stop_at = exp.total_frames if stop_after_frames is None else min(exp.total_frames,
                                                                         stop_after_frames)
        last = {}
        batches = iter(self.collector)
        progress = tqdm(total=exp.total_frames, initial=counters["frames"], unit="frame",
                        desc=f"flock-train {self.cfg.algo_name}", dynamic_ncols=True)
        previous = {s: signal.signal(s, self._on_signal) for s in STOP_SIGNALS}
        try:
            while (counters["frames"] < stop_at and counters["train_seconds"] < budget_s
                   and self._stop_signal is None):
                start = time.perf_counter()
                self._apply_crash_curriculum()
                batch = next(batches)
                stats = self._learn_from(batch, checkpointer)
                self._check_arrivals()
                if counters["frames"] - counters["last_eval_frames"] >= exp.eval_every_frames:
                    stats.update(self.evaluate_now())
                if self._restart_without_onset():
                    batches = iter(self.collector)
                    stats["restarts"] = counters["restarts"]
                counters["train_seconds"] += time.perf_counter() - start
                stats["train_seconds"] = counters["train_seconds"]
                self.logger.log(stats, counters["frames"])
                last.update(stats)
                progress.update(batch.numel())
                progress.set_postfix(self._postfix(last), refresh=False)
                if (counters["frames"] - counters["last_checkpoint_frames"]
                        >= exp.checkpoint_every_frames):
                    checkpointer.save()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            progress.close()
        checkpointer.save()
        self.collector.shutdown()
        if (note := self._early_tight_actor_note()) is not None:
            tqdm.write(note)
        return {**last, **counters, "stopped_by": self._stop_signal}

    def _early_tight_actor_note(self) -> str | None:
        """The F7 limit's hazard, named: `policy_best.pt` kept for its F7 from an evaluation below
        `experiment.onset_f1` (often one from before learning) while another reached it."""
        exp, counters = self.cfg.experiment, self.counters
        if exp.select_best_max_f7 is None or not counters.get("best_eval_tight", False) \
                or "best_f1_score" not in counters:
            return None
        kept, best = counters["best_eval_score"], counters["best_f1_score"]
        if not kept < exp.onset_f1 <= best:
            return None
        return (f"flock-train: {BEST_POLICY} is the actor of the evaluation at "
                f"{counters['best_eval_frames']} frames (F1 {kept:.3f}), kept for its F7 within "
                f"experiment.select_best_max_f7={exp.select_best_max_f7}: no evaluation with F1 >= "
                f"experiment.onset_f1={exp.onset_f1} was within it. The best F1, {best:.3f} at "
                f"{counters['best_f1_frames']} frames, is {BEST_F1_POLICY}; "
                f"experiment.select_best_min_f1={exp.onset_f1} leaves such evaluations out")

    def no_onset_note(self) -> str | None:
        """A run whose budget is spent with no periodic evaluation of its last attempt at F1 >=
        `experiment.onset_f1`, named: its kept actor has not learned the task."""
        exp, counters = self.cfg.experiment, self.counters
        if self.cfg.env.kind == "vmas" or counters["attempt_onset"] \
                or "best_eval_score" not in counters:
            return None
        best = counters.get("best_f1_score", counters["best_eval_score"])
        attempt = ("" if not counters["restarts"] else
                   f" of attempt {counters['restarts']} (seed "
                   f"{attempt_seed(self.cfg.seed, counters['restarts'])}, from frame "
                   f"{counters['attempt_start_frames']})")
        return (f"flock-train: no periodic evaluation{attempt} reached F1 >= experiment.onset_f1="
                f"{exp.onset_f1} (the best: {best:.3f}): the run has not learned the task, nor "
                f"has its {BEST_POLICY}")

    def _restart_without_onset(self) -> bool:
        """Start a new attempt when no periodic evaluation of this attempt reached F1 >=
        `experiment.onset_f1` by `experiment.restart_without_onset_frames` of its frames (a late
        start, which ends worse: docs/training.md), at most `experiment.max_restarts` times."""
        exp, counters = self.cfg.experiment, self.counters
        limit = exp.restart_without_onset_frames
        if limit is None or counters["attempt_onset"] or self.attempt_frames() < limit \
                or counters["restarts"] >= exp.max_restarts \
                or counters["frames"] >= exp.total_frames:  # no frames left for an attempt
            return False
        restarts = counters["restarts"] + 1
        tqdm.write(f"flock-train: no evaluation reached F1 >= {exp.onset_f1} in "
                   f"{self.attempt_frames()} frames of attempt {restarts - 1} (experiment."
                   f"restart_without_onset_frames={limit}); attempt {restarts} starts at frame "
                   f"{counters['frames']} with seed {attempt_seed(self.cfg.seed, restarts)}")
        self.start_attempt(restarts, counters["frames"])
        return True

    def _check_arrivals(self) -> None:
        """Stop like a signal (checkpoint, no final evaluation, a sweep goes on to its next
        job) when no training episode has ended with an arrival by
        `experiment.stop_without_arrival_frames`: the hovering failure."""
        limit, counters = self.cfg.experiment.stop_without_arrival_frames, self.counters
        if limit is None or not self.flocking or self.attempt_frames() < limit \
                or counters["train_arrivals"] > 0:
            return
        self._stop_signal = "no_arrival"
        tqdm.write(f"flock-train: no training episode ended with an arrival in "
                   f"{counters['frames']} frames (experiment.stop_without_arrival_frames={limit}):"
                   f" the run is not finding the target; stopped and checkpointed in "
                   f"{self.run_dir}")

    def _apply_crash_curriculum(self) -> None:
        """Crashes on from `env.crash_on_after_frames` on (derived from the frame count, so a
        resumed run switches at the same frame)."""
        after = self.cfg.env.crash_on_after_frames
        env = self.env.base_env
        if self.flocking and after is not None and self.attempt_frames() >= after \
                and not env.task.crash_on_collision:
            env.task = env.task.replace(crash_on_collision=True)

    def _learn_from(self, batch: TensorDictBase, checkpointer) -> dict:
        exp, counters = self.cfg.experiment, self.counters
        counters["frames"] += batch.numel()
        counters["batches"] += 1
        if self.algorithm.on_policy:
            self.buffer.empty()
        self.buffer.extend(self.algorithm.process_batch(batch))
        self.algorithm.after_collection(batch.numel())
        stats = self._batch_stats(batch)
        stats.update(self._episode_returns(batch))
        if exp.lr_end_fraction != 1.0:
            stats["lr_scale"] = self._lr_scale()
            self.algorithm.set_learning_rate_scale(stats["lr_scale"])
        if self.attempt_frames() < exp.warmup_frames:
            return stats
        update_start = time.perf_counter()
        totals: dict[str, float] = {}
        for _ in range(exp.updates_per_batch):
            losses = self.algorithm.update(self.buffer.sample())
            counters["updates"] += 1
            for name, value in losses.items():
                value = float(value)
                if not math.isfinite(value):
                    raise TrainingDivergedError(
                        f"{name} = {value} at update {counters['updates']} (frame "
                        f"{counters['frames']}); the last good checkpoint is kept: "
                        f"{checkpointer.latest()}")
                totals[name] = totals.get(name, 0.0) + value
        if self.workers > 1:
            self.collector.update_policy_weights_()
        elapsed = time.perf_counter() - update_start
        stats.update({k: v / max(exp.updates_per_batch, 1) for k, v in totals.items()})
        stats["updates_per_s"] = exp.updates_per_batch / max(elapsed, 1e-9)
        return stats

    def _lr_scale(self) -> float:
        """Learning-rate factor at the current frame count: 1 at the start of the attempt,
        falling linearly to `experiment.lr_end_fraction` at total_frames (a function of the
        counters, so a resumed run continues the same schedule)."""
        exp = self.cfg.experiment
        attempt_total = exp.total_frames - self.counters["attempt_start_frames"]
        progress = min(1.0, self.attempt_frames() / attempt_total)
        return 1.0 - (1.0 - exp.lr_end_fraction) * progress

    def _batch_stats(self, batch: TensorDictBase) -> dict:
        active = batch["agents", "status"] == 0
        reward = batch["next", "agents", "reward"].squeeze(-1)
        stats = {"reward_per_step": float(reward[active].mean()) if active.any() else 0.0}
        ended = batch["next", "done"].squeeze(-1)
        if self.flocking and ended.any():
            arrived = batch["next", "agents", "status"][ended] == 1
            stats["train_arrival_rate"] = float(arrived.float().mean())
            self.counters["train_arrivals"] += int(arrived.sum())
            stats["episodes_ended"] = int(ended.sum())
        return stats

    def _episode_returns(self, batch: TensorDictBase) -> dict:
        """Mean over UAVs of each episode's summed reward, for episodes that ended in `batch`."""
        reward = batch["next", "agents", "reward"].squeeze(-1).mean(-1)
        done = batch["next", "done"].squeeze(-1)
        finished = []
        for t in range(reward.shape[1]):
            self.running_return = self.running_return + reward[:, t]
            finished.append(self.running_return[done[:, t]])
            self.running_return = torch.where(done[:, t], 0.0, self.running_return)
        finished = torch.cat(finished)
        return {"episode_return": float(finished.mean())} if finished.numel() else {}

    def evaluate_now(self) -> dict:
        """F1-F9 of the deterministic policy on the fixed evaluation layouts, crashes on (the
        flocking task, natively or through PettingZoo); another task's mean episode return."""
        self.counters["last_eval_frames"] = self.counters["frames"]
        if self.cfg.env.kind == "vmas":
            score = self._evaluate_return()
            metrics = {"episode_return": {"mean": score}}
        else:
            metrics = self._flocking_metrics(self.algorithm.policy)
            score = metrics["F1_arrival_rate"]["mean"]
        from flock_torchrl.checkpoint import save_policy

        # the score: F1 on the flocking task, the mean episode return on another
        tight = self._tight_enough(metrics)
        best = (False, -math.inf)
        if "best_eval_score" in self.counters:  # runs from before the F7 limit had all tight
            best = (self.counters.get("best_eval_tight", True), self.counters["best_eval_score"])
        if (tight, score) > best:
            self.counters["best_eval_score"] = score
            self.counters["best_eval_tight"] = tight
            self.counters["best_eval_frames"] = self.counters["frames"]
            save_policy(self, self.run_dir / BEST_POLICY)
        if self.cfg.experiment.select_best_max_f7 is not None \
                and score > self.counters.get("best_f1_score", -math.inf):
            self.counters["best_f1_score"] = score
            self.counters["best_f1_frames"] = self.counters["frames"]
            save_policy(self, self.run_dir / BEST_F1_POLICY)
        scalars = _means(metrics, "eval")
        if self.cfg.env.kind != "vmas":
            for label, policy in self.algorithm.extra_eval_policies().items():
                extra = self._flocking_metrics(policy)
                scalars.update(_means(extra, f"eval_{label}"))
                score = max(score, extra["F1_arrival_rate"]["mean"])
            if score >= self.cfg.experiment.onset_f1:
                self.counters["attempt_onset"] = True
        return scalars

    def _tight_enough(self, metrics: dict) -> bool:
        """Whether the evaluation's F7 is within `experiment.select_best_max_f7` (always, when
        that is null) and its F1 at least `experiment.select_best_min_f1` (when set): the best
        policy is the best F1 of those that are, if any is."""
        exp = self.cfg.experiment
        if exp.select_best_max_f7 is None:
            return True
        learned = exp.select_best_min_f1 is None \
            or metrics["F1_arrival_rate"]["mean"] >= exp.select_best_min_f1
        return learned and metrics["F7_neighbour_distance"]["mean"] <= exp.select_best_max_f7

    def _flocking_metrics(self, policy) -> dict:
        env = with_neighbour_history(
            FlockingEnv(num_envs=self.cfg.experiment.eval_episodes, device=self.device,
                        task=self.eval_task), self.cfg.env.history_length,
            self.cfg.env.neighbour_history)
        return evaluate_metrics(fly_episodes(env, policy, self.eval_layouts), self.eval_task)

    @torch.no_grad()
    def _evaluate_return(self) -> float:
        """Mean over episodes and agents of the summed reward, deterministic policy, one
        episode per evaluation env (seeded by `experiment.eval_seed`)."""
        exp = self.cfg.experiment
        env = make_training_env(self.cfg.env, self.task, exp.eval_seed, self.device,
                                num_envs=exp.eval_episodes)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(self.cfg.env.max_steps, self.algorithm.policy,
                                  break_when_any_done=False)
        env.close()
        reward = rollout.get(("next", "agents", "reward")).squeeze(-1)
        acting = rollout.get(("agents", "status")) == 0
        return float((reward * acting).sum(1).mean())

    @staticmethod
    def _postfix(stats: dict) -> dict:
        keys = {"episode_return": "return", "updates_per_s": "upd/s",
                "eval/F1_arrival_rate": "F1", "eval/F3_collision_rate": "F3",
                "eval/episode_return": "eval_return"}
        return {short: f"{stats[k]:.3g}" for k, short in keys.items() if k in stats}

    def _on_signal(self, signum, frame) -> None:
        self._stop_signal = signal.Signals(signum).name


def _means(metrics: dict, prefix: str) -> dict[str, float]:
    return {f"{prefix}/{name}": entry["mean"] for name, entry in metrics.items()
            if isinstance(entry, dict) and entry.get("mean") is not None}
