"""Handler of ``wam4d export``: a checkpoint as a LeRobot pretrained-policy folder."""

from __future__ import annotations

import argparse
from typing import Any

from wam4d.errors import Wam4dError


def cli_export(section: Any, args: argparse.Namespace) -> int:
    try:
        from lerobot_policy_wam4d.export import export
    except ModuleNotFoundError as err:
        if err.name != "lerobot_policy_wam4d":
            raise
        raise Wam4dError("the plugin distribution lerobot_policy_wam4d is not installed, "
                         "which writes LeRobot policy folders; run `make setup`, or `pip install "
                         "-e lerobot_policy_wam4d` from the project root") from None
    to = export(args.checkpoint, args.to, overwrite=args.overwrite,
                n_action_steps=args.n_action_steps, flow_steps=args.flow_steps)
    print(f"wrote {to}\n  lerobot-eval --policy.path={to} --env.type=...")
    return 0
