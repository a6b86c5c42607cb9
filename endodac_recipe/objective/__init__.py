"""The training objective: camera geometry, the photometric and smoothness losses and their terms.

- :mod:`~endodac_recipe.objective.geometry`: back-projection, projection, pose composition and warping;
- :mod:`~endodac_recipe.objective.loss_terms`: SSIM, the edge-aware smoothness and the other per-pixel terms;
- :mod:`~endodac_recipe.objective.losses`: EndoDAC's loss (paper §2, eq. 4-6) over the multi-scale outputs;
- :mod:`~endodac_recipe.objective.relative_depth`: the affine-invariant loss the synthetic foundation is trained
  with, and scale-and-shift alignment;
- :mod:`~endodac_recipe.objective.observability`: how much a frame pair says about depth and focal length;
- :mod:`~endodac_recipe.objective.verdict`: how well a video determines the focal lengths a run learned.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from endodac_recipe.front_doors import front_door

#: The names other packages use, by the module that holds them.
_MODULES: dict[str, tuple[str, ...]] = {
    "geometry": (
        "backproject",
        "check_shape",
        "disp_to_depth",
        "flow_warp",
        "full_precision",
        "image_pyramid",
        "intrinsics_matrix",
        "invert_intrinsics",
        "occlusion_mask_from_flow",
        "project",
        "transformation_from_parameters",
        "translation_matrix",
        "warp_image",
    ),
    "verdict": (
        "MIN_MOTION_SIGNAL",
        "MIN_ROTATION_DEG_PER_PAIR",
        "SIGNAL_THRESHOLD",
        "VERDICT_SCALES",
        "IntrinsicsVerdict",
        "intrinsics_verdict",
        "verdict_from_landscape",
    ),
    "loss_terms": ("LightingTerms", "LossWeights", "MainLossBreakdown", "PositionLossBreakdown", "ReprojectionTerms"),
    "losses": (
        "AppearanceFlowLoss",
        "MultiscaleLoss",
        "Reprojection",
        "edge_aware_smoothness",
        "main_loss",
        "main_loss_without_lighting",
        "normalise_disparity",
        "photometric_error",
        "position_loss",
        "ssim_loss",
    ),
    "relative_depth": ("affine_invariant_loss", "align_disparity_to_depth", "depth_to_disparity", "normalise_affine"),
}
if TYPE_CHECKING:  # type checkers and the API pages read the modules themselves
    from .geometry import *  # noqa: F403
    from .loss_terms import *  # noqa: F403
    from .losses import *  # noqa: F403
    from .relative_depth import *  # noqa: F403
    from .verdict import *  # noqa: F403

__getattr__, __dir__, __all__ = front_door(__name__, _MODULES, globals())
