"""The pipeline configuration: one typed, frozen section per stage.

``pipeline.yaml`` at the repository root is parsed into :class:`PipelineConfig`.
Each stage receives only its own section; what a stage needs from an upstream
stage (dataset layout, teacher, cache fingerprint, checkpoint config) it reads
from that artifact's recorded provenance, never from another section.
Paths in a section are relative to the working directory unless absolute.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from wam4d.configtools import (
    ConfigError,
    apply_override,
    build,
    check_sections,
    field,
    load_yaml,
    read_config_text,
    to_dict,
)

DEFAULT_TASKS = ("reach-v3", "button-press-v3", "drawer-open-v3", "push-v3")
PERTURBATION_NAMES = ("camera", "robot", "language", "light", "background", "noise", "layout")


@dataclass(frozen=True)
class CollectConfig:
    """Stage 0: scripted demonstrations (Meta-World or LIBERO) written as a LeRobotDataset."""

    benchmark: Literal["metaworld", "libero"] = field(
        "metaworld", doc="simulator of the demonstrations; libero needs the optional extra "
        "(`make libero`) and tasks named SUITE/ID (libero_spatial/0)", result="unless-default")
    output: str = field("runs/default/dataset", doc="dataset root directory", result=False, resume=True)
    repo_id: str = field("wam4d/metaworld", doc="LeRobot repo id recorded in the dataset")
    tasks: tuple[str, ...] = field(list(DEFAULT_TASKS), doc="Meta-World v3 task names, or LIBERO "
                                   "SUITE/ID (e.g. libero_spatial/0; see --list-tasks)")
    episodes_per_task: int = field(40, min=1, doc="successful demonstrations kept per task")
    seed: int = field(0, min=0, doc="base seed; slot k, attempt a of a task uses seed + a * episodes_per_task + k")
    max_attempts_per_episode: int = field(3, min=1, doc="attempts before a task is reported short")
    horizon: int = field(200, min=1, max=500, doc="env steps per episode at most")
    image_size: int = field(128, min=16, max=1024, doc="rendered square image side (px)")
    cameras: tuple[str, ...] = field(["corner3"], doc="camera names (Meta-World: corner3, ...; "
                                     "LIBERO: agentview, robot0_eye_in_hand)")
    codec: Literal["libsvtav1", "h264", "hevc", "png"] = field(
        "h264", doc="video codec; 'png' stores lossless frames (no train/test codec gap)")
    sidecar: bool = field(True, doc="write the geometry sidecar (depth, segmentation, poses)")
    workers: int = field(0, min=0, doc="parallel worker processes; 0 = one per core", result=False, resume=True)


@dataclass(frozen=True)
class StoreConfig:
    """Caches on disk: how `wam4d extract` writes the feature cache, and train's latent cache."""

    dtype: Literal["float16", "bfloat16", "float32"] = field(
        "float16", doc="on-disk feature dtype (bfloat16 is stored as uint16 bit patterns)")
    chunk_mib: float = field(1.0, min=0.05, max=64.0,
                             doc="target inner-chunk size (MiB); one shard file per episode")
    fsync: bool = field(True, doc="fsync shard files before each done marker (power-loss safety)", result=False, resume=True)
    latents: bool = field(
        False, doc="train: encode the window latents of a frozen latent encoder (the wan backbone's "
        "VAE) once into a verified, content-addressed cache instead of in every batch",
        result=False, resume=True)
    latents_dir: str = field("", doc="where store.latents keeps them; empty = <train.cache>.latents",
                             result=False, resume=True)


@dataclass(frozen=True)
class ExtractConfig:
    """Stage 1: run a frozen teacher over the dataset into the feature cache."""

    dataset: str = field("runs/default/dataset", doc="LeRobotDataset root to read", result=False, resume=True)
    output: str = field("runs/default/cache", doc="feature cache (zarr group) to write", result=False, resume=True)
    teacher: str = field("geometric", doc="teacher name (see `wam4d extract --list-teachers`)")
    teacher_args: dict[str, Any] = field({}, doc="teacher-specific options, validated by the teacher")
    cameras: tuple[str, ...] = field([], doc="camera keys to extract; empty = every camera")
    clip_policy: Literal["balanced_disjoint", "official_subsample", "whole_segment"] = field(
        "balanced_disjoint", doc="how episodes become teacher clips: balanced_disjoint = disjoint "
        "clips of <= clip_frames; official_subsample = Trace Anything's inference (the episode, "
        "> 40 frames subsampled); whole_segment = 4D-WAM's extraction (the whole episode jointly)",
        result="unless-default")
    clip_frames: int = field(32, min=2, doc="frames per teacher clip under balanced_disjoint "
                             "(features depend on the clip)")
    frame_stride: int = field(1, min=1, doc="take every k-th dataset frame")
    video_backend: Literal["pyav", "torchcodec"] = field("pyav", doc="lerobot video decoder")
    threads: int = field(
        1, min=1, doc="threads of the teacher's arithmetic (torch, BLAS, OpenMP, OpenCV): fixed, so the "
        "cache's bits do not depend on OMP_NUM_THREADS or the ranks; recorded, kept on --resume",
        result="unless-default")


@dataclass(frozen=True)
class AlignConfig:
    """4D-WAM alignment: which block, projectors and the two losses."""

    layer: int = field(-1, min=-1, doc="0-based block index; -1 = floor(2/3 * depth)")
    block: str = field("", doc="block module name (e.g. blocks.2); overrides layer when set")
    feature: str = field("", doc="teacher feature to align to; empty = the cache's first feature")
    proj_dim: int = field(128, min=1, doc="shared projection dim d (official: 2048 for width 3072)")
    student_hidden: int = field(128, min=1, doc="P_h hidden width")
    teacher_hidden: int = field(128, min=1, doc="P_z hidden width (frozen, seeded)")
    projector_seed: int = field(1234, doc="seed of the frozen teacher projector P_z")
    variant: Literal["paper", "official_fastwam", "official_lingbot"] = field(
        "paper", doc="loss form: the paper's equations or an official-release variant")
    tau_sim: float = field(0.1, min=1e-4, doc="destination similarity temperature")
    lambda_motion: float = field(0.4, min=0.0, doc="weight of L_motion (calibrated by the gradient-norm ratio of an aligned run, results/bench_train/README.md; official 0.005)")
    lambda_dest: float = field(0.02, min=0.0, doc="weight of L_dest (calibrated with lambda_motion, results/bench_train/README.md; official 0.01)")
    prenorm: bool | None = field(None, doc="l2-normalise before frame differences; null = variant's")
    src_topk: float | None = field(None, min=0.0, max=1.0,
                                   doc="fraction of moving source tokens weighted; 0 = all; null = variant's")
    tau_src: float | None = field(None, min=1e-4, doc="source-weight softmax temperature; null = variant's")
    dest_prior: float | None = field(None, min=0.0, max=1.0,
                                     doc="fraction of smallest-norm destination tokens in the prior; null = variant's")
    tau_dest: float | None = field(None, min=1e-4, doc="destination-prior softmax temperature; null = variant's")
    dest_scale: float | None = field(None, min=0.0, doc="factor on L_dest; null = variant's")
    motion_mask: bool | None = field(
        None, doc="average L_motion over moving teacher entries only; null = on for teachers "
        "whose static tokens are exact (oracle, geometric)")
    motion_threshold: float | None = field(
        None, min=0.0, doc="relative teacher motion ||dz|| / ||z|| above which an entry moves; null = 1e-3")


@dataclass(frozen=True)
class TrainConfig:
    """Stage 2: train the world action model (baseline, cached or online)."""

    dataset: str = field("runs/default/dataset", doc="LeRobotDataset root", result=False, resume=True)
    cache: str = field("runs/default/cache", doc="feature cache (cached/online modes)", result=False, resume=True)
    cache_fingerprint: str = field("", doc="expected cache fingerprint; empty = accept the cache's", result=False)
    output: str = field("runs/default/train", doc="run directory (checkpoints, logs)", result=False, resume=True)
    mode: Literal["baseline", "cached", "online"] = field("cached", doc="alignment target source")
    teacher_weights: str = field(
        "", doc="online mode: the teacher's weights file if it moved since extraction (loaded only if "
        "its sha256 is the cache's); empty = extract.teacher_args.weights if extract.output is "
        "train.cache, else the cache's path", result=False, resume=True)
    trainer: Literal["wam4d", "lerobot"] = field(
        "wam4d", doc="'wam4d': the world action model; 'lerobot': LeRobot's own Diffusion Policy "
        "trained by lerobot-train on the same dataset, camera, state, steps, batch size and seed, the "
        "privileged state left out (an anchor; train/README.md)", result="unless-default")
    lerobot_args: dict[str, Any] = field(
        {}, doc="trainer=lerobot: lerobot-train options over the anchor's CPU-sized defaults "
        "(train/lerobot_anchor.py), e.g. {policy.down_dims: [64, 128, 256]}", result="unless-default")
    backbone: str = field("wam_dit", doc="backbone name (wam_dit, wan)")
    preset: str = field("default", doc="backbone size preset (wam_dit: tiny, small, default, base, large, xl)")
    backbone_args: dict[str, Any] = field(
        {}, doc="backbone-specific options, validated by the backbone (wan: pretrained: <diffusers "
        "folder>, or init: random with transformer / vae / action_head configs; train/README.md)",
        result="unless-default")
    attention: Literal["joint", "causal"] = field("joint", doc="joint, or frame-causal over video frames")
    pos_embed: Literal["rope", "sincos"] = field(
        "rope", doc="3-D rotary positions in attention, or absolute sin-cos codes on the tokens")
    video_target: Literal["residual", "frame"] = field(
        "residual", doc="generate each future frame as its change from the current one, or whole")
    video_prediction: Literal["x", "velocity"] = field(
        "x", doc="the video head predicts the clean target (velocity derived) or the velocity")
    camera: str = field("", doc="camera key; empty = the dataset's first camera")
    state_key: str = field("observation.state", doc="dataset feature fed as proprio state")
    action_key: str = field("action", doc="dataset feature predicted as actions")
    state_dims: tuple[int, ...] = field(
        [], doc="indices of the state feature the model sees ([] = all); e.g. [0, 1, 2, 3] keeps "
        "Meta-World's hand xyz and gripper and drops the previous step's copy, whose velocity lets a "
        "policy copy its last action instead of looking; [0, 1, 2, 6, 7] drops LIBERO's orientation, which "
        "wam4d's expert never turns, so that it shows only the controller's wobble (train/README.md)",
        result="unless-default")
    image_size: int = field(64, min=8, doc="model input height (px); width keeps the aspect ratio")
    patch: int = field(8, min=1, doc="pixels per token side")
    state_dropout: float = field(
        0.0, min=0.0, max=1.0, doc="share of training windows whose state is replaced by the mean state "
        "(zeros after normalisation), so that the policy must find in the image what the state would "
        "tell it; 1 = the model never sees a state (its policy ignores the one it is given)",
        result="unless-default")
    action_norm: Literal["meanstd", "minmax"] = field(
        "meanstd", doc="how actions are normalised for the flow: by the training split's mean and std, "
        "or min-max to [-1, 1] per dimension, as Diffusion Policy does (recorded in the checkpoint as "
        "the equivalent centre and half-range)", result="unless-default")
    augment_shift: int = field(
        0, min=0, max=64, doc="random-shift augmentation: each training window moves by up to this many "
        "pixels (model resolution) in x and y, edges replicated, its cached teacher tokens with it; "
        "0 = off (validation windows are never shifted)", result="unless-default")
    future_frames: int = field(2, min=1, doc="predicted future video frames")
    frame_stride: int = field(8, min=1, doc="dataset frames between video frames (window: future_frames * frame_stride)")
    action_chunk: int = field(8, min=1, doc="actions predicted per chunk (<= future_frames * frame_stride)")
    steps: int = field(2000, min=1, max=10**8, doc="optimisation steps", resume=True)
    batch_size: int = field(64, min=1, doc="per-process micro-batch size")
    grad_accum: int = field(1, min=1, doc="micro-batches per optimiser step")
    lr: float = field(1e-3, min=0.0, doc="peak learning rate (1e-3: the default preset's video branch learns motion within 600 steps; 3e-4 does not)")
    weight_decay: float = field(1e-2, min=0.0, doc="AdamW weight decay")
    betas: tuple[float, float] = field([0.9, 0.95], doc="AdamW betas")
    warmup_frac: float = field(0.05, min=0.0, max=1.0, doc="share of the steps with linear learning-rate warm-up")
    min_lr_frac: float = field(0.01, min=0.0, max=1.0, doc="the cosine schedule ends at this fraction of lr")
    grad_clip: float = field(1.0, min=0.0, doc="max grad norm; 0 disables")
    ema: float = field(0.999, min=0.0, max=1.0, doc="EMA decay; 0 disables")
    latent_weight: float = field(1.0, min=0.0, doc="weight of L_latent")
    video_scale: float = field(
        0.0, min=0.0, doc="the video target is divided by this (unit RMS like the noise); 0 = its RMS "
        "measured on the training windows, 1 = unscaled")
    time_shift: float = field(3.0, min=0.1, max=20.0,
                              doc="video flow times drawn as s*u/(1+(s-1)*u), u uniform (actions keep u); > 1 trains the video more at high noise")
    action_time: Literal["paired", "independent"] = field(
        "paired", doc="the actions' flow time in training: paired = u, the draw the video's time is "
        "shifted from; independent = its own uniform draw, so that windows whose future video is "
        "noisier than their actions teach the actions to read the current frame instead of the "
        "future's (train/README.md; validation stays paired)", result="unless-default")
    latent_loss: Literal["velocity", "x"] = field(
        "x", doc="L_latent on the velocity, or on the predicted clean target (x head only)")
    action_weight: float = field(1.0, min=0.0, doc="weight of L_action")
    precision: Literal["auto", "fp32", "bf16"] = field(
        "auto", doc="auto = bf16 on GPU, fp32 on CPU; bf16 on a CPU with bf16 instructions "
        "(avx512_bf16, AMX) takes about 2/3 of the fp32 step (results/bench_train/README.md)")
    compile: bool = field(
        False, doc="run the training forward and backward under torch.compile (inductor; on a CPU "
        "it needs a C++ compiler): the first steps compile (about a minute), later ones fuse the "
        "element-wise work; with bf16 on a 2-core CPU the default preset's step takes about half "
        "the time (results/bench_train/README.md)", result="unless-default")
    device: str = field("auto", doc="auto = cuda when available, else cpu", resume=True)
    parallel: Literal["ddp", "fsdp"] = field(
        "ddp", doc="several processes (torchrun): ddp = a full model per process, gradients averaged; "
        "fsdp = parameters, gradients, optimiser state and EMA sharded per block (FSDP2), for models "
        "beyond one GPU's memory; fixed for a run (not changeable on --resume)", result=False)
    activation_checkpointing: bool = field(
        False, doc="recompute each block's activations in the backward pass (less memory, about one "
        "more forward pass of compute; same results)", result=False, resume=True)
    threads: int = field(0, min=0, doc="torch CPU threads per process; 0 = cores / processes", result=False, resume=True)
    seed: int = field(0, doc="seed of the initialisation, the train/val split, batch order and noise")
    val_fraction: float = field(0.1, min=0.0, max=0.9, doc="held-out episodes (by episode)")
    val_every: int = field(250, min=1, doc="steps between validation losses", resume=True)
    val_windows: int = field(256, min=1, doc="validation windows (evenly spaced, fixed noise)")
    num_workers: int = field(2, min=0, doc="DataLoader workers per training process", result=False, resume=True)
    video_backend: Literal["pyav", "torchcodec"] = field("pyav", doc="lerobot video decoder")
    log_every: int = field(20, min=1, doc="steps between logged training metrics", result=False, resume=True)
    grad_ratio_every: int = field(
        0, min=0, doc="steps between gradient-norm ratio measurements (3 extra backward passes over "
        "blocks <= L, left out of time/step_s); 0 = every log step", result=False, resume=True)
    ckpt_every: int = field(500, min=1, doc="steps between checkpoints (and at the last step)", result=False, resume=True)
    keep_last: int = field(2, min=1, doc="checkpoints kept; older ones are deleted", result=False, resume=True)
    align: AlignConfig = field(AlignConfig())


@dataclass(frozen=True)
class EvalConfig:
    """Stage 3: closed-loop rollouts, perturbations and analyses."""

    policy: Literal["checkpoint", "lerobot", "expert"] = field(
        "checkpoint", doc="'checkpoint': a wam4d checkpoint; 'lerobot': a LeRobot pretrained-policy folder "
        "(lerobot-train's checkpoints/<step>/pretrained_model, eval/README.md); 'expert' runs the "
        "benchmark's scripted expert through the same loop (sanity check and reference row)",
        result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus"))
    checkpoint: str = field("runs/default/train", doc="run directory or checkpoint file; with "
                            "policy=lerobot a pretrained_model folder (or a lerobot-train output_dir: "
                            "its checkpoints/last)", result=False)
    benchmark: Literal["", "metaworld", "libero"] = field(
        "", doc="simulator benchmark; empty = the one the checkpoint's dataset was collected in "
        "(anything else is an error)", result=False)
    dataset: str = field("", doc="training dataset root; empty = the one the checkpoint records", result=False)
    cache: str = field("", doc="feature cache for probe/similarity; empty = the checkpoint's", result=False, resume=True)
    output: str = field("runs/default/eval", doc="evaluation output directory", result=False, resume=True)
    name: str = field("", doc="model name in tables; empty = the checkpoint's directory name", result=False, resume=True)
    device: str = field("cpu", doc="torch device for policy inference", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus", "probe", "similarity"), resume=True)
    tasks: tuple[str, ...] = field([], doc="tasks to evaluate; empty = the checkpoint's tasks", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus"))
    camera: str = field("", doc="camera; empty = the checkpoint's (anything else is an error)", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus"))
    episodes_per_task: int = field(20, min=1, doc="episodes per task per condition", result=False, resume=True)
    seed: int = field(100000, min=0, doc="first evaluation seed (checked disjoint from demo seeds)", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus", "probe", "similarity"))
    horizon: int = field(200, min=1, doc="env steps per episode at most", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus"))
    execute_steps: int = field(4, min=1, doc="actions executed per predicted chunk", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus"))
    flow_steps: int = field(10, min=1, doc="denoising steps per chunk", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus"))
    perturbations: tuple[str, ...] = field(
        list(PERTURBATION_NAMES), choices=PERTURBATION_NAMES,
        doc="'rollouts': clean plus one condition per listed perturbation ([] = clean only)", result=("rollouts",), resume=True)
    suite: tuple[str, ...] = field(list(PERTURBATION_NAMES), choices=PERTURBATION_NAMES,
                                   doc="'suite': the perturbation dimensions (table columns; 'libero-plus': the dimensions run)",
                                   result=("suite", "videopred", "libero-plus"), resume=True)
    randomize: tuple[str, ...] = field(list(PERTURBATION_NAMES), choices=PERTURBATION_NAMES,
                                       doc="'clean2rand': perturbations switched on together", result=("clean2rand",), resume=True)
    level: int = field(2, min=1, max=5, doc="perturbation level (1 mild ... 5 severe)", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus"))
    perturbation_seed: int = field(0, min=0, doc="seed of the perturbation draws", result=("rollouts", "suite", "clean2rand", "videopred", "libero-plus"))
    videos_per_condition: int = field(
        2, min=0, doc="rollout mp4s per task in each condition: the first success and the first failure, "
        "then the second of each (libero-plus: per dimension; 0 = none)", result=False, resume=True)
    libero_budget: Literal["lerobot", "openvla"] = field(
        "lerobot", doc="LIBERO's episode budget per suite, capped by horizon: LeRobot 0.4.4's (libero_spatial "
        "280) or the OpenVLA-style scripts' that LIBERO-Plus's evaluation uses (libero_spatial 220, object "
        "280, goal 300, libero_10 520); the 4D-WAM paper does not say which", result="unless-default")
    libero_plus_classification: str = field(
        "", doc="'libero-plus': LIBERO-Plus's task_classification.json (your copy: its repository's "
        "libero/libero/benchmark/); it gives every variant's dimension and difficulty level", result=False)
    libero_plus_protocol: Literal["upstream", "stratified"] = field(
        "upstream", doc="'libero-plus': every classified variant of the policy's tasks once, as LIBERO-Plus's "
        "authors run it (upstream), or libero_plus_per_cell of each (dimension, level) drawn with "
        "perturbation_seed (stratified, for CPU-sized runs)", result=("libero-plus",))
    libero_plus_per_cell: int = field(2, min=1, doc="'libero-plus' stratified: variants per (dimension, level)",
                                      result=("libero-plus",))
    libero_plus_instruction: Literal["clean", "upstream"] = field(
        "clean", doc="'libero-plus': the instruction fed: the task's own, as the training data has it "
        "(language variants: their rewritten one), or upstream's Task.language (the variant file name's "
        "words, e.g. '... view 0 0 100 2 352 initstate 0')", result=("libero-plus",))
    workers: int = field(0, min=0, doc="rollout worker processes; 0 = one per core", result=False, resume=True)
    batch_envs: int = field(
        1, min=1, doc="environments each rollout worker steps together, with one batched policy call for "
        "their observations (eval/README.md: how outcomes depend on it)", result=False, resume=True)
    policy_host: Literal["auto", "worker", "main"] = field(
        "auto", doc="where the policy runs with worker processes: a copy in each ('worker'), or one in "
        "the main process answering every worker's environments in one batched call ('main'); "
        "auto = main on a CUDA device", result=False, resume=True)
    shard: str = field(
        "", doc="this process's share of the rollouts as 'RANK/WORLD' (a Slurm array task, a Ray task: "
        "eval/README.md); empty = torchrun's RANK and WORLD_SIZE, or all of them", result=False, resume=True)
    # The analyses of wam4d.analysis (video prediction, probes, similarity) from here on; their
    # keys stay in this section, where results and studies recorded them.
    videopred_episodes: int = field(4, min=1, doc="'videopred': episodes per task per condition", result=False, resume=True)
    videopred_flow_steps: int = field(
        1, min=0, doc="'videopred': denoising steps of predicted frames (1 = the mean prediction; 0 = flow_steps)", result=("videopred",))
    videopred_samples: int = field(
        8, min=1, doc="'videopred': noise draws averaged per prediction (the Monte-Carlo mean E[x | now])", result=("videopred",))
    videopred_source: Literal["sim", "dataset"] = field(
        "sim", doc="'videopred' targets: simulator frames in closed loop, or held-out demo frames", result=False, resume=True)
    videopred_dataset: str = field(
        "", doc="'videopred' with source 'dataset': score every episode of this collection (a fresh "
        "validation collection, never used to choose settings) instead of the training dataset's "
        "held-out episodes; gate.json gives the margin over copying with an interval over episodes",
        result="unless-default")
    probe_layer: int = field(-1, min=-1, doc="block probed; -1 = the checkpoint's aligned block", result=("probe",))
    probe_hidden: int = field(256, min=1, doc="probe MLP hidden width", result=("probe",))
    probe_steps: int = field(300, min=1, doc="probe optimisation steps", result=("probe",))
    probe_lr: float = field(3e-3, min=0.0, doc="probe learning rate (Adam)", result=("probe",))
    probe_tau: float = field(0.1, min=1e-4, doc="temperature of the teacher target distribution", result=("probe",))
    probe_moving_share: float = field(
        0.1, min=0.0, max=1.0, doc="landing probes: a source is moving when at least this share of "
        "its points land outside its own cell", result=("probe",))
    probe_target: Literal["auto", "landing", "cosine"] = field(
        "auto", doc="probe targets: landing = where a token's points land (oracle/geometric caches), "
        "cosine = softmax of teacher-feature cosines; auto = landing where possible", result=("probe",))
    analysis_windows: int = field(64, min=2, doc="dataset windows used by probe/similarity at most", result=("probe", "similarity"))
    feature_t: float = field(0.0, min=0.0, max=1.0,
                             doc="flow time of the true future frames when reading block tokens (0 = clean)", result=("probe", "similarity"))
    val_fraction: float = field(0.25, min=0.05, max=0.9, doc="held-out share of episodes for probes", result=("probe",))


@dataclass(frozen=True)
class BenchConfig:
    """The cached-vs-online training cost benchmark."""

    train_run: str = field("runs/default/train", doc="train run whose recorded config gives model, data, batch, seed")
    output: str = field("runs/default/bench", doc="where the cost table and JSON go")
    preset: str = field("", doc="backbone preset for the benchmark; empty = the run's")
    batch_size: int = field(0, min=0, doc="micro-batch size; 0 = the run's")
    steps: int = field(0, min=0, doc="training steps the projected total time is for; 0 = the run's")
    warmup_steps: int = field(3, min=0, doc="steps per mode discarded before timing")
    block_steps: int = field(5, min=1, doc="steps per measured block")
    block_warmup: int = field(1, min=0, doc="steps run before each block and not timed (the first "
                              "step after switching modes is slow)")
    blocks: int = field(3, min=1, doc="interleaved rounds (baseline, cached, online, baseline, ...)")
    memory_steps: int = field(3, min=1, doc="steps run in each fresh per-mode memory process")
    teacher_weights: str = field("", doc="online mode: the teacher's weights file if it moved "
                                 "(see train.teacher_weights); empty = the train run's")
    modes: tuple[str, ...] = field(["baseline", "cached", "online"], choices=["baseline", "cached", "online"],
                                   doc="training modes measured, in table order")


@dataclass(frozen=True)
class RunConfig:
    """The end-to-end job `wam4d run`."""

    root: str = field("runs/default", doc="where every stage writes")
    profile: Literal["quick", "paper", "tiny"] = field("quick", doc="settings for fields left at defaults (quick: 4 tasks, the recipe, ~15 min)")
    extract_ranks: int = field(0, min=0, doc="extraction processes (torchrun); 0 = one per core")


@dataclass(frozen=True)
class PipelineConfig:
    collect: CollectConfig = field(CollectConfig())
    store: StoreConfig = field(StoreConfig())
    extract: ExtractConfig = field(ExtractConfig())
    train: TrainConfig = field(TrainConfig())
    eval: EvalConfig = field(EvalConfig())
    bench: BenchConfig = field(BenchConfig())
    run: RunConfig = field(RunConfig())


def parse_override(text: str) -> tuple[str, Any]:
    """``"train.steps=100"`` -> ``("train.steps", 100)`` (value parsed as YAML)."""
    key, sep, value = text.removeprefix("--").partition("=")
    if not sep or not key:
        raise ConfigError(f"override {text!r}: expected --section.key=value")
    return key, load_yaml(value, f"override {text!r}") if value != "" else ""


def load_pipeline(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> PipelineConfig:
    """Read ``pipeline.yaml`` (or defaults when ``path`` is None) and apply overrides."""
    raw: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        loaded = load_yaml(read_config_text(path), str(path)) or {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping of sections at the top level")
        check_sections(PipelineConfig, loaded, str(path))
        raw = loaded
    for text in overrides:
        key, value = parse_override(text)
        apply_override(raw, key, value)
    return build(PipelineConfig, raw, str(path) if path else "pipeline")


def given_keys(path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()) -> frozenset[str]:
    """The dotted names (``train.steps``, ``train.align.lambda_motion``, and every prefix of
    two parts or more) that the file at ``path`` or the ``overrides`` set explicitly, so that a
    profile can leave them alone even when they equal the default."""
    keys: set[str] = set()

    def walk(prefix: str, value: Any) -> None:
        if prefix.count(".") >= 1:
            keys.add(prefix)
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)

    if path is not None and Path(path).exists():
        loaded = load_yaml(read_config_text(path), str(path)) or {}
        if isinstance(loaded, dict):
            walk("", loaded)
    for text in overrides:
        key, value = parse_override(text)
        parts = key.split(".")
        keys.update(".".join(parts[:i]) for i in range(2, len(parts) + 1))
        walk(key, value)
    return frozenset(keys)


__all__ = [
    "AlignConfig", "BenchConfig", "CollectConfig", "ConfigError", "EvalConfig", "ExtractConfig",
    "PipelineConfig", "RunConfig", "StoreConfig", "TrainConfig", "build", "load_pipeline",
    "parse_override", "to_dict", "given_keys",
]
