"""VFE: variational feature encoding of 3D objects for probabilistic semantic SLAM.

The library layer of the project: it never imports gymnasium, stable_baselines3, vfe_env or agents,
and its import graph has no circle (``tests/test_structure.py`` checks both).
``vfe.load_encoder()`` is the entry point of the encoder API (:mod:`vfe.api`).
"""

__version__ = "0.1.0"
__all__ = ["load_encoder", "__version__"]


def __getattr__(name):  # lazy, so `import vfe` does not import torch
    if name == "load_encoder":
        from vfe.api import load_encoder

        return load_encoder
    raise AttributeError(f"module 'vfe' has no attribute {name!r}")
