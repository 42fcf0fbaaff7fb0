"""The twin's `model_error` (its mirror's prediction against the filter's estimate of the
predicted time) in lockstep flights across a symmetric link, for three digital models: the
filter's extrapolation with a lag, that lag with model-based prediction, and the second-order
response with it.

    python launch/twin_model_error.py OUT.json [LATENCY_S ...]   (default 0 and 0.1; ~4 s a flight)
"""

from __future__ import annotations

import sys

import numpy as np

from flock_torchrl.results import write_json_atomic
from flock_torchrl.twin.links import LinkConfig
from flock_torchrl.twin.lockstep import LockstepFlight, fly

FLIGHT = {"n_agents": 3, "max_steps": 40, "layout_seed": 2}  # tests/test_twin_lockstep.py's
TWINS = {"filter_lag0.09": {"velocity_lag": 0.09},
         "predicted_lag0.09": {"velocity_lag": 0.09, "predict_with_model": True},
         # the online fit at scale 1 (docs/digital_twin.md)
         "predicted_second_order": {"velocity_omega": 7.44, "velocity_zeta": 0.44,
                                    "predict_with_model": True}}


def main(argv: list[str]) -> None:
    if not argv:
        raise SystemExit(__doc__)
    latencies = [float(v) for v in argv[1:]] or [0.0, 0.1]
    rows = []
    for latency in latencies:
        link = LinkConfig(latency_s=latency)
        for name, twin in TWINS.items():
            result = fly(LockstepFlight(**FLIGHT, uplink=link, downlink=link, twin=twin))
            scored = [u["model_error"] for u in result["twin"]["uavs"]]
            rows.append({"latency_s": latency, "twin": name,
                         "model_error_mean": float(np.mean([m["mean"] for m in scored])),
                         "per_uav": scored})
            print(f"latency {latency:.3f} s  {name:24s} model_error "
                  f"{rows[-1]['model_error_mean']:.4f}  scored {[m['count'] for m in scored]}")
    write_json_atomic(argv[0], {"command": "python launch/twin_model_error.py " + " ".join(argv),
                                "flight": FLIGHT, "rows": rows})


if __name__ == "__main__":
    main(sys.argv[1:])
