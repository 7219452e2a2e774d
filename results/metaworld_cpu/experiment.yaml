# The shipped small-scale replication of 4D-WAM's claims, sized for a 2-core CPU.
#
#   wam4d compare experiments/metaworld_cpu.yaml   # run, or continue where it stopped
#
# Results: results/metaworld_cpu/report.md (rebuilt after every finished run).
# The sizing arithmetic is in `notes` below (it is copied into the report).
name: metaworld_cpu
description: >
  Does aligning a WAM's intermediate block to a 4D trajectory-field teacher help, at CPU
  scale? The default WAM (wam_dit preset `default`: width 128, 4 blocks, 64 px, two future
  frames) is trained on scripted Meta-World demonstrations of two tasks without alignment
  (baseline), with 4D-WAM's paper losses on the geometric teacher (the paper's method: a
  trajectory field estimated from RGB + depth), on the oracle teacher (the simulator's
  exact trajectory fields: the best a teacher can be), and on a random teacher of the
  same shape (a fixed random projection of each token's pixels, 56 dims on the same 8 x 8
  grid: a target carrying no motion, so that a gain from mere regularisation shows up
  here too). Three training seeds per arm; every run is evaluated on the same 50 episodes
  per task, clean and under each of the seven perturbation dimensions at level 2.
work_dir: runs/compare/metaworld_cpu
results_dir: results/metaworld_cpu
base:
  collect:
    tasks: [button-press-v3, drawer-open-v3]
    episodes_per_task: 40
  train:
    preset: default
    steps: 600
    ckpt_every: 200
    val_every: 200
  eval:
    episodes_per_task: 50
    horizon: 120          # 1.3 x the longest demonstration (drawer-open: 86-93 steps)
    flow_steps: 5
    execute_steps: 4
    videos_per_condition: 1
    videopred_episodes: 2
arms:
  - name: baseline
    about: the WAM without alignment (L_latent + L_action)
    overrides: {train.mode: baseline}
  - name: geometric
    about: 4D-WAM (paper losses) aligned to the geometric teacher
    overrides: {extract.teacher: geometric}
  - name: oracle
    about: 4D-WAM (paper losses) aligned to the simulator's exact trajectory fields
    overrides: {extract.teacher: oracle}
  - name: random
    about: control - 4D-WAM losses on a random pixel projection of the same shape (8 x 8 x 56)
    overrides: {extract: {teacher: random, teacher_args: {patch: 16, dim: 56}}}
control: baseline
roles: {method: geometric, random_control: random}
seeds: [0, 1, 2]
conditions:
  perturbations: [camera, robot, language, light, background, noise, layout]
  level: 2
analyses: [probe, similarity, videopred]
reference: {teacher: oracle}   # probes and similarity of every arm read the exact trajectories
statistics: {bootstrap: 4000, seed: 0}
notes: |
  **How the sizes were chosen.** Single-run costs were measured on this 2-core machine
  with `benchmarks/bench_compare.py` (defaults: 40 training steps, 5 episodes per task,
  horizon 150) on a 4-task, 160-demonstration dataset; figures in
  `results/metaworld_cpu/sizing.json`. The machine was shared (load average 2-7), so CPU
  seconds are the reliable figures; wall times assume an idle machine.

  - Training, preset `default`, batch 64: 1.0 s/step cached (alignment on), 0.77 s/step
    baseline (load ~2.5 while measured).
  - Rollouts with an untrained policy (every episode runs to the horizon), 150 steps,
    10 flow steps, 4 actions per chunk, 2 worker processes: 6.5-6.9 CPU-s per episode
    (policy 3.8 s = 38 decisions x 10 flow steps x 10 ms; environment step + 128 px
    render 2.7 s = 18 ms a step); video-prediction episodes 12 CPU-s.
  - Probe 75 CPU-s, layer similarity 18 CPU-s (64 windows, 300 probe steps).
  - Collection and extraction are measured by this experiment itself (status table).

  **Choices**: the minimum the question needs is 4 arms x 3 seeds = 12 runs and
  50 episodes per task for clean and for each of 7 perturbation dimensions = 400
  episodes per task per run. Rollouts are the dominant cost, so: 2 tasks (the two the
  default WAM learns best: button-press, drawer-open), horizon 120, 5 flow steps
  (policy 30 decisions x 5 x 10 ms = 1.5 s, environment 120 x 18 ms = 2.2 s: 3.7 CPU-s
  for a failed episode, ~3.1 s on average with successes ending early), 600 training
  steps (10 min).

  **Arithmetic** (idle 2-core machine; rollouts on 2 workers):

  | item | per run | runs | total |
  |---|---|---|---|
  | training, 600 steps | 10.3 min (aligned) / 8 min (baseline) + 0.3 min set-up | 9 + 3 | 1.9 h |
  | suite: 2 tasks x 8 conditions x 50 episodes = 800 x 3.1 CPU-s / 2 | 21 min | 12 | 4.1 h |
  | video prediction: 2 x 8 x 2 = 32 episodes x 6 CPU-s / 2 | 1.6 min | 12 | 0.3 h |
  | probe + similarity | 1 min | 12 | 0.2 h |
  | collection (80 demos) + 3 extractions (estimate) | | once | 0.3 h |
  | **total** | | | **≈ 6.8 h** |

  That is more than one sitting on a 2-core CPU: the experiment is resumable and runs
  seed by seed, so after the first seed (4 runs, ≈ 2.3 h) every arm has one finished,
  paired run and the report already compares them; each further seed narrows the
  intervals. Smallest success difference 3 seeds x 100 paired episodes detect (80 %
  power, independent episodes, rates near 50 %): ≈ 11 points per condition; the paper's
  in-distribution gain (+0.4 points) is far below that, its perturbation-average gain
  (+8.8) near it, its camera gain (+17.3) above it.
