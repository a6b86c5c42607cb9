"""The kinds of data the recipe reads, in one registry: what each trains or evaluates, its depth caps, its K.

The config (which ``--data`` may train), the data builders (which kind each builder takes), training (what
to evaluate afterwards) and ``evaluate`` all read this table. Torch-free, so that ``--help`` stays fast.

Depth caps are the published evaluation caps in mm, exclusive on both ends (``evaluate_depth.py`` of
ShuweiShao/AF-SfMLearner and BeileiCui/EndoDAC; C3VD's 100 mm is EndoDAC's; Hamlyn uses EndoDAC's 150 mm,
not EDaM's 1-300 mm): numbers with other caps are not comparable to the paper's Table 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

__all__ = [
    "DATA_KINDS",
    "DEPTH_EVAL_KINDS",
    "POSE_EVAL_KINDS",
    "SCARED_INTRINSICS",
    "TRAIN_KINDS",
    "DataKind",
    "data_kind",
    "published_depth_caps",
]

#: The normalised K (fx/W, fy/H, cx/W, cy/H) AF-SfMLearner and EndoDAC use for every SCARED frame
#: (``datasets/scared_dataset.py``): the "Ground Truth" column of the paper's Table 3.
SCARED_INTRINSICS: tuple[float, float, float, float] = (0.82, 1.02, 0.5, 0.5)


@dataclass(frozen=True)
class DataKind:
    """One kind of data (``--data NAME``).

    Attributes:
        name: what ``--data`` / ``--eval-data`` call it.
        train: a training builder reads it (:func:`endodac_recipe.data.build_train_dataset`).
        depth_eval: it has depth ground truth (:func:`endodac_recipe.data.build_depth_eval_dataset`).
        pose_eval: it has pose sequences (:func:`endodac_recipe.data.build_pose_eval_dataset`).
        depth_cap_mm: the evaluation's (min, max) ground-truth depth in mm, or None (no depth ground truth).
        published_caps: the caps are a published protocol's (the synthetic data borrows SCARED's).
        intrinsics: the normalised K every frame has, or None (per-frame K from the data, or unknown).
    """

    name: str
    train: bool
    depth_eval: bool
    pose_eval: bool
    depth_cap_mm: Optional[tuple[float, float]] = None
    published_caps: bool = True
    intrinsics: Optional[tuple[float, float, float, float]] = None


#: Depth caps (min, max) in mm.
_MM_150, _MM_100 = (1e-3, 150.0), (1e-3, 100.0)

_KINDS = (
    DataKind("synthetic", train=True, depth_eval=True, pose_eval=True, depth_cap_mm=_MM_150, published_caps=False),
    DataKind("scared", train=True, depth_eval=True, pose_eval=True, depth_cap_mm=_MM_150, intrinsics=SCARED_INTRINSICS),
    DataKind("hamlyn", train=False, depth_eval=True, pose_eval=False, depth_cap_mm=_MM_150),
    DataKind("c3vd", train=False, depth_eval=True, pose_eval=False, depth_cap_mm=_MM_100),
    DataKind("video", train=True, depth_eval=False, pose_eval=False),  # a video file or a folder of videos
    DataKind("folder", train=True, depth_eval=False, pose_eval=False),  # a folder of frames, or of frame folders
)
DATA_KINDS: dict[str, DataKind] = {kind.name: kind for kind in _KINDS}

TRAIN_KINDS: tuple[str, ...] = tuple(name for name, kind in DATA_KINDS.items() if kind.train)
DEPTH_EVAL_KINDS: tuple[str, ...] = tuple(name for name, kind in DATA_KINDS.items() if kind.depth_eval)
POSE_EVAL_KINDS: tuple[str, ...] = tuple(name for name, kind in DATA_KINDS.items() if kind.pose_eval)


def data_kind(name: str) -> DataKind:
    """The registry entry of ``name``; an unknown name is a ValueError listing the kinds."""
    if name not in DATA_KINDS:
        raise ValueError(f"unknown data kind {name!r}; choose one of {', '.join(DATA_KINDS)}.")
    return DATA_KINDS[name]


def published_depth_caps() -> dict[str, tuple[float, float]]:
    """The published depth caps (min, max) in mm per data set (the synthetic data's are not published)."""
    return {name: kind.depth_cap_mm for name, kind in DATA_KINDS.items() if kind.depth_cap_mm and kind.published_caps}
