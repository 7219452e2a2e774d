stage: eval
config:
  policy: checkpoint
  checkpoint: runs/libero_spatial_cpu/train
  benchmark: ''
  dataset: ''
  cache: ''
  output: runs/libero_spatial_cpu/eval
  name: ''
  device: cpu
  tasks: []
  camera: ''
  episodes_per_task: 5
  seed: 100000
  horizon: 200
  execute_steps: 4
  flow_steps: 10
  perturbations:
  - camera
  - robot
  - language
  - light
  - background
  - noise
  - layout
  suite:
  - camera
  - robot
  - language
  - light
  - background
  - noise
  - layout
  randomize:
  - camera
  - robot
  - language
  - light
  - background
  - noise
  - layout
  level: 2
  perturbation_seed: 0
  videos_per_condition: 1
  workers: 1
  videopred_episodes: 4
  videopred_flow_steps: 1
  videopred_samples: 8
  videopred_source: sim
  probe_layer: -1
  probe_hidden: 256
  probe_steps: 300
  probe_lr: 0.003
  probe_tau: 0.1
  probe_moving_share: 0.1
  probe_target: auto
  analysis_windows: 64
  feature_t: 0.0
  val_fraction: 0.25
environment:
  time_utc: '2026-12-16T18:58:52+00:00'
  host: vm
  platform: Linux-6.18.44-fc-v2633-x86_64-with-glibc2.36
  python: 3.11.7
  cpu_count: 2
  git_commit: 8f8f2ee4cb23e5d10f955038a26ef673089b1aa7
  packages:
    wam4d: 0.1.0
    torch: 2.10.0
    lerobot: 0.4.4
    zarr: 3.1.6
    numpy: 2.2.6
    mujoco: 3.3.0
    metaworld: 3.1.1
    opencv-python-headless: 4.12.0.88
    pycolmap: 4.2.1
    open3d: 0.20.0
    diffusers: 0.35.2
analysis: suite
model: train
policy:
  kind: checkpoint
  path: /work/lrun/runs/libero_spatial_cpu/train/checkpoints/step_0000600.pt
  step: 600
  fingerprint: 56f5066ae490a9d7
  mode: cached
dataset: /work/lrun/runs/libero_spatial_cpu/dataset
camera: observation.images.agentview
image_size: 128
training_codec: h264
codec_gap: training frames were h264-compressed, rollouts feed uncompressed renders;
  collect with collect.codec=png for a lossless dataset
eval_seeds:
- 100000
- 100001
- 100002
- 100003
- 100004
tasks:
- libero_spatial/0
- libero_spatial/1
