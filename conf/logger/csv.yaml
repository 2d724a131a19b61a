# metrics.csv (and hparams.yaml) directly in the run folder, kept across resumes (each row once).
# Rows are appended as they are logged, so a killed run loses none.
csv:
  _target_: yoloz.callbacks.csv_history.CSVLogger
  save_dir: ${paths.output_dir}
  name: ""
  version: ""
  flush_logs_every_n_steps: 1
