"""`flock-bench export`: per-UAV onboard decision latency of a trained actor.

One UAV, batch 1: the original actor (a `TensorDictSequential` on a tensordict), the plain
`OnboardActor` it exports as, its TorchScript file and, when onnxruntime is installed, its ONNX
file in onnxruntime, and the whole onboard step of onboard mode (`OnboardPilot.decide`: the
observation built from every UAV's state with `dynamics.observation_blocks`, the neighbour
window, the ONNX actor, the motion rule). Every subject gets the same real FlockingEnv observations (a different one
per call, cycling). After `--warmup` calls each, `--repeats` rounds of `--calls` calls per
subject are timed interleaved (A, B, C, ... per round), each call on its own clock; the figures
are the median and p99 of all timed calls, and ratios against the original actor measured in
the same run. Torch runs with `--threads` intra-op threads, onnxruntime with the same
intra-op and 1 inter-op thread.

Example:
    flock-bench export results/train_seed0/bcddpg_seed0_best.pt --json bench_export.json
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time

import torch
from tensordict import TensorDict

from flock_torchrl.bench.common import (format_load, git_state, header, interleaved,
                                        json_output, loadavg, int_at_least, print_table,
                                        write_json)

GOAL_S = 1e-3  # the goal: <= 1 ms per UAV decision


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def _subjects(policy, inputs: dict[str, torch.Tensor], out_dir: str, threads: int) -> dict:
    """name -> callable(i) making the decision for input row i."""
    from flock_torchrl.dynamics import observation_sizes
    from flock_torchrl.twin.export import (NEIGHBOUR_HISTORY, OnboardActor, export_policy,
                                           load_exported, onnx_available)

    result = export_policy(policy["source"], out_dir, onnx=None)
    trained = policy["trained"]
    sizes = observation_sizes(trained.config.env.task_config())
    split = [sizes["obs_target"], sizes["obs_neighbours"], sizes["obs_obstacles"]]
    history_key = NEIGHBOUR_HISTORY[-1]
    obs, hist = inputs["observation"], inputs[history_key]
    rows = [(obs[i:i + 1].clone(), hist[i:i + 1].clone()) for i in range(obs.shape[0])]
    onboard = OnboardActor(trained.module, sizes).eval()
    uses_history = onboard.uses_history

    def original(i):
        o, h = rows[i % len(rows)]
        s_f, s_c, s_o = o.split(split, dim=-1)
        agents = TensorDict({"observation": o, "obs_target": s_f, "obs_neighbours": s_c,
                             "obs_obstacles": s_o, history_key: h}, batch_size=[1])
        return trained.module(TensorDict({"agents": agents}, batch_size=[1])).get(
            ("agents", "action"))

    def plain(i):
        o, h = rows[i % len(rows)]
        return onboard(o, h) if uses_history else onboard(o)

    subjects = {"torch module": original, "plain module": plain}
    script = load_exported(out_dir, "torchscript")
    subjects["TorchScript"] = lambda i: script(*rows[i % len(rows)])
    if onnx_available() and "onnx" in result.files:
        from flock_torchrl.twin.export import ACTION, onnx_session
        session = onnx_session(f"{out_dir}/{result.files['onnx']}", threads)
        names = result.manifest["inputs"]
        feeds = [{n: t.numpy() for n, t in zip(names, row)} for row in rows]
        subjects["ONNX Runtime"] = lambda i: session.run([ACTION], feeds[i % len(feeds)])[0]
        subjects["onboard step (ONNX)"] = _onboard_step(trained, out_dir, inputs)
    return subjects, result


def _onboard_step(trained, out_dir: str, inputs: dict[str, torch.Tensor]):
    """`OnboardPilot.decide` of UAV 0 on the recorded states of every UAV (episode 0)."""
    from flock_torchrl.twin.onboard import Neighbour, OnboardPilot, load_onboard_actor

    task = trained.config.env.task_config()
    actor = load_onboard_actor(out_dir, "onnx", task)
    pilot = OnboardPilot(0, actor, task, inputs["layout"], 0.0, 1e9)
    pilot.last_relay = 0.0
    states = [s.double().numpy() for s in inputs["states"]]  # [N, 4]: pos, vel per step
    relayed = [{j: Neighbour(s[j, :2], s[j, 2:], 0, 0, 0.0) for j in range(1, task.n_agents)}
               for s in states]

    def decide(i):
        pilot.neighbours = relayed[i % len(states)]
        pilot.records.clear()
        state = states[i % len(states)]
        return pilot.decide(0.0, state[0, :2], state[0, 2:])
    return decide


def run_export(args) -> dict:
    from flock_torchrl.checkpoint import load_trained_policy
    from flock_torchrl.twin.export import real_observations

    torch.set_num_threads(args.threads)
    head = header(args.threads)
    head["git"] = git_state()
    try:
        import onnxruntime
        head["versions"]["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        head["versions"]["onnxruntime"] = None
    trained = load_trained_policy(args.policy)
    print(f"flock-bench export | cpu: {head['cpu']} ({head['logical_cpus']} logical) | "
          f"torch threads: {torch.get_num_threads()} | onnxruntime intra-op threads: "
          f"{args.threads} | load avg {format_load(head['loadavg_1_5_15'])} | "
          f"{trained.name} actor {args.policy} | one UAV, batch 1 | {args.calls} x "
          f"{args.repeats} timed calls per subject after {args.warmup}", flush=True)
    inputs = real_observations(trained, steps=args.obs_steps, seed=args.seed)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="flock-bench-export-") as out_dir, torch.no_grad():
        subjects, exported = _subjects({"source": args.policy, "trained": trained}, inputs,
                                       out_dir, args.threads)
        for fn in subjects.values():
            for i in range(args.warmup):
                fn(i)
        calls: dict[str, list[float]] = {name: [] for name in subjects}

        def timer(name):
            fn = subjects[name]

            def block():
                t0w, t0c = time.perf_counter(), time.process_time()
                for i in range(args.calls):
                    t = time.perf_counter()
                    fn(i)
                    calls[name].append(time.perf_counter() - t)
                return time.perf_counter() - t0w, time.process_time() - t0c
            return block

        blocks = interleaved({name: timer(name) for name in subjects}, args.repeats)
    base = statistics.median(calls["torch module"])
    figures, rows = {}, []
    for name, times in calls.items():
        med, p99 = statistics.median(times), _percentile(times, 0.99)
        cpu = sum(blocks[name]["cpu_s"]) / sum(blocks[name]["wall_s"])
        figures[name] = {"median_s": med, "p99_s": p99, "mean_s": statistics.fmean(times),
                         "min_s": min(times), "calls": len(times),
                         "ratio_median_vs_torch_module": med / base,
                         "cpu_over_wall": cpu, "meets_goal_median": med <= GOAL_S,
                         "block_seconds": blocks[name]}
        rows.append([name, f"{med * 1e3:.3f}", f"{p99 * 1e3:.3f}", f"{min(times) * 1e3:.3f}",
                     f"{med / base:.2f}x", f"{cpu:.2f}"])
    print()
    print_table(["subject", "median ms", "p99 ms", "min ms", "vs torch module", "cpu/wall"],
                rows, sys.stdout, left=1)
    total = time.perf_counter() - t_start
    head["loadavg_end"] = loadavg()
    print(f"\ngoal <= {GOAL_S * 1e3:.0f} ms per decision | parity (max |action diff| vs the "
          f"original on {exported.manifest['parity']['rows']} real observations): "
          + ", ".join(f"{k} {v:.1e}" for k, v in
                      exported.manifest["parity"]["max_abs_diff"].items()))
    print(f"total {total:.0f} s, load avg at the end {format_load(head['loadavg_end'])}"
          f" on {head['logical_cpus']} logical CPUs (above 1 per CPU: other processes compete)")
    result = {"command": "flock-bench export " + " ".join(args.argv), "header": head,
              "policy": args.policy, "algo": trained.name, "figures": figures,
              "parity": exported.manifest["parity"], "goal_s": GOAL_S, "total_seconds": total}
    write_json(args.json, result)
    return result


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="per-UAV decision latency: torch vs TorchScript vs ONNX",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("policy", help="policy.pt, a run folder or a checkpoint")
    p.add_argument("--threads", type=int_at_least("--threads"), default=1,
                   help="torch and onnxruntime intra-op threads (default 1)")
    p.add_argument("--calls", type=int_at_least("--calls"), default=500,
                   help="timed calls per subject per repeat (default 500)")
    p.add_argument("--repeats", type=int_at_least("--repeats"), default=4,
                   help="interleaved rounds (default 4: 2000 calls per subject)")
    p.add_argument("--warmup", type=int_at_least("--warmup"), default=200,
                   help="untimed calls per subject first (default 200)")
    p.add_argument("--obs-steps", type=int_at_least("--obs-steps"), default=20,
                   help="env steps of real observations to cycle through (default 20)")
    p.add_argument("--seed", type=int, default=0, help="layout seed of those episodes")
    p.add_argument("--json", metavar="PATH", type=json_output, help="write all figures as JSON")
    p.set_defaults(func=run_export)
