"""Any camera: a video file or a folder of frames, with no intrinsics unless given.

A folder holding images is one sequence; a folder holding only subfolders of images gives one
sequence per subfolder. A video (mp4 / avi / mov / mkv through PyAV) is decoded once, every frame
in stream order, into a PNG cache folder (as ``ffmpeg -i video %010d.png`` would), then read like a
folder. Neighbour j of frame i is frame i + j * stride. Without given intrinsics, K is the SCARED
default guess and ``intrinsics_known`` is False (the trainer learns K).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Sequence
from pathlib import Path

from .errors import DataError, raise_or_warn_problems
from .frames import FrameRecord, TrainFrameDataset, k_tuple
from .images import IMAGE_EXTENSIONS, image_size
from .options import SampleOptions
from .samples import SCARED_NORMALIZED_K, as_normalized_K

__all__ = [
    "VIDEO_EXTENSIONS",
    "build_folder_train_dataset",
    "build_video_train_dataset",
    "decode_video_frames",
    "default_frame_cache",
    "discover_frame_sequences",
    "list_frame_files",
]

VIDEO_EXTENSIONS: tuple[str, ...] = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")


def _natural_key(name: str) -> list[object]:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_frame_files(folder: Path | str) -> list[Path]:
    """Image files directly in ``folder``, in natural order (``2.png`` before ``10.png``)."""
    folder = Path(folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    return sorted(files, key=lambda p: _natural_key(p.name))


def discover_frame_sequences(path: Path | str) -> list[tuple[str, list[Path]]]:
    """(name, frames) per sequence: ``path`` itself if it holds images, else each subfolder that does.

    Raises:
        DataError: ``path`` is missing or holds no image frames.
    """
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"frame folder {path} does not exist or is not a folder.")
    frames = list_frame_files(path)
    if frames:
        return [(path.name, frames)]
    sequences = []
    for sub in sorted((p for p in path.iterdir() if p.is_dir()), key=lambda p: _natural_key(p.name)):
        sub_frames = list_frame_files(sub)
        if sub_frames:
            sequences.append((sub.name, sub_frames))
    if not sequences:
        raise DataError(
            f"no image frames ({', '.join(IMAGE_EXTENSIONS)}) in {path} or its subfolders; point the data path "
            "at a folder of frames."
        )
    return sequences


def default_frame_cache() -> Path:
    """Where decoded video frames are cached: ``$XDG_CACHE_HOME/endodac_recipe/video_frames``."""
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "endodac_recipe" / "video_frames"


def decode_video_frames(video: Path | str, cache_dir: Path | str | None = None) -> list[Path]:
    """Decode every frame of ``video`` (stream order) to ``<cache>/<stem>-<hash>/%010d.png`` (1-based).

    The cache is keyed by the video's absolute path, size and modification time and reused when
    complete.

    Raises:
        DataError: the file is missing or cannot be decoded.
    """
    import av  # PyAV: imported here so that image-only use does not need it

    video = Path(video)
    if not video.is_file():
        raise DataError(f"video file {video} does not exist.")
    stat = video.stat()
    key = hashlib.sha1(f"{video.resolve()}|{stat.st_size}|{stat.st_mtime_ns}".encode()).hexdigest()[:12]
    folder = Path(cache_dir or default_frame_cache()) / f"{video.stem}-{key}"
    marker = folder / "complete.json"
    if marker.is_file():
        count = json.loads(marker.read_text())["frames"]
        return [folder / f"{i:010d}.png" for i in range(1, count + 1)]
    tmp = folder.with_name(folder.name + f".partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    count = 0
    try:
        with av.open(str(video)) as container:
            if not container.streams.video:
                raise DataError(f"{video}: the file has no video stream.")
            for frame in container.decode(video=0):
                count += 1
                frame.to_image().save(tmp / f"{count:010d}.png", compress_level=1)
    except DataError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except Exception as exc:  # PyAV raises many FFmpeg error types
        shutil.rmtree(tmp, ignore_errors=True)
        raise DataError(f"{video}: cannot decode the video ({exc}); check that it is a valid video file.") from exc
    (tmp / "complete.json").write_text(json.dumps({"frames": count, "video": str(video.resolve())}))
    if folder.exists():
        shutil.rmtree(folder, ignore_errors=True)
    try:
        tmp.rename(folder)
    except OSError:  # another process won the race; its copy is equivalent
        shutil.rmtree(tmp, ignore_errors=True)
    return [folder / f"{i:010d}.png" for i in range(1, count + 1)]


def _sequence_records(
    sequences: Sequence[tuple[str, list[Path], str]],
    frame_ids: tuple[int, ...],
    stride: int,
    k: tuple[float, ...],
) -> tuple[list[FrameRecord], list[str], tuple[int, int] | None, int]:
    offsets = [f * stride for f in frame_ids]
    lo, hi = -min(offsets), max(offsets)
    needed = hi + lo + 1
    records: list[FrameRecord] = []
    problems: list[str] = []
    reference: tuple[int, int] | None = None
    reference_path: Path | None = None
    total = 0
    for name, frames, what in sequences:
        if len(frames) < needed:
            total += 1
            problems.append(
                f"{what} has {len(frames)} frame(s); frame_ids {frame_ids} with stride {stride} need at least "
                f"{needed}. Use a longer video, a smaller stride or fewer frame ids."
            )
            continue
        bad: dict[int, str] = {}
        for i, path in enumerate(frames):
            try:
                size = image_size(path, context=what)
            except DataError as exc:
                bad[i] = str(exc)
                continue
            if reference is None:
                reference, reference_path = size, path
            elif size != reference:
                bad[i] = (
                    f"{what}: frame {path} is {size[0]}x{size[1]} but {reference_path} is "
                    f"{reference[0]}x{reference[1]}; mixed image sizes are not supported: resize or crop the frames "
                    "to one size first."
                )
        for i in range(lo, len(frames) - hi):
            total += 1
            idx = [i + o for o in offsets]
            broken = [j for j in idx if j in bad]
            if broken:
                problems.append(f"sample {name} {i + 1}: {bad[broken[0]]}")
                continue
            records.append(
                FrameRecord(
                    name=f"{name} {i + 1}",
                    paths=tuple(str(frames[j]) for j in idx),
                    origin=f"{what} frame {i + 1}",
                    normalized_K=k,
                )
            )
    return records, problems, reference, total


def _build(sequences: Sequence[tuple[str, list[Path], str]], options: SampleOptions, *, what: str) -> TrainFrameDataset:
    ids = options.checked_frame_ids()
    known = options.intrinsics is not None
    k = as_normalized_K(options.intrinsics) if known else SCARED_NORMALIZED_K
    records, problems, size, total = _sequence_records(sequences, ids, options.stride, k_tuple(k))
    raise_or_warn_problems(
        problems, total=max(total, 1), what=what, skip_bad=options.skip_bad, fix="Fix or remove these files."
    )
    if not records:
        raise DataError(f"{what}: no usable samples (frame_ids {ids}, stride {options.stride}).")
    return options.dataset(
        records,
        ids,
        intrinsics_known=known,
        native_size=size,
        normalized_K=k if known else None,
        description=what,
    )


def build_folder_train_dataset(path: Path | str, options: SampleOptions) -> TrainFrameDataset:
    """Training samples from a folder of frames (or a folder of such folders), see the module doc.

    ``intrinsics`` are normalised to the *uncropped* frame; a crop re-normalises them.
    """
    sequences = [(name, frames, f"frame folder {frames[0].parent}") for name, frames in discover_frame_sequences(path)]
    return _build(sequences, options, what=f"frame folder {path}")


def build_video_train_dataset(
    path: Path | str, options: SampleOptions, *, cache_dir: Path | str | None = None
) -> TrainFrameDataset:
    """Training samples from a video file, or every video file in a folder (one sequence each)."""
    path = Path(path)
    if path.is_dir():
        videos = sorted(
            (p for p in path.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS),
            key=lambda p: _natural_key(p.name),
        )
        if not videos:
            raise DataError(f"no video files ({', '.join(VIDEO_EXTENSIONS)}) in {path}.")
    elif path.is_file():
        videos = [path]
    else:
        raise DataError(f"video {path} does not exist.")
    sequences = [(v.stem, decode_video_frames(v, cache_dir), f"video {v}") for v in videos]
    return _build(sequences, options, what=f"video {path}")
