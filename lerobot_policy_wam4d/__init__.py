"""wam4d's trained policy as a LeRobot policy plugin (``type: wam4d``), and the export that
writes a wam4d checkpoint as a LeRobot pretrained-policy folder.

This package is its own distribution, ``lerobot_policy_wam4d`` (``pyproject.toml`` here, which
``make setup`` installs), because lerobot 0.4.4 finds plugins by distribution name:
``register_third_party_plugins``, which ``lerobot-eval`` and ``lerobot-train`` call first,
imports every installed distribution named ``lerobot_policy_*``. LeRobot is loaded by then,
so importing this package registers the config type (``configuration_wam4d``) at once. Without
LeRobot loaded it imports nothing heavy, so that loading wam4d's command line stays light; the
register then happens when ``configuration_wam4d`` is imported, as ``load_plugin`` (any
``*.discover_packages_path`` argument) also does."""

import sys as _sys

if "lerobot.configs.policies" in _sys.modules:  # imported by LeRobot's own plugin discovery
    from lerobot_policy_wam4d import configuration_wam4d  # noqa: F401  (registers ``wam4d``)
