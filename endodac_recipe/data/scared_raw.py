"""Turn the raw SCARED release into the AF-SfMLearner layout (``prepare scared``): the raw
release as read by dimitrisPs/scared_toolkit, the split files of AF-SfMLearner ``splits/endovis/``.

Raw input, per keyframe: ``dataset_N/keyframe_M/data/`` with ``rgb.mp4`` (left view stacked on top
of the right one), ``scene_points.tar.gz`` (``scene_points%06d.tiff``, 0-based) and
``frame_data.tar.gz`` (``frame_data%06d.json``, 0-based); already-extracted ``scene_points/`` and
``frame_data/`` folders work too, as do ``datasetN`` / ``keyframeM`` names without underscores.

Output: ``datasetN/keyframeM/image_02/data/%010d.png`` (left half of every decoded frame, 1-based
as ``ffmpeg -i rgb.mp4 %10d.png`` then AF's ``extract_left_frames.py``), with ``groundtruth/`` and
``frame_data/`` copied as they are. A dataset whose keyframes start at 0 (SCARED 8 and 9) is
renumbered from 1, as AF-SfMLearner does. Split files are copied from ``splits_dir`` (e.g.
AF-SfMLearner's ``splits/endovis``) or, without it, generated with AF's folder assignment; then
``gt_depths.npz`` and ``gt_poses_sequence{1,2}.npz`` are exported.
"""

from __future__ import annotations

import re
import shutil
import sys
import tarfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from .errors import DataError, DataWarning
from .frames import FileIndex
from .scared import (
    SPLIT_FILE_NAMES,
    image_path,
    read_split_file,
    scene_points_path,
    write_split_file,
)
from .scared_ground_truth import export_gt_depths, export_gt_poses

__all__ = ["PrepareReport", "RawKeyframe", "extract_left_frames", "find_raw_keyframes", "prepare_scared"]

_DATASET = re.compile(r"^dataset_?(\d+)$", re.IGNORECASE)
_KEYFRAME = re.compile(r"^keyframe_?(\d+)$", re.IGNORECASE)
_TIFF = re.compile(r"^scene_points\d{6}\.tiff?$")
_JSON = re.compile(r"^frame_data\d{6}\.json$")

#: AF-SfMLearner's folder assignment (its split files): test and val folders; everything else trains.
AF_TEST_FOLDERS = ("dataset1/keyframe3",) + tuple(f"dataset{d}/keyframe4" for d in range(2, 8))
AF_VAL_FOLDERS = tuple(f"dataset{d}/keyframe3" for d in range(2, 8))
AF_SEQUENCES = {"sequence1": "dataset5/keyframe4", "sequence2": "dataset3/keyframe4"}


@dataclass(frozen=True)
class RawKeyframe:
    """One raw keyframe: its numbers as found, the output folder name, and its data folder."""

    dataset: int
    keyframe: int
    folder: str
    data_dir: Path


@dataclass
class PrepareReport:
    """What :func:`prepare_scared` wrote."""

    output: Path
    keyframes: list[str] = field(default_factory=list)
    frames: int = 0
    split_files: list[Path] = field(default_factory=list)
    exports: list[Path] = field(default_factory=list)


def find_raw_keyframes(raw: Path | str) -> list[RawKeyframe]:
    """Every ``rgb.mp4`` under ``raw`` whose ancestors are named ``dataset_N`` and ``keyframe_M``.

    Raises:
        DataError: nothing found, or an ``rgb.mp4`` outside that naming.
    """
    raw = Path(raw)
    if not raw.is_dir():
        raise DataError(f"raw SCARED folder {raw} does not exist.")
    found: list[tuple[int, int, Path]] = []
    for video in sorted(raw.rglob("rgb.mp4")):
        dataset = keyframe = None
        for parent in video.parents:
            if keyframe is None and (m := _KEYFRAME.match(parent.name)):
                keyframe = int(m.group(1))
            elif keyframe is not None and (m := _DATASET.match(parent.name)):
                dataset = int(m.group(1))
                break
            if parent == raw.parent:
                break
        if dataset is None or keyframe is None:
            raise DataError(
                f"{video}: cannot tell its dataset and keyframe; keep the release's dataset_N/keyframe_M/data/ folders."
            )
        found.append((dataset, keyframe, video.parent))
    if not found:
        raise DataError(f"no rgb.mp4 under {raw}; expected the raw release's dataset_N/keyframe_M/data/rgb.mp4.")
    starts_at_zero = {d for d, k, _ in found if k == 0}
    keyframes = [
        RawKeyframe(d, k, f"dataset{d}/keyframe{k + 1 if d in starts_at_zero else k}", data_dir)
        for d, k, data_dir in found
    ]
    names = [k.folder for k in keyframes]
    duplicates = {n for n in names if names.count(n) > 1}
    if duplicates:
        raise DataError(f"raw SCARED folder {raw} holds {sorted(duplicates)} more than once.")
    return sorted(keyframes, key=lambda k: (k.dataset, k.keyframe))


def extract_left_frames(video: Path | str, output_dir: Path | str) -> int:
    """Decode every frame of a stacked-stereo video and save its top (left) half as ``%010d.png`` from 1."""
    import av

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    count = 0
    try:
        with av.open(str(video)) as container:
            for frame in container.decode(video=0):
                img = frame.to_image()
                if img.height % 2:
                    raise DataError(f"{video}: frame height {img.height} is odd; expected left over right views.")
                count += 1
                img.crop((0, 0, img.width, img.height // 2)).save(output_dir / f"{count:010d}.png")
    except DataError:
        raise
    except Exception as exc:  # PyAV raises many FFmpeg error types
        raise DataError(f"{video}: cannot decode the video ({exc}).") from exc
    return count


def _copy_members(source: Path, pattern: re.Pattern[str], output_dir: Path) -> int:
    # Members are written flat under their base name (never a path from the archive).
    output_dir.mkdir(parents=True, exist_ok=True)
    count = 0
    if source.is_dir():
        for path in sorted(source.iterdir()):
            if path.is_file() and pattern.match(path.name):
                shutil.copyfile(path, output_dir / path.name)
                count += 1
        return count
    try:
        with tarfile.open(source, "r:*") as tar:
            for member in tar:
                name = Path(member.name).name
                if member.isfile() and pattern.match(name):
                    src = tar.extractfile(member)
                    if src is None:
                        continue
                    with src, open(output_dir / name, "wb") as dst:
                        shutil.copyfileobj(src, dst)
                    count += 1
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise DataError(f"{source}: cannot read the archive ({exc}); re-download or re-extract it.") from exc
    return count


def _source(data_dir: Path, name: str) -> Path | None:
    for candidate in (data_dir / f"{name}.tar.gz", data_dir / f"{name}.tar", data_dir / f"{name}.tgz", data_dir / name):
        if candidate.exists():
            return candidate
    return None


def _frame_count(root: Path, folder: str) -> int:
    names = FileIndex().listing(image_path(root, folder, 1).parent) or frozenset()
    return sum(1 for n in names if n.endswith(".png") and n[:-4].isdigit())


def _generated_splits(root: Path, folders: list[str]) -> dict[str, list[tuple[str, int]]]:
    out: dict[str, list[tuple[str, int]]] = {"train": [], "val": [], "test": [], "sequence1": [], "sequence2": []}
    for folder in folders:
        n = _frame_count(root, folder)
        role = "test" if folder in AF_TEST_FOLDERS else "val" if folder in AF_VAL_FOLDERS else "train"
        out[role] += [(folder, i) for i in range(2, n)]
        for seq, seq_folder in AF_SEQUENCES.items():
            if folder == seq_folder:
                out[seq] = [(folder, i) for i in range(1, n)]
    return out


def prepare_scared(
    raw: Path | str,
    output: Path | str,
    *,
    splits_dir: Path | str | None = None,
    export: bool = True,
    overwrite: bool = False,
    progress: bool = True,
) -> PrepareReport:
    """Convert the raw release under ``raw`` into the AF-SfMLearner layout under ``output``.

    Args:
        raw: folder holding ``dataset_N/keyframe_M/data/``.
        output: data root to write (``datasetN/keyframeM/image_02/data/...`` and ``splits/``).
        splits_dir: copy ``train_files.txt`` ... from here (AF-SfMLearner's ``splits/endovis``) instead
            of generating them.
        export: write ``splits/gt_depths.npz`` and ``splits/gt_poses_sequence{1,2}.npz``.
        overwrite: replace keyframe folders that already exist in ``output``.
        progress: print one line per keyframe to stderr.
    """
    output = Path(output)
    keyframes = find_raw_keyframes(raw)
    report = PrepareReport(output=output)
    for kf in keyframes:
        target = output / kf.folder
        if target.exists():
            if not overwrite:
                raise DataError(f"{target} exists; pass overwrite=True (--overwrite) to replace it.")
            shutil.rmtree(target)
        data_out = image_path(output, kf.folder, 1).parent
        frames = extract_left_frames(kf.data_dir / "rgb.mp4", data_out)
        counts = {}
        for name, pattern, sub in (
            ("scene_points", _TIFF, scene_points_path(output, kf.folder, 1).parent),
            ("frame_data", _JSON, data_out / "frame_data"),
        ):
            src = _source(kf.data_dir, name)
            if src is None:
                warnings.warn(
                    f"{kf.data_dir}: no {name}.tar.gz or {name}/; {kf.folder} has no {name}.", DataWarning, stacklevel=2
                )
                counts[name] = 0
                continue
            counts[name] = _copy_members(src, pattern, sub)
        for name, n in counts.items():
            if n and n != frames:
                warnings.warn(
                    f"{kf.folder}: {frames} video frames but {n} {name} files; frames without them cannot be "
                    "evaluated.",
                    DataWarning,
                    stacklevel=2,
                )
        report.keyframes.append(kf.folder)
        report.frames += frames
        if progress:
            renamed = "" if kf.folder.endswith(f"keyframe{kf.keyframe}") else f" (raw keyframe_{kf.keyframe})"
            print(
                f"{kf.folder}{renamed}: {frames} frames, {counts['scene_points']} scene_points, "
                f"{counts['frame_data']} frame_data",
                file=sys.stderr,
            )
    splits = output / "splits"
    if splits_dir is not None:
        for name in SPLIT_FILE_NAMES.values():
            src = Path(splits_dir) / name
            if src.is_file():
                splits.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, splits / name)
                report.split_files.append(splits / name)
        if not report.split_files:
            raise DataError(f"no split files ({', '.join(SPLIT_FILE_NAMES.values())}) in {splits_dir}.")
    else:
        all_folders = sorted({k.folder for k in keyframes} | _existing_folders(output))
        for split, lines in _generated_splits(output, all_folders).items():
            if lines:
                report.split_files.append(write_split_file(splits / SPLIT_FILE_NAMES[split], lines))
    if export:
        report.exports += _export(output, splits)
    return report


def _existing_folders(root: Path) -> set[str]:
    # Keyframes converted by earlier runs into the same output also get split lines.
    return {
        f"{d.name}/{k.name}"
        for d in root.glob("dataset*")
        if d.is_dir()
        for k in d.glob("keyframe*")
        if (k / "image_02" / "data").is_dir()
    }


def _export(root: Path, splits: Path) -> list[Path]:
    written = []
    index = FileIndex()
    for split, name in SPLIT_FILE_NAMES.items():
        path = splits / name
        if split in ("train", "val") or not path.is_file():
            continue
        lines = read_split_file(path)
        if split == "test":
            needed = [scene_points_path(root, ln.folder, ln.frame_index, ln.side) for ln in lines]
        else:
            needed = [image_path(root, ln.folder, ln.frame_index + 1, ln.side) for ln in lines]
        missing = [p for p in needed if not index.exists(p)]
        if missing:
            warnings.warn(
                f"{path}: {len(missing)} of {len(lines)} lines need files that are not in {root} "
                f"(first: {missing[0]}); "
                "not exporting its ground truth. Convert the missing keyframes first.",
                DataWarning,
                stacklevel=3,
            )
            continue
        if split == "test":
            written.append(export_gt_depths(root, split="test", splits_dir=splits))
        else:
            written.append(export_gt_poses(root, sequence=split, splits_dir=splits))
    return written
