# The small LIBERO CPU run: scripted LIBERO-Spatial demonstrations -> geometric-teacher cache ->
# cached 4D-WAM training -> the LIBERO-Plus perturbation suite -> the cost benchmark.
#
#   wam4d run --config results/libero_spatial_cpu/pipeline.yaml     # needs `make libero`
#
# Sizes are the smallest that still train a policy on two tasks in about two hours on a 2-core
# CPU (results/libero_spatial_cpu/README.md has the measured stage times). Demonstrations start
# in placements sampled from their seeds; evaluation runs on LIBERO's fixed scenes 0..4 of each
# task (eval.seed 100000 = scene 0), so no evaluated scene was seen in training.
collect:
  benchmark: libero
  tasks: [libero_spatial/0, libero_spatial/1]
  episodes_per_task: 20
  cameras: [agentview]
  image_size: 128
  horizon: 280          # LeRobot's LIBERO-Spatial episode budget
  workers: 1
train:
  steps: 600
  batch_size: 32
  ckpt_every: 200
  val_every: 200
eval:
  episodes_per_task: 5
  horizon: 200          # about twice the scripted demonstrations' length (95-105 steps)
  videos_per_condition: 1
  workers: 1
run:
  root: runs/libero_spatial_cpu
  profile: quick
  extract_ranks: 1
