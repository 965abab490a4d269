# synth-bench: the synthetic benchmark (CPU, about an hour end to end). See BENCHMARKS.md.
run:
  name: synth-bench
  dataset: ./data/synth-bench
  layout: mapfree
