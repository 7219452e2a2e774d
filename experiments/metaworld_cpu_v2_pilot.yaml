# The pilot of the study on the fixed instrument: one training seed of the control, the
# oracle-aligned WAM at the calibrated lambda, and the shuffled null.
#
#   wam4d compare experiments/metaworld_cpu_v2_pilot.yaml   # run, or continue where it stopped
#
# Results: results/metaworld_cpu_v2/pilot/report.md. What the pilot is for (can the instrument
# resolve an effect of the paper's size under perturbation, and what the full study needs) is
# answered in results/metaworld_cpu_v2/pilot/discussion.md.
name: metaworld_cpu_v2_pilot
description: >
  Pilot on the fixed instrument. The default WAM (wam_dit preset `default`: width 128, 4 blocks,
  64 px; residual video target with an x-prediction head and 3-D RoPE; two future frames 8
  dataset frames apart, so that a window spans 16 frames) is trained on scripted Meta-World
  demonstrations of two tasks without alignment (baseline: alignment weights 0, the same
  batches as the aligned arms), with 4D-WAM's paper losses on the oracle teacher (the
  simulator's exact trajectory fields) at the lambdas calibrated by the gradient-norm ratio,
  and with the same losses and lambdas on the shuffled null (the oracle cache's own features,
  each episode given another episode's at the same relative time: the statistics of a 4D
  target, the correspondence to nothing). One training seed; every run is evaluated on the
  same 50 episodes per task, clean and under the four perturbation dimensions where the paper
  reports its largest gains.
work_dir: runs/compare/metaworld_cpu_v2_pilot
results_dir: results/metaworld_cpu_v2/pilot
base:
  collect:
    tasks: [button-press-v3, drawer-open-v3]
    episodes_per_task: 40
  train:
    preset: default
    steps: 600
    ckpt_every: 200
    val_every: 200
    align:
      lambda_motion: 0.4
      lambda_dest: 0.02
  eval:
    episodes_per_task: 50
    horizon: 120          # 1.3 x the longest demonstration (drawer-open: 86-93 steps)
    flow_steps: 5
    execute_steps: 4
    videos_per_condition: 1
    videopred_episodes: 2
arms:
  - name: baseline
    about: >
      the WAM without alignment (lambda_motion = lambda_dest = 0), on the same training windows
      and batches as the aligned arms
    overrides: {train.align.lambda_motion: 0.0, train.align.lambda_dest: 0.0, extract.teacher: oracle}
  - name: oracle
    about: 4D-WAM (paper losses, calibrated lambdas) aligned to the simulator's exact trajectory fields
    overrides: {extract.teacher: oracle}
  - name: shuffled
    about: >
      the null - the same losses and lambdas on the oracle cache's features reassigned to other
      episodes at the same relative time (same marginal statistics, no correspondence)
    overrides: {extract: {teacher: shuffled, teacher_args: {source_teacher: oracle, mode: episode, seed: 0}}}
control: baseline
roles: {method: oracle, random_control: shuffled}
seeds: [0]
conditions:
  perturbations: [camera, light, noise, layout]
  level: 2
analyses: [probe, similarity, videopred]
reference: {teacher: oracle}
statistics: {bootstrap: 4000, seed: 0}
notes: |
  **What the pilot is for.** Whether the fixed instrument can resolve an effect of the paper's
  size under perturbation (+8.8 points on the perturbed average), and what the full study
  (experiments/metaworld_cpu_v2.yaml) needs in seeds, episodes and hours. One training seed
  per arm cannot measure seed-to-seed spread; the pilot measures the episode-level paired
  spread per condition and the per-step costs, and the first experiment supplies the
  per-seed SD of paired differences (0.8-1.8 points on the perturbed average).

  **Sizes.** 3 arms x 1 seed; 2 tasks x 50 evaluation episodes x (clean + 4 perturbation
  dimensions) = 500 rollouts per run. Camera, light, noise and layout are where the paper
  reports its largest gains. The λ of the aligned arms (lambda_motion 0.4, lambda_dest 0.02)
  were calibrated by the gradient-norm ratio measured in the first pilot's aligned oracle run
  (||grad L_motion|| ≈ 1.0, ||grad L_dest|| ≈ 1.6, ||grad(L_latent + L_action)|| ≈ 2.7 over the
  blocks up to the aligned one; target ratio 0.1-0.3, predicted ≈ 0.17, train/README.md);
  the oracle run logs the ratio it actually had (`grad/align_ratio`).

  **Arithmetic** (2-core CPU, idle): training 600 steps ≈ 10-12 min, suite 500 rollouts ≈ 6
  min, video prediction, probe and similarity ≈ 3 min per run; collection 3 min and two
  extractions 1.5 min once: ≈ 1 h in all.

  **Video gate.** The closed-loop video table shows each arm beside copy-current-frame on
  the same frame pairs; the held-out demonstration gate is in results/metaworld_cpu_v2/gate/.
