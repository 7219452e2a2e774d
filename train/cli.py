"""``wam4d train`` on the command line: one run, or one run per combination of ``--sweep`` values."""

from __future__ import annotations

import argparse
import itertools
import json
import os
from pathlib import Path

from wam4d.config import StoreConfig, TrainConfig
from wam4d.configtools import to_dict
from wam4d.progress import get_logger
from wam4d.train.trainer import train

log = get_logger("wam4d.train")


def sweep_configs(cfg: TrainConfig, sweeps: list[str]) -> list[tuple[str, TrainConfig]]:
    """``["align.layer=1,2", "align.lambda_dest=0,0.01"]`` -> one config per combination."""
    from wam4d.config import parse_override
    from wam4d.configtools import apply_override, build, path_component

    axes = []
    for text in sweeps:
        key, _ = parse_override(text.split("=", 1)[0] + "=0")
        values = [parse_override(f"{key}={v}")[1] for v in text.split("=", 1)[1].split(",")]
        axes.append([(key.removeprefix("train."), v) for v in values])
    out = []
    for combo in itertools.product(*axes):
        raw = to_dict(cfg)
        name = path_component("_".join(f"{k.split('.')[-1]}={v}" for k, v in combo),
                              f"--sweep {', '.join(sweeps)}: the run folder")  # one folder in train.output
        for k, v in combo:
            apply_override(raw, k, v)
        raw["output"] = str(Path(cfg.output) / name)
        out.append((name, build(TrainConfig, raw, "train")))
    return out


def cli_train(section: TrainConfig, store: StoreConfig, args: argparse.Namespace) -> int:
    """Handler of ``wam4d train`` (``--sweep KEY=V1,V2`` runs one run per value; ``store``: the
    latent cache)."""
    sweeps = list(getattr(args, "sweep", None) or [])
    runs = sweep_configs(section, sweeps) if sweeps else [("", section)]
    for name, cfg in runs:
        if name:
            log.info("sweep run %s -> %s", name, cfg.output)
        last = train(cfg, store=store, resume=bool(getattr(args, "resume", False)),
                     overwrite=bool(getattr(args, "overwrite", False)))
        if int(os.environ.get("RANK", "0")) == 0:
            shown = {k: round(v, 5) for k, v in last.items() if k.startswith(("loss/", "val/"))}
            print(f"{cfg.output}: step {cfg.steps}, {json.dumps(shown)}")
    return 0
