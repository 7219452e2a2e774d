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
  actions normalised to [-1, 1] by min-max, 4,000 steps of batch 64, trained without alignment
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
    steps: 4000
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
  - name: bf16_compiled
    about: >
      the recipe with its matrix products in bfloat16 (train.precision bf16: torch.autocast on the
      CPU; weights, optimiser state and losses stay float32) and the training step under
      torch.compile (train.compile): the same 4,000 steps of batch 64 in about half the time on a
      CPU with bfloat16 instructions (avx512_bf16), the lever for the 20-min goal
    overrides:
      train: {precision: bf16, compile: true}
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

  **Why 4,000 steps of batch 64.** At batch 64, 2,000 steps gave 87 / 73 / 89 % over three
  seeds (no task below 72 %) and 4,000 steps 100 and 98 % over seeds 2 and 1 (README.md, fourth
  round). 4,000 steps of batch 32, the cheaper schedule tried first in this experiment, gave
  97 % on seed 0 but 66 % on seed 1 (drawer-open 40 %): half the samples lose the hard seed
  (README.md, fifth round; its runs are kept in levers/batch32_4000/). A step of batch 64 took
  0.29-0.42 s on the idle machine in five sittings (the machine's speed varies by that much
  from one sitting to the next), so 4,000 steps take 19-28 min against the 20-min budget; the
  train step times of every run are in the report.

  **Fewer steps do not keep the recipe competent.** 2,500 steps of batch 64, which fit
  the 20-min budget at the 0.41-0.42 s step of 2026-12-24 (17.4-17.9 min per seed), gave 88 / 83
  / 75 % clean over seeds 0-2 (mean 82.0, SD 6.6; button-press 62 % on seed 2), against 100 / 98
  / 100 % at 4,000 steps on the same seeds (README.md, ninth round; the runs are kept in
  levers/batch64_2500/). The experiment keeps 4,000 steps.

  **The recipe's final configuration: bf16 under torch.compile** (arm bf16_compiled, added
  2026-12-25 after the other arms had finished; README.md, tenth round). The same 4,000 steps
  took 10.2-15.0 min per seed on a host with bf16 instructions (AMD EPYC family 26), where the
  fp32 step was 0.31-0.37 s and the compiled bf16 step 0.15-0.22 s. On a host without them
  bf16 is emulated and slower, and the fp32 arm's 22-29 min stand.
