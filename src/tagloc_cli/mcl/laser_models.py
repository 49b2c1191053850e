"""The laser model a filter uses: the one ``laser_model_type`` names (nav2's three in
:mod:`tagloc_cli.mcl.laser` and :mod:`tagloc_cli.mcl.laser_beam`, tagloc's tempered products in
:mod:`tagloc_cli.mcl.laser_tempered`)."""

from __future__ import annotations

from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.laser import LikelihoodFieldModel, LikelihoodFieldProbModel
from tagloc_cli.mcl.laser_beam import BeamModel
from tagloc_cli.mcl.laser_tempered import BeamTemperedModel, LikelihoodFieldTemperedModel
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.mcl.raycast import RangeCaster
from tagloc_cli.worker_cache import range_caster


def make_laser_model(params: AmclParams, occ_map: OccupancyMap,
                     caster: RangeCaster | None = None
                     ) -> LikelihoodFieldModel | LikelihoodFieldProbModel | BeamModel:
    """The model named by ``params.laser_model_type``. The beam models' ray caster depends on the
    map alone: built once per map object (a worker's cached map keeps it for the next case)."""
    if caster is None and params.laser_model_type in ("beam", "beam_tempered"):
        caster = range_caster(occ_map)
    if params.laser_model_type == "likelihood_field_tempered":
        return LikelihoodFieldTemperedModel(params, occ_map)
    if params.laser_model_type == "beam_tempered":
        return BeamTemperedModel(params, occ_map, caster)
    if params.laser_model_type == "beam":
        return BeamModel(params, occ_map, caster)
    if params.laser_model_type == "likelihood_field_prob":
        return LikelihoodFieldProbModel(params, occ_map)
    return LikelihoodFieldModel(params, occ_map)
