# The study on the competent baseline (5 arms): does aligning the v3 recipe to a 4D
# trajectory-field teacher help under perturbation, against a null of the same teacher's own
# statistics, and does any gain survive against the unaligned baseline?
#
#   wam4d compare experiments/metaworld_cpu_v3.yaml   # run, or continue where it stopped
#
# Results: results/metaworld_cpu_v3/study/report.md (every finished run is kept in its data/
# folder, so a fresh clone continues where the last sitting stopped). The design, written before
# the first run: results/metaworld_cpu_v3/study/preregistration.md.
name: metaworld_cpu_v3
description: >
  The v2 study's question asked again of a policy that learns its tasks on every seed. Every arm
  is the v3 recipe (results/metaworld_cpu_v3/recipe: the default WAM, wam_dit preset `default`,
  16-pixel patches, actions normalised to [-1, 1] by min-max, 4,000 steps of batch 64, bf16
  products under torch.compile) on scripted Meta-World demonstrations of button-press and
  drawer-open (40 each, the v2 study's collection). The baseline trains without alignment on the
  same windows and batches; the geometric arm aligns to trajectory fields estimated from RGB +
  depth (the method), the oracle arm to the simulator's exact fields, and each teacher has its own
  shuffled null: that teacher's cached features given to other episodes at the same relative
  time (same statistics, no correspondence). Teacher clips are whole episodes (4D-WAM's
  extraction), so the aligned arms train on every window the recipe trains on. Every run is
  evaluated on the same 50 episodes per task, clean and under the v2 study's four perturbation
  dimensions at level 2.
work_dir: runs/compare/metaworld_cpu_v3
results_dir: results/metaworld_cpu_v3/study
base:
  collect:
    tasks: [button-press-v3, drawer-open-v3]
    episodes_per_task: 40
  extract:
    clip_policy: whole_segment
  train:
    preset: default
    patch: 16
    action_norm: minmax
    steps: 4000
    precision: bf16
    compile: true
    ckpt_every: 500
    val_every: 500
    align:
      lambda_motion: 0.4
      lambda_dest: 0.02
  eval:
    episodes_per_task: 50
    horizon: 120          # 1.3 x the longest demonstration (drawer-open: 86-93 steps)
    flow_steps: 5
    execute_steps: 4
    videos_per_condition: 1
    batch_envs: 4
arms:
  - name: baseline
    about: >
      the recipe without alignment (lambda_motion = lambda_dest = 0) on the geometric cache's
      windows: the same windows and batches as the aligned arms
    overrides: {train.align.lambda_motion: 0.0, train.align.lambda_dest: 0.0, extract.teacher: geometric}
  - name: geometric
    about: 4D-WAM (paper losses) aligned to the geometric teacher (trajectory fields from RGB + depth)
    own_null: shuffled_geometric
    overrides: {extract.teacher: geometric}
  - name: oracle
    about: 4D-WAM (paper losses) aligned to the simulator's exact trajectory fields
    own_null: shuffled_oracle
    overrides: {extract.teacher: oracle}
  - name: shuffled_geometric
    about: >
      the geometric teacher's null: the same losses and lambdas on the geometric cache's features
      reassigned to other episodes at the same relative time
    overrides: {extract: {teacher: shuffled, teacher_args: {source_teacher: geometric, mode: episode, seed: 0}}}
  - name: shuffled_oracle
    about: >
      the oracle teacher's null: the same losses and lambdas on the oracle cache's features
      reassigned to other episodes at the same relative time
    overrides: {extract: {teacher: shuffled, teacher_args: {source_teacher: oracle, mode: episode, seed: 0}}}
control: baseline
roles: {method: geometric, random_control: shuffled_geometric}
primary:
  condition: average
  contrasts:
    - geometric - shuffled_geometric
    - oracle - shuffled_oracle
    - geometric - baseline
    - oracle - baseline
seeds: [0, 1, 2, 3, 4, 5, 6, 7]
conditions:
  perturbations: [camera, light, noise, layout]
  level: 2
analyses: []
reference: {teacher: oracle}
statistics: {bootstrap: 4000, seed: 0}
notes: |
  The design, its power and its budget were written before the first run:
  results/metaworld_cpu_v3/study/preregistration.md.
