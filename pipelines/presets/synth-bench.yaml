# synth-bench: the synthetic benchmark on indoor scenes (CPU, about 1.5 h end to end). See BENCHMARKS.md.
# Sizes only differ from the paper's; the method is the same. The estimate per stage is in
# docs/benchmarks/accuracy.md; `benchmarks/accuracy.py synth-bench` runs it and prints the tables.
run:
  name: synth-bench
  dataset: ./data/synth-bench-indoor  # the courtyard scenes of the same ids live in ./data/synth-bench
  layout: mapfree
  # 28 training scenes (both directions: 56 heads; 52 feed the regressor, the 4 of train.val_scenes
  # validate it) and 4 held-out scenes that are mapped (orig head) and evaluated only, never seen by
  # training (as Map-free val/test vs train).
  train_scenes: []  # = every scene not in eval_scenes
  eval_scenes: [s00028, s00029, s00030, s00031]

synth:  # 32 furnished rooms x 2 scans x 40 frames at 180x240: a few minutes on 2 cores
  world: indoor  # docs/synthetic_world.md; the courtyard family's rows: synth-bench-courtyard
  scenes: 32
  frames_per_scan: 40
  width: 180
  height: 240
preprocess:  # 120x160 network input (15x20 coordinate maps): generation is ~1.5x the cost of 96x128
  short_side: 120
  orientation: native  # the frames as stored, as the synthetic encoder was pretrained (see demo.yaml)
map:
  num_cpus: 1
generate:  # 4 variants (the paper stores 16): 56 heads x 40 frames x 5 = 11,200 samples
  variants: 4
  crop_height: 120
  crop_width: 160
  num_cpus: 1
regressor:  # the demo's small model (the paper's 256/12/8 needs a GPU)
  d_model: 64
  nhead: 4
  nlayers: 6
  groups: 3
  optim:
    batch_size: 16
    # 13,000 steps (~57 min on 2 cores): the first budget at which marepo beats the constant pose here;
    # 25 epochs (3,250 steps) answered near the constant (docs/benchmarks/accuracy.md).
    epochs: 100
    max_lr: 2.0e-3
train:  # DDP over both CPU cores (gloo)
  num_workers: 2
  use_gpu: false
  cpus_per_worker: 1
  # 2 of the 28 training scenes held out of training and validated after every epoch: the validation
  # curves beside the training loss in MLflow (their heads and shards are made as for the others).
  val_scenes: [s00026, s00027]
  val_every_epochs: 4
  health_check_interval_s: 1.0  # each epoch's report waits for a poll (docs/benchmarks/train.md)
finetune:
  device: cpu
evaluate:
  device: cpu
  all_frames: true  # every query frame: the synthetic world is no leaderboard (its subset: every 5th)
head:  # the demo's head (~20 s of mapping each on one core): 60 heads map in ~10-15 min on 2 cores
  width: 128
  num_blocks: 1
mapping:
  buffer_size: 131072  # 128 frames x 1024 cells
  batch_size: 1024
  epochs: 16  # 2,048 iterations
  head_formulation: auto  # flat or the ACE code's fake-image convs, whichever is faster here beyond the spread
ransac:
  max_tries: 10000
pretrain:  # the GPU encoder run this benchmark waits for (benchmarks/gpu_pretrain.sh, sized to a 15-min device lease)
  synth:  # 100 scenes of their own world (seed 1000, disjoint from the benchmark's seed 0), as ACE's 100
    scenes: 100
    frames_per_scan: 40
    width: 180
    height: 240
    seed: 1000
  dataset: ./data/pretrain-synth-bench
  short_side: 120  # the benchmark's network input
  head:
    width: 128
  steps: 100000  # an upper bound: the time budget decides
  time_budget_s: 360
  images_per_step: 8
  lr: 1.0e-3
