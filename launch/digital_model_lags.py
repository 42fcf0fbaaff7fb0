"""Which digital-model lag predicts the fleet? A sim-to-real report's variants flown in
FlockingEnv at several velocity lags, on the report's own layouts (paired with its fleet flights)
and on more, beside the fleet's F1 at each link setting the report flew.

    python launch/digital_model_lags.py REPORT_DIR OUT.json [lag | second_order:OMEGA:ZETA ...]

REPORT_DIR holds a `twin.report` run's report.json (its config is reused: layouts, scale, N, M);
for each latency it flew, the digital model also runs with the link's round trip as command
delay, as the report's own digital model does.
Default lags: 1 (the task's model), 0.128 (the one-step fit of the reports), 0.2, 0.33 (the
4-step fit), 0.5. `second_order:15.9:0.41` flies the second-order response that
`launch/calibration_second_order.py` fits.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from flock_torchrl.results import read_json, write_json_atomic
from flock_torchrl.twin.calibration import VelocityModel
from flock_torchrl.twin.report import ReportConfig, digital_model, link_delay_steps

LAGS = (1.0, 0.128, 0.2, 0.33, 0.5)
WIDE_LAYOUTS = 200


def parse_models(tokens: tuple[str, ...]) -> list[tuple[str, VelocityModel]]:
    """(label, velocity response) of each model asked for: a lag in (0, 1], or
    `second_order:OMEGA:ZETA` (the second-order response, omega > 0 per task second, zeta >= 0);
    none: `LAGS`."""
    models = []
    for text in tokens or [str(lag) for lag in LAGS]:
        if text.startswith("second_order:"):
            try:
                omega, zeta = (float(x) for x in text.split(":")[1:])
            except ValueError:
                raise SystemExit(f"{text!r} is not second_order:OMEGA:ZETA") from None
            try:
                models.append((text, VelocityModel(omega=omega, zeta=zeta)))
            except ValueError as error:
                raise SystemExit(f"{text!r}: {error}") from None
            continue
        try:
            lag = float(text)
        except ValueError:
            raise SystemExit(f"lag {text!r} is not a number") from None
        if not 0 < lag <= 1:
            raise SystemExit(f"lag {text!r} must be in (0, 1]")
        models.append((str(lag), VelocityModel(alpha=lag)))
    return models


def main(report_dir: str, out: str, *lags: str) -> None:
    torch.set_num_threads(1)
    chosen = parse_models(lags)
    if not (Path(report_dir) / "report.json").is_file():
        raise SystemExit(f"{report_dir!r} holds no report.json")
    report = read_json(Path(report_dir) / "report.json")
    cfg = ReportConfig(**report["config"])
    rows = {}
    for variant in cfg.variants:
        fleet = report["variants"][variant.name]["fleet"]
        row = {"fleet_F1": {f"{f['latency_s']}_{f['loss']}": f["metrics"]["F1_arrival_rate"]["mean"]
                            for f in fleet}, "digital_model": {}}
        for label, model in chosen:
            paired = digital_model(variant, cfg, model)
            wide = digital_model(variant, cfg, model, layouts=WIDE_LAYOUTS)
            row["digital_model"][label] = {
                f"F1_{cfg.layouts}_layouts": paired["metrics"]["F1_arrival_rate"]["mean"],
                f"F1_{WIDE_LAYOUTS}_layouts": wide["metrics"]["F1_arrival_rate"]["mean"],
                f"F1_{WIDE_LAYOUTS}_layouts_ci95": wide["metrics"]["F1_arrival_rate"]["ci95"]}
            for latency in sorted({f["latency_s"] for f in fleet} - {0.0}):
                steps = link_delay_steps(cfg, latency)  # the link's round trip, as the report
                delayed = digital_model(variant, cfg, model, delay_steps=steps)
                row["digital_model"][label][f"F1_{cfg.layouts}_layouts_delay_{steps}"] = \
                    delayed["metrics"]["F1_arrival_rate"]["mean"]
        print(variant.name, row, flush=True)
        rows[variant.name] = row
    write_json_atomic(out, {"command": " ".join(["python launch/digital_model_lags.py",
                                                 report_dir, out, *lags]),
                            "report_layouts": cfg.layouts, "variants": rows})


if __name__ == "__main__":
    main(*sys.argv[1:])
