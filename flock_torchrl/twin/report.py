"""The sim-to-real report: policies on the same layouts in the digital model (FlockingEnv) and
on the fleet (rotorpy vehicles behind impaired MAVLink links, `lockstep.fly`), across link
latency x loss, with F1-F9 side by side, the twin's prediction errors, and plots.

```
python -m flock_torchrl.twin.report --config conf/twin/report.yaml --out results/twin/sim_to_real
```

Each variant is a policy and the twin's settings for its flights (e.g. the calibrated digital
model and model-based prediction); it is flown in two digital models, the task's (instant
velocity) and the calibrated one, and on the fleet. First the calibration flights
(`calibration_policy` on `calibration_layouts`, perfect links) fit the digital model's velocity
response to the fleet's telemetry (calibration.py): the lag (`calibration_model: lag`;
`velocity_lag`, if given, is used instead of the fitted value, e.g. the value a policy was
trained with) or the second-order response (`second_order`). A variant's twin setting
`velocity_lag: calibrated` (or `velocity_omega: calibrated`) flies the twin with the fitted
model. Every link setting applies to both directions of every UAV's link; each flight's links
are seeded by its layout.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.evaluate import load_policy, names_a_policy
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.policies import POLICY_NAMES
from flock_torchrl.results import write_json_atomic
from flock_torchrl.rollout import fly_episodes, layouts_td
from flock_torchrl.twin.calibration import MODELS, VelocityModel, as_model, calibrate, fitted_model
from flock_torchrl.twin.config import load_config, reports_config_errors
from flock_torchrl.twin.links import LinkConfig
from flock_torchrl.twin.lockstep import LockstepFlight, fly
from flock_torchrl.twin.scale import TwinConfigError, require

CALIBRATED = "calibrated"
CALIBRATED_KEYS = ("velocity_lag", "velocity_omega", "velocity_zeta")
WITH_LINK_DELAY = "calibrated_with_link_delay"
MODEL_LABELS = {"task_model": "task's model", CALIBRATED: "calibrated model"}
SHOWN = ("F1_arrival_rate", "F3_collision_rate", "F6_arrival_time", "F7_neighbour_distance")


@dataclass
class Variant:
    name: str = "apf_spread"
    policy: str = "apf_spread"  # a controller name or a trained run / policy.pt
    twin: dict[str, Any] = field(default_factory=dict)  # TwinConfig keys for its flights;
    # velocity_lag (or velocity_omega): calibrated puts the fitted model there
    # with twin.continual: the learner goes on from flight to flight of a link setting (the
    # layouts flown one after another as missions), else each flight starts afresh
    continual_across_flights: bool = True
    conditions: list[list[float]] | None = None  # [latency_s, loss] pairs; null: the full grid


@dataclass
class ReportConfig:
    variants: list[Variant] = field(default_factory=lambda: [Variant()])
    latencies_s: list[float] = field(default_factory=lambda: [0.0, 0.05, 0.1, 0.2])
    losses: list[float] = field(default_factory=lambda: [0.0, 0.01, 0.05])
    layouts: int = 8  # flights per variant and link setting
    layout_seed: int = 700000  # layouts layout_seed .. layout_seed + layouts - 1
    # episodes of the two digital models on layouts layout_seed .. (the fleet's first): a
    # policy's F1 there to +-0.05, where the fleet's few layouts leave +-0.2; null: none
    digital_model_layouts: int | None = None
    n_agents: int = 6
    n_obstacles: int = 6
    max_steps: int = 150  # task steps of every flight and digital-model episode
    velocity_lag: float | None = None  # the digital model's lag; null: the calibration's
    calibration_model: str = "lag"  # the fit: lag | second_order (omega and zeta, 1-8 steps
    # ahead; velocity_lag must be null)
    calibration_policy: str = "apf_spread"
    calibration_layouts: int = 4  # flights of the calibration, seeds calibration_seed, + 1, ...
    calibration_seed: int = 100
    calibration_horizon_steps: int = 1
    workers: int = 1  # processes flying the (variant, link setting) cells at once
    scale: dict[str, Any] = field(default_factory=dict)  # TwinScale keys (fleet and twin)
    fleet: dict[str, Any] = field(default_factory=dict)  # FleetConfig keys of every flight

    def __post_init__(self) -> None:
        self.variants = [v if isinstance(v, Variant) else Variant(**v) for v in self.variants]
        require(self.variants, "report.variants must name at least one variant")
        for v in self.variants:
            require(v.conditions is None or (v.conditions and all(
                isinstance(c, (list, tuple)) and len(c) == 2 and c[0] >= 0 and 0 <= c[1] <= 1
                for c in v.conditions)),
                f"report.variants[{v.name}].conditions={v.conditions!r} must be null or a "
                f"list of [latency_s >= 0, loss in [0, 1]]")
        names = [v.name for v in self.variants]
        require(len(set(names)) == len(names), f"report.variants names {names} must differ")
        for name in ("latencies_s", "losses"):
            values = getattr(self, name)
            require(values and all(isinstance(x, (int, float)) and x >= 0 for x in values),
                    f"report.{name}={values!r} must be a non-empty list of numbers >= 0")
        require(all(x <= 1 for x in self.losses), f"report.losses={self.losses!r} must be <= 1")
        require(isinstance(self.layouts, int) and self.layouts >= 1,
                f"report.layouts={self.layouts!r} must be an int >= 1")
        require(self.digital_model_layouts is None or (
            isinstance(self.digital_model_layouts, int) and self.digital_model_layouts >= 1),
            f"report.digital_model_layouts={self.digital_model_layouts!r} must be an int >= 1 "
            f"or null")
        require(isinstance(self.workers, int) and self.workers >= 1,
                f"report.workers={self.workers!r} must be an int >= 1")
        require(self.velocity_lag is None or 0 < self.velocity_lag <= 1,
                f"report.velocity_lag={self.velocity_lag!r} must be in (0, 1] or null")
        require(self.calibration_model in MODELS,
                f"report.calibration_model={self.calibration_model!r} must be one of {MODELS}")
        require(self.calibration_model == "lag" or self.velocity_lag is None,
                f"report.velocity_lag={self.velocity_lag!r} must be null with "
                f"calibration_model={self.calibration_model!r} (the fit is the model)")
        for v in self.variants:
            bad = [k for k, x in v.twin.items() if x == CALIBRATED and k not in CALIBRATED_KEYS]
            require(not bad, f"report.variants[{v.name}].twin: {bad} cannot be {CALIBRATED!r} "
                             f"(only {CALIBRATED_KEYS})")
        for name in ("calibration_layouts", "calibration_horizon_steps"):
            require(getattr(self, name) >= 1, f"report.{name}={getattr(self, name)!r} must be >= 1")
        for key, policy in [("calibration_policy", self.calibration_policy),
                            *((f"variants[{v.name}].policy", v.policy) for v in self.variants)]:
            require(names_a_policy(policy),
                    f"report.{key}={policy!r} is neither a registered controller "
                    f"{list(POLICY_NAMES)}, a module:factory nor an existing run or policy file")
        example = VelocityModel(alpha=0.5) if self.calibration_model == "lag" \
            else VelocityModel(omega=10.0)
        for v in self.variants:  # every flight's fleet, twin and scale settings, before any
            self.flight(policy=v.policy, twin=twin_settings(v.twin, example)).configs()

    def flight(self, **keys: Any) -> LockstepFlight:
        """A flight of this report (its N, M, length, scale and fleet settings) with `keys`."""
        return LockstepFlight(n_agents=self.n_agents, n_obstacles=self.n_obstacles,
                              max_steps=self.max_steps, scale=self.scale, fleet=self.fleet, **keys)


def calibration_records(cfg: ReportConfig) -> tuple[dict, dict, float]:
    """Fly `calibration_policy` on perfect links: each UAV's telemetry samples and set-point
    log, keyed by (layout seed, UAV), and the task's dt."""
    samples, logs = {}, {}
    seeds = [cfg.calibration_seed + k for k in range(cfg.calibration_layouts)]
    require(not set(seeds) & set(range(cfg.layout_seed, cfg.layout_seed + cfg.layouts)),
            f"report.calibration_seed={cfg.calibration_seed!r}: the calibration layouts must "
            f"not be among the compared ones")
    for seed in seeds:
        twin = fly(cfg.flight(layout_seed=seed, policy=cfg.calibration_policy))["twin_server"]
        for uav in twin.uavs:
            samples[(seed, uav.index)] = uav.samples_log
            logs[(seed, uav.index)] = uav.commands_log
    return samples, logs, twin.task.dt


def calibration_flights(cfg: ReportConfig) -> dict[str, Any]:
    """Fly `calibration_policy` on perfect links and fit the digital model to the telemetry."""
    samples, logs, dt = calibration_records(cfg)
    result = calibrate(samples, logs, dt, cfg.calibration_horizon_steps,
                       model=cfg.calibration_model)
    seeds = sorted({seed for seed, _ in samples})
    return {"policy": cfg.calibration_policy, "layout_seeds": seeds, **result}


def twin_settings(twin: dict[str, Any], model: VelocityModel) -> dict[str, Any]:
    """A variant's twin settings with `model`'s velocity keys where any of them is
    `calibrated`."""
    if CALIBRATED not in twin.values():
        return dict(twin)
    return {**{k: v for k, v in twin.items() if k not in CALIBRATED_KEYS}, **model.task_keys()}


def model_keys(model: VelocityModel) -> dict[str, Any]:
    """How a flown model is recorded: its lag, and omega and zeta when it has them."""
    keys = {"velocity_lag": model.alpha}
    if model.omega is not None:
        keys.update(velocity_omega=model.omega, velocity_zeta=model.zeta)
    return keys


def link_delay_steps(cfg: ReportConfig, latency_s: float) -> int:
    """A link setting's round trip (both directions) in task steps, rounded."""
    twin = cfg.flight().configs()[1]
    return round(2 * latency_s / twin.scale.to_seconds(twin.task().dt))


def digital_model(variant: Variant, cfg: ReportConfig, model: VelocityModel | float,
                  delay_steps: int = 0, layouts: int | None = None,
                  **task_keys: Any) -> dict[str, Any]:
    """F1-F9 of the variant's policy in FlockingEnv with the velocity response `model` (or that
    lag) and `delay_steps` of command delay on `layouts` layouts from `cfg.layout_seed` on
    (null: the fleet's `cfg.layouts`); `task_keys`: other `TaskConfig` fields."""
    model = as_model(model)
    keys = {**model.task_keys(), **task_keys}
    task = cfg.flight().configs()[1].task().replace(command_delay_steps=delay_steps, **keys)
    count = cfg.layouts if layouts is None else layouts
    layouts_flown = torch.cat([layouts_td(task, 1, cfg.layout_seed + k) for k in range(count)])
    loaded = load_policy(variant.policy, task)
    env = with_neighbour_history(FlockingEnv(num_envs=count, task=task),
                                 loaded.history_length, loaded.neighbour_history)
    traj = fly_episodes(env, loaded.module, layouts_flown)
    return {**model_keys(model), "command_delay_steps": delay_steps, "layouts": count,
            **task_keys,
            "metrics": evaluate_metrics(traj, task),
            "per_layout_F1": (traj["agents", "status"][:, -1] == 1).float().mean(-1).tolist()}


def fleet_flights(variant: Variant, cfg: ReportConfig, model: VelocityModel, latency: float,
                  loss: float) -> dict[str, Any]:
    twin = twin_settings(variant.twin, model)
    link = LinkConfig(latency_s=latency, loss=loss)
    trajectories, per_layout, errors, events = [], [], {"task_model": [], "digital_model": []}, {}
    task = learner = None
    continual = []
    for k in range(cfg.layouts):
        seed = cfg.layout_seed + k
        result = fly(cfg.flight(layout_seed=seed, policy=variant.policy, uplink=link,
                                downlink=link, link_seed=seed, twin=twin), learner)
        task = result["twin_server"].task
        if result["twin"]["continual"] is not None:
            continual.append(result["twin"]["continual"])
            if variant.continual_across_flights:
                learner = result["twin_server"].learner
        trajectories.append(result["trajectory"])
        per_layout.append(result["fleet"]["metrics"]["F1_arrival_rate"]["mean"])
        for uav in result["twin_server"].uavs:
            for name in errors:
                errors[name].extend(uav.prediction_errors[name])
        for name, count in result["twin"]["events"].items():
            events[name] = events.get(name, 0) + count
    mean = {k: (sum(v) / len(v) if v else None) for k, v in errors.items()}
    return {"latency_s": latency, "loss": loss,
            "metrics": evaluate_metrics(torch.cat(trajectories), task),
            "per_layout_F1": per_layout, "twin_events": events, "continual": continual or None,
            "prediction_error": {**mean, "samples": len(errors["task_model"]),
                                 "ratio": mean["digital_model"] / mean["task_model"]
                                 if mean["task_model"] else None}}


def _cells(cfg: ReportConfig) -> list[tuple[int, float, float]]:
    """(variant index, latency, loss) of every fleet cell, in the report's order."""
    grid = [(lat, loss) for lat in cfg.latencies_s for loss in cfg.losses]
    return [(k, lat, loss) for k, v in enumerate(cfg.variants)
            for lat, loss in (v.conditions or grid)]


def _fly_cell(cfg: ReportConfig, model: VelocityModel, index: int,
              cell: tuple[int, float, float]) -> dict[str, Any]:
    torch.set_num_threads(1)
    k, latency, loss = cell
    # a continual learner samples its buffer with torch's generator: seeded by the cell, a
    # cell's flights are the same whichever process flies it, after whatever
    torch.manual_seed(index)
    return fleet_flights(cfg.variants[k], cfg, model, latency, loss)


def run(cfg: ReportConfig, out: Path) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    calibration = calibration_flights(cfg)
    fitted = fitted_model(calibration)
    model = fitted if cfg.velocity_lag is None else VelocityModel(alpha=cfg.velocity_lag)
    print(f"calibration: {fitted.describe()}, one-step error ratio "
          f"{calibration['one_step']['ratio']:.3f}; the digital model: {model.describe()}",
          flush=True)
    report = {"config": asdict(cfg), **model_keys(model), "calibration": calibration,
              "threads": torch.get_num_threads(), "variants": {}}
    for variant in cfg.variants:
        entry = {"policy": variant.policy, "twin": variant.twin,
                 "digital_model": {
                     "task_model": digital_model(variant, cfg, 1.0),
                     CALIBRATED: digital_model(variant, cfg, model),
                     # the calibrated model with each link setting's round trip as command delay
                     WITH_LINK_DELAY: {str(latency): digital_model(
                         variant, cfg, model, link_delay_steps(cfg, latency))
                         for latency in cfg.latencies_s}},
                 "fleet": []}
        if cfg.digital_model_layouts is not None:
            entry["digital_model_wide"] = {
                name: digital_model(variant, cfg, flown, layouts=cfg.digital_model_layouts)
                for name, flown in (("task_model", 1.0), (CALIBRATED, model))}
        report["variants"][variant.name] = entry
        print(f"{variant.name}: digital model F1 task model "
              f"{entry['digital_model']['task_model']['metrics']['F1_arrival_rate']['mean']:.3f}"
              f", calibrated "
              f"{entry['digital_model'][CALIBRATED]['metrics']['F1_arrival_rate']['mean']:.3f}",
              flush=True)
    cells = _cells(cfg)
    order = {cell: n for n, cell in enumerate(cells)}

    def record(cell, flights):
        entry = report["variants"][cfg.variants[cell[0]].name]
        entry["fleet"].append(flights)
        entry["fleet"].sort(key=lambda f: order[(cell[0], f["latency_s"], f["loss"])])
        print(f"  {cfg.variants[cell[0]].name} on the fleet at {cell[1] * 1e3:.0f} ms, "
              f"{cell[2]:.0%} loss: F1 {flights['metrics']['F1_arrival_rate']['mean']:.3f}",
              flush=True)
        report["seconds"] = time.monotonic() - start
        _write(out, report)  # as it goes: a stopped sweep keeps what it measured

    if cfg.workers == 1:
        for n, cell in enumerate(cells):
            record(cell, _fly_cell(cfg, model, n, cell))
    else:
        context = multiprocessing.get_context("spawn")  # no torch state forked mid-use
        with ProcessPoolExecutor(cfg.workers, mp_context=context) as pool:
            futures = {pool.submit(_fly_cell, cfg, model, n, cell): cell
                       for n, cell in enumerate(cells)}
            for future in as_completed(futures):
                record(futures[future], future.result())
    report["seconds"] = time.monotonic() - start
    _write(out, report)
    plot(report, out / "sim_to_real_F1.png")
    (out / "report.md").write_text(markdown(report))
    return report


def _write(out: Path, report: dict[str, Any]) -> None:
    write_json_atomic(out / "report.json", report, indent=1, default=str)


def flown_model(record: dict[str, Any]) -> VelocityModel:
    """The velocity response a report, or one of its digital-model entries, records."""
    return VelocityModel(record["velocity_lag"], record.get("velocity_omega"),
                         record.get("velocity_zeta", VelocityModel.zeta))


def _mean(metrics: dict[str, Any], name: str) -> float | None:
    return metrics[name]["mean"]


def markdown(report: dict[str, Any]) -> str:
    cfg = report["config"]
    lines = [f"# Sim-to-real: {cfg['layouts']} layouts (seeds {cfg['layout_seed']}..), "
             f"N = {cfg['n_agents']}, M = {cfg['n_obstacles']}", "",
             f"Digital model: {flown_model(report).describe()}"]
    if report["calibration"]:
        c = report["calibration"]
        fit = (f"omega {c['omega']:.4g} per task s, zeta {c['zeta']:.3f}; fitted 1-8 steps ahead"
               if c.get("model") == "second_order" else
               f"alpha {c['alpha']:.4f} (time constant {c['time_constant_s']:.2f} s); fitted "
               f"{c['horizon_steps']} step(s) ahead")
        lines += ["", f"Calibration ({c['policy']} on layouts {c['layout_seeds']}, perfect "
                      f"links): {fit}; held-out prediction error one step ahead "
                      f"{c['one_step']['task_model']:.5f} -> {c['one_step']['calibrated']:.5f} "
                      f"(ratio {c['one_step']['ratio']:.3f})"]
    for name, entry in report["variants"].items():
        lines += ["", f"## {name} (`{entry['policy']}`, twin {json.dumps(entry['twin'])})", ""]
        for model, label in MODEL_LABELS.items():
            d = entry["digital_model"][model]
            lines.append(f"- digital model, {label} ({flown_model(d).describe()}): "
                         + ", ".join(f"{m.split('_')[0]} {_fmt(_mean(d['metrics'], m))}"
                                     for m in SHOWN))
        for model, d in entry.get("digital_model_wide", {}).items():
            f1 = d["metrics"]["F1_arrival_rate"]
            lines.append(f"- digital model, {MODEL_LABELS[model]}, on {d['layouts']} layouts "
                         f"(the fleet's first): F1 {_fmt(f1['mean'])} +- {_fmt(f1['ci95'])}, F3 "
                         f"{_fmt(_mean(d['metrics'], 'F3_collision_rate'))}")
        dm = entry["digital_model"][CALIBRATED]["metrics"]
        delayed = entry["digital_model"][WITH_LINK_DELAY]
        lines.append("- digital model, calibrated, with the link's round trip as command delay: "
                     + ", ".join(f"{float(lat) * 1e3:.0f} ms ({d['command_delay_steps']} steps) "
                                 f"F1 {_fmt(_mean(d['metrics'], 'F1_arrival_rate'))}"
                                 for lat, d in delayed.items()))
        lines += ["", ("On the fleet (F1 gap: fleet minus the calibrated digital model, without "
                       "and with the link's round trip as command delay):"), "",
                  ("| latency | loss | F1 | F3 | F6 | F7 | F1 gap | delay (steps) | F1 gap, "
                   "with delay | prediction error task / digital model |"),
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for f in entry["fleet"]:
            m, p = f["metrics"], f["prediction_error"]
            f1 = _mean(m, "F1_arrival_rate")
            with_delay = delayed[str(f["latency_s"])]
            pred = (f"{p['task_model']:.5f} / {p['digital_model']:.5f}" if p["task_model"]
                    else "-")
            lines.append(f"| {f['latency_s'] * 1e3:.0f} ms | {f['loss']:.0%} | "
                         + " | ".join(_fmt(_mean(m, k)) for k in SHOWN)
                         + f" | {f1 - _mean(dm, 'F1_arrival_rate'):+.3f} | "
                         f"{with_delay['command_delay_steps']} | "
                         f"{f1 - _mean(with_delay['metrics'], 'F1_arrival_rate'):+.3f} | {pred} |")
    return "\n".join(lines) + "\n"


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    losses = report["config"]["losses"]
    fig, axes = plt.subplots(1, len(losses), figsize=(4.2 * len(losses), 4.6), sharey=True,
                             squeeze=False)
    for ax, loss in zip(axes[0], losses):
        for k, (name, entry) in enumerate(report["variants"].items()):
            rows = [f for f in entry["fleet"] if f["loss"] == loss]
            color = f"C{k}"
            ax.plot([f["latency_s"] * 1e3 for f in rows],
                    [f["metrics"]["F1_arrival_rate"]["mean"] for f in rows], "o-", color=color,
                    label=f"{name}: fleet")
            ax.axhline(entry["digital_model"][CALIBRATED]["metrics"]["F1_arrival_rate"]["mean"],
                       color=color, ls=":", label=f"{name}: calibrated digital model")
        ax.set_title(f"loss {loss:.0%}")
        ax.set_xlabel("one-way latency (ms)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("F1 arrival rate")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=7)
    fig.tight_layout(rect=(0, 0.06 * math.ceil(len(labels) / 4) + 0.02, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="YAML, e.g. conf/twin/report.yaml")
    parser.add_argument("--out", required=True)
    parser.add_argument("overrides", nargs="*", help="key=value overrides")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        cfg = load_config(ReportConfig, args.config, args.overrides)
    except TwinConfigError as error:
        parser.error(str(error))
    report = run(cfg, Path(args.out))
    print(f"wrote {args.out}/report.json, report.md, sim_to_real_F1.png in "
          f"{report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
