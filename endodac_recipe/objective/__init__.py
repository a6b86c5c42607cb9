"""The training objective: camera geometry, the photometric and smoothness losses and their terms.

- :mod:`~endodac_recipe.objective.geometry`: back-projection, projection, pose composition and warping;
- :mod:`~endodac_recipe.objective.loss_terms`: SSIM, the edge-aware smoothness and the other per-pixel terms;
- :mod:`~endodac_recipe.objective.losses`: EndoDAC's loss (paper §2, eq. 4-6) over the multi-scale outputs;
- :mod:`~endodac_recipe.objective.relative_depth`: the affine-invariant loss the synthetic foundation is trained
  with, and scale-and-shift alignment.
"""
