# wam4d pipeline: one section per stage. Every key is optional; each is shown here,
# commented out, with its default. Uncomment a key to set it: a key set here (or on the
# command line) is never replaced by a `wam4d run` profile, even when it equals the default.
# Override any value on the command line: wam4d train --train.steps=100

collect:  # Stage 0: scripted demonstrations (Meta-World or LIBERO) written as a LeRobotDataset.
  # benchmark: metaworld  # simulator of the demonstrations; libero needs the optional extra (`make libero`) and tasks named SUITE/ID (libero_spatial/0)
  # output: runs/default/dataset  # dataset root directory
  # repo_id: wam4d/metaworld  # LeRobot repo id recorded in the dataset
  # tasks: [reach-v3, button-press-v3, drawer-open-v3, push-v3]  # Meta-World v3 task names, or LIBERO SUITE/ID (e.g. libero_spatial/0; see --list-tasks)
  # episodes_per_task: 40  # successful demonstrations kept per task
  # seed: 0  # base seed; slot k, attempt a of a task uses seed + a * episodes_per_task + k
  # max_attempts_per_episode: 3  # attempts before a task is reported short
  # horizon: 200  # env steps per episode at most
  # image_size: 128  # rendered square image side (px)
  # cameras: [corner3]  # camera names (Meta-World: corner3, ...; LIBERO: agentview, robot0_eye_in_hand)
  # codec: h264  # video codec; 'png' stores lossless frames (no train/test codec gap)
  # sidecar: true  # write the geometry sidecar (depth, segmentation, poses)
  # workers: 0  # parallel worker processes; 0 = one per core

store:  # Caches on disk: how `wam4d extract` writes the feature cache, and train's latent cache.
  # dtype: float16  # on-disk feature dtype (bfloat16 is stored as uint16 bit patterns)
  # chunk_mib: 1.0  # target inner-chunk size (MiB); one shard file per episode
  # fsync: true  # fsync shard files before each done marker (power-loss safety)
  # latents: false  # train: encode the window latents of a frozen latent encoder (the wan backbone's VAE) once into a verified, content-addressed cache instead of in every batch
  # latents_dir: ''  # where store.latents keeps them; empty = <train.cache>.latents

extract:  # Stage 1: run a frozen teacher over the dataset into the feature cache.
  # dataset: runs/default/dataset  # LeRobotDataset root to read
  # output: runs/default/cache  # feature cache (zarr group) to write
  # teacher: geometric  # teacher name (see `wam4d extract --list-teachers`)
  # teacher_args: {}  # teacher-specific options, validated by the teacher
  # cameras: []  # camera keys to extract; empty = every camera
  # clip_policy: balanced_disjoint  # how episodes become teacher clips: balanced_disjoint = disjoint clips of <= clip_frames; official_subsample = Trace Anything's inference (the episode, > 40 frames subsampled); whole_segment = 4D-WAM's extraction (the whole episode jointly)
  # clip_frames: 32  # frames per teacher clip under balanced_disjoint (features depend on the clip)
  # frame_stride: 1  # take every k-th dataset frame
  # video_backend: pyav  # lerobot video decoder
  # threads: 1  # threads of the teacher's arithmetic (torch, BLAS, OpenMP, OpenCV): fixed, so the cache's bits do not depend on OMP_NUM_THREADS or the ranks; recorded, kept on --resume

train:  # Stage 2: train the world action model (baseline, cached or online).
  # dataset: runs/default/dataset  # LeRobotDataset root
  # cache: runs/default/cache  # feature cache (cached/online modes)
  # cache_fingerprint: ''  # expected cache fingerprint; empty = accept the cache's
  # output: runs/default/train  # run directory (checkpoints, logs)
  # mode: cached  # alignment target source
  # teacher_weights: ''  # online mode: the teacher's weights file if it moved since extraction (loaded only if its sha256 is the cache's); empty = extract.teacher_args.weights if extract.output is train.cache, else the cache's path
  # trainer: wam4d  # 'wam4d': the world action model; 'lerobot': LeRobot's own Diffusion Policy trained by lerobot-train on the same dataset, camera, state, steps, batch size and seed, the privileged state left out (an anchor; train/README.md)
  # lerobot_args: {}  # trainer=lerobot: lerobot-train options over the anchor's CPU-sized defaults (train/lerobot_anchor.py), e.g. {policy.down_dims: [64, 128, 256]}
  # backbone: wam_dit  # backbone name (wam_dit, wan)
  # preset: default  # backbone size preset (wam_dit: tiny, small, default, base, large, xl)
  # backbone_args: {}  # backbone-specific options, validated by the backbone (wan: pretrained: <diffusers folder>, or init: random with transformer / vae / action_head configs; train/README.md)
  # attention: joint  # joint, or frame-causal over video frames
  # pos_embed: rope  # 3-D rotary positions in attention, or absolute sin-cos codes on the tokens
  # video_target: residual  # generate each future frame as its change from the current one, or whole
  # video_prediction: x  # the video head predicts the clean target (velocity derived) or the velocity
  # camera: ''  # camera key; empty = the dataset's first camera
  # state_key: observation.state  # dataset feature fed as proprio state
  # action_key: action  # dataset feature predicted as actions
  # state_dims: []  # indices of the state feature the model sees ([] = all); e.g. [0, 1, 2, 3] keeps Meta-World's hand xyz and gripper and drops the previous step's copy, whose velocity lets a policy copy its last action instead of looking; [0, 1, 2, 6, 7] drops LIBERO's orientation, which wam4d's expert never turns, so that it shows only the controller's wobble (train/README.md)
  # image_size: 64  # model input height (px); width keeps the aspect ratio
  # patch: 8  # pixels per token side
  # state_dropout: 0.0  # share of training windows whose state is replaced by the mean state (zeros after normalisation), so that the policy must find in the image what the state would tell it; 1 = the model never sees a state (its policy ignores the one it is given)
  # action_norm: meanstd  # how actions are normalised for the flow: by the training split's mean and std, or min-max to [-1, 1] per dimension, as Diffusion Policy does (recorded in the checkpoint as the equivalent centre and half-range)
  # augment_shift: 0  # random-shift augmentation: each training window moves by up to this many pixels (model resolution) in x and y, edges replicated, its cached teacher tokens with it; 0 = off (validation windows are never shifted)
  # future_frames: 2  # predicted future video frames
  # frame_stride: 8  # dataset frames between video frames (window: future_frames * frame_stride)
  # action_chunk: 8  # actions predicted per chunk (<= future_frames * frame_stride)
  # steps: 2000  # optimisation steps
  # batch_size: 64  # per-process micro-batch size
  # grad_accum: 1  # micro-batches per optimiser step
  # lr: 0.001  # peak learning rate (1e-3: the default preset's video branch learns motion within 600 steps; 3e-4 does not)
  # weight_decay: 0.01  # AdamW weight decay
  # betas: [0.9, 0.95]  # AdamW betas
  # warmup_frac: 0.05  # share of the steps with linear learning-rate warm-up
  # min_lr_frac: 0.01  # the cosine schedule ends at this fraction of lr
  # grad_clip: 1.0  # max grad norm; 0 disables
  # ema: 0.999  # EMA decay; 0 disables
  # latent_weight: 1.0  # weight of L_latent
  # video_scale: 0.0  # the video target is divided by this (unit RMS like the noise); 0 = its RMS measured on the training windows, 1 = unscaled
  # time_shift: 3.0  # video flow times drawn as s*u/(1+(s-1)*u), u uniform (actions keep u); > 1 trains the video more at high noise
  # action_time: paired  # the actions' flow time in training: paired = u, the draw the video's time is shifted from; independent = its own uniform draw, so that windows whose future video is noisier than their actions teach the actions to read the current frame instead of the future's (train/README.md; validation stays paired)
  # latent_loss: x  # L_latent on the velocity, or on the predicted clean target (x head only)
  # action_weight: 1.0  # weight of L_action
  # precision: auto  # auto = bf16 on GPU, fp32 on CPU; bf16 on a CPU with bf16 instructions (avx512_bf16, AMX) takes about 2/3 of the fp32 step (results/bench_train/README.md)
  # compile: false  # run the training forward and backward under torch.compile (inductor; on a CPU it needs a C++ compiler): the first steps compile (about a minute), later ones fuse the element-wise work; with bf16 on a 2-core CPU the default preset's step takes about half the time (results/bench_train/README.md)
  # device: auto  # auto = cuda when available, else cpu
  # parallel: ddp  # several processes (torchrun): ddp = a full model per process, gradients averaged; fsdp = parameters, gradients, optimiser state and EMA sharded per block (FSDP2), for models beyond one GPU's memory; fixed for a run (not changeable on --resume)
  # activation_checkpointing: false  # recompute each block's activations in the backward pass (less memory, about one more forward pass of compute; same results)
  # threads: 0  # torch CPU threads per process; 0 = cores / processes
  # seed: 0  # seed of the initialisation, the train/val split, batch order and noise
  # val_fraction: 0.1  # held-out episodes (by episode)
  # val_every: 250  # steps between validation losses
  # val_windows: 256  # validation windows (evenly spaced, fixed noise)
  # num_workers: 2  # DataLoader workers per training process
  # video_backend: pyav  # lerobot video decoder
  # log_every: 20  # steps between logged training metrics
  # grad_ratio_every: 0  # steps between gradient-norm ratio measurements (3 extra backward passes over blocks <= L, left out of time/step_s); 0 = every log step
  # ckpt_every: 500  # steps between checkpoints (and at the last step)
  # keep_last: 2  # checkpoints kept; older ones are deleted
  # align:
    # layer: -1  # 0-based block index; -1 = floor(2/3 * depth)
    # block: ''  # block module name (e.g. blocks.2); overrides layer when set
    # feature: ''  # teacher feature to align to; empty = the cache's first feature
    # proj_dim: 128  # shared projection dim d (official: 2048 for width 3072)
    # student_hidden: 128  # P_h hidden width
    # teacher_hidden: 128  # P_z hidden width (frozen, seeded)
    # projector_seed: 1234  # seed of the frozen teacher projector P_z
    # variant: paper  # loss form: the paper's equations or an official-release variant
    # tau_sim: 0.1  # destination similarity temperature
    # lambda_motion: 0.4  # weight of L_motion (calibrated by the gradient-norm ratio of an aligned run, results/bench_train/README.md; official 0.005)
    # lambda_dest: 0.02  # weight of L_dest (calibrated with lambda_motion, results/bench_train/README.md; official 0.01)
    # prenorm: null  # l2-normalise before frame differences; null = variant's
    # src_topk: null  # fraction of moving source tokens weighted; 0 = all; null = variant's
    # tau_src: null  # source-weight softmax temperature; null = variant's
    # dest_prior: null  # fraction of smallest-norm destination tokens in the prior; null = variant's
    # tau_dest: null  # destination-prior softmax temperature; null = variant's
    # dest_scale: null  # factor on L_dest; null = variant's
    # motion_mask: null  # average L_motion over moving teacher entries only; null = on for teachers whose static tokens are exact (oracle, geometric)
    # motion_threshold: null  # relative teacher motion ||dz|| / ||z|| above which an entry moves; null = 1e-3

eval:  # Stage 3: closed-loop rollouts, perturbations and analyses.
  # policy: checkpoint  # 'checkpoint': a wam4d checkpoint; 'lerobot': a LeRobot pretrained-policy folder (lerobot-train's checkpoints/<step>/pretrained_model, eval/README.md); 'expert' runs the benchmark's scripted expert through the same loop (sanity check and reference row)
  # checkpoint: runs/default/train  # run directory or checkpoint file; with policy=lerobot a pretrained_model folder (or a lerobot-train output_dir: its checkpoints/last)
  # benchmark: ''  # simulator benchmark; empty = the one the checkpoint's dataset was collected in (anything else is an error)
  # dataset: ''  # training dataset root; empty = the one the checkpoint records
  # cache: ''  # feature cache for probe/similarity; empty = the checkpoint's
  # output: runs/default/eval  # evaluation output directory
  # name: ''  # model name in tables; empty = the checkpoint's directory name
  # device: cpu  # torch device for policy inference
  # tasks: []  # tasks to evaluate; empty = the checkpoint's tasks
  # camera: ''  # camera; empty = the checkpoint's (anything else is an error)
  # episodes_per_task: 20  # episodes per task per condition
  # seed: 100000  # first evaluation seed (checked disjoint from demo seeds)
  # horizon: 200  # env steps per episode at most
  # execute_steps: 4  # actions executed per predicted chunk
  # flow_steps: 10  # denoising steps per chunk
  # perturbations: [camera, robot, language, light, background, noise, layout]  # 'rollouts': clean plus one condition per listed perturbation ([] = clean only)
  # suite: [camera, robot, language, light, background, noise, layout]  # 'suite': the perturbation dimensions (table columns; 'libero-plus': the dimensions run)
  # randomize: [camera, robot, language, light, background, noise, layout]  # 'clean2rand': perturbations switched on together
  # level: 2  # perturbation level (1 mild ... 5 severe)
  # perturbation_seed: 0  # seed of the perturbation draws
  # videos_per_condition: 2  # rollout mp4s per task in each condition: the first success and the first failure, then the second of each (libero-plus: per dimension; 0 = none)
  # libero_budget: lerobot  # LIBERO's episode budget per suite, capped by horizon: LeRobot 0.4.4's (libero_spatial 280) or the OpenVLA-style scripts' that LIBERO-Plus's evaluation uses (libero_spatial 220, object 280, goal 300, libero_10 520); the 4D-WAM paper does not say which
  # libero_plus_classification: ''  # 'libero-plus': LIBERO-Plus's task_classification.json (your copy: its repository's libero/libero/benchmark/); it gives every variant's dimension and difficulty level
  # libero_plus_protocol: upstream  # 'libero-plus': every classified variant of the policy's tasks once, as LIBERO-Plus's authors run it (upstream), or libero_plus_per_cell of each (dimension, level) drawn with perturbation_seed (stratified, for CPU-sized runs)
  # libero_plus_per_cell: 2  # 'libero-plus' stratified: variants per (dimension, level)
  # libero_plus_instruction: clean  # 'libero-plus': the instruction fed: the task's own, as the training data has it (language variants: their rewritten one), or upstream's Task.language (the variant file name's words, e.g. '... view 0 0 100 2 352 initstate 0')
  # workers: 0  # rollout worker processes; 0 = one per core
  # batch_envs: 1  # environments each rollout worker steps together, with one batched policy call for their observations (eval/README.md: how outcomes depend on it)
  # policy_host: auto  # where the policy runs with worker processes: a copy in each ('worker'), or one in the main process answering every worker's environments in one batched call ('main'); auto = main on a CUDA device
  # shard: ''  # this process's share of the rollouts as 'RANK/WORLD' (a Slurm array task, a Ray task: eval/README.md); empty = torchrun's RANK and WORLD_SIZE, or all of them
  # videopred_episodes: 4  # 'videopred': episodes per task per condition
  # videopred_flow_steps: 1  # 'videopred': denoising steps of predicted frames (1 = the mean prediction; 0 = flow_steps)
  # videopred_samples: 8  # 'videopred': noise draws averaged per prediction (the Monte-Carlo mean E[x | now])
  # videopred_source: sim  # 'videopred' targets: simulator frames in closed loop, or held-out demo frames
  # videopred_dataset: ''  # 'videopred' with source 'dataset': score every episode of this collection (a fresh validation collection, never used to choose settings) instead of the training dataset's held-out episodes; gate.json gives the margin over copying with an interval over episodes
  # probe_layer: -1  # block probed; -1 = the checkpoint's aligned block
  # probe_hidden: 256  # probe MLP hidden width
  # probe_steps: 300  # probe optimisation steps
  # probe_lr: 0.003  # probe learning rate (Adam)
  # probe_tau: 0.1  # temperature of the teacher target distribution
  # probe_moving_share: 0.1  # landing probes: a source is moving when at least this share of its points land outside its own cell
  # probe_target: auto  # probe targets: landing = where a token's points land (oracle/geometric caches), cosine = softmax of teacher-feature cosines; auto = landing where possible
  # analysis_windows: 64  # dataset windows used by probe/similarity at most
  # feature_t: 0.0  # flow time of the true future frames when reading block tokens (0 = clean)
  # val_fraction: 0.25  # held-out share of episodes for probes

bench:  # The cached-vs-online training cost benchmark.
  # train_run: runs/default/train  # train run whose recorded config gives model, data, batch, seed
  # output: runs/default/bench  # where the cost table and JSON go
  # preset: ''  # backbone preset for the benchmark; empty = the run's
  # batch_size: 0  # micro-batch size; 0 = the run's
  # steps: 0  # training steps the projected total time is for; 0 = the run's
  # warmup_steps: 3  # steps per mode discarded before timing
  # block_steps: 5  # steps per measured block
  # block_warmup: 1  # steps run before each block and not timed (the first step after switching modes is slow)
  # blocks: 3  # interleaved rounds (baseline, cached, online, baseline, ...)
  # memory_steps: 3  # steps run in each fresh per-mode memory process
  # teacher_weights: ''  # online mode: the teacher's weights file if it moved (see train.teacher_weights); empty = the train run's
  # modes: [baseline, cached, online]  # training modes measured, in table order

run:  # The end-to-end job `wam4d run`.
  # root: runs/default  # where every stage writes
  # profile: quick  # settings for fields left at defaults (quick: 4 tasks, the recipe, ~15 min)
  # extract_ranks: 0  # extraction processes (torchrun); 0 = one per core
