# labels.png at fit start (train class counts, box sizes, x/y and w/h histograms) and
# train_batch0..2.jpg, the first three training batches with their boxes.
labels_plot:
  _target_: yoloz.callbacks.run_plots.LabelsPlot
  dirpath: ${paths.output_dir}
train_batch_plot:
  _target_: yoloz.callbacks.run_plots.TrainBatchPlot
  dirpath: ${paths.output_dir}
  num_batches: 3
