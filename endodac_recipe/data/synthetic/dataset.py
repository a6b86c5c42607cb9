"""Writing synthetic data sets in the AF-SfMLearner SCARED layout, and the keyed cache of them."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tifffile
import torch
from PIL import Image

from ..errors import DataError
from ..scared import (
    SPLIT_FILE_NAMES,
    frame_data_path,
    image_path,
    scene_points_path,
    write_split_file,
)
from ..scared_ground_truth import export_gt_depths, export_gt_poses
from .configs import SyntheticConfig
from .scene import SyntheticScene

__all__ = [
    "MARKER",
    "GenerationReport",
    "default_synthetic_root",
    "ensure_synthetic_dataset",
    "generate_synthetic_dataset",
    "scene_seed",
    "sequence_layout",
    "synthetic_cache_root",
]

_FORMAT_VERSION = 2
#: The file, written last, that marks a complete data set and records its config.
MARKER = "synthetic_config.json"
_CHUNK_FRAMES = 25
_MIN_FRAMES_FOR_WORKERS = 100
#: Pose sequences: the first two test sequences.
_POSE_SEQUENCES = 2


def sequence_layout(config: SyntheticConfig) -> list[tuple[str, str, int]]:
    """(folder, role, frames) per sequence: ``("dataset1/keyframe1", "train", 60)``, ..."""
    return [
        (f"dataset{i + 1}/keyframe1", role, length)
        for i, (role, length) in enumerate(zip(config.sequence_roles(), config.sequence_lengths()))
    ]


def scene_seed(config: SyntheticConfig, number: int) -> tuple[int, ...]:
    """The seed of sequence ``number``'s scene: the config's seed, its domain's name and the number."""
    return (config.seed, zlib.crc32(config.domain.encode()), number)


@dataclass
class GenerationReport:
    """What :func:`generate_synthetic_dataset` wrote and how fast."""

    root: Path
    frames: int
    seconds: float
    frames_per_second: float
    folders: list[str]


def _frame_json(config: SyntheticConfig, pose: np.ndarray, index: int) -> str:
    k = config.K.tolist()
    data = {
        "camera-calibration": {
            "KL": k,
            "KR": k,
            "DL": [[0.0] * 5],
            "DR": [[0.0] * 5],
            "R": np.eye(3).tolist(),
            "T": [[0.0], [0.0], [0.0]],
        },
        "camera-pose": pose.tolist(),
        "timestamp": round(index * 1e6 / 30),
    }
    return json.dumps(data)


@dataclass(frozen=True)
class _Chunk:
    """Frames [start, stop) of sequence ``number`` (a unit of work for one process)."""

    number: int
    folder: str
    length: int
    start: int
    stop: int
    with_points: bool


def _render_chunk(root: str, config: SyntheticConfig, chunk: _Chunk) -> int:
    # The scene is rebuilt from its seed in every chunk, so chunks are independent and identical to
    # rendering the sequence in one go.
    seed = scene_seed(config, chunk.number)
    scene = SyntheticScene(config, seed, chunk.length, config.sequence_scenes()[chunk.number])
    for i in range(chunk.start, chunk.stop):
        frame = scene.render(scene.camera_to_scene(i), (*seed, 1, i))
        png = image_path(root, chunk.folder, i + 1)
        Image.fromarray(frame.image).save(png, compress_level=config.png_compress_level)
        frame_data_path(root, chunk.folder, i + 1).write_text(_frame_json(config, scene.world_to_camera(i), i))
        if chunk.with_points:
            # Interleaved RGB-style samples, as SCARED's files (OpenCV then reads them as Z, Y, X).
            tifffile.imwrite(scene_points_path(root, chunk.folder, i + 1), frame.points, photometric="rgb")
    return chunk.stop - chunk.start


def _init_worker() -> None:
    # One intra-op thread per worker process: the processes share the cores, and OpenMP threads that
    # spin against other processes' threads are many times slower on a busy machine.
    torch.set_num_threads(1)


def generate_synthetic_dataset(
    output: Path | str,
    config: SyntheticConfig | None = None,
    *,
    overwrite: bool = False,
    progress: bool = False,
    workers: int | None = None,
) -> GenerationReport:
    """Render ``config`` into ``output`` in the AF-SfMLearner SCARED layout, with split files and
    ground-truth exports (``splits/gt_depths.npz``, ``splits/gt_poses_sequence{1,2}.npz``).

    Args:
        output: data root to create.
        config: what to render (default :class:`SyntheticConfig`).
        overwrite: replace a non-empty ``output``.
        progress: print frames and frames/s to stderr.
        workers: rendering processes (spawned; each with one torch thread). None: one per CPU core,
            capped by the number of chunks, and in-process for small jobs (< 100 frames); 0: render in
            this process with its own threads.

    Raises:
        DataError: ``output`` exists and is not empty (pass ``overwrite=True`` to replace it).
    """
    config = config or SyntheticConfig()
    root = Path(output)
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise DataError(
                f"{root} exists and is not empty; pass overwrite=True (--overwrite) or choose another folder."
            )
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    layout = sequence_layout(config)
    total = sum(n for *_, n in layout)
    chunks = []
    for number, (folder, role, length) in enumerate(layout):
        with_points = config.scene_points == "all" or role != "train"
        folder_dir = image_path(root, folder, 1).parent
        (folder_dir / "frame_data").mkdir(parents=True, exist_ok=True)
        if with_points:
            (folder_dir / "groundtruth").mkdir(parents=True, exist_ok=True)
        for first in range(0, length, _CHUNK_FRAMES):
            chunks.append(_Chunk(number, folder, length, first, min(first + _CHUNK_FRAMES, length), with_points))
    if workers is None:
        workers = min(os.cpu_count() or 1, len(chunks)) if total >= _MIN_FRAMES_FOR_WORKERS else 0
    done = 0

    def report(n: int) -> None:
        nonlocal done
        done += n
        if progress:
            rate = done / (time.perf_counter() - start)
            print(f"\r  rendered {done}/{total} frames ({rate:.1f} frames/s)", end="", file=sys.stderr, flush=True)

    if workers <= 0:
        for chunk in chunks:
            report(_render_chunk(str(root), config, chunk))
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker) as pool:
            for future in as_completed([pool.submit(_render_chunk, str(root), config, c) for c in chunks]):
                report(future.result())
    if progress:
        print(file=sys.stderr)
    _write_splits(root, config, layout)
    seconds = time.perf_counter() - start
    (root / MARKER).write_text(
        json.dumps({"format": _FORMAT_VERSION, "frames": total, "config": config.to_dict()}, indent=2)
    )
    return GenerationReport(root, total, seconds, total / seconds, [f for f, *_ in layout])


def _write_splits(root: Path, config: SyntheticConfig, layout: list[tuple[str, str, int]]) -> None:
    splits = root / "splits"
    rng = np.random.default_rng((config.seed, 1_000_003))
    by_role: dict[str, list[tuple[str, int]]] = {"train": [], "val": [], "test": []}
    test_folders = []
    for folder, role, length in layout:
        # Interior frames only, so frame_index - 1 and + 1 exist (as the reference's splits).
        by_role[role] += [(folder, i) for i in range(2, length)]
        if role == "test" and len(test_folders) < _POSE_SEQUENCES:
            test_folders.append((folder, length))
    for role in ("train", "test"):  # shuffled like SCARED's; gt_depths.npz follows this order
        order = rng.permutation(len(by_role[role]))
        by_role[role] = [by_role[role][i] for i in order]
    for role, lines in by_role.items():
        if lines:
            write_split_file(splits / SPLIT_FILE_NAMES[role], lines)
    for j, (folder, length) in enumerate(test_folders, start=1):
        write_split_file(splits / SPLIT_FILE_NAMES[f"sequence{j}"], [(folder, i) for i in range(1, length)])
        export_gt_poses(root, sequence=f"sequence{j}", splits_dir=splits)
    if by_role["test"]:
        # Stored, not deflated: float depth maps shrink by only ~20% and deflating costs seconds.
        export_gt_depths(root, split="test", splits_dir=splits, compress=False)


def default_synthetic_root() -> Path:
    """Where the default synthetic data lives: ``$ENDODAC_DATA_DIR/synthetic`` or
    ``~/.cache/endodac_recipe/synthetic``."""
    base = os.environ.get("ENDODAC_DATA_DIR")
    if base:
        return Path(base) / "synthetic"
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "endodac_recipe" / "synthetic"


def synthetic_cache_root(config: SyntheticConfig | None = None) -> Path:
    """The cache folder of ``config``'s data: ``default_synthetic_root() / <domain or "default">-<hash>``,
    the hash (12 hex digits) of the generator's config and format, so every option has its own folder."""
    config = config or SyntheticConfig()
    key = json.dumps({"format": _FORMAT_VERSION, "config": config.to_dict()}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:12]
    return default_synthetic_root() / f"{config.domain or 'default'}-{digest}"


def ensure_synthetic_dataset(root: Path | str | None = None, config: SyntheticConfig | None = None) -> Path:
    """Return ``root`` holding the synthetic data of ``config``, generating it on first use.

    ``root`` None: the config's own cache folder (:func:`synthetic_cache_root`).

    Idempotent: a complete data set with the same config is reused (its ``synthetic_config.json``
    is written last, so an interrupted generation is redone). Safe against concurrent calls (each
    renders into its own temporary folder, then renames it into place).

    Raises:
        DataError: ``root`` holds something else (another config, or unrelated files).
    """
    config = config or SyntheticConfig()
    root = Path(root) if root is not None else synthetic_cache_root(config)
    wanted = config.to_dict()
    marker = root / MARKER
    if marker.is_file():
        found = json.loads(marker.read_text())
        if found.get("config") == wanted and found.get("format") == _FORMAT_VERSION:
            return root
        raise DataError(
            f"{root} holds synthetic data generated with another config; delete it or choose another folder."
        )
    if root.exists() and any(root.iterdir()):
        raise DataError(
            f"{root} exists, is not empty and holds no complete synthetic data set ({MARKER} missing); "
            "delete it or choose another folder."
        )
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.partial-{os.getpid()}-{time.monotonic_ns()}"
    try:
        generate_synthetic_dataset(tmp, config)
        try:
            if root.exists():
                root.rmdir()  # empty (checked above); rename needs it gone
            tmp.rename(root)
        except OSError:
            # Another process finished first: accept its result if it matches.
            if not (marker.is_file() and json.loads(marker.read_text()).get("config") == wanted):
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root
