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
  (baseline: the alignment weights set to zero, so that it sees exactly the batches of the
  aligned arms), with 4D-WAM's paper losses on the geometric teacher (the paper's method: a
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
    about: >
      the WAM without alignment (L_latent + L_action: lambda_motion = lambda_dest = 0), on
      the same training windows and batches as the aligned arms
    # Not train.mode=baseline: that mode trains on every window of the dataset, the aligned
    # arms only on windows inside one teacher clip, so the two would see different batches
    # and a difference between them would not be the alignment's alone.
    overrides: {train.align.lambda_motion: 0.0, train.align.lambda_dest: 0.0}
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
  **How the sizes were chosen.** The minimum the question needs is 4 arms x 3 seeds = 12
  runs and 50 episodes per task for clean and for each of 7 perturbation dimensions = 400
  episodes per task per run. Rollouts were the dominant cost, so: 2 tasks (the two the
  default WAM learns best: button-press, drawer-open), horizon 120 (1.3 x the longest
  demonstration), 5 flow steps, 600 training steps at batch 64.

  **Measured single-run cost** (2-core machine, this experiment's own status table, run
  `baseline-s0` of the sitting that started 2026-12-14 18:33 UTC):

  - training, 600 steps of batch 64: 0.61 s/step when the machine is idle (the recorded
    842 s includes minutes shared with other jobs); aligned arms add the heads and losses;
  - suite, 2 tasks x 8 conditions x 50 episodes = 800 rollouts on 2 worker processes:
    578 s (0.72 s wall, 1.39 CPU-s per episode). The camera is rendered only when the
    policy decides (every 4th step): a 128 px render costs ~11-19 ms on this CPU and a
    simulation step 0.3 ms, so rendering every step had cost 2.5x more (1408 s for the
    same 800 episodes in an earlier sitting). The 700 episodes of every condition but
    `noise` came out identical, episode by episode, to that earlier sitting (same
    successes, same lengths); `noise` draws its sensor noise per rendered frame, so 10 of
    its 100 episodes differ;
  - video prediction (32 episodes) 58 s, probe 7 s, layer similarity 4 s;
  - once: collection of 80 demonstrations 157 s, extraction 126 s (geometric), 80 s
    (oracle), 27 s (random).

  The first estimate, before any run, came from `benchmarks/bench_compare.py` (figures in
  `results/metaworld_cpu/sizing.json`, measured on a shared machine and with a camera
  render on every step; it projected 6.8 h).

  **Arithmetic** (idle machine):

  | item | per run | runs | total |
  |---|---|---|---|
  | training, 600 steps | 6-7 min + 0.3 min set-up | 12 | 1.4 h |
  | suite, 800 rollouts | 9.6 min | 12 | 1.9 h |
  | video prediction, probe, similarity | 1.2 min | 12 | 0.25 h |
  | collection + 3 extractions | | once | 0.1 h |
  | **total** | | | **≈ 3.7 h** |

  That is more than one sitting on a 2-core CPU: the experiment is resumable and runs
  seed by seed, so after the first seed (4 runs, ≈ 1.3 h) every arm has one finished,
  paired run and the report already compares them; each further seed narrows the
  intervals. Smallest success difference 3 seeds x 100 paired episodes detect (80 %
  power, independent episodes, rates near 50 %): ≈ 11 points per condition; the paper's
  in-distribution gain (+0.4 points) is far below that, its perturbation-average gain
  (+8.8) near it, its camera gain (+17.3) above it.
