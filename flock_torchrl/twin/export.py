"""Export a trained actor for onboard execution on one UAV: TorchScript and ONNX.

`OnboardActor` is a plain `torch.nn.Module` built from the trained `TensorDictSequential`: the
same sub-modules (egocentric frame, MLPs, the neighbour LSTM, coupler, tanh) run on plain
tensors, so the graph traces with `torch.jit.trace` and exports to ONNX. Inputs, one UAV or a
batch of them:

    observation        [B, 47]      s_f | s_c | s_o, as FlockingEnv's ("agents", "observation")
    neighbour_history  [B, L, 25]   the window of the last L steps, oldest first, of the
                                    manifest's `neighbour_history` kind (BCDDPG actors only)

and the output is the action `[B, 2]` in [-1, 1]. `export_policy` writes into `OUT_DIR`:
`actor.ts` (TorchScript), `actor.onnx` (when onnx is installed) and `export.json` (inputs,
shapes, the source, and the largest difference from the original actor on real FlockingEnv
observations). Any exported file whose actions differ from the original's by more than `atol`
makes the export fail.

    python -m flock_torchrl.twin.export results/train_seed0/bcddpg_seed0_best.pt runs/export
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from flock_torchrl.checkpoint import TrainedPolicy, load_trained_policy
from flock_torchrl.dynamics import observation_sizes
from flock_torchrl.envs.history import NEIGHBOUR_HISTORY
from flock_torchrl.models.bcddpg import WindowLSTM
from flock_torchrl.models.egocentric import EgocentricObservation
from flock_torchrl.results import write_json_atomic
from flock_torchrl.twin.config import reports_config_errors

TORCHSCRIPT_FILE, ONNX_FILE, MANIFEST_FILE = "actor.ts", "actor.onnx", "export.json"
ACTION = "action"
ATOL = 1e-5


class _Slots:
    """The `get` / `set` of a tensordict over a plain dict, keyed by the last key element, for
    running `EgocentricObservation.forward` unchanged on tensors."""

    def __init__(self, values: dict[str, torch.Tensor]):
        self.values = values

    def get(self, key):
        return self.values[key[-1]]

    def set(self, key, value):
        self.values[key[-1]] = value


class _Step(nn.Module):
    """One module of the actor on named tensors."""

    def __init__(self, kind: str, module: nn.Module, in_keys: list[str], out_keys: list[str],
                 input_scale: torch.Tensor | None = None):
        super().__init__()
        self.kind, self.module = kind, module
        self.in_names, self.out_names = in_keys, out_keys
        if input_scale is not None:
            self.register_buffer("input_scale", input_scale.clone())

    def run(self, values: dict[str, torch.Tensor]) -> None:
        if self.kind == "egocentric":
            self.module.forward(_Slots(values))
        elif self.kind == "window_lstm":  # WindowLSTM: zero initial state, last step's output
            # the window is [B, L, F] here, so no reshape (which ONNX would fix to one batch)
            encoded, _ = self.module(values[self.in_names[0]] * self.input_scale)
            values[self.out_names[0]] = encoded[:, -1]
        else:
            out = self.module(*[values[k] for k in self.in_names])
            values[self.out_names[0]] = out


def _leaf(key) -> str:
    if isinstance(key, tuple):
        if len(key) != 2 or key[0] != "agents":
            raise ValueError(f"actor key {key!r}: expected ('agents', name)")
        return key[1]
    return key


def _steps(actor: TensorDictSequential) -> list[_Step]:
    steps = []
    for module in actor.module:
        if isinstance(module, EgocentricObservation):
            steps.append(_Step("egocentric", module, [_leaf(k) for k in module.in_keys],
                               [_leaf(k) for k in module.out_keys]))
        elif isinstance(module, WindowLSTM):
            lstm = module.lstm.lstm
            if not isinstance(lstm, nn.LSTM) or not lstm.batch_first:
                raise ValueError(f"WindowLSTM holds {type(lstm).__name__}: expected a "
                                 f"batch-first torch.nn.LSTM")
            steps.append(_Step("window_lstm", lstm, [_leaf(module.in_keys[0])],
                               [_leaf(module.out_keys[0])], module.input_scale))
        elif isinstance(module, TensorDictModule):
            if len(module.out_keys) != 1:
                raise ValueError(f"actor module {type(module.module).__name__} writes "
                                 f"{module.out_keys}: one output key expected")
            steps.append(_Step("module", module.module, [_leaf(k) for k in module.in_keys],
                               [_leaf(k) for k in module.out_keys]))
        else:
            raise ValueError(f"actor module {type(module).__name__} cannot be exported "
                             f"(known: EgocentricObservation, WindowLSTM, TensorDictModule)")
    return steps


class OnboardActor(nn.Module):
    """A trained actor on plain tensors: `forward(observation[, neighbour_history]) -> action`."""

    def __init__(self, actor: TensorDictSequential, sizes: dict[str, int]):
        super().__init__()
        if not isinstance(actor, TensorDictSequential):
            raise ValueError(f"actor is a {type(actor).__name__}: expected the "
                             f"TensorDictSequential of a trained policy")
        in_keys = {_leaf(k) for k in actor.in_keys}
        known = {"obs_target", "obs_neighbours", "obs_obstacles", "observation",
                 NEIGHBOUR_HISTORY[-1]}
        if in_keys - known:
            raise ValueError(f"actor reads {sorted(in_keys - known)}: not an observation block")
        self.uses_history = NEIGHBOUR_HISTORY[-1] in in_keys
        self.sizes = dict(sizes)
        self.split = [sizes["obs_target"], sizes["obs_neighbours"], sizes["obs_obstacles"]]
        self.steps = nn.ModuleList(_steps(actor))
        if ACTION not in self.steps[-1].out_names:
            raise ValueError(f"the actor's last module writes {self.steps[-1].out_names}, "
                             f"not {ACTION!r}")

    @property
    def input_names(self) -> list[str]:
        return ["observation", NEIGHBOUR_HISTORY[-1]] if self.uses_history else ["observation"]

    def forward(self, observation: torch.Tensor,
                neighbour_history: torch.Tensor | None = None) -> torch.Tensor:
        if observation.dim() != 2 or observation.shape[-1] != self.sizes["observation"]:
            raise ValueError(f"observation has shape {tuple(observation.shape)}: expected "
                             f"[B, {self.sizes['observation']}]")
        if self.uses_history and (neighbour_history is None or neighbour_history.dim() != 3
                                  or neighbour_history.shape[-1] != self.sizes["obs_neighbours"]):
            shape = None if neighbour_history is None else tuple(neighbour_history.shape)
            raise ValueError(f"neighbour_history has shape {shape}: expected "
                             f"[B, L, {self.sizes['obs_neighbours']}]")
        s_f, s_c, s_o = observation.split(self.split, dim=-1)
        values = {"observation": observation, "obs_target": s_f, "obs_neighbours": s_c,
                  "obs_obstacles": s_o}
        if self.uses_history:
            values[NEIGHBOUR_HISTORY[-1]] = neighbour_history
        for step in self.steps:
            step.run(values)
        return values[ACTION]


@dataclass
class ExportResult:
    out_dir: Path
    files: dict[str, str]
    manifest: dict[str, Any]


def real_observations(policy: TrainedPolicy, steps: int = 20, seed: int = 0,
                      num_envs: int = 2) -> dict[str, torch.Tensor]:
    """Per-UAV inputs `[S, ...]` from FlockingEnv episodes flown by the policy itself (with
    the neighbour window), for comparing exported and original actions; also `states`
    `[steps, N, 4]` (pos, vel of every UAV of episode 0) and its `layout` (a reset tensordict)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    from flock_torchrl.envs import FlockingEnv, with_neighbour_history
    from flock_torchrl.rollout import layouts_td

    task = policy.config.env.task_config()
    env = with_neighbour_history(FlockingEnv(num_envs=num_envs, task=task),
                                 policy.history_length, policy.neighbour_history)
    rows = {"observation": [], NEIGHBOUR_HISTORY[-1]: [], ACTION: [], "states": []}
    layouts = layouts_td(task, num_envs, seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset(layouts.clone(), set_state=True)
        for _ in range(steps):
            td = policy.module(td)
            rows["observation"].append(td.get(("agents", "observation")).flatten(0, 1))
            rows[NEIGHBOUR_HISTORY[-1]].append(td.get(NEIGHBOUR_HISTORY).flatten(0, 1))
            rows[ACTION].append(td.get(("agents", ACTION)).flatten(0, 1))
            rows["states"].append(torch.cat([td.get(("agents", "pos"))[:1],
                                             td.get(("agents", "vel"))[:1]], dim=-1))
            td = step_mdp(env.step(td), keep_other=True)
    out = {k: torch.cat(v) for k, v in rows.items()}
    out["layout"] = layouts[0]
    return out


def _original_actions(policy: TrainedPolicy, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
    """The original actor's action for each row, one UAV per call (batch 1)."""
    sizes = observation_sizes(policy.config.env.task_config())
    out = []
    with torch.no_grad():
        for i in range(inputs["observation"].shape[0]):
            obs = inputs["observation"][i:i + 1]
            s_f, s_c, s_o = obs.split([sizes["obs_target"], sizes["obs_neighbours"],
                                       sizes["obs_obstacles"]], dim=-1)
            agents = {"observation": obs, "obs_target": s_f, "obs_neighbours": s_c,
                      "obs_obstacles": s_o,
                      NEIGHBOUR_HISTORY[-1]: inputs[NEIGHBOUR_HISTORY[-1]][i:i + 1]}
            td = TensorDict({"agents": TensorDict(agents, batch_size=[1])}, batch_size=[1])
            out.append(policy.module(td).get(("agents", ACTION)))
    return torch.cat(out)


def onnx_available() -> bool:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def onnx_session(path: str | Path, threads: int = 1):
    """An onnxruntime CPU session with `threads` intra-op and 1 inter-op threads."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), sess_options=options,
                                providers=["CPUExecutionProvider"])


def _example(onboard: OnboardActor, inputs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    return tuple(inputs[name][:1] for name in onboard.input_names)


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


def export_policy(source: str | Path, out_dir: str | Path, onnx: bool | None = None,
                  atol: float = ATOL, steps: int = 20, seed: int = 0) -> ExportResult:
    """Export the trained actor at `source` (policy.pt, run folder or checkpoint) into
    `out_dir`; `onnx=None` exports ONNX when onnx and onnxruntime are installed."""
    policy = load_trained_policy(source)
    sizes = observation_sizes(policy.config.env.task_config())
    onboard = OnboardActor(policy.module, sizes).eval()
    inputs = real_observations(policy, steps=steps, seed=seed)
    reference = _original_actions(policy, inputs)
    rows = inputs["observation"].shape[0]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    diffs: dict[str, float] = {}
    with torch.no_grad():
        feeds = [tuple(inputs[n][i:i + 1] for n in onboard.input_names) for i in range(rows)]
        diffs["module"] = _max_diff(torch.cat([onboard(*f) for f in feeds]), reference)
        with warnings.catch_warnings():  # the input-shape checks are constant in the trace
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(onboard, _example(onboard, inputs), check_trace=False)
        traced = torch.jit.freeze(traced)
        ts_path = out / TORCHSCRIPT_FILE
        traced.save(str(ts_path))
        loaded = torch.jit.load(str(ts_path))
        diffs["torchscript"] = _max_diff(torch.cat([loaded(*f) for f in feeds]), reference)
        batch = tuple(inputs[n] for n in onboard.input_names)
        diffs["torchscript_batch"] = _max_diff(loaded(*batch), reference)
    files = {"torchscript": TORCHSCRIPT_FILE}
    want_onnx = onnx_available() if onnx is None else onnx
    if want_onnx:
        if not onnx_available():
            raise RuntimeError("onnx=True but onnx / onnxruntime are not installed "
                               "(pip install -e '.[export]')")
        onnx_path = out / ONNX_FILE
        _export_onnx(onboard, _example(onboard, inputs), onnx_path)
        session = onnx_session(onnx_path)
        got = [session.run([ACTION], {n: t.numpy() for n, t in zip(onboard.input_names, f)})[0]
               for f in feeds]
        diffs["onnx"] = _max_diff(torch.as_tensor(np.concatenate(got)), reference)
        got = session.run([ACTION], {n: t.numpy() for n, t in zip(onboard.input_names, batch)})
        diffs["onnx_batch"] = _max_diff(torch.as_tensor(got[0]), reference)
        files["onnx"] = ONNX_FILE
    shapes = {"observation": [1, sizes["observation"]]}
    if onboard.uses_history:
        shapes[NEIGHBOUR_HISTORY[-1]] = [1, policy.history_length, sizes["obs_neighbours"]]
    manifest = {"source": str(source), "algo": policy.name, "frames": policy.frames,
                "inputs": onboard.input_names, "input_shapes": shapes,
                "output": ACTION, "output_shape": [1, 2], "history_length": policy.history_length,
                "neighbour_history": policy.neighbour_history,
                "sizes": sizes, "files": files, "task": _task_fields(policy),
                "parity": {"rows": rows, "layout_seed": seed, "atol": atol,
                           "max_abs_diff": diffs}}
    write_json_atomic(out / MANIFEST_FILE, manifest, indent=1)
    bad = {k: v for k, v in diffs.items() if not v <= atol}
    if bad:
        raise RuntimeError(f"exported actor differs from the original by {bad} > atol={atol}")
    return ExportResult(out, files, manifest)


def _task_fields(policy: TrainedPolicy) -> dict[str, Any]:
    task = policy.config.env.task_config()
    return {"n_agents": task.n_agents, "n_obstacles": task.n_obstacles,
            "k_observed_neighbours": task.k_observed_neighbours,
            "n_observed_obstacles": task.n_observed_obstacles, "action_mode": task.action_mode}


def _export_onnx(onboard: OnboardActor, example: tuple[torch.Tensor, ...], path: Path) -> None:
    # The TorchScript-based exporter: the dynamo one needs onnxscript, which is not a dependency.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        # its LSTM warns of batch sizes other than 1; the window has no padding here, and the
        # parity check runs every row, one by one and as one batch
        warnings.filterwarnings("ignore", message="Exporting a model to ONNX with a batch_size")
        torch.onnx.export(onboard, example, str(path), input_names=onboard.input_names,
                          output_names=[ACTION], dynamo=False, opset_version=17,
                          dynamic_axes={n: {0: "batch"} for n in onboard.input_names + [ACTION]})


def load_exported(out_dir: str | Path, runtime: str = "torchscript", threads: int = 1):
    """A callable `f(observation, neighbour_history) -> action [B, 2]` (torch tensors) for an
    export folder; `runtime` is "torchscript" or "onnx"."""
    out = Path(out_dir)
    manifest_path = out / MANIFEST_FILE
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{out} is not an export folder: no {MANIFEST_FILE}")
    manifest = json.loads(manifest_path.read_text())
    names = manifest["inputs"]
    if runtime == "torchscript":
        module = torch.jit.load(str(out / manifest["files"]["torchscript"]))

        def run(observation, neighbour_history=None):
            args = (observation, neighbour_history)[:len(names)]
            with torch.no_grad():
                return module(*args)
    elif runtime == "onnx":
        if "onnx" not in manifest["files"]:
            raise FileNotFoundError(f"{out} holds no ONNX export ({manifest['files']})")
        session = onnx_session(out / manifest["files"]["onnx"], threads)

        def run(observation, neighbour_history=None):
            args = (observation, neighbour_history)[:len(names)]
            feed = {n: a.numpy() for n, a in zip(names, args)}
            return torch.from_numpy(session.run([ACTION], feed)[0])
    else:
        raise ValueError(f"runtime={runtime!r} must be 'torchscript' or 'onnx'")
    run.manifest = manifest
    return run


@reports_config_errors
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flock_torchrl.twin.export",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="policy.pt, a run folder or a checkpoint")
    parser.add_argument("out_dir", help="where actor.ts, actor.onnx and export.json go")
    parser.add_argument("--no-onnx", action="store_true", help="TorchScript only")
    parser.add_argument("--atol", type=float, default=ATOL,
                        help=f"largest action difference allowed (default {ATOL})")
    parser.add_argument("--steps", type=int, default=20,
                        help="env steps of real observations for the parity check")
    parser.add_argument("--seed", type=int, default=0, help="layout seed of those episodes")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps={args.steps} must be >= 1")
    if not args.atol > 0:
        parser.error(f"--atol={args.atol} must be > 0")
    torch.set_num_threads(1)
    result = export_policy(args.policy, args.out_dir, onnx=False if args.no_onnx else None,
                           atol=args.atol, steps=args.steps, seed=args.seed)
    print(json.dumps({"out_dir": str(result.out_dir), "files": result.files,
                      "parity": result.manifest["parity"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
