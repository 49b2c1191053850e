"""Particle filter with nav2_amcl parity: parameters, motion and laser models, filter core.

Public API (see each module): :class:`AmclParams` / :func:`load_amcl_params`;
:class:`DifferentialMotionModel`, :class:`OmniMotionModel`; :class:`LaserObservation`,
:class:`LikelihoodFieldModel`, :class:`LikelihoodFieldProbModel`, :class:`BeamModel` (nav2's) and
:class:`LikelihoodFieldTemperedModel`, :class:`BeamTemperedModel` (tagloc's);
:class:`ParticleFilter`, :class:`Estimate`; :class:`UpdateGate`; :class:`Amcl`.
"""

# The names below are imported on first use (PEP 562), so that importing one light module
# of the package (its parameters, for the CLI's options) does not import numpy and the rest.
from typing import TYPE_CHECKING

from tagloc_cli.lazy_exports import lazy_exports

if TYPE_CHECKING:
    from tagloc_cli.mcl.amcl import Amcl, UpdateGate, UpdateInfo, make_free_space_sampler
    from tagloc_cli.mcl.cluster import cluster_labels
    from tagloc_cli.mcl.filter import Estimate, ParticleFilter
    from tagloc_cli.mcl.kld import bin_keys, kld_cut, kld_limit
    from tagloc_cli.mcl.laser import (
        LaserModel,
        LaserObservation,
        LikelihoodFieldModel,
        LikelihoodFieldProbModel,
        prepare_scan,
    )
    from tagloc_cli.mcl.laser_beam import BeamModel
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

_EXPORTS = {
    "Amcl": "tagloc_cli.mcl.amcl",
    "UpdateGate": "tagloc_cli.mcl.amcl",
    "UpdateInfo": "tagloc_cli.mcl.amcl",
    "make_free_space_sampler": "tagloc_cli.mcl.amcl",
    "cluster_labels": "tagloc_cli.mcl.cluster",
    "Estimate": "tagloc_cli.mcl.filter",
    "ParticleFilter": "tagloc_cli.mcl.filter",
    "bin_keys": "tagloc_cli.mcl.kld",
    "kld_cut": "tagloc_cli.mcl.kld",
    "kld_limit": "tagloc_cli.mcl.kld",
    "BeamModel": "tagloc_cli.mcl.laser_beam",
    "LaserModel": "tagloc_cli.mcl.laser",
    "LaserObservation": "tagloc_cli.mcl.laser",
    "LikelihoodFieldModel": "tagloc_cli.mcl.laser",
    "LikelihoodFieldProbModel": "tagloc_cli.mcl.laser",
    "prepare_scan": "tagloc_cli.mcl.laser",
    "make_laser_model": "tagloc_cli.mcl.laser_models",
    "BeamTemperedModel": "tagloc_cli.mcl.laser_tempered",
    "LikelihoodFieldTemperedModel": "tagloc_cli.mcl.laser_tempered",
    "DifferentialMotionModel": "tagloc_cli.mcl.motion",
    "MotionModel": "tagloc_cli.mcl.motion",
    "OmniMotionModel": "tagloc_cli.mcl.motion",
    "make_motion_model": "tagloc_cli.mcl.motion",
    "IGNORED_NAV2_KEYS": "tagloc_cli.mcl.params",
    "AmclParams": "tagloc_cli.mcl.params",
    "load_amcl_params": "tagloc_cli.mcl.params",
    "RangeCaster": "tagloc_cli.mcl.raycast",
    "systematic_counts": "tagloc_cli.mcl.resample",
    "systematic_resample": "tagloc_cli.mcl.resample",
}


__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)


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
