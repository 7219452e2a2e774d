# The study on the fixed instrument (4 arms x 5 training seeds): does aligning the default WAM
# to a 4D trajectory-field teacher help under perturbation, and does the gain survive a null
# with the same target statistics?
#
#   wam4d compare experiments/metaworld_cpu_v2.yaml   # run, or continue where it stopped
#
# Results: results/metaworld_cpu_v2/study/report.md (every finished run is kept in its data/
# folder, so a fresh clone continues where the last sitting stopped). The pilot that sized it:
# results/metaworld_cpu_v2/pilot/discussion.md.
name: metaworld_cpu_v2
description: >
  The study on the fixed instrument. The default WAM (wam_dit preset `default`: width 128, 4
  blocks, 64 px; unit-RMS residual video target with an x-prediction head and 3-D RoPE; two
  future frames 8 dataset frames apart; lr 1e-3, 600 steps of batch 64) is trained on scripted
  Meta-World demonstrations of two tasks without alignment (baseline: alignment weights 0, the
  same batches as the aligned arms), with 4D-WAM's paper losses on the geometric teacher (the
  paper's method here: trajectory fields estimated from RGB + depth), on the oracle teacher
  (the simulator's exact trajectory fields), and on the shuffled null (the geometric cache's
  own features given to other episodes at the same relative time: the statistics of the
  method's target, the correspondence to nothing). Aligned arms use lambda_motion 0.4 and
  lambda_dest 0.02 (gradient ratio 0.18 measured in the pilot's oracle run). Five training
  seeds per arm; every run is evaluated on the same 50 episodes per task, clean and under the
  four perturbation dimensions where the paper reports its largest gains.
work_dir: runs/compare/metaworld_cpu_v2
results_dir: results/metaworld_cpu_v2/study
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
    overrides: {train.align.lambda_motion: 0.0, train.align.lambda_dest: 0.0, extract.teacher: geometric}
  - name: geometric
    about: 4D-WAM (paper losses, calibrated lambdas) aligned to the geometric teacher (RGB + depth)
    overrides: {extract.teacher: geometric}
  - name: oracle
    about: 4D-WAM (paper losses, calibrated lambdas) aligned to the simulator's exact trajectory fields
    overrides: {extract.teacher: oracle}
  - name: shuffled
    about: >
      the null - the same losses and lambdas on the geometric cache's features reassigned to
      other episodes at the same relative time (same marginal statistics, no correspondence)
    overrides: {extract: {teacher: shuffled, teacher_args: {source_teacher: geometric, mode: episode, seed: 0}}}
control: baseline
roles: {method: geometric, random_control: shuffled}
seeds: [0, 1, 2, 3, 4]
conditions:
  perturbations: [camera, light, noise, layout]
  level: 2
analyses: [probe, similarity, videopred]
reference: {teacher: oracle}
statistics: {bootstrap: 4000, seed: 0}
notes: |
  **Conditions, chosen before any run.** Clean plus camera, light, noise and layout at level
  2: where the paper reports its largest gains (camera +17.3 points). The other three
  dimensions (robot, language, background) would add 75 % to the suite's cost.

  **Power, written before any run** (results/metaworld_cpu_v2/pilot/discussion.md). The
  pilot (one seed, 50 episodes per task per condition) gave a 95 % crossed-bootstrap
  half-width of 4.5 points on the perturbed-average paired difference, i.e. an episode-level
  SE of 2.3 points. The pilot has one seed, so the seed-to-seed SD of paired differences is
  the first experiment's (0.8-1.8 points on the perturbed average; 1.8 used). With 5 seeds at
  50 episodes per task: SE = sqrt((2.3^2 + 1.8^2) / 5) = 1.3 points, 95 % half-width 2.6; the
  smallest paired difference detected at 80 % power (two-sided, alpha 0.05) is 2.8 x 1.3 =
  **3.7 points** on the perturbed average. The paper's +8.8 is well above it; the pilot's
  oracle-baseline +3.2 is at its edge. A per-dimension difference (100 episodes) has SE ≈
  sqrt((4.6^2 + 1.8^2) / 5) = 2.2, detectable from ≈ 6.2 points.

  **Sizes and hours** (2-core CPU, measured in the pilot): training 600 steps 10-15 min, the
  500-rollout suite 7 min, probe + similarity + video prediction 1.5 min: ≈ 20-24 min per
  run, 20 runs ≈ 7-8 h over several sittings; collection 3 min and three extractions once.

  **Reading it.** An effect that is found must survive the shuffled null (geometric -
  shuffled); an effect that is not found is reported with the smallest effect the design
  could have detected.
