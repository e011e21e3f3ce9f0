"""The benchmarks, `python -m experiments.bench.NAME` (docs/performance.md): `sparse` (the sparse
operators), `model` (the network's forward and backward, useful FLOP), `train` (the train step and
its memory), `input` (the input pipeline against Grain), `objectives` (targets, losses, decoding)
and `gpu` (everything one GPU session should measure, in one JSON file); each prints a table and
writes JSON with `--json` (`gpu`: `--out`). Their helpers: `reporting` (compile and run times),
`memory` (compiled and peak device memory), `operations` (the XLA operations a compiled step
executes and their time), `matmul_peak` (the dense matmul rate) and
`model_flops` (the network's useful FLOP)."""
