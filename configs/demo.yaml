# demo: the whole pipeline on a 2-core CPU in minutes (tiny synthetic world, small networks).
run:
  name: demo
  dataset: ./data/demo
  layout: mapfree
