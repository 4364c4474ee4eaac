# snnctl's configuration. Every node is typed by a library dataclass (the schemas are generated
# from them: snnctl.cli.schemas): plant = its kind's parameters (plant.kind: plate, beam,
# cartpole), task = its kind's decision problem (task.kind: plate, cartpole), controller = the
# chosen controller's config, eval = snnctl.metrics.MetricsParams, serial =
# snnctl.hardware.config.SerialConfig, ppo = snnctl.baselines.ppo_config.PPOConfig.
defaults:
  - run_schema
  - plant: default       # default | frictionless | turbulent | rig | beam | cartpole
  - task: paper          # the task: paper (default) | robust | cartpole
  - controller: bdm_snn  # bdm_snn | pd | lqr | ppo | region_policy
  - rule: null           # the BDM-SNN's learning rule: snnctl (its default) | braincog
  - mode: sim            # sim | ppo | serial: what runs (mode=ppo selects controller=ppo)
  - eval: default        # metrics parameters (Welch PSD, cut-off, evaluation window)
  - serial: default      # the serial link (mode=serial)
  - ppo: default         # PPO hyperparameters (mode=ppo)
  - _self_

seed: 0                  # seeds the plant, the controller and (PPO) training
steps: 5000              # control steps of the run (5000 x 20 ms = 100 s)
episode_steps: 0         # simulation: restart the plate every N steps, weights kept (0: never)
episodes: 0              # stop after N episodes (0: after `steps` steps; `steps` bounds it)
checkpoint: null         # start the controller from saved weights (run folder or checkpoint.pt)
resume: null             # continue an interrupted run (its folder)
ppo_cache_dir: null      # keep trained PPO models here (a sweep over seeds trains PPO once)
train:                   # a training phase before the scored steps (snnctl.spec.TrainingSpec)
  steps: 0               # env steps of training from fresh weights (0: none); then the run's
                         # `steps` are scored, starting from the trained controller
  episode_steps: 250     # training episodes (5 s) from random starts, weights kept
  seed: 42               # seed of the training (the scored run has its own `seed`)
  cache_dir: null        # keep trained controllers here: trained once, reused by later runs
snapshot_steps: []       # after these steps save snapshots/<step>/ (checkpoint= loads one)
checkpoint_every: 1000   # steps between periodic checkpoints (0: end and interrupt only)
tb_every: 500            # steps between TensorBoard weight histograms and spike rasters
tb_scalar_every: 10      # steps between TensorBoard scalars
log_every: 500           # steps between plain progress lines (when not on a terminal)
progress: auto           # auto | bar | log | none
plots: true              # write plots/ at the end of the run

hydra:
  callbacks:
    report:                # a sweep with report.out=DIR writes its comparison report there
      _target_: snnctl.cli.app.CompareOnMultirunEnd
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}_${mode.name}_${controller.name}_s${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}_${mode.name}_${controller.name}_s${seed}
  job:
    name: snnctl
    chdir: false
