"""Synthetic rendering cost per scene style, side by side with the flat wall (the old default).

    python benchmarks/synthetic_scenes.py [--width 320] [--height 256] [--frames 6] [--threads 1]

Renders ``--frames`` views of one scene of each style in this process (after one warm-up view) and
prints the median ms/frame and its ratio to ``heightfield``; then the default mix's mean ratio, which
is how much longer ``prepare synthetic`` takes than with ``--scenes heightfield`` (writing the files
aside). Target: the default mix <= 3x the flat wall, so the quickstart's generation stays well under
its training time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from endodac_recipe.data import SCENE_STYLES, SyntheticConfig, SyntheticScene


def ms_per_frame(config: SyntheticConfig, style: str, frames: int) -> float:
    scene = SyntheticScene(config, (0, 0, 3), 4 * frames + 1, style)
    scene.render(scene.camera_to_scene(0))
    times = []
    for i in range(frames):
        start = time.perf_counter()
        scene.render(scene.camera_to_scene(4 * i + 1))
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = SyntheticConfig(width=args.width, height=args.height)
    results = {style: ms_per_frame(config, style, args.frames) for style in SCENE_STYLES}
    base = results["heightfield"]
    for style, ms in results.items():
        print(f"{style:12s} {ms:8.1f} ms/frame  {ms / base:5.2f}x heightfield")
    mix = statistics.mean(results[s] for s in config.scenes)
    print(f"default mix ({', '.join(config.scenes)}): {mix / base:.2f}x heightfield")


if __name__ == "__main__":
    main()
