# mapfree-paper: the paper's scale (450 Map-free training scenes -> 900 heads, 8 GPUs),
# reference hyper-parameters throughout (see docs/architecture.md and the spec).
run:
  name: mapfree-paper
  storage: s3://marepo/runs
  dataset: /data/mapfree
  layout: mapfree
