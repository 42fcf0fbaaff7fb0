"""`flock-eval`: the evaluation protocol (docs/evaluation.md) as a Hydra app."""

from __future__ import annotations

import dataclasses
import importlib
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from flock_torchrl import CONF_DIR
from flock_torchrl.config import TRAINING_SEED_LIMIT
from flock_torchrl.dynamics import observation_sizes
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.fields import check_fields, instance_values, reports_errors
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.policies import POLICY_NAMES, make_policy
from flock_torchrl.report import plot_metrics_vs_obstacles, plot_scene_trajectories, write_report
from flock_torchrl.results import over_seeds, write_json_atomic
from flock_torchrl.rollout import fly_episodes, layouts_td
from flock_torchrl.task import TaskConfig, TaskConfigError


DEFAULT_HISTORY = 4


class EvalConfigError(ValueError):
    """An evaluation setting has a value the evaluation cannot run with."""


@dataclass
class EvalConfig:
    """Typed schema of conf/eval.yaml; see the comments there."""

    policies: list[str] = field(default_factory=lambda: list(POLICY_NAMES))
    n_obstacles: list[int] = field(default_factory=lambda: [5, 6, 7, 8, 9, 10])
    episodes: int = 500
    n_agents: int = 6
    seed: int = 1_000_000
    batch_size: int = 500
    device: str = "cpu"
    threads: int = 1
    task: dict[str, Any] = field(default_factory=dict)
    scene_obstacles: int = 8
    scene_seed: int = 7
    save_trajectories: bool = True
    check_only: bool = False

    def validate(self) -> "EvalConfig":
        check_fields(EvalConfig, instance_values(self), EvalConfigError)
        if self.seed < TRAINING_SEED_LIMIT:
            raise EvalConfigError(f"seed={self.seed!r} must be >= {TRAINING_SEED_LIMIT}: training "
                                  f"seeds stay below it, so evaluation layouts are not theirs")
        if self.scene_seed < 0:
            raise EvalConfigError(f"scene_seed={self.scene_seed!r} must be >= 0")
        for name in ("episodes", "n_agents", "batch_size", "threads"):
            if getattr(self, name) < 1:
                raise EvalConfigError(f"{name}={getattr(self, name)!r} must be >= 1")
        if not self.policies:
            raise EvalConfigError("policies=[] names no policy to evaluate")
        if not self.n_obstacles or any(m < 0 for m in self.n_obstacles):
            raise EvalConfigError(f"n_obstacles={self.n_obstacles!r} must be a non-empty list "
                                  f"of counts >= 0")
        if self.task.get("crash_on_collision", True) is not True:
            raise EvalConfigError("task.crash_on_collision=false: evaluation always crashes "
                                  "colliding UAVs (docs/evaluation.md)")
        for key in ("n_agents", "n_obstacles"):
            if key in self.task:
                raise EvalConfigError(f"task.{key}={self.task[key]!r}: set {key} instead (it "
                                      f"overrides task)")
        if self.task.get("n_obstacles_min") is not None:
            raise EvalConfigError(f"task.n_obstacles_min={self.task['n_obstacles_min']!r}: the "
                                  "protocol flies each M of n_obstacles on its own")
        for m in {*self.n_obstacles, self.scene_obstacles}:
            self.task_for(m)
        try:
            device = torch.device(self.device)
        except RuntimeError as error:
            raise EvalConfigError(f"device={self.device!r} is not a torch device") from error
        if device.type == "cuda" and not torch.cuda.is_available():
            raise EvalConfigError(f"device={self.device!r} but no CUDA device is available")
        return self

    def task_for(self, n_obstacles: int) -> TaskConfig:
        overrides = {**self.task, "n_agents": self.n_agents, "n_obstacles": n_obstacles}
        try:
            return TaskConfig().replace(**overrides)
        except TaskConfigError as error:
            raise EvalConfigError(f"task for M={n_obstacles}: {error}") from error


@dataclass
class LoadedPolicy:
    """A policy to evaluate and the neighbour-history window its environment must provide."""

    module: torch.nn.Module
    label: str
    history_length: int = DEFAULT_HISTORY
    neighbour_history: str = "frames"  # the window's kind (envs/history.py)


def split_label(spec: str) -> tuple[str | None, str]:
    """(LABEL, SPEC) of `LABEL=SPEC`; (None, spec) for a spec without a label (a path holding
    '=' counts as a path)."""
    label, sep, inner = spec.partition("=")
    if sep and not Path(spec).expanduser().exists():
        return label, inner
    return None, spec


def names_a_policy(spec: str) -> bool:
    """Whether `spec` (without its label) is a registered name, an existing run or policy file,
    or a `module:factory` path: what `load_policy` accepts, checked without loading it."""
    inner = split_label(spec)[1]
    return inner in POLICY_NAMES or Path(inner).expanduser().exists() or ":" in inner


def load_policy(spec: str, task: TaskConfig, device: str = "cpu") -> LoadedPolicy:
    """A policy from a registered name, a `package.module:factory` path, or a trained run
    (`policy.pt`, a checkpoint folder or a run folder); `LABEL=SPEC` names it LABEL in the
    results (`<name>_seed<k>` labels are summarized over seeds)."""
    label, inner = split_label(spec)
    if label is not None:
        if not label or policy_label(label) != label:
            raise EvalConfigError(f"policy {spec!r}: label {label!r} must be letters, digits, "
                                  f"'-', '_' or '.'")
        return dataclasses.replace(load_policy(inner, task, device), label=label)
    if spec in POLICY_NAMES:
        return LoadedPolicy(make_policy(spec, task).to(device), spec)
    if Path(spec).expanduser().exists():
        from flock_torchrl.checkpoint import load_trained_policy

        try:
            trained = load_trained_policy(spec, device)
        except Exception as error:
            raise EvalConfigError(f"policy {spec!r} cannot be loaded: {error}") from error
        check_trained_for(spec, trained.config, task)
        return LoadedPolicy(trained.module, f"{trained.name}_seed{trained.config.seed}",
                            trained.history_length, trained.neighbour_history)
    if ":" in spec:
        module_name, _, attr = spec.partition(":")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as error:
            raise EvalConfigError(f"policy {spec!r} cannot be imported: {error}") from error
        policy = factory
        if callable(factory) and not isinstance(factory, torch.nn.Module):
            try:
                policy = factory(task)
            except Exception as error:
                raise EvalConfigError(f"policy {spec!r}: {attr}(task) failed: {error!r}") \
                    from error
        if not isinstance(policy, torch.nn.Module):
            raise EvalConfigError(f"policy {spec!r} gave {type(policy).__name__}, not a "
                                  f"torch.nn.Module (a TensorDictModule reading the task's keys)")
        return LoadedPolicy(policy.to(device), policy_label(attr))
    raise EvalConfigError(f"policy {spec!r} is neither a registered name {list(POLICY_NAMES)}, "
                          f"a 'package.module:factory' path, nor an existing run or checkpoint")


def check_trained_for(spec: str, train_cfg, task: TaskConfig) -> None:
    """A trained actor reads observation blocks of the sizes it was trained on: refuse a task
    whose blocks differ (fewer UAVs than its neighbour slots, other sensed obstacle slots)."""
    if train_cfg.env.kind == "vmas":
        raise EvalConfigError(f"policy {spec!r} was trained on env.kind='vmas' "
                              f"({train_cfg.env.scenario}), not on the flocking task")
    trained, here = observation_sizes(train_cfg.env.task_config()), observation_sizes(task)
    if trained != here:
        differ = {k: (trained[k], here[k]) for k in trained if trained[k] != here[k]}
        raise EvalConfigError(f"policy {spec!r} reads observation blocks of sizes {trained}; "
                              f"this task's (n_agents={task.n_agents}, n_observed_neighbours="
                              f"{task.k_observed_neighbours}, n_observed_obstacles="
                              f"{task.n_observed_obstacles}) differ: {differ} (trained, here)")


def policy_label(spec: str) -> str:
    """A file-system safe name for a policy spec."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in spec)


def unique_labels(policies: list[LoadedPolicy]) -> dict[str, LoadedPolicy]:
    """Policies by label; repeated labels get a numeric suffix."""
    out: dict[str, LoadedPolicy] = {}
    for policy in policies:
        label, k = policy.label, 2
        while label in out:
            label, k = f"{policy.label}_{k}", k + 1
        out[label] = policy
    return out


def load_policies(cfg: EvalConfig) -> dict[str, LoadedPolicy]:
    """Every policy of `cfg`, by its unique label."""
    task = cfg.task_for(cfg.n_obstacles[0])
    return unique_labels([load_policy(spec, task, cfg.device) for spec in cfg.policies])


def evaluation_env(num_envs: int, task: TaskConfig, policy: LoadedPolicy, device: str):
    """FlockingEnv with the neighbour-history window the policy reads."""
    return with_neighbour_history(FlockingEnv(num_envs=num_envs, device=device, task=task),
                                  policy.history_length, policy.neighbour_history)


def layout_seed(cfg: EvalConfig, n_obstacles: int) -> int:
    return cfg.seed + 1009 * n_obstacles


def evaluate(cfg: EvalConfig, out_dir: Path) -> dict:
    """Run the protocol of `cfg`; write everything into `out_dir`; return the metrics."""
    cfg.validate()
    torch.set_num_threads(cfg.threads)
    tasks = {m: cfg.task_for(m) for m in cfg.n_obstacles}
    policies = load_policies(cfg)
    chunks = [(start, min(cfg.batch_size, cfg.episodes - start))
              for start in range(0, cfg.episodes, cfg.batch_size)]
    results: dict[str, dict[str, dict]] = {label: {} for label in policies}
    progress = tqdm(total=len(policies) * len(tasks) * len(chunks), desc="flock-eval",
                    unit="batch", dynamic_ncols=True)
    for m, task in tasks.items():
        layouts = layouts_td(task, cfg.episodes, layout_seed(cfg, m), cfg.device)
        for label, policy in policies.items():
            parts = []
            for start, size in chunks:
                env = evaluation_env(size, task, policy, cfg.device)
                parts.append(fly_episodes(env, policy.module, layouts[start:start + size]).cpu())
                progress.update()
            traj = torch.cat(parts, dim=0)
            metrics = evaluate_metrics(traj, task)
            results[label][str(m)] = metrics
            progress.set_postfix(policy=label, M=m, F1=f"{metrics['F1_arrival_rate']['mean']:.2f}")
            if cfg.save_trajectories:
                save_memmap(traj, out_dir / "trajectories" / label / f"M{m}")
    progress.close()
    scene_task = cfg.task_for(cfg.scene_obstacles)
    scene = layouts_td(scene_task, 1, cfg.seed + cfg.scene_seed, cfg.device)
    scene_trajectories = {}
    for label, policy in policies.items():
        env = evaluation_env(1, scene_task, policy, cfg.device)
        scene_trajectories[label] = fly_episodes(env, policy.module, scene).cpu()
    payload = {"config": dataclasses.asdict(cfg), "metrics": results,
               "over_seeds": over_seeds(results)}
    write_json_atomic(out_dir / "metrics.json", payload)
    plot_metrics_vs_obstacles(results, out_dir / "metrics_vs_obstacles.png")
    plot_scene_trajectories(scene_trajectories, out_dir / "scene_trajectories.png")
    write_report(payload, out_dir / "report.md")
    return results


def save_memmap(td, path: Path) -> None:
    """Write `td` as a memmap folder; a crash leaves no half-written folder under `path`."""
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    td.memmap(tmp)
    shutil.rmtree(path, ignore_errors=True)
    os.replace(tmp, path)


def evaluate_trained(train_cfg, run_dir: Path) -> dict:
    """The final evaluation of a training run: its policy against the configured baselines."""
    from flock_torchrl.experiment import BEST_POLICY

    exp = train_cfg.experiment
    policy = run_dir / BEST_POLICY if exp.select_best and (run_dir / BEST_POLICY).exists() \
        else run_dir / "policy.pt"
    return evaluate(final_eval_config(train_cfg, str(policy)), run_dir / "eval")


def final_eval_config(train_cfg, policy: str) -> EvalConfig:
    """The protocol a training run ends with: `policy` against `final_eval_compare` (and
    `ddpg_checkpoint`) on the training task at each M of `final_eval_obstacles`."""
    exp = train_cfg.experiment
    policies = [policy, *exp.final_eval_compare]
    if train_cfg.ddpg_checkpoint:
        policies.append(train_cfg.ddpg_checkpoint)
    # the protocol flies every M of final_eval_obstacles on its own: no mixed obstacle counts
    task = {k: v for k, v in train_cfg.env.task.items() if k != "n_obstacles_min"}
    return EvalConfig(policies=policies, n_obstacles=list(exp.final_eval_obstacles),
                      episodes=exp.final_eval_episodes, n_agents=train_cfg.env.n_agents,
                      device=train_cfg.device, threads=train_cfg.threads, task=task)


def config_from_hydra(cfg: DictConfig) -> EvalConfig:
    """Check `cfg` against the `EvalConfig` schema (types, unknown keys) and build it."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(EvalConfig), cfg)
    except Exception as error:  # omegaconf's ValidationError and friends name the key
        raise EvalConfigError(str(error)) from error
    return OmegaConf.to_object(merged).validate()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="eval")
@reports_errors(EvalConfigError, TaskConfigError)
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    eval_cfg = config_from_hydra(cfg)
    if eval_cfg.check_only:
        load_policies(eval_cfg)  # as the evaluation loads them, then dropped
        print(f"flock-eval: settings valid ({len(eval_cfg.policies)} policies, "
              f"M = {eval_cfg.n_obstacles}); check_only=true, nothing flown")
        return
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    evaluate(eval_cfg, out_dir)
    print(f"flock-eval: report in {out_dir / 'report.md'}")


if __name__ == "__main__":
    main()
