# synth-bench: the synthetic benchmark (CPU, about an hour end to end). See BENCHMARKS.md.
run:
  name: synth-bench
  dataset: ./data/synth-bench
  layout: mapfree

synth:  # 32 scenes x 2 scans x 50 frames at 180x240: a few minutes on 2 cores
  scenes: 32
  frames_per_scan: 50
  width: 180
  height: 240
preprocess:
  short_side: 180
map:
  num_cpus: 1
generate:  # 8 variants (the paper stores 16) keep the benchmark near an hour on 2 cores
  variants: 8
  crop_height: 180
  crop_width: 240
  num_cpus: 1
train:  # DDP over both CPU cores (gloo)
  num_workers: 2
  use_gpu: false
  cpus_per_worker: 1
  health_check_interval_s: 0.5
finetune:
  device: cpu
evaluate:
  device: cpu
head:  # smaller than the paper's 512 x 1 so that 64 heads map in minutes on 2 cores
  width: 256
  num_blocks: 1
mapping:
  buffer_size: 262144  # 256 frames x 1024 cells
  batch_size: 2048
  epochs: 16  # 2,048 iterations
ransac:
  max_tries: 10000
