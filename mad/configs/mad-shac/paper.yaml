# MAD-SHAC at GPU scale: the paper SHAC with a paper-size task-agnostic MAD trained alongside.
extends: shac/paper
env:
  grid_maps: true
mad:
  model:
    task_agnostic: true
    deter: 512
    groups: 32
    classes: 32
    units: 512
    layers: 2
    grid_units: 512
    cnn_channels: 32
    embed: 512
    sensory_embed: 128
  replay:
    capacity: 2000000
  prefill: 50000
  batch_size: 16
  sequence_length: 64
