"""Tag fusion: AprilTag fixes into the particle filter (the paper's Algorithm 1, and beyond).

Per filter update (when the odometry gate opens), :class:`TagFusion`:

1. takes the image frames seen since the last update (then clears them), decodes and detects
   only the ones the update needs (``tag_frames``: the newest frame, every frame in the window,
   or every frame as it arrives: the slow path, kept to measure it);
2. estimates each tag's pose in the camera optical frame: IPPE gives two candidate solutions
   (the planar-target ambiguity); each is refined by least squares on the corner pixels plus a
   *level-base prior* (base_link's roll and pitch in the map are 0 ± ``tag_level_sigma_rad``:
   the robot drives on a floor). The mirror solution of a wall tag implies a base tilted by
   0.1-0.6 rad, so the prior tells the two apart where the pixels alone cannot (oblique tags at
   2-4 m); the costs of the two decide, and only a gap below ``tag_ambiguity_chi2`` leaves the
   tag ambiguous. An ambiguous tag takes the solution that agrees with the filter's estimate
   when exactly one does, and is dropped otherwise (``tag_skip_ambiguous``);
3. moves the tag pose into base_link through the log's TF and computes the robot's map pose by
   eq. 1, ξ_R = ξ_T ⊖ (^Rξ_C ⊕ ^Cξ_T) (:mod:`tagloc_cli.tags.fix`); all tags of a frame are
   fused (information-weighted); carries the fix from the image stamp to the scan stamp with
   the odometry increment between them;
4. applies it by ``tag_update``:

   - ``resample`` (the paper): a fraction ``tag_resample_fraction`` of the particles is drawn
     anew around the fix, with the covariance inflated by ``tag_single_inflation`` when the
     frame held one tag (the paper's contribution 2); w_slow / w_fast are reset after an
     injection (the paper's conclusion). Not gated, as in the paper. DEPARTURE, only with
     ``tag_single_inflation_adaptive`` (off by default): the injection's scale is estimated
     between 1 and ``tag_single_inflation`` from how well fixes of different tags agree
     (:meth:`.policy.UpdatePolicy.inject_scale`), instead of the fixed inflation; the paper uses
     the AprilTag covariance, and a fixed 4 is already tagloc's reading of its contribution 2.
   - ``weight``: the fix is a measurement: every particle's log-weight gains
     log N(fix; particle, Σ_fix) in the same update as the laser. Gated. When the filter is
     lost (below), it is re-initialised at the fix, as a new initial pose would.
   - ``hybrid``: weights as ``weight``; when the filter is lost, injects as ``resample``
     instead of re-initialising (the laser may still prefer the old particles).

Injected particles (resample, hybrid) are drawn from the fix fused with the filter's yaw:
DEPARTURE from the paper, which draws them from the fix alone. A tag fix's position error is
mostly the robot's azimuth around the tag, so position and yaw errors are strongly correlated,
and given a better yaw the position is better than its marginal. The filter's yaw (whole-set
circular variance) is a prior on the injected particles' yaw only when the fix's yaw agrees
with it (χ², 1 dof, 99.9 %); otherwise (kidnapped, global start) the fix alone. With nav2's
default motion noise the cloud's own yaw spread is about 0.2 rad, wider than a near tag's
0.03-0.06 rad, so on the sample logs this changes little.

Yaw in ``resample`` mode: once tags pin the position along the corridor, KLD sampling keeps far
fewer particles (about 700 instead of 1600 on corridor_low), and with a 0.2 rad cloud the yaw
of the cluster mean is then noisier than laser-only AMCL's; at a fixed particle count the
resample mode's yaw is better than AMCL's (``benchmarks/fusion_accuracy.py``, case 1b).
``weight`` / ``hybrid`` also use the fix's yaw as a measurement and beat AMCL either way.

Gating (``weight`` and ``hybrid``): a fix whose Mahalanobis distance to the estimate (the
heaviest cluster's mean and covariance, plus the fix's covariance) exceeds ``tag_gate_chi2``
times :meth:`TagFusion.gate_scale` is rejected, so a wrong id or a tag moved since the survey
cannot drag a converged filter away. The scale calibrates the predicted innovation covariance
on the innovations of the accepted fixes (``tag_gate_adaptive``): nav2's defaults predict them
tens of times too large, and an uncalibrated 99.9 % gate lets a 1 m survey error through.
After a global start (nothing accepted yet) there is no estimate to gate against: the first
fix relocalises the filter. The filter counts as *lost* when

- nav2's recovery ratio w_fast / w_slow falls below ``tag_lost_ratio`` (only with
  recovery_alpha_* set), or
- rejected fixes that agree with each other (carried to a common time by odometry) come for at
  least ``tag_lost_s`` and ``tag_lost_fixes`` frames, and either they come from at least two
  different tag ids (a single wrong tag cannot make two ids agree), or from one id while the
  filter had no accepted fix for ``tag_confirm_s`` and no rejected fix of another id since then
  contradicts them. One id alone cannot tell "this tag is wrong" from "the filter is wrong";
  the rule trusts a recently tag-confirmed estimate over one disagreeing tag, and a kidnapping
  is still recovered (after at most ``tag_confirm_s``, or at the second tag id). A given
  initial pose counts as a confirmation at the first update.

The package, in the order of the data flow:

- :mod:`.params`: :class:`FusionParams`, parsed and checked;
- :mod:`.source`: where a frame's tag sightings come from (:class:`~.source.DetectionSource`;
  today the images: decode, detect, IPPE pose);
- :mod:`tagloc_cli.tags.level`: the level-base refinement of the two IPPE solutions (step 2);
- :mod:`.fixes`: frames -> robot fixes at the scan's stamp (camera TF, eq. 1, odometry carry,
  floors; steps 1-3);
- :mod:`.policy`: resample / weight / hybrid, the gate, injection, re-initialisation (step 4),
  with :mod:`.lost` (the lost test) and :mod:`.gaussian` (the Gaussian pieces);
- :mod:`.fusion`: :class:`TagFusion`, the one object the replay loop drives, composing them.
"""

# The names below are imported on first use (PEP 562), so that importing one light module
# of the package (its parameters, for the CLI's options) does not import numpy and the rest.
from typing import TYPE_CHECKING

from tagloc_cli.lazy_exports import lazy_exports

if TYPE_CHECKING:
    from tagloc_cli.fusion.fusion import TagFusion
    from tagloc_cli.fusion.gaussian import (
        chi2_3_cdf,
        chi2_3_quantile,
        fix_log_likelihood,
        fuse_yaw_prior,
        mahalanobis2,
        sample_around,
    )
    from tagloc_cli.fusion.params import TAG_FRAMES, TAG_UPDATES, FusionParams
    from tagloc_cli.tags.level import LevelTagProblem, TagObservation, level_tag_fixes

_EXPORTS = {
    "TagFusion": "tagloc_cli.fusion.fusion",
    "chi2_3_cdf": "tagloc_cli.fusion.gaussian",
    "chi2_3_quantile": "tagloc_cli.fusion.gaussian",
    "fix_log_likelihood": "tagloc_cli.fusion.gaussian",
    "fuse_yaw_prior": "tagloc_cli.fusion.gaussian",
    "mahalanobis2": "tagloc_cli.fusion.gaussian",
    "sample_around": "tagloc_cli.fusion.gaussian",
    "TAG_FRAMES": "tagloc_cli.fusion.params",
    "TAG_UPDATES": "tagloc_cli.fusion.params",
    "FusionParams": "tagloc_cli.fusion.params",
    "LevelTagProblem": "tagloc_cli.tags.level",
    "TagObservation": "tagloc_cli.tags.level",
    "level_tag_fixes": "tagloc_cli.tags.level",
}


__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)


# the names importable from tagloc_cli.fusion before it became a package
__all__ = ["TAG_FRAMES", "TAG_UPDATES", "FusionParams", "LevelTagProblem", "TagFusion", "TagObservation",
           "chi2_3_cdf", "chi2_3_quantile", "fix_log_likelihood", "fuse_yaw_prior", "level_tag_fixes",
           "mahalanobis2", "sample_around"]
