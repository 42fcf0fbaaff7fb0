"""The fleet's physics without the network: a policy flies rotorpy multirotors on task layouts
from their exact state, as fast as the CPU allows, beside `FlockingEnv` on the same layouts.

This separates what the vehicle's dynamics cost a policy from what the links and the estimator
cost it (run the harness for those). Each task step: the mirror is reset to the vehicles' true
state (heading: the last commanded one, as in the twin server), the policy acts, the action
becomes a velocity set-point by the task's motion rule, and every vehicle integrates it for one
task step; then the task's rules (collisions, arrival) are applied to the true positions.

```
python -m flock_torchrl.twin.offline --policy apf_spread --layouts 8 --seed 0
```
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from flock_torchrl import dynamics as dyn
from flock_torchrl.envs import FlockingEnv
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.results import write_json_atomic
from flock_torchrl.rollout import STATE_KEYS, fly_episodes, layouts_td
from flock_torchrl.task import TaskConfig
from flock_torchrl.twin.config import reports_config_errors
from flock_torchrl.twin.scale import TwinScale
from flock_torchrl.twin.vehicle import Multicopter, VehicleConfig


@torch.no_grad()
def fly_on_vehicles(policy, task: TaskConfig, layout: TensorDict, scale: TwinScale,
                    vehicle: VehicleConfig) -> TensorDict:
    """One episode `[1, T + 1]` with `STATE_KEYS`: `policy` flying rotorpy vehicles from `layout`
    (a `[1]` reset tensordict). The policy must not need a neighbour-history window."""
    env = FlockingEnv(num_envs=1, task=task)
    env._allow_done_after_reset = True  # mid-flight states may have no UAV flying
    n = task.n_agents
    pos = layout["agents", "pos"].clone()
    towards = layout["target_pos"] - pos.mean(1)
    heading = torch.atan2(towards[:, 1], towards[:, 0]).expand(1, n).clone()
    vel = torch.stack((heading.cos(), heading.sin()), -1) * task.start_speed_fraction * task.v_max
    vehicles = [Multicopter(vehicle, scale.task_to_enu(pos[0, i].double().numpy()),
                            scale.task_vel_to_enu(vel[0, i].double().numpy())) for i in range(n)]
    status = torch.zeros(1, n, dtype=torch.long)
    has_collided = torch.zeros(1, n, dtype=torch.bool)
    physics_steps = round(scale.to_seconds(task.dt) * vehicle.physics_rate_hz)
    hold = [None] * n
    states = []

    def record():
        td = layout.clone()
        td.set(("agents", "vel"), vel)
        td.set(("agents", "heading"), heading)
        td.set(("agents", "status"), status)
        td.set(("agents", "has_collided"), has_collided)
        states.append(td.select(*STATE_KEYS))

    record()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(task.max_steps):
            td = layout.clone()
            for key, value in (("pos", pos), ("vel", vel), ("heading", heading),
                               ("status", status)):
                td.set(("agents", key), value)
            action = policy(env.reset(td, set_state=True, set_motion=True))["agents", "action"]
            command, new_heading = dyn.heading_mode_velocity(action, heading, task.v_min,
                                                             task.v_max, task.theta_max)
            flying = status == dyn.FLYING
            heading = torch.where(flying, new_heading, heading)
            for i, v in enumerate(vehicles):
                for _ in range(physics_steps):
                    if flying[0, i]:
                        v.step(scale.task_vel_to_enu(command[0, i].double().numpy()))
                    else:
                        hold[i] = v.position.copy() if hold[i] is None else hold[i]
                        v.step(v.hold_velocity(hold[i]))
            pos = torch.tensor(np.stack([scale.enu_to_task(v.position) for v in vehicles]),
                               dtype=torch.float32)[None]
            vel = torch.tensor(np.stack([scale.enu_vel_to_task(v.velocity) for v in vehicles]),
                               dtype=torch.float32)[None]
            collisions = dyn.detect_collisions(
                dyn.pairwise_distance(pos), dyn.obstacle_surface_distance(
                    pos, layout["obstacle_pos"], layout["obstacle_radius"]),
                flying, task.d1, task.d3)
            status = dyn.update_status(status, pos, layout["target_pos"], task.target_radius,
                                       collisions, True)
            has_collided = has_collided | collisions.any
            layout.set(("agents", "pos"), pos)
            record()
            if not (status == dyn.FLYING).any():
                break
    states.extend([states[-1]] * (task.max_steps + 1 - len(states)))
    return torch.stack(states, dim=1)


def compare(policy_name: str, layouts: int, seed: int, scale: TwinScale,
            vehicle: VehicleConfig) -> dict:
    """F1-F9 of `policy_name` on `layouts` layouts (`layouts_td(task, 1, seed + k)`, the
    fleet's own layout rule) in `FlockingEnv` and on the rotorpy vehicles."""
    from flock_torchrl.policies import make_policy

    task = TaskConfig()
    policy = make_policy(policy_name, task)
    env_trajs, vehicle_trajs = [], []
    for k in range(layouts):
        layout = layouts_td(task, 1, seed + k)
        env_trajs.append(fly_episodes(FlockingEnv(num_envs=1, task=task), policy, layout))
        vehicle_trajs.append(fly_on_vehicles(policy, task, layout.clone(), scale, vehicle))
    return {"policy": policy_name, "layout_seeds": [seed + k for k in range(layouts)],
            "scale": vars(scale), "vehicle": vars(vehicle),
            "flocking_env": evaluate_metrics(torch.cat(env_trajs), task),
            "rotorpy_exact_state": evaluate_metrics(torch.cat(vehicle_trajs), task),
            "per_layout_F1": {
                "flocking_env": [float((t["agents", "status"][0, -1] == 1).float().mean())
                                 for t in env_trajs],
                "rotorpy_exact_state": [float((t["agents", "status"][0, -1] == 1).float().mean())
                                        for t in vehicle_trajs]}}


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="apf_spread")
    parser.add_argument("--layouts", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seconds-per-unit", type=float, default=1.0)
    parser.add_argument("--model", default="crazyflie")
    parser.add_argument("--out", default=None, help="write the result as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    result = compare(args.policy, args.layouts, args.seed,
                     TwinScale(seconds_per_unit=args.seconds_per_unit),
                     VehicleConfig(model=args.model))
    if args.out:
        write_json_atomic(args.out, result, indent=1, default=str)
    print(json.dumps({k: {m: v[m]["mean"] for m in ("F1_arrival_rate", "F3_collision_rate",
                                                      "F6_arrival_time", "F7_neighbour_distance")}
                      for k, v in result.items() if k in ("flocking_env", "rotorpy_exact_state")}))
    print(json.dumps(result["per_layout_F1"]))


if __name__ == "__main__":
    main()
