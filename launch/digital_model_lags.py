"""Which digital-model lag predicts the fleet? A sim-to-real report's variants flown in
FlockingEnv at several velocity lags, on the report's own layouts (paired with its fleet flights)
and on more, beside the fleet's F1 at each link setting the report flew.

    python launch/digital_model_lags.py REPORT_DIR OUT.json [lag ...]

REPORT_DIR holds a `twin.report` run's report.json (its config is reused: layouts, scale, N, M);
for each latency it flew, the digital model also runs with the link's round trip as command
delay, as the report's own digital model does.
Default lags: 1 (the task's model), 0.128 (the one-step fit), 0.2, 0.33 (the 4-step fit), 0.5.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from flock_torchrl.results import read_json, write_json_atomic
from flock_torchrl.twin.report import ReportConfig, digital_model, link_delay_steps

LAGS = (1.0, 0.128, 0.2, 0.33, 0.5)
WIDE_LAYOUTS = 200


def parse_lags(lags: tuple[str, ...]) -> list[float]:
    """The velocity lags asked for, each a number in (0, 1]; none: `LAGS`."""
    parsed = []
    for text in lags:
        try:
            lag = float(text)
        except ValueError:
            raise SystemExit(f"lag {text!r} is not a number") from None
        if not 0 < lag <= 1:
            raise SystemExit(f"lag {text!r} must be in (0, 1]")
        parsed.append(lag)
    return parsed or list(LAGS)


def main(report_dir: str, out: str, *lags: str) -> None:
    torch.set_num_threads(1)
    chosen = parse_lags(lags)
    if not (Path(report_dir) / "report.json").is_file():
        raise SystemExit(f"{report_dir!r} holds no report.json")
    report = read_json(Path(report_dir) / "report.json")
    cfg = ReportConfig(**report["config"])
    rows = {}
    for variant in cfg.variants:
        fleet = report["variants"][variant.name]["fleet"]
        row = {"fleet_F1": {f"{f['latency_s']}_{f['loss']}": f["metrics"]["F1_arrival_rate"]["mean"]
                            for f in fleet}, "digital_model": {}}
        for lag in chosen:
            paired = digital_model(variant, cfg, lag)
            wide = digital_model(variant, cfg, lag, layouts=WIDE_LAYOUTS)
            row["digital_model"][str(lag)] = {
                f"F1_{cfg.layouts}_layouts": paired["metrics"]["F1_arrival_rate"]["mean"],
                f"F1_{WIDE_LAYOUTS}_layouts": wide["metrics"]["F1_arrival_rate"]["mean"],
                f"F1_{WIDE_LAYOUTS}_layouts_ci95": wide["metrics"]["F1_arrival_rate"]["ci95"]}
            for latency in sorted({f["latency_s"] for f in fleet} - {0.0}):
                steps = link_delay_steps(cfg, latency)  # the link's round trip, as the report
                delayed = digital_model(variant, cfg, lag, delay_steps=steps)
                row["digital_model"][str(lag)][f"F1_{cfg.layouts}_layouts_delay_{steps}"] = \
                    delayed["metrics"]["F1_arrival_rate"]["mean"]
        print(variant.name, row, flush=True)
        rows[variant.name] = row
    write_json_atomic(out, {"command": " ".join(["python launch/digital_model_lags.py",
                                                 report_dir, out, *lags]),
                            "report_layouts": cfg.layouts, "variants": rows})


if __name__ == "__main__":
    main(*sys.argv[1:])
