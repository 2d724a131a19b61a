"""Task functions over the package: what the commands run, callable from Python too.

- `yoloz.tasks.build`: trainer, data module, module and callbacks from a composed config;
- `yoloz.tasks.train`: training (and resume) of one job, ending with the test of its best
  checkpoint;
- `yoloz.tasks.test`: testing a checkpoint, writing ``results.json``, predictions and plots;
- `yoloz.tasks.api`: the Python API of training (`compose_config`, `train_from_overrides`,
  `optimized_metric`): the config ``yoloz-train`` composes, the run, the metric a sweep
  optimises.

The commands in `yoloz.cli` compose the config and call these; nothing here imports `yoloz.cli`.
"""
