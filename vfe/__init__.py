"""VFE: variational feature encoding of 3D objects for probabilistic semantic SLAM.

The library layer of the project (it never imports gymnasium, stable_baselines3 or vfe_env).
"""

__version__ = "0.1.0"
