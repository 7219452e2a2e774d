"""wam4d's trained policy as a LeRobot policy plugin (``type: wam4d``), and the export that
writes a wam4d checkpoint as a LeRobot pretrained-policy folder.

LeRobot finds the plugin with ``--env.discover_packages_path=lerobot_policy_wam4d`` (any
``*.discover_packages_path`` argument; lerobot-eval 0.4.4 refuses ``--policy.`` beside
``--policy.path``): its ``load_plugin`` imports this package and every module in it, and
:mod:`~lerobot_policy_wam4d.configuration_wam4d` registers the config type. This file
imports nothing heavy, so that loading wam4d's command line stays light."""
