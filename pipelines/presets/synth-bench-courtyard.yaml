# synth-bench-courtyard: synth-bench on the hard courtyard family (repeating facades, sky, the query
# relit and far from the mapping scan), as BENCHMARKS.md's rows before the indoor family. See BENCHMARKS.md.
base: synth-bench
run:
  name: synth-bench-courtyard
  dataset: ./data/synth-bench  # the folder synth-bench used before the indoor family: its scenes stay valid
synth:
  world: courtyard
encoder:  # the encoder of those rows (pretrained on courtyards only; the default continued it indoors)
  path: weights/ace_encoder_synth.pt
regressor:  # the training budget of those rows (synth-bench's is 100 epochs since 2026-12-21)
  optim:
    epochs: 25
train:
  val_every_epochs: 1
