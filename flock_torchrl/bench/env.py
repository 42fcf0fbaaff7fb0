"""`flock-bench env`: FlockingEnv against VMAS's `flocking` scenario: raw step, torchrl
`EnvBase.step`, a torchrl `Collector`, and a memory-bandwidth floor for one step.

Every figure is the median of `--repeats` timed repeats of a fixed number of steps, after a
warm-up; the two environments are timed interleaved (A, B, A, B, ...) so that load from other
processes hits both alike. `--json PATH` writes every figure, including each repeat's time.

Example:
    flock-bench env --threads 1 --json bench_env.json
"""

from __future__ import annotations

import statistics
import sys
import time
from typing import Callable

import torch

from flock_torchrl.bench.common import (clock, cpu_over_wall, fmt_rate, format_load, header,
                                        interleaved, json_output, int_at_least,
                                        positive_int_list, print_table, since, write_json)

N_AGENTS = 6
N_OBSTACLES = 6
ACTION_KEY = ("agents", "action")
# state tensors FlockingEnv._step reads (besides the action)
FLOCK_STATE = ("pos", "vel", "heading", "status", "has_collided", "target_pos", "obstacle_pos",
               "obstacle_radius", "step_count")


# ---------------------------------------------------------------------------- helpers
def steps_for(batch: int, args) -> int:
    """Steps per repeat: `--steps` if given, else ~`--frames` env-steps, clamped."""
    if args.steps:
        return args.steps
    return max(args.min_steps, min(args.max_steps, round(args.frames / batch)))


def warmup_for(steps: int) -> int:
    return max(2, steps // 5)


def action_pool(batch: int, kind: str, seed: int, pool: int = 16) -> list[torch.Tensor]:
    """Pre-drawn actions `[B, N, 2]` in [-1, 1]: one fixed draw ("constant") or `pool` draws
    cycled through ("random"), so that no RNG cost lands in the timed loops."""
    g = torch.Generator().manual_seed(seed)
    count = 1 if kind == "constant" else pool
    return [torch.rand(batch, N_AGENTS, 2, generator=g) * 2 - 1 for _ in range(count)]


def rate_row(batch: int, steps: int, times: dict[str, dict[str, list[float]]],
             names: tuple[str, ...], frames_per_call: int | None = None) -> dict:
    """Medians and rates of each name in `names`; `ratio` = first / second (if two).

    `frames_per_call`: env-steps per timed unit (default B x steps). `cpu_over_wall`: process CPU
    time over wall time of the row's repeats (below 1: this process waited for a core).
    """
    env_steps = frames_per_call if frames_per_call is not None else batch * steps
    row = {"batch": batch, "steps": steps, "env_steps_per_repeat": env_steps,
           "repeat_seconds": {n: times[n] for n in names}}
    for name in names:
        med = statistics.median(times[name]["wall_s"])
        cpu_med = statistics.median(times[name]["cpu_s"])
        row[name] = {"median_s": med, "median_cpu_s": cpu_med, "ms_per_step": 1e3 * med / steps,
                     "env_steps_per_s": env_steps / med,
                     "agent_steps_per_s": env_steps * N_AGENTS / med,
                     "env_steps_per_cpu_s": env_steps / cpu_med if cpu_med > 0 else None}
    row["cpu_over_wall"] = cpu_over_wall(times, names)
    row["ratio"] = (row[names[0]]["env_steps_per_s"] / row[names[1]]["env_steps_per_s"]
                    if len(names) > 1 else None)
    return row


# ---------------------------------------------------------------------------- env factories
def make_flock(batch: int, seed: int):
    from flock_torchrl.envs import FlockingEnv
    return FlockingEnv(num_envs=batch, n_agents=N_AGENTS, n_obstacles=N_OBSTACLES, seed=seed,
                       device="cpu", action_mode="heading")


def make_vmas_raw(batch: int, seed: int):
    import vmas
    return vmas.make_env("flocking", num_envs=batch, device="cpu", continuous_actions=True,
                         n_agents=N_AGENTS, n_obstacles=N_OBSTACLES, seed=seed)


def make_vmas_wrapped(batch: int, seed: int, max_steps: int | None = None):
    from torchrl.envs.libs.vmas import VmasEnv
    return VmasEnv(scenario="flocking", num_envs=batch, device="cpu", continuous_actions=True,
                   n_agents=N_AGENTS, n_obstacles=N_OBSTACLES, seed=seed, max_steps=max_steps)


# ---------------------------------------------------------------------------- timing loops
Timer = Callable[[int], tuple[float, float]]


def flock_raw_timer(env, actions: list[torch.Tensor]) -> Timer:
    """`FlockingEnv._step` (the env's own step, no torchrl bookkeeping), no resets."""
    from tensordict import TensorDict
    b = env.num_envs
    tds = [TensorDict({"agents": TensorDict({"action": a}, batch_size=(b, N_AGENTS))},
                      batch_size=(b,)) for a in actions]
    env.reset()

    def run(steps: int) -> tuple[float, float]:
        step, k = env._step, len(tds)
        t0 = clock()
        for i in range(steps):
            step(tds[i % k])
        return since(t0)
    return run


def vmas_raw_timer(env, actions: list[torch.Tensor]) -> Timer:
    """`vmas.simulator.environment.Environment.step(list of [B, 2] actions)`, no resets."""
    lists = [[a[:, j].contiguous() for j in range(N_AGENTS)] for a in actions]
    env.reset()

    def run(steps: int) -> tuple[float, float]:
        step, k = env.step, len(lists)
        t0 = clock()
        for i in range(steps):
            step(lists[i % k])
        return since(t0)
    return run


def wrapped_timer(env, actions: list[torch.Tensor]) -> Timer:
    """torchrl `EnvBase.step` loop, no resets: set action, step, carry on from "next"."""
    state = {"td": env.reset()}

    def run(steps: int) -> tuple[float, float]:
        td, k = state["td"], len(actions)
        t0 = clock()
        for i in range(steps):
            td.set(ACTION_KEY, actions[i % k])
            td = env.step(td).get("next")
        elapsed = since(t0)
        state["td"] = td
        return elapsed
    return run


class ConstantPolicy:
    """Writes one fixed action into every tensordict (a policy for the Collector)."""

    def __init__(self, action: torch.Tensor):
        self.action = action

    def __call__(self, td):
        td.set(ACTION_KEY, self.action)
        return td


def make_policy(env, kind: str, action: torch.Tensor):
    if kind == "constant":
        return ConstantPolicy(action)
    from torchrl.envs.utils import RandomPolicy
    return RandomPolicy(env.full_action_spec)


def collector_timer(env, policy, frames_per_batch: int):
    """One `next()` of a torchrl `Collector` over `env` (auto-resets done episodes)."""
    from torchrl.collectors import Collector
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1)
    it = iter(collector)

    def run(_steps: int) -> tuple[float, float]:
        t0 = clock()
        batch = next(it)
        elapsed = since(t0)
        assert batch.numel() == frames_per_batch, (batch.shape, frames_per_batch)
        return elapsed
    return run, collector


# ---------------------------------------------------------------------------- sections
def section_step(batch, steps, args, use_vmas, kinds) -> dict:
    """Raw and/or wrapped step loops of both envs, all interleaved in one repeat loop."""
    actions = action_pool(batch, args.actions, args.seed)
    timers = {}
    if "raw" in kinds:
        timers["raw/flock"] = flock_raw_timer(make_flock(batch, args.seed), actions)
        if use_vmas:
            timers["raw/vmas"] = vmas_raw_timer(make_vmas_raw(batch, args.seed), actions)
    if "wrapped" in kinds:
        timers["wrapped/flock"] = wrapped_timer(make_flock(batch, args.seed), actions)
        if use_vmas:
            timers["wrapped/vmas"] = wrapped_timer(make_vmas_wrapped(batch, args.seed), actions)
    for run in timers.values():
        run(warmup_for(steps))
    times = interleaved({n: (lambda r=r: r(steps)) for n, r in timers.items()}, args.repeats)
    rows = {}
    for kind in kinds:
        sub = {n.split("/")[1]: t for n, t in times.items() if n.startswith(kind + "/")}
        rows[kind] = rate_row(batch, steps, sub, tuple(sub))
    return rows


def section_collector(batch, steps, args, use_vmas) -> dict:
    action = action_pool(batch, "constant", args.seed)[0]
    fpb = batch * steps
    envs = {"flock": make_flock(batch, args.seed)}
    if use_vmas:
        envs["vmas"] = make_vmas_wrapped(batch, args.seed, max_steps=args.vmas_max_steps)
    timers, collectors = {}, []
    for name, env in envs.items():
        run, coll = collector_timer(env, make_policy(env, args.actions, action), fpb)
        timers[name] = run
        collectors.append(coll)
    try:
        for run in timers.values():  # warm-up: one batch each
            run(steps)
        times = interleaved({n: (lambda r=r: r(steps)) for n, r in timers.items()}, args.repeats)
    finally:
        for coll in collectors:
            coll.shutdown()
    return rate_row(batch, steps, times, tuple(times), frames_per_call=fpb)


def copy_bandwidth(megabytes: int, repeats: int) -> dict:
    """Bytes moved per second (read + write) by `dst.copy_(src)` of a `megabytes` MiB buffer."""
    n = megabytes * 2**20 // 4
    src = torch.rand(n)
    dst = torch.empty_like(src)
    dst.copy_(src)  # touch the pages
    times = []
    for _ in range(max(3, repeats)):
        t0 = time.perf_counter()
        dst.copy_(src)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    moved = 2 * src.nbytes
    return {"buffer_bytes": src.nbytes, "median_s": med, "best_s": min(times),
            "bytes_per_s": moved / med, "best_bytes_per_s": moved / min(times)}


def _leaf_tensors(td):
    return [v for v in td.values(include_nested=True, leaves_only=True)
            if isinstance(v, torch.Tensor)]


def _storages(tensors) -> dict[int, int]:
    """data_ptr -> nbytes of the distinct storages behind `tensors` (views count once)."""
    out = {}
    for t in tensors:
        st = t.untyped_storage()
        out.setdefault(st.data_ptr(), st.nbytes())
    return out


def step_bytes(batch: int, seed: int) -> dict:
    """Bytes one `FlockingEnv._step` must at least read and write.

    read: the action plus the state tensors the step starts from (`FLOCK_STATE`);
    written: every distinct tensor storage in the step's output tensordict (observation with its
    block views, reward, done flags, the new state) that is not a pre-step state tensor passed
    through (the layout). Intermediates (distance matrices, top-k, stacks) are not counted, so
    this is a lower bound on the traffic.
    """
    env = make_flock(batch, seed)
    td = env.reset()
    td.set(ACTION_KEY, action_pool(batch, "constant", seed)[0])
    state = [getattr(env, name) for name in FLOCK_STATE]  # kept alive: no address reuse
    before = _storages(state + [td.get(ACTION_KEY)])
    out = env._step(td)
    after = _storages(_leaf_tensors(out))
    written = {p: n for p, n in after.items() if p not in before}
    per_key = {".".join(k) if isinstance(k, tuple) else k: v.nbytes
               for k, v in out.items(include_nested=True, leaves_only=True)}
    read, wrote = sum(before.values()), sum(written.values())
    return {"read_bytes": read, "written_bytes": wrote, "total_bytes": read + wrote,
            "output_leaf_nbytes": per_key}


def section_floor(args, raw_rows, wrapped_rows) -> dict:
    batch = args.floor_batch
    bw = copy_bandwidth(args.copy_mb, args.repeats)
    sb = step_bytes(batch, args.seed)
    floor_s = sb["total_bytes"] / bw["bytes_per_s"]
    out = {"batch": batch, "bandwidth": bw, "step_bytes": sb, "floor_s_per_step": floor_s}
    measured = {}
    for label, rows in (("raw", raw_rows), ("wrapped", wrapped_rows)):
        row = next((r for r in rows if r["batch"] == batch), None)
        if row is not None:
            measured[label] = row["flock"]["ms_per_step"] / 1e3
    if "raw" not in measured:  # not in --batch-sizes: time the raw step here
        steps = steps_for(batch, args)
        timer = flock_raw_timer(make_flock(batch, args.seed),
                                action_pool(batch, args.actions, args.seed))
        timer(warmup_for(steps))
        t = statistics.median(timer(steps)[0] for _ in range(args.repeats))
        measured["raw"] = t / steps
    out["measured_s_per_step"] = measured
    out["measured_over_floor"] = {k: v / floor_s for k, v in measured.items()}
    return out


# ---------------------------------------------------------------------------- printing
def print_rate_table(title: str, rows: list[dict], unit: str, agent_unit: str,
                     out=None) -> None:
    out = out or sys.stdout
    print(f"\n== {title} ==", file=out)
    has_vmas = bool(rows) and "vmas" in rows[0]
    cols = ["B", "steps", "Flock ms/step", f"Flock {unit}/s", f"Flock {agent_unit}/s"]
    if has_vmas:
        cols += ["VMAS ms/step", f"VMAS {unit}/s", f"VMAS {agent_unit}/s", "Flock/VMAS"]
    cols.append("cpu/wall")
    lines = []
    for r in rows:
        f = r["flock"]
        line = [str(r["batch"]), str(r["steps"]), f"{f['ms_per_step']:.3f}",
                fmt_rate(f["env_steps_per_s"]), fmt_rate(f["agent_steps_per_s"])]
        if has_vmas:
            v = r["vmas"]
            line += [f"{v['ms_per_step']:.3f}", fmt_rate(v["env_steps_per_s"]),
                     fmt_rate(v["agent_steps_per_s"]), f"{r['ratio']:.1f}x"]
        line.append(f"{r['cpu_over_wall']:.2f}")
        lines.append(line)
    print_table(cols, lines, out)


def print_floor(fl: dict, out=None) -> None:
    out = out or sys.stdout
    sb, bw = fl["step_bytes"], fl["bandwidth"]
    print(f"\n== memory floor, FlockingEnv at B={fl['batch']} ==", file=out)
    print(f"bytes per step: read {sb['read_bytes'] / 1e6:.2f} MB (action + state tensors) "
          f"+ written {sb['written_bytes'] / 1e6:.2f} MB (new distinct storages in the step's "
          f"output tensordict) = {sb['total_bytes'] / 1e6:.2f} MB; intermediates not counted "
          f"(lower bound)", file=out)
    print(f"copy bandwidth: {bw['bytes_per_s'] / 1e9:.2f} GB/s (read+write, median "
          f"tensor.copy_ of {bw['buffer_bytes'] / 2**20:.0f} MiB; best "
          f"{bw['best_bytes_per_s'] / 1e9:.2f} GB/s)", file=out)
    print(f"floor: {fl['floor_s_per_step'] * 1e3:.3f} ms/step", file=out)
    for k, v in fl["measured_s_per_step"].items():
        print(f"measured {k}: {v * 1e3:.3f} ms/step = {fl['measured_over_floor'][k]:.1f}x floor",
              file=out)


# ---------------------------------------------------------------------------- entry points
SECTIONS = ("raw", "wrapped", "collector", "floor")


def run_env(args) -> dict:
    torch.set_num_threads(args.threads)
    if args.vmas_max_steps == 0:
        args.vmas_max_steps = None
    use_vmas = not args.no_vmas
    if use_vmas:
        try:
            import vmas  # noqa: F401
        except ImportError:
            print("vmas is not installed (pip install 'flock_torchrl[bench]'); "
                  "timing FlockingEnv only", file=sys.stderr)
            use_vmas = False
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise SystemExit(f"unknown --sections {bad}; choose from {SECTIONS}")
    batches = args.batch_sizes
    head = header(args.threads)
    result = {"command": "flock-bench env " + " ".join(args.argv), "header": head,
              "config": {"batch_sizes": batches, "repeats": args.repeats,
                         "actions": args.actions, "steps_per_repeat":
                             {b: steps_for(b, args) for b in batches},
                         "n_agents": N_AGENTS, "n_obstacles": N_OBSTACLES,
                         "action_mode": "heading", "vmas": use_vmas,
                         "vmas_collector_max_steps": args.vmas_max_steps, "seed": args.seed}}
    v = head["versions"]
    print(f"flock-bench env | cpu: {head['cpu']} ({head['logical_cpus']} logical) | "
          f"threads: {torch.get_num_threads()} | torch {v['torch']} torchrl {v['torchrl']} "
          f"tensordict {v['tensordict']} vmas {v['vmas']} | load avg "
          f"{format_load(head['loadavg_1_5_15'])}")
    print(f"N={N_AGENTS} agents, M={N_OBSTACLES} obstacles, heading mode, {args.actions} actions "
          f"in [-1,1]; median of {args.repeats} interleaved repeats; 'env-steps' = B x steps",
          flush=True)
    t_start = time.perf_counter()
    raw_rows, wrapped_rows, coll_rows = [], [], []
    for batch in batches:
        steps = steps_for(batch, args)
        kinds = [k for k in ("raw", "wrapped") if k in sections]
        if kinds:
            rows = section_step(batch, steps, args, use_vmas, kinds)
            if "raw" in rows:
                raw_rows.append(rows["raw"])
            if "wrapped" in rows:
                wrapped_rows.append(rows["wrapped"])
        if "collector" in sections:
            coll_rows.append(section_collector(batch, steps, args, use_vmas))
        print(f"  .. B={batch} done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr)
    vs_raw = " vs vmas Environment.step" if use_vmas else ""
    vs_wrapped = " vs torchrl VmasEnv" if use_vmas else ""
    vs_coll = f"; VmasEnv max_steps={args.vmas_max_steps}" if use_vmas else ""
    if raw_rows:
        result["raw"] = raw_rows
        print_rate_table(f"raw step: FlockingEnv._step{vs_raw} (no resets)", raw_rows,
                         "env-steps", "agent-steps")
    if wrapped_rows:
        result["wrapped"] = wrapped_rows
        print_rate_table(f"torchrl EnvBase.step: FlockingEnv{vs_wrapped} (no resets)",
                         wrapped_rows, "env-steps", "agent-steps")
    if coll_rows:
        result["collector"] = coll_rows
        print_rate_table(f"torchrl Collector (frames_per_batch = B x steps, auto-reset{vs_coll})",
                         coll_rows, "frames", "agent-frames")
    if "floor" in sections:
        result["floor"] = section_floor(args, raw_rows, wrapped_rows)
        print_floor(result["floor"])
    result["total_seconds"] = time.perf_counter() - t_start
    print("cpu/wall: process CPU time / wall time over a row's repeats (< 1: waited for a core)")
    print(f"\ntotal {result['total_seconds']:.0f} s")
    write_json(args.json, result)
    return result


def add_parser(sub) -> None:
    """The `env` subcommand of the `flock-bench` parser."""
    env = sub.add_parser("env", help="FlockingEnv vs VMAS flocking: step, EnvBase.step, "
                                     "Collector, memory floor",
                         description=__doc__.split("\n\n")[0])
    env.add_argument("--batch-sizes", type=positive_int_list("--batch-sizes"),
                     default=[1, 64, 1024, 4096],
                     help="comma-separated B values (default: 1,64,1024,4096)")
    env.add_argument("--repeats", type=int_at_least("--repeats"),
                     default=5, help="timed repeats per figure (median)")
    env.add_argument("--frames", type=int_at_least("--frames"), default=8192,
                     help="target env-steps (B x steps) per repeat (default 8192)")
    env.add_argument("--min-steps", type=int_at_least("--min-steps"),
                     default=4, help="fewest steps per repeat")
    env.add_argument("--max-steps", type=int_at_least("--max-steps"),
                     default=100, help="most steps per repeat")
    env.add_argument("--steps", type=int_at_least("--steps", 0), default=0,
                     help="fixed steps per repeat for every B (overrides --frames)")
    env.add_argument("--actions", choices=("random", "constant"), default="random",
                     help="random: cycle 16 pre-drawn uniform actions (RandomPolicy in the "
                          "collector); constant: one fixed draw")
    env.add_argument("--threads", type=int_at_least("--threads"),
                     default=1, help="torch.set_num_threads (default 1)")
    env.add_argument("--sections", default=",".join(SECTIONS),
                     help=f"comma-separated subset of {','.join(SECTIONS)}")
    env.add_argument("--floor-batch", type=int_at_least("--floor-batch"), default=4096,
                     help="B for the memory-floor estimate (default 4096)")
    env.add_argument("--copy-mb", type=int_at_least("--copy-mb"), default=256,
                     help="MiB copied to measure memory bandwidth (default 256)")
    env.add_argument("--vmas-max-steps", type=int_at_least("--vmas-max-steps"), default=150,
                     help="VmasEnv max_steps in the collector section (FlockingEnv truncates "
                          "at 150); 0: none")
    env.add_argument("--no-vmas", action="store_true", help="time FlockingEnv only")
    env.add_argument("--seed", type=int, default=0)
    env.add_argument("--json", metavar="PATH", type=json_output, help="write all figures as JSON")
    env.set_defaults(func=run_env)
