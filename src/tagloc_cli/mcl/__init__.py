"""Particle filter with nav2_amcl parity: parameters, motion and laser models, filter core.

Public API (see each module): :class:`AmclParams` / :func:`load_amcl_params`;
:class:`DifferentialMotionModel`, :class:`OmniMotionModel`; :class:`LaserObservation`,
:class:`LikelihoodFieldModel`, :class:`LikelihoodFieldProbModel`, :class:`BeamModel` (nav2's) and
:class:`LikelihoodFieldTemperedModel`, :class:`BeamTemperedModel` (tagloc's);
:class:`ParticleFilter`, :class:`Estimate`; :class:`UpdateGate`; :class:`Amcl`.
"""

from tagloc_cli.mcl.amcl import Amcl, UpdateGate, UpdateInfo, make_free_space_sampler
from tagloc_cli.mcl.cluster import cluster_labels
from tagloc_cli.mcl.filter import Estimate, ParticleFilter
from tagloc_cli.mcl.kld import bin_keys, kld_cut, kld_limit
from tagloc_cli.mcl.laser import (
    BeamModel,
    LaserModel,
    LaserObservation,
    LikelihoodFieldModel,
    LikelihoodFieldProbModel,
    prepare_scan,
)
from tagloc_cli.mcl.laser_models import make_laser_model
from tagloc_cli.mcl.laser_tempered import BeamTemperedModel, LikelihoodFieldTemperedModel
from tagloc_cli.mcl.motion import (
    DifferentialMotionModel,
    MotionModel,
    OmniMotionModel,
    make_motion_model,
)
from tagloc_cli.mcl.params import IGNORED_NAV2_KEYS, AmclParams, load_amcl_params
from tagloc_cli.mcl.raycast import RangeCaster
from tagloc_cli.mcl.resample import systematic_counts, systematic_resample

__all__ = [
    "IGNORED_NAV2_KEYS",
    "Amcl",
    "AmclParams",
    "BeamModel",
    "BeamTemperedModel",
    "DifferentialMotionModel",
    "Estimate",
    "LaserModel",
    "LaserObservation",
    "LikelihoodFieldModel",
    "LikelihoodFieldProbModel",
    "LikelihoodFieldTemperedModel",
    "MotionModel",
    "OmniMotionModel",
    "ParticleFilter",
    "RangeCaster",
    "UpdateGate",
    "UpdateInfo",
    "bin_keys",
    "cluster_labels",
    "kld_cut",
    "kld_limit",
    "load_amcl_params",
    "make_free_space_sampler",
    "make_laser_model",
    "make_motion_model",
    "prepare_scan",
    "systematic_counts",
    "systematic_resample",
]
