"""EndoDAC: self-supervised depth, ego-motion and intrinsics from monocular endoscopic video.

The reference downstream package of :mod:`dvlora`. It uses only the names that
``dvlora/__init__.py`` exports.
"""

__version__ = "0.1.0"
