"""Input pipeline benchmark: seconds per training batch of the project's `InputIterator` and of the
same pipeline built on Grain, with their determinism and resume checked on the way.

    python -m experiments.bench.input --config=experiments/configs/synthetic_demo.py \
        [--frames 16] [--batches 8] [--json PATH]

Both read the same procedural frames (written once to a temporary folder with the config's
generator), apply the training transform (filters and augmentation) and batch with the config's
`Batcher` (voxelization on the CPU). Times are per batch after the first batch (which compiles the
voxelizer), with 1 and 2 reading threads. "deterministic": two fresh pipelines yield the same
batches; "resumes": a pipeline restored from the state saved after batch k yields batch k + 1 as
the uninterrupted one does. A train step slower than the input's time per batch means training is
not input-bound (compare `experiments.bench.train`).
"""

from __future__ import annotations

import json
import tempfile
import time

import grain
import jax
import numpy as np
from absl import flags

from experiments import cli, outputs, run_config
from voxelkp_jax import build, inputs
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.data.pipeline import InputIterator
from voxelkp_jax.data.transforms import training_transform


def project_pipeline(config, source, batcher, threads: int):
    """(iterator, save, restore) of InputIterator."""
    iterator = InputIterator(source, batcher, batch_size=config.train.batch_size,
                             seed=config.train.seed,
                             transform=training_transform(config.data.point_range,
                                                          inputs.augmentation(config.input)),
                             prefetch=config.input.prefetch, frame_workers=threads)
    return iterator, iterator.state, iterator.restore


def grain_pipeline(config, source, batcher, threads: int):
    """(iterator, save, restore) of the same pipeline on Grain's MapDataset: shuffle, the
    training transform as a random map (Grain seeds each element), then the Batcher."""
    transform = training_transform(config.data.point_range, inputs.augmentation(config.input))
    dataset = (grain.MapDataset.source(source).seed(config.train.seed).shuffle()
               .repeat().random_map(transform)
               .batch(config.train.batch_size, drop_remainder=True,
                      batch_fn=lambda frames: batcher(frames, np.random.default_rng(0))))
    iterator = iter(dataset.to_iter_dataset(grain.ReadOptions(
        num_threads=threads, prefetch_buffer_size=config.input.prefetch)))
    return iterator, iterator.get_state, iterator.set_state


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                    strict=True))


def measure(make, config, source, batcher, threads: int, batches: int) -> dict:
    iterator, save, restore = make(config, source, batcher, threads)
    first = next(iterator)  # compiles the voxelizer
    start = time.perf_counter()
    seen = [next(iterator) for _ in range(batches)]
    seconds = (time.perf_counter() - start) / batches
    saved = save()
    following = next(iterator)
    again, _, _ = make(config, source, batcher, threads)
    deterministic = _same(next(again), first) and _same(next(again), seen[0])
    resumed, _, restore_resumed = make(config, source, batcher, threads)
    restore_resumed(saved)
    resumes = _same(next(resumed), following)
    for pipeline in (iterator, again, resumed):
        getattr(pipeline, "close", lambda: None)()
    return {"seconds_per_batch": seconds, "deterministic": deterministic, "resumes": resumes}


def benchmark(config, frames: int, batches: int) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        inputs.make_dataset(folder, frames, config.input.train_seed,
                            config.input.synthetic,
                            workers=config.input.generator_workers)
        source = Dataset(folder)
        batcher = build.batcher(config)
        return {f"{name} ({threads} thread{'s' * (threads > 1)})":
                measure(make, config, source, batcher, threads, batches)
                for name, make in (("InputIterator", project_pipeline), ("Grain", grain_pipeline))
                for threads in (1, 2)}


def define_flags(flag_values) -> None:
    flags.DEFINE_integer("frames", 16, "procedural frames to read", lower_bound=1,
                         flag_values=flag_values)
    flags.DEFINE_integer("batches", 8, "timed batches per measurement", lower_bound=1,
                         flag_values=flag_values)
    outputs.define_json_flags(flag_values)


def main(argv=None):
    args = cli.parse_flags(define_flags, argv, doc=__doc__,
                           config=run_config.CONFIGS / "synthetic_demo.py")
    outputs.check_json_flag(args)
    results = benchmark(args.config, args.frames, args.batches)
    print(f"batch of {args.config.train.batch_size} frames\n\n| pipeline | s / batch | "
          "deterministic | resumes |\n|---|---:|---|---|")
    for name, r in results.items():
        print(f"| {name} | {r['seconds_per_batch']:.3f} | {r['deterministic']} | "
              f"{r['resumes']} |")
    if args.json:
        write_text_atomic(args.json, json.dumps(results, indent=1))


if __name__ == "__main__":
    cli.run(main)
