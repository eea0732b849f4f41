# `python -m pipelines.run --help`: the presets and the mixture's settings first; the full
# composed config (hundreds of lines, mostly the scene simulator) only on request (--cfg job).
app_name: pipelines.run

header: |
  ${hydra.help.app_name}: pretrain M NeRF experts, finetune a gate + mixture of them (Top-k and the
  ensemble), train the single-expert baseline on the same budget, evaluate all, write a report.
  One run = one MLflow parent run; its stages are child runs.  Stages are cached by key.

footer: |
  See the full composed config (every key, with the overrides applied):
    python -m pipelines.run --cfg job                       [overrides...]
    python -m pipelines.run --cfg job --package moe         just one group
  Hydra's own flags (launchers, sweepers, logging): --hydra-help.  Docs: pipelines/README.md.

template: |
  ${hydra.help.header}
  == Presets (experiment=NAME) ==
    experiment=tiny    tests: a 16x16 scene, 4 training views, M=2 tiny experts, Top-1, tens of
                       steps; seconds per pipeline.
    experiment=quick   the README main job (`make main`): a built-in 100x100 scene, M=3 dense
                       experts (48^3 -> 76^3 voxels), 1500 pretrain + 750 finetune steps,
                       Top-1, Top-2, the ensemble and the single-expert controls; sized
                       (its YAML says) to finish in about 15 minutes on 2 CPU cores.
    experiment=paper   the paper's settings (Sec. 4.1): M=5 experts from 128^3, lambda 1e-3,
                       Top-1/Top-2/ensemble, 20k pretrain and 20k finetune steps, full test
                       split; days of compute on 2 CPU cores -- for a machine with a GPU.
    (none)             the defaults below: M=3, Top-1 and Top-2, 2000 + 1000 steps.

  == The mixture's main settings ==
    moe.num_experts=3          M, the number of experts; expert i has 2^i x the smallest's capacity
    moe.top_k=[1,2]            k of the Top-k router; a list finetunes one mixture per k in one job
                               (-m moe.top_k=1,2 makes two jobs instead)
    moe.ensemble=true          also finetune the ensemble (k=M, G_i=1/M, no gate)
    moe.lambda_aux=1e-3        weight of the resolution-weighted load-balancing loss (Eq. 10-13)
    moe.gate.resolution=...    the gate's grid resolution
    expert=dense|hash|tensorf  the expert family (expert.kwargs: the smallest expert's arguments)
    scene=diffuse|glossy|tabletop|translucent a built-in simulated scene, or
    scene=folder scene.path=DIR        a NeRF Blender-format dataset folder
    seed=0                     the run's seed; -m seed=0,1,2 runs one job per seed
    train.pretrain.steps / train.finetune.steps   iterations per stage
    tracking=local|server|off  where MLflow runs go (local: <workdir>/mlflow.db)
    jobs=2                     stages at once, each on its own worker process (quick: 2)
    progress=true              also the trainer's own tqdm bar (stage progress is always shown on
                               stderr: "stage i/N name  step/total  ETA  loss  PSNR", a live line
                               per running stage on a terminal, else a line every 30 s,
                               MOENERF_PROGRESS_EVERY=seconds)

  == Examples ==
    python -m pipelines.run experiment=quick
    python -m pipelines.run scene=glossy moe.num_experts=4 moe.top_k=2 moe.lambda_aux=1e-3
    python -m pipelines.run -m moe.lambda_aux=1e-4,1e-3,1e-2 moe.num_experts=3,4,5   (a sweep)

  == Configuration groups (group=option) ==
  $APP_CONFIG_GROUPS

  ${hydra.help.footer}
