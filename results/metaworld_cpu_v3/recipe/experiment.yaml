# The v3 recipe on the study's tasks: does the default WAM learn button-press and drawer-open on
# every training seed, and how does it stand against LeRobot's own Diffusion Policy trained on
# the same demonstrations with the same CPU budget?
#
#   wam4d compare experiments/metaworld_cpu_v3_recipe.yaml   # run, or continue where it stopped
#
# Results: results/metaworld_cpu_v3/recipe/report.md; the levers that led to this recipe and
# their commands: results/metaworld_cpu_v3/recipe/README.md.
name: metaworld_cpu_v3_recipe
description: >
  The recipe of the v3 study, over six training seeds. The default WAM (wam_dit preset
  `default`: width 128, 4 blocks, 64 px) with 16-pixel patches (4 x 4 per frame, 58 tokens),
  actions normalised to [-1, 1] by min-max, 2,500 steps of batch 64, trained without alignment
  on scripted Meta-World demonstrations of button-press and drawer-open (40 each, as the v2
  study collects them). Every run is evaluated on the same 50 episodes per task, clean and
  under the v2 study's four perturbation dimensions at level 2.
work_dir: runs/compare/metaworld_cpu_v3_recipe
results_dir: results/metaworld_cpu_v3/recipe
base:
  collect:
    tasks: [button-press-v3, drawer-open-v3]
    episodes_per_task: 40
  train:
    mode: baseline
    preset: default
    patch: 16
    action_norm: minmax
    steps: 2500
    ckpt_every: 500
    val_every: 500
  eval:
    episodes_per_task: 50
    horizon: 120          # 1.3 x the longest demonstration (drawer-open: 86-93 steps)
    flow_steps: 5
    execute_steps: 4
    videos_per_condition: 1
    batch_envs: 4
arms:
  - name: baseline
    about: "the v3 recipe without alignment (train.mode baseline: every window of the dataset)"
  - name: lerobot_dp
    about: >
      the anchor: LeRobot's own Diffusion Policy (lerobot 0.4.4), trained by lerobot-train on the
      same demonstrations with the camera and the proprioceptive state as its only inputs, sized for
      the same CPU budget per seed (train/lerobot_anchor.py)
    seeds: [0, 1, 2]
    overrides:
      train: {trainer: lerobot, steps: 1000, batch_size: 32, ckpt_every: 500}
control: baseline
seeds: [0, 1, 2, 3, 4, 5]
conditions:
  perturbations: [camera, light, noise, layout]
  level: 2
analyses: []
statistics: {bootstrap: 4000, seed: 0}
notes: |
  **Goals, set before any run** (the competent-baseline issue): clean success >= 85 % on
  average over at least six seeds, a seed SD <= 6 points, no seed with either task below 60 %
  clean, <= 20 min of training per seed on the idle 2-core CPU, and the perturbed average
  beside it.

  **Why 2,500 steps of batch 64.** At batch 64, 2,000 steps gave 87 / 73 / 89 % over three
  seeds (no task below 72 %; README.md, fourth round), and 4,000 steps 98.7 % over six seeds
  (SD 2.4, no task below 88 %), but 22-29 min of training per seed against the 20-min budget
  (those six runs and their report are kept in levers/batch64_4000/). 4,000 steps of batch 32
  gave 97 % on seed 0 and 66 % on seed 1 (drawer-open 40 %): half the samples lose the hard
  seed (levers/batch32_4000/). So the budget is met by fewer steps of the same batch. A step
  took 0.28-0.45 s on the idle machine over its sittings (0.397 s on 2026-12-24, when this
  schedule was chosen), and a run adds about 75 s of start-up, validation and checkpoints:
  3,000 steps would take 15-24 min, 2,500 steps 13-20 min. The train step times of every run
  are in the report.
