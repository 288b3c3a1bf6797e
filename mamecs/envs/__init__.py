"""The exploration environment: geometry, coverage raster, simulation core and adapters."""

from mamecs.envs.config import ExplorationConfig
from mamecs.envs.coverage import CoverageRaster
from mamecs.envs.exploration import ExplorationEnv
from mamecs.envs.geometry import (
    lens_area,
    repeated_coverage_reward,
    union_area,
    union_area_simpson,
)
from mamecs.envs.kdtree import KDTree2D
from mamecs.envs.pettingzoo import ExplorationParallelEnv

__all__ = [
    "CoverageRaster",
    "ExplorationConfig",
    "ExplorationEnv",
    "ExplorationParallelEnv",
    "KDTree2D",
    "lens_area",
    "repeated_coverage_reward",
    "union_area",
    "union_area_simpson",
]
