# The paper-sized comparison, for a GPU machine (documented here, never run in CI or on a CPU).
#
#   wam4d compare experiments/paper_gpu.yaml            # run / continue (one GPU; steps in order)
#   wam4d compare experiments/paper_gpu.yaml --dry-run  # the plan and what is finished
#
# Sizes follow the paper (sections 4.1-4.3 and its appendix) and the official FastWAM recipe:
# 100 demonstrations per task (LIBERO has 100 per task), 50 evaluation episodes per task per
# condition (the LIBERO protocol), seven perturbation dimensions, alignment at block 20 of a
# 30-block DiT, Trace Anything as the teacher, AdamW (0.9, 0.95), lr 1e-4, weight decay 1e-2,
# cosine with 5 % warm-up to 1 %, grad-clip 1, bf16, lambda_motion 0.005 and lambda_dest 0.01
# (the official 0.01 * (1.0 L_dest + 0.5 L_motion)), projectors 2048 wide (P_h hidden 2048,
# P_z hidden 3072). The benchmark is Meta-World's 50 v3 tasks rendered at 256 px; the same
# comparison on LIBERO-Spatial and LIBERO-Object with the LIBERO-Plus table is
# experiments/libero_gpu.yaml.
#
# Cost, estimated from the CPU experiment (not measured on a GPU): 8 arms x 3 seeds = 24
# trainings of 30k steps (18 at the xl preset, 6 of the Wan2.2-TI2V-5B pair), plus 24 x 50
# tasks x 8 conditions x 50 episodes = 480k evaluation episodes. Expect days on one GPU; split the plan across machines by giving
# each its own copy of the work folder and the same experiment file (finished steps are
# recognised by fingerprint, so merging the work folders' compare_state.json is a union).
#
# Trace Anything's weights (trace_anything.pt, CC BY-NC 4.0) and the Wan2.2-TI2V-5B diffusers
# folder (the wan_* arms) are the user's: set the paths.
name: paper_gpu
description: >
  Paper-sized replication of 4D-WAM's claims on Meta-World (50 tasks, 256 px): the
  xl WAM without alignment against 4D-WAM aligned to Trace Anything (the paper's
  teacher), to the simulator's exact trajectory fields (oracle), to the geometric
  teacher, and to the shuffled null (Trace Anything's features given to other episodes: the
  statistics of the target, the correspondence to nothing); 3 training seeds each, 50 episodes per task clean and under each of the
  seven perturbation dimensions at level 2.
work_dir: runs/compare/paper_gpu
results_dir: results/paper_gpu
base:
  collect:
    tasks: [assembly-v3, basketball-v3, bin-picking-v3, box-close-v3, button-press-topdown-v3,
            button-press-topdown-wall-v3, button-press-v3, button-press-wall-v3, coffee-button-v3,
            coffee-pull-v3, coffee-push-v3, dial-turn-v3, disassemble-v3, door-close-v3,
            door-lock-v3, door-open-v3, door-unlock-v3, drawer-close-v3, drawer-open-v3,
            faucet-close-v3, faucet-open-v3, hammer-v3, hand-insert-v3, handle-press-side-v3,
            handle-press-v3, handle-pull-side-v3, handle-pull-v3, lever-pull-v3,
            peg-insert-side-v3, peg-unplug-side-v3, pick-out-of-hole-v3, pick-place-v3,
            pick-place-wall-v3, plate-slide-back-side-v3, plate-slide-back-v3,
            plate-slide-side-v3, plate-slide-v3, push-back-v3, push-v3, push-wall-v3, reach-v3,
            reach-wall-v3, shelf-place-v3, soccer-v3, stick-pull-v3, stick-push-v3,
            sweep-into-v3, sweep-v3, window-close-v3, window-open-v3]
    episodes_per_task: 100
    image_size: 256
    horizon: 300
    codec: png            # lossless: no train/test codec gap
  extract:
    teacher: trace_anything
    teacher_args: {preset: full, weights: /data/trace_anything.pt, height: 256, width: 256}
    clip_frames: 40       # disjoint clips of <= 40 frames (balanced_disjoint); Trace Anything's script
                          # is clip_policy: official_subsample, 4D-WAM's released caches are
                          # clip_policy: whole_segment with teacher_args.pixel_range: [0, 1]
  train:
    preset: xl            # 1536 wide, 30 blocks
    image_size: 256
    patch: 32             # 8 x 8 video tokens; Trace Anything's 16 x 16 grid pooled 2 x 2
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
    episodes_per_task: 50
    horizon: 300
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
      the WAM without alignment (L_latent + L_action: lambda_motion = lambda_dest = 0), on
      the same training windows and batches as the aligned arms
    # Not train.mode=baseline: that mode trains on every window, the aligned arms only on
    # windows inside one teacher clip (different batches, so not a paired control).
    overrides: {train.align.lambda_motion: 0.0, train.align.lambda_dest: 0.0}
  - name: trace_anything
    about: 4D-WAM, paper losses, aligned to Trace Anything
    overrides: {}
  - name: trace_anything_official
    about: 4D-WAM with the official FastWAM loss variant (source weights, destination prior)
    overrides: {train.align.variant: official_fastwam}
  - name: oracle
    about: 4D-WAM aligned to the simulator's exact trajectory fields
    overrides: {extract: {teacher: oracle, teacher_args: {patch: 16}}}
  - name: geometric
    about: >
      4D-WAM aligned to the geometric teacher (trajectory fields estimated from RGB and the
      simulator's depth, no learnt model): the CPU study's method, here beside Trace Anything
    overrides: {extract: {teacher: geometric, teacher_args: {patch: 16}}}
  - name: shuffled
    about: >
      the null - the same losses and lambdas on Trace Anything's own cached features, each
      episode given another episode's at the same relative time (the statistics of the 4D
      target, the correspondence to nothing); the `random` teacher stays available
    overrides:
      extract:
        teacher: shuffled
        teacher_args:
          source_teacher: trace_anything
          source_teacher_args: {preset: full, weights: /data/trace_anything.pt, height: 256, width: 256}
          mode: episode
          seed: 0
  # The FastWAM-shaped pair: the pretrained Wan2.2-TI2V-5B (diffusers folder: transformer/ 30
  # blocks 3072 wide, vae/ the residual Wan2.2 VAE, 48 channels, 4x time, 16x space), aligned at
  # block 20 of 30 with the official variant, projectors P_h 3072 -> 2048 -> 2048 and
  # P_z 1024 -> 3072 -> 2048 and weights 0.01 (1.0 L_dest + 0.5 L_motion) of the base, its own
  # velocity head kept (frame target, velocity prediction and loss). 256 px -> 16 x 16 latents,
  # transformer patch 2 -> 8 x 8 tokens per latent frame = Trace Anything's 16 x 16 pooled 2 x 2;
  # 4 future frames 4 apart -> 1 + 1 latent frames. The VAE's latents are encoded once
  # (store.latents) beside the cache and shared by the seeds. Memory: fp32 weights, gradients
  # and AdamW moments of 5 B parameters are ~80 GB before activations (recomputed here): a GPU
  # of 96 GB or more (H200), or these arms' `wam4d train` under torchrun with
  # train.parallel: fsdp. wan_fastwam's paired control is wan_baseline (same backbone and
  # batches): compare the two rows, or run the pair with `control: wan_baseline`. The action
  # branch is the light cross-attention head; train.backbone_args.action_head: {kind:
  # shared_attention, width: W} gives the mixture-of-transformers expert instead (one layer
  # per Wan block; train/README.md), W being a choice this file does not make.
  - name: wan_baseline
    about: the pretrained Wan2.2-TI2V-5B WAM without alignment (lambda_motion = lambda_dest = 0)
    overrides:
      store.latents: true
      train: {backbone: wan, preset: default, backbone_args: {pretrained: /data/Wan2.2-TI2V-5B-Diffusers},
              patch: 32, video_target: frame, video_prediction: velocity, latent_loss: velocity,
              batch_size: 8, activation_checkpointing: true,
              align: {variant: official_fastwam, lambda_motion: 0.0, lambda_dest: 0.0}}
  - name: wan_fastwam
    about: >
      4D-WAM the FastWAM way - the pretrained Wan2.2-TI2V-5B aligned to Trace Anything at block
      20 of 30 with the official loss variant, projector widths and loss weights
    overrides:
      store.latents: true
      train: {backbone: wan, preset: default, backbone_args: {pretrained: /data/Wan2.2-TI2V-5B-Diffusers},
              patch: 32, video_target: frame, video_prediction: velocity, latent_loss: velocity,
              batch_size: 8, activation_checkpointing: true,
              align: {variant: official_fastwam, lambda_motion: 0.005, lambda_dest: 0.01}}
control: baseline
roles: {method: trace_anything, random_control: shuffled}
seeds: [0, 1, 2]
conditions:
  perturbations: [camera, robot, language, light, background, noise, layout]
  level: 2
analyses: [probe, similarity, videopred]
reference: {teacher: trace_anything}
statistics: {bootstrap: 4000, seed: 0}
