# demo: the whole pipeline on a 2-core CPU in 5-15 min (docs/benchmarks/pipeline.md; small world and networks).
run:
  name: demo
  dataset: ./data/demo
  layout: mapfree
  eval_scenes: [s00004]  # held out: mapped (orig head) and evaluated only, never seen by training
  # (s00005 is train.val_scenes: mapped like the training rooms, its shards validate the training)
synth:  # 6 furnished rooms x 2 scans x 40 frames at 180x240: about a minute on 2 cores (docs/synthetic_world.md)
  world: indoor  # the regime where ACE works (the hard courtyard family: synth-bench-courtyard)
  scenes: 6  # 4 training rooms + 1 validation room (10 heads) + 1 evaluated (scene i depends on i alone)
  frames_per_scan: 40
  width: 180
  height: 240
  objects: 7
  # Its own rooms: scene i comes from (seed, i) alone, so seed 0 would rebuild synth-bench's training
  # rooms s00000-s00004, on which the regressor the demo starts from was trained (regressor.init).
  seed: 2000
preprocess:
  short_side: 180  # the frames' own short side: no resize
  # The synthetic encoders were pretrained on these portrait frames as stored; turned to landscape the
  # courtyard encoder's demo head measured 1.08 m / 16.4 deg median on s00000 (tests/test_ace_mapping.py)
  # against 0.81 m / 12.5 deg.
  orientation: native
regressor:  # a small model that trains in minutes on 2 CPU cores (see docs/benchmarks/regressor.md)
  d_model: 64
  nhead: 4
  nlayers: 6
  groups: 3
  # Continues the regressor trained on synth-bench's 26 training rooms (13,000 steps; its data, metrics and
  # sha256: docs/benchmarks/accuracy.md): the demo's 4 rooms alone teach rotation but not position
  # (the 20,000-step curves there). Gently: training on these 4 rooms added nothing held out; on this room
  # it moved the start's 44 cm away, the more the larger the lr and the longer (800 steps at peak lr 2e-4:
  # 61-64 cm; at 1e-5: 51-53; 200 at 1e-5: 47), on a second world (seed 2001) by under 1.5 cm either way.
  # So 200 steps at marepo_S's fine-tuning lr (docs/benchmarks/accuracy.md, "The demo's continuation,
  # swept"). The table's "marepo's start" row is the start itself.
  init: weights/marepo_synth.pt
  optim:
    batch_size: 8
    epochs: 5
    max_lr: 1.0e-5
map:  # one head per scene direction on each CPU core
  num_cpus: 1
generate:  # 2 variants of every query frame, cropped to the frames' own 180x240 size (23x30 maps)
  variants: 2
  crop_height: 180
  crop_width: 240
  rows_per_shard: 500
  num_cpus: 1
head:  # ACE head sized for the demo: ~20 s of mapping per head on one core (docs/benchmarks/ace.md)
  width: 128
  num_blocks: 1
mapping:
  buffer_size: 65536  # 64 frame visits x 1024 cells
  batch_size: 1024
  # 2,048 iterations: on indoor scenes s00000-2 (benchmarks/ace_demo.py) 1,024 gave ACE + RANSAC
  # 0.20 / 0.47 / 0.37 m median, 2,048 0.16 / 0.32 / 0.17 m (docs/benchmarks/ace.md)
  epochs: 32
  head_formulation: auto  # flat or the ACE code's fake-image convs, whichever is faster here beyond the spread
ransac:
  max_tries: 1000  # per hypothesis; bounds the time spent on a hopeless map
# The encoder is the default, weights/ace_encoder_indoor.pt: weights/ace_encoder_synth.pt (made by this
# pretrain section, then 1800 and 4000 more steps) continued for 22,000 steps on 48 indoor rooms of their
# own world (seed 3000); docs/benchmarks/ace.md has the commands.
pretrain:  # weights/ace_encoder_synth.pt's first 1500 steps
  synth:  # 16 scenes of their own world (seed 1000), disjoint from every benchmark scene (seed 0)
    scenes: 16
    frames_per_scan: 40
    width: 180
    height: 240
    seed: 1000
  dataset: ./data/pretrain-demo
  short_side: 120
  orientation: native  # as weights/ace_encoder_synth.pt was trained
  head:
    width: 128
  steps: 1500
  images_per_step: 4
  lr: 1.0e-3
train:  # DDP over both CPU cores (gloo); the global batch regressor.optim.batch_size is split over them
  num_workers: 2
  use_gpu: false
  cpus_per_worker: 1
  shuffle_window: 512
  # A validation room of its own, never the evaluated one: every epoch's checkpoint and the start (step 0)
  # are validated on it, and the lowest median error is the trained model (train.select: best_val, the
  # default with val_scenes), so the model is never worse than its start on this room.
  val_scenes: [s00005]
  log_every_steps: 5
  # Each report (one per epoch) waits for Ray Train's poll (2 s by default); 0.2 s and 1.0 s gave the
  # same step times within this machine's noise (docs/benchmarks/train.md).
  health_check_interval_s: 1.0
finetune:
  device: cpu
evaluate:
  device: cpu
  all_frames: true  # every query frame: the synthetic world is no leaderboard (its subset: every 5th)
  methods: [ace, marepo, marepo_s, marepo_init, constant]  # marepo_init: regressor.init's weights as they are
