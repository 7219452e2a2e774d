stage: train
config:
  dataset: runs/libero_spatial_cpu/dataset
  cache: runs/libero_spatial_cpu/cache
  cache_fingerprint: ''
  output: runs/libero_spatial_cpu/train
  mode: cached
  teacher_weights: ''
  backbone: wam_dit
  preset: default
  backbone_args: {}
  attention: joint
  pos_embed: rope
  video_target: residual
  video_prediction: x
  camera: ''
  state_key: observation.state
  action_key: action
  image_size: 64
  patch: 8
  future_frames: 2
  frame_stride: 8
  action_chunk: 8
  steps: 600
  batch_size: 32
  grad_accum: 1
  lr: 0.001
  weight_decay: 0.01
  betas:
  - 0.9
  - 0.95
  warmup_frac: 0.05
  min_lr_frac: 0.01
  grad_clip: 1.0
  ema: 0.999
  latent_weight: 1.0
  video_scale: 0.0
  time_shift: 3.0
  latent_loss: x
  action_weight: 1.0
  precision: auto
  device: auto
  parallel: ddp
  activation_checkpointing: false
  threads: 0
  seed: 0
  val_fraction: 0.1
  val_every: 200
  val_windows: 256
  num_workers: 2
  video_backend: pyav
  log_every: 20
  grad_ratio_every: 0
  ckpt_every: 200
  keep_last: 2
  align:
    layer: -1
    block: ''
    feature: ''
    proj_dim: 128
    student_hidden: 128
    teacher_hidden: 128
    projector_seed: 1234
    variant: paper
    tau_sim: 0.1
    lambda_motion: 0.4
    lambda_dest: 0.02
    prenorm: null
    src_topk: null
    tau_src: null
    dest_prior: null
    tau_dest: null
    dest_scale: null
    motion_mask: null
    motion_threshold: null
environment:
  time_utc: '2026-12-16T18:53:34+00:00'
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
run:
  dataset:
    root: /work/lrun/runs/libero_spatial_cpu/dataset
    repo_id: dataset
    fps: 20.0
    camera: observation.images.agentview
    frame_hw:
    - 128
    - 128
    codec: h264
    state_key: observation.state
    action_key: action
    episodes: 40
  tasks:
  - libero_spatial/0
  - libero_spatial/1
  instructions:
  - pick up the black bowl between the plate and the ramekin and place it on the plate
  - pick up the black bowl next to the ramekin and place it on the plate
  split:
    train:
    - 0
    - 1
    - 2
    - 3
    - 5
    - 6
    - 7
    - 8
    - 9
    - 10
    - 12
    - 13
    - 14
    - 15
    - 16
    - 17
    - 18
    - 19
    - 20
    - 21
    - 22
    - 23
    - 25
    - 26
    - 28
    - 29
    - 30
    - 31
    - 32
    - 33
    - 34
    - 35
    - 36
    - 37
    - 38
    - 39
    val:
    - 4
    - 11
    - 24
    - 27
  windows:
    train: 1746
    val: 183
  stats:
    state_mean:
    - -0.06728475540876389
    - 0.22544978559017181
    - 1.0341928005218506
    - -0.15480001270771027
    - -0.00021228990226518363
    - -0.025934161618351936
    - 0.01846490614116192
    - -0.018370196223258972
    state_std:
    - 0.10571077466011047
    - 0.09425941854715347
    - 0.06928079575300217
    - 3.1277096271514893
    - 0.009999999776482582
    - 0.10357688367366791
    - 0.017393359914422035
    - 0.017227744683623314
    action_mean:
    - 0.17360849678516388
    - 0.1346670389175415
    - -0.14853741228580475
    - 0.0
    - 0.0
    - 0.0
    - 0.22742801904678345
    action_std:
    - 0.41948333382606506
    - 0.43237465620040894
    - 0.5447234511375427
    - 0.009999999776482582
    - 0.009999999776482582
    - 0.009999999776482582
    - 0.9737948775291443
  model_hw:
  - 64
  - 64
  text:
    kind: hashed_ngrams_blake2b
    dim: 512
    stopwords:
    - a
    - an
    - and
    - are
    - at
    - be
    - by
    - from
    - in
    - into
    - is
    - it
    - its
    - of
    - 'on'
    - onto
    - or
    - please
    - robot
    - that
    - the
    - then
    - this
    - to
    - with
    canonical:
      anticlockwise: counter clockwise
      ccw: counter clockwise
      closed: close
      closing: close
      counterclockwise: counter clockwise
      cw: clockwise
      drag: pull
      drop: place
      grab: pick
      grasp: pick
      hit: press
      lift: pick
      nudge: push
      opened: open
      opening: open
      pressing: press
      put: place
      set: place
      shove: push
      shut: close
      spin: rotate
      take: pick
      target: goal
      towards: toward
      tug: pull
      turn: rotate
      twist: rotate
    weights:
    - 1.0
    - 0.5
    - 1.0
  mode: cached
  backbone: wam_dit
  model_config:
    image_h: 64
    image_w: 64
    channels: 3
    patch: 8
    future_frames: 2
    action_dim: 7
    action_chunk: 8
    state_dim: 8
    text_dim: 512
    width: 128
    depth: 4
    heads: 2
    mlp_ratio: 4.0
    attention: joint
    pos_embed: rope
    video_target: residual
    video_prediction: x
    target_scale: 0.20159686426690482
  params: 2394695
  cache:
    path: /work/lrun/runs/libero_spatial_cpu/cache
    fingerprint: 61331fa501fabc708da2
    teacher:
      args:
        camera_motion: estimate
        depth: sidecar
        depth_jump: 0.03
        fb_alpha: 0.01
        fb_beta: 0.5
        flow_preset: medium
        freqs:
        - 3.0
        - 10.0
        max_depth: 100.0
        patch: 16
        pose_max_error: 1.0
        query_stride: 4
        seed: 0
        smoothness: 0.03
        still_radius: 8
        still_threshold: 12.0
      depth_source: sidecar
      field_space: camera_3d
      libraries:
        opencv: 4.12.0
        pycolmap: 4.2.1
      name: geometric
    view: observation.images.agentview
    feature: trajectory
    grid:
    - 8
    - 8
    dtype: float16
  align:
    block: blocks.2
    p_z_hash: 2d85a5d14bd9edcd
    options:
      prenorm: true
      src_topk: 0.0
      tau_src: 3.0
      dest_prior: 0.0
      tau_dest: 3.0
      dest_scale: 1.0
      tau_sim: 0.1
      motion_mask: true
      motion_threshold: 0.001
      eps: 1.0e-08
    extra_params: 33024
