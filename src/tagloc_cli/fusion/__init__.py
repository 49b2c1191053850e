"""Tag fusion: AprilTag fixes into the particle filter (the module doc of :mod:`.fusion`)."""

from tagloc_cli.fusion.fusion import (
    TAG_FRAMES,
    TAG_UPDATES,
    FusionParams,
    LevelTagProblem,
    TagFusion,
    TagObservation,
    chi2_3_cdf,
    chi2_3_quantile,
    fix_log_likelihood,
    fuse_yaw_prior,
    level_tag_fixes,
    mahalanobis2,
    sample_around,
)

__all__ = ["TAG_FRAMES", "TAG_UPDATES", "FusionParams", "LevelTagProblem", "TagFusion", "TagObservation",
           "chi2_3_cdf", "chi2_3_quantile", "fix_log_likelihood", "fuse_yaw_prior", "level_tag_fixes",
           "mahalanobis2", "sample_around"]
