"""Endoscopic data: the synthetic default and the SCARED / Hamlyn / C3VD / video / folder loaders.

Entry points: :func:`build_train_dataset`, :func:`build_depth_eval_dataset`,
:func:`build_pose_eval_dataset` and :func:`ensure_synthetic_dataset`; samples and batches are the
dataclasses of :mod:`.samples` (use ``collate_train`` etc. as ``DataLoader(collate_fn=...)``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .lazy import lazy_exports

if TYPE_CHECKING:  # for type checkers and the API docs; at run time a name is imported when first used
    from .augment import AugmentConfig, AugmentDraw, ColorJitterDraw, apply_color_jitter, draw_augmentation
    from .builders import (
        DEPTH_EVAL_KINDS,
        POSE_EVAL_KINDS,
        TRAIN_KINDS,
        build_depth_eval_dataset,
        build_pose_eval_dataset,
        build_train_dataset,
    )
    from .c3vd import C3VD_CROP_BOX, C3VD_DEPTH_CAP_MM, C3VD_DEPTH_SCALE_MM, C3VDDepthEvalDataset
    from .errors import DataError, DataWarning
    from .frames import FrameRecord, TrainFrameDataset
    from .hamlyn import HAMLYN_CROP_BOX, HAMLYN_DEPTH_CAP_MM, HamlynDepthEvalDataset
    from .options import SampleOptions
    from .samples import (
        SCARED_NORMALIZED_K,
        DepthEvalBatch,
        DepthEvalSample,
        PosePairBatch,
        PosePairSample,
        TrainBatch,
        TrainSample,
        as_normalized_K,
        collate_depth_eval,
        collate_pose_pairs,
        collate_train,
        intrinsics_pyramid,
    )
    from .scared import (
        SCARED_DEPTH_CAP_MM,
        ScaredDepthEvalDataset,
        ScaredPosePairDataset,
        SplitLine,
        read_camera_pose,
        read_split_file,
        relative_pose,
    )
    from .scared_ground_truth import export_gt_depths, export_gt_poses
    from .scared_raw import PrepareReport, prepare_scared
    from .synthetic import (
        SCENE_STYLES,
        SYNTHETIC_DOMAINS,
        GenerationReport,
        LightConfig,
        RenderedFrame,
        SurfaceConfig,
        SyntheticConfig,
        SyntheticScene,
        TextureConfig,
        TrajectoryConfig,
        default_synthetic_root,
        ensure_synthetic_dataset,
        generate_synthetic_dataset,
        synthetic_cache_root,
        synthetic_domain,
    )
    from .video import decode_video_frames

#: Where each public name lives. ``import endodac_recipe.data`` imports none of them (PEP 562): the
#: commands' ``--help`` and the data-set writers then run without torch.
_EXPORTS: dict[str, str] = {
    "AugmentConfig": "augment",
    "AugmentDraw": "augment",
    "ColorJitterDraw": "augment",
    "apply_color_jitter": "augment",
    "draw_augmentation": "augment",
    "DEPTH_EVAL_KINDS": "builders",
    "POSE_EVAL_KINDS": "builders",
    "TRAIN_KINDS": "builders",
    "build_depth_eval_dataset": "builders",
    "build_pose_eval_dataset": "builders",
    "build_train_dataset": "builders",
    "C3VD_CROP_BOX": "c3vd",
    "C3VD_DEPTH_CAP_MM": "c3vd",
    "C3VD_DEPTH_SCALE_MM": "c3vd",
    "C3VDDepthEvalDataset": "c3vd",
    "DataError": "errors",
    "DataWarning": "errors",
    "FrameRecord": "frames",
    "TrainFrameDataset": "frames",
    "HAMLYN_CROP_BOX": "hamlyn",
    "HAMLYN_DEPTH_CAP_MM": "hamlyn",
    "HamlynDepthEvalDataset": "hamlyn",
    "SampleOptions": "options",
    "SCARED_NORMALIZED_K": "samples",
    "DepthEvalBatch": "samples",
    "DepthEvalSample": "samples",
    "PosePairBatch": "samples",
    "PosePairSample": "samples",
    "TrainBatch": "samples",
    "TrainSample": "samples",
    "as_normalized_K": "samples",
    "collate_depth_eval": "samples",
    "collate_pose_pairs": "samples",
    "collate_train": "samples",
    "intrinsics_pyramid": "samples",
    "SCARED_DEPTH_CAP_MM": "scared",
    "ScaredDepthEvalDataset": "scared",
    "ScaredPosePairDataset": "scared",
    "SplitLine": "scared",
    "read_camera_pose": "scared",
    "read_split_file": "scared",
    "relative_pose": "scared",
    "export_gt_depths": "scared_ground_truth",
    "export_gt_poses": "scared_ground_truth",
    "PrepareReport": "scared_raw",
    "prepare_scared": "scared_raw",
    "SCENE_STYLES": "synthetic",
    "SYNTHETIC_DOMAINS": "synthetic",
    "GenerationReport": "synthetic",
    "LightConfig": "synthetic",
    "RenderedFrame": "synthetic",
    "SurfaceConfig": "synthetic",
    "SyntheticConfig": "synthetic",
    "SyntheticScene": "synthetic",
    "TextureConfig": "synthetic",
    "TrajectoryConfig": "synthetic",
    "default_synthetic_root": "synthetic",
    "ensure_synthetic_dataset": "synthetic",
    "generate_synthetic_dataset": "synthetic",
    "synthetic_cache_root": "synthetic",
    "synthetic_domain": "synthetic",
    "decode_video_frames": "video",
}

__all__ = [
    "C3VD_CROP_BOX",
    "C3VD_DEPTH_CAP_MM",
    "C3VD_DEPTH_SCALE_MM",
    "DEPTH_EVAL_KINDS",
    "SYNTHETIC_DOMAINS",
    "HAMLYN_CROP_BOX",
    "HAMLYN_DEPTH_CAP_MM",
    "POSE_EVAL_KINDS",
    "SCARED_DEPTH_CAP_MM",
    "SCARED_NORMALIZED_K",
    "SCENE_STYLES",
    "TRAIN_KINDS",
    "AugmentConfig",
    "AugmentDraw",
    "C3VDDepthEvalDataset",
    "ColorJitterDraw",
    "DataError",
    "DataWarning",
    "DepthEvalBatch",
    "DepthEvalSample",
    "FrameRecord",
    "GenerationReport",
    "HamlynDepthEvalDataset",
    "LightConfig",
    "PosePairBatch",
    "PosePairSample",
    "PrepareReport",
    "RenderedFrame",
    "ScaredDepthEvalDataset",
    "ScaredPosePairDataset",
    "SplitLine",
    "SurfaceConfig",
    "SyntheticConfig",
    "SyntheticScene",
    "TextureConfig",
    "TrainBatch",
    "SampleOptions",
    "TrainFrameDataset",
    "TrainSample",
    "TrajectoryConfig",
    "apply_color_jitter",
    "as_normalized_K",
    "build_depth_eval_dataset",
    "build_pose_eval_dataset",
    "build_train_dataset",
    "collate_depth_eval",
    "collate_pose_pairs",
    "collate_train",
    "decode_video_frames",
    "default_synthetic_root",
    "draw_augmentation",
    "ensure_synthetic_dataset",
    "export_gt_depths",
    "export_gt_poses",
    "generate_synthetic_dataset",
    "intrinsics_pyramid",
    "prepare_scared",
    "read_camera_pose",
    "read_split_file",
    "relative_pose",
    "synthetic_cache_root",
    "synthetic_domain",
]


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
