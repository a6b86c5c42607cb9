"""Data benchmark: synthetic generation speed, and training-sample throughput with DataLoader workers.

    python benchmarks/data_loading.py [--frames 1000] [--workers 2] [--batches 40]

Prints one line per measurement: generation frames/s (the issue's target: 1,000 frames at 320x256 in
<= 60 s), then samples/s of the synthetic (SCARED layout) loader and of the folder-of-frames loader,
each with ``--workers`` DataLoader workers at the default training size (256x320, frame ids 0, -1, 1,
augmentation on).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from torch.utils.data import DataLoader

from endodac_recipe.data import SyntheticConfig, build_train_dataset, collate_train, generate_synthetic_dataset


def samples_per_second(dataset, *, batch_size: int, workers: int, batches: int) -> float:
    """Samples/s over ``batches`` batches after one warm-up batch (worker start-up excluded)."""
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        num_workers=workers,
        collate_fn=collate_train,
        drop_last=True,
        persistent_workers=workers > 0,
    )
    it = iter(loader)
    next(it)
    start = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        n += len(batch)
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1000, help="synthetic frames to generate (default 1000)")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--workers", type=int, default=2, help="DataLoader workers (default 2)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=40, help="timed batches per loader")
    parser.add_argument("--output", default=None, help="keep the generated data here (default: a temporary folder)")
    args = parser.parse_args()

    root = Path(args.output) if args.output else Path(tempfile.mkdtemp(prefix="endodac_bench_")) / "synthetic"
    try:
        config = SyntheticConfig(width=args.width, height=args.height, num_frames=args.frames)
        report = generate_synthetic_dataset(root, config, overwrite=True)
        print(
            f"synthetic generation: {report.frames} frames at {args.width}x{args.height} in {report.seconds:.1f} s "
            f"= {report.frames_per_second:.1f} frames/s"
        )
        synthetic = build_train_dataset("synthetic", root, height=args.height, width=args.width)
        rate = samples_per_second(synthetic, batch_size=args.batch_size, workers=args.workers, batches=args.batches)
        setup = f"{args.workers} workers, batch {args.batch_size}, 3 frames each"
        print(f"synthetic loader: {rate:.1f} samples/s ({setup})")
        folder = root / "dataset1" / "keyframe1" / "image_02" / "data"
        frames = build_train_dataset("folder", folder, height=args.height, width=args.width)
        rate = samples_per_second(frames, batch_size=args.batch_size, workers=args.workers, batches=args.batches)
        print(f"folder loader: {rate:.1f} samples/s ({setup})")
    finally:
        if not args.output:
            shutil.rmtree(root.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
