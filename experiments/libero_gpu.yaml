# The paper's own benchmark, sized for a GPU machine: LIBERO-Spatial and LIBERO-Object with the
# LIBERO-Plus perturbation table (documented here, never run in CI or on a CPU). Needs the
# LIBERO extra (`make libero`).
#
#   wam4d compare experiments/libero_gpu.yaml            # run / continue (one GPU; steps in order)
#   wam4d compare experiments/libero_gpu.yaml --dry-run  # the plan and what is finished
#
# Demonstrations: wam4d's scripted pick-and-place expert (collect/libero_expert.py), 100 per
# task as in LIBERO's own datasets. The expert solves 18 of the 20 tasks of the two suites;
# libero_spatial/4 (bowl in the cabinet's top drawer) and libero_spatial/6 (bowl next to the
# cookie box) are left out because it solved neither in any try (collect/README.md), and
# max_attempts_per_episode 4 covers the tasks it solves about half the time.
#
# Scenes: every demonstration starts in a placement the task's own samplers draw from its seed;
# evaluation runs on LIBERO's 50 fixed initial scenes per task (eval.seed 100000 = scene 0, 50
# episodes = scenes 0..49: the LIBERO protocol), so no evaluated scene was a training scene, and
# wam4d eval refuses a dataset whose demonstrations started in the scenes it evaluates on.
#
# Perturbations: camera, robot, language, noise and layout are LIBERO-Plus's own variants; light
# and background are wam4d's runtime MuJoCo edits, its approximation of LIBERO-Plus's light and
# background variants (their assets are not public), labelled so in every table. A layout variant
# ships one initial scene: the 50 layout episodes of a task are repeated trials of that scene.
#
# The rest follows experiments/paper_gpu.yaml (the paper's optimiser, schedule, precision,
# alignment block, projector widths and lambdas) at 256 px, where Trace Anything's 16 x 16 grid
# pools 2 x 2 onto the WAM's 8 x 8 tokens.
#
# Cost, estimated (not measured on a GPU): collection renders 18 x 100 demonstrations (about
# 5 s of simulation and 30 s of rendering each on one CPU core: parallelise with
# collect.workers); 4 arms x 3 seeds = 12 trainings of 30k steps at the xl preset; evaluation
# 12 x 18 tasks x 8 conditions x 50 episodes = 86 400 episodes, where a LIBERO scene takes 10-40 s
# to build and about 1.4 GB of memory per worker (results/libero_spatial_cpu/README.md).
#
# Trace Anything's weights (trace_anything.pt, CC BY-NC 4.0) are the user's: set the paths.
name: libero_gpu
description: >
  4D-WAM on LIBERO-Spatial and LIBERO-Object (18 tasks the scripted expert solves, 256 px,
  agent-view camera): the xl WAM without alignment against 4D-WAM aligned to Trace Anything,
  to the simulator's exact trajectory fields (oracle), and to the shuffled null (Trace
  Anything's features given to other episodes); 3 training seeds each, 50 episodes per task
  (LIBERO's 50 fixed scenes) clean and under the seven LIBERO-Plus dimensions at level 2.
work_dir: runs/compare/libero_gpu
results_dir: results/libero_gpu
base:
  collect:
    benchmark: libero
    tasks: [libero_spatial/0, libero_spatial/1, libero_spatial/2, libero_spatial/3,
            libero_spatial/5, libero_spatial/7, libero_spatial/8, libero_spatial/9,
            libero_object/0, libero_object/1, libero_object/2, libero_object/3, libero_object/4,
            libero_object/5, libero_object/6, libero_object/7, libero_object/8, libero_object/9]
    episodes_per_task: 100
    max_attempts_per_episode: 4
    cameras: [agentview]
    image_size: 256
    horizon: 280          # LeRobot's LIBERO-Spatial and LIBERO-Object episode budget
    codec: png            # lossless: no train/test codec gap
    workers: 8
  extract:
    teacher: trace_anything
    teacher_args: {preset: full, weights: /data/trace_anything.pt, height: 256, width: 256}
    clip_frames: 40
  train:
    preset: xl
    image_size: 256
    patch: 32
    future_frames: 4
    frame_stride: 4
    action_chunk: 16
    steps: 30000
    batch_size: 32
    lr: 1.0e-4
    weight_decay: 1.0e-2
    warmup_frac: 0.05
    min_lr_frac: 0.01
    grad_clip: 1.0
    precision: bf16
    device: cuda
    num_workers: 8
    ckpt_every: 2000
    val_every: 1000
    align:
      layer: 20
      proj_dim: 2048
      student_hidden: 2048
      teacher_hidden: 3072
      lambda_motion: 0.005
      lambda_dest: 0.01
  eval:
    episodes_per_task: 50  # LIBERO's 50 fixed scenes per task
    horizon: 280
    device: cuda
    workers: 8
    videos_per_condition: 2
    videopred_episodes: 10
    analysis_windows: 512
    probe_steps: 2000
    probe_hidden: 1024
arms:
  - name: baseline
    about: >
      the WAM without alignment (lambda_motion = lambda_dest = 0), on the same training windows
      and batches as the aligned arms
    overrides: {train.align.lambda_motion: 0.0, train.align.lambda_dest: 0.0}
  - name: trace_anything
    about: 4D-WAM, paper losses, aligned to Trace Anything
    overrides: {}
  - name: oracle
    about: 4D-WAM aligned to the simulator's exact trajectory fields
    overrides: {extract: {teacher: oracle, teacher_args: {patch: 16}}}
  - name: shuffled
    about: >
      the null - the same losses and lambdas on Trace Anything's own cached features, each
      episode given another episode's at the same relative time
    overrides:
      extract:
        teacher: shuffled
        teacher_args:
          source_teacher: trace_anything
          source_teacher_args: {preset: full, weights: /data/trace_anything.pt, height: 256, width: 256}
          mode: episode
          seed: 0
control: baseline
roles: {method: trace_anything, random_control: shuffled}
seeds: [0, 1, 2]
conditions:
  perturbations: [camera, robot, language, light, background, noise, layout]
  level: 2
analyses: [probe, similarity, videopred]
reference: {teacher: trace_anything}
statistics: {bootstrap: 4000, seed: 0}
