"""Handler of ``wam4d export``: a checkpoint as a LeRobot pretrained-policy folder."""

from __future__ import annotations

import argparse
from typing import Any


def cli_export(section: Any, args: argparse.Namespace) -> int:
    from lerobot_policy_wam4d.export import export

    to = export(args.checkpoint, args.to, overwrite=args.overwrite,
                n_action_steps=args.n_action_steps, flow_steps=args.flow_steps)
    print(f"wrote {to}\n  lerobot-eval --policy.path={to} "
          "--env.discover_packages_path=lerobot_policy_wam4d --env.type=...")
    return 0
