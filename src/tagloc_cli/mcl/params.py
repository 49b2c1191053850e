"""AMCL parameters with nav2_amcl's names and defaults, so a nav2 ``amcl`` YAML means the same here.

Every default below was checked against nav2_amcl's ``src/amcl_node.cpp`` (the ``add_parameter``
calls in ``AmclNode::AmclNode``) unless the comment names another file, except
``laser_model_type``: tagloc's default model is its own ``beam_tempered`` (nav2:
``likelihood_field``). Parameters nav2 does not have are marked ``extra``; each says where its value comes from.

:func:`AmclParams.from_mapping` accepts a plain mapping of these names; :func:`load_amcl_params`
reads a YAML file that is either that mapping or a nav2 parameters file
(``amcl: {ros__parameters: {...}}``) unchanged. nav2 keys that mean nothing offline (frames,
topics, TF broadcasting...) are accepted and ignored by the filter (:data:`IGNORED_NAV2_KEYS`;
replay reads the frames and the scan topic: :mod:`tagloc_cli.replay.frames`).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from tagloc_cli.errors import ParamError
from tagloc_cli.io_utils import check_input_file, read_yaml

MOTION_MODELS = {
    "nav2_amcl::DifferentialMotionModel": "differential",
    "nav2_amcl::OmniMotionModel": "omnidirectional",
    # nav2 Foxy/Galactic spelled them short; ROS 1 amcl says "diff" / "omni" (and "-corrected").
    "differential": "differential",
    "omnidirectional": "omnidirectional",
    "diff": "differential",
    "omni": "omnidirectional",
    "diff-corrected": "differential",
    "omni-corrected": "omnidirectional",
}
# nav2's three models (their formulas exactly), then tagloc's own (see mcl/laser.py). With nav2's
# three, scan_deskew "auto" is off, as nav2 has no de-skew.
NAV2_LASER_MODELS = ("likelihood_field", "beam", "likelihood_field_prob")
LASER_MODELS = (*NAV2_LASER_MODELS, "likelihood_field_tempered", "beam_tempered")
# What a scan's header stamp means for de-skew (the keys of mcl/deskew.py's stamp fractions).
SCAN_STAMPS = ("first_beam", "mid_sweep", "last_beam")
SCAN_DESKEW = ("auto", "true", "false")
#: The most particles tagloc accepts (max_particles): ten million, 5000x nav2's default 2000;
#: its poses and log-weights alone are 320 MB (4 float64 per particle).
MAX_PARTICLES_LIMIT = 10_000_000
#: The largest initial variance (m^2, rad^2) accepted: a 1000 km standard deviation. Beyond it the
#: particles' KLD bins overflow int64 (a variance of 1e300 ended in an OverflowError).
MAX_INITIAL_VAR = 1e12

# nav2 amcl keys that only matter to a live ROS node. Accepted (a nav2 file loads unchanged) and
# ignored by the filter. `initial_pose` / `set_initial_pose` are NOT here: they are parsed.
# base_frame_id / odom_frame_id / scan_topic are read by replay (replay/frames.py: the defaults of
# --base-frame / --odom-frame / --scan-topic), global_frame_id names the map frame.
IGNORED_NAV2_KEYS = frozenset({
    "base_frame_id", "global_frame_id", "odom_frame_id", "scan_topic", "map_topic",
    "tf_broadcast", "transform_tolerance", "always_reset_initial_pose", "first_map_only",
    "save_pose_rate", "use_sim_time", "bond_heartbeat_period", "bond_disable_heartbeat_timeout",
    "introspection_mode", "service_introspection_mode", "freespace_downsampling",
    "use_map_topic", "first_map_only_", "qos_overrides", "use_intra_process_comms",
    "laser_scan_topic", "map_frame_id",
})


#: The nav2 keys replay reads (above): a resolved parameter set keeps them when given (batch and
#: tune cases replay with them as replay --params does), though AmclParams has no field for them.
REPLAY_NAV2_KEYS = ("base_frame_id", "odom_frame_id", "scan_topic", "global_frame_id")


@dataclass
class AmclParams:
    """nav2_amcl's parameters (same names, same defaults) plus a few documented extras."""

    # --- motion model (amcl_node.cpp; meaning: motion_model/*_motion_model.cpp)
    alpha1: float = 0.2  # rotation noise from rotation
    alpha2: float = 0.2  # rotation noise from translation
    alpha3: float = 0.2  # translation noise from translation
    alpha4: float = 0.2  # translation noise from rotation
    alpha5: float = 0.2  # strafe noise from translation (omni only)
    robot_model_type: str = "nav2_amcl::DifferentialMotionModel"
    # --- laser model (amcl_node.cpp; meaning: sensors/laser/*.cpp)
    # DEPARTURE: tagloc's default is its own beam_tempered (the beam model's product of per-beam
    # likelihoods, tempered; laser_tempered.BeamTemperedModel), not nav2's likelihood_field: on four real
    # logs nav2's default was 1.2-1.6x worse than nav2's beam (see benchmarks/real_logs.py). A
    # parameters file that names laser_model_type gets exactly that model with nav2's formula.
    laser_model_type: str = "beam_tempered"
    z_hit: float = 0.5
    z_short: float = 0.05
    z_max: float = 0.05
    z_rand: float = 0.5
    sigma_hit: float = 0.2
    lambda_short: float = 0.1
    laser_likelihood_max_dist: float = 2.0
    max_beams: int = 60
    laser_min_range: float = -1.0  # <= 0: use the scan's range_min
    laser_max_range: float = 100.0  # <= 0: use the scan's range_max
    do_beamskip: bool = False
    beam_skip_distance: float = 0.5
    beam_skip_threshold: float = 0.3
    beam_skip_error_threshold: float = 0.9
    # --- particle filter (amcl_node.cpp; meaning: pf/pf.c)
    min_particles: int = 500
    max_particles: int = 2000
    pf_err: float = 0.05
    pf_z: float = 0.99  # used by pf.c as the normal quantile itself (nav2 passes it unchanged)
    recovery_alpha_slow: float = 0.0
    recovery_alpha_fast: float = 0.0
    resample_interval: int = 1
    update_min_d: float = 0.25
    update_min_a: float = 0.2
    # --- initial pose (amcl_node.cpp: set_initial_pose, initial_pose.{x,y,z,yaw})
    set_initial_pose: bool = False
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x, y, yaw (z is dropped)
    # --- extras (not nav2 parameters)
    # extra: KLD / cluster histogram bins; pf_kdtree.c hard-codes 0.5 m, 0.5 m, 10 degrees.
    kld_bin_xy_m: float = 0.5
    kld_bin_yaw_rad: float = math.radians(10.0)
    # extra: ROS 1 amcl's `selective_resampling` (nav2 has no such option): resample only when
    # n_eff < N / 2. False keeps nav2's behaviour.
    selective_resampling: bool = False
    # extra: pf.c's `dist_threshold`: the set is "converged" when every particle is within this
    # of the mean in x and in y; beam skipping (likelihood_field_prob) only runs when converged.
    converged_dist_m: float = 0.5
    # extra: initial covariance when no other is given; nav2's initOdometry uses 0.5 m, 0.5 m,
    # pi/12 rad standard deviations (ROS 1 amcl's initial_cov_xx/yy/aa have the same defaults).
    initial_cov_xx: float = 0.25
    initial_cov_yy: float = 0.25
    initial_cov_aa: float = (math.pi / 12.0) ** 2
    # extra: beam model only. Beams whose |measured - expected| is beyond this many sigma_hit get
    # a Gaussian term below exp(-32) ~ 1e-14, so the ray cast stops there (see laser_beam.BeamModel).
    beam_cutoff_sigmas: float = 8.0
    # extra: likelihood_field_tempered and beam_tempered only (laser_tempered.*TemperedModel). The product of
    # the used beams' likelihoods is raised to min(1, tempered_effective_beams / beams used): a
    # scan weighs as this many independent beams, however many it has. 5 was chosen on the
    # plateau 3-10 measured on the real logs intel, aces and jarvis (one seed each; 20 and 60, the
    # untempered product at nav2's max_beams, were worse on intel and aces): a fitted constant.
    tempered_effective_beams: float = 5.0
    # extra: the tempered models only. The exponent is lowered further until the update's
    # weights keep an effective sample size of at least this share of the particles (0: off).
    tempered_min_ess: float = 0.0
    # extra: scan de-skew (nav2 has none; mcl/deskew.py). A scan whose time_increment is not 0 is
    # measured beam by beam while the robot moves: each beam is moved into the base frame at the
    # scan's stamp with the odometry's motion to its own time. No effect when time_increment is 0;
    # "false" gives nav2's (and tagloc's earlier) treatment, one pose for the whole sweep. "auto"
    # (the default) de-skews with tagloc's own models and not with nav2's three: a parameters file
    # that names a nav2 model gets nav2's behaviour, de-skew included (on the jarvis logs nav2's
    # beam and likelihood field were 0.6-1.5 cm worse with it). true/false are accepted too.
    scan_deskew: str = "auto"
    # extra: what a scan's header stamp means for de-skew: "first_beam" (sensor_msgs/LaserScan's
    # convention: beam i at stamp + i * time_increment), "mid_sweep" (beam i at stamp + (i - (n-1)/2)
    # * time_increment) or "last_beam" (a driver stamping the sweep's end: stamp + (i - (n-1)) *
    # time_increment). The filter's pose stays stamped at the header stamp in every case.
    scan_stamp_at: str = "first_beam"

    # ------------------------------------------------------------------ derived

    @property
    def motion_model(self) -> str:
        """'differential' or 'omnidirectional'."""
        return MOTION_MODELS[self.robot_model_type]

    # ------------------------------------------------------------------ validation

    def validate(self) -> AmclParams:
        """Check ranges; raise :class:`ParamError` naming the parameter, value and expectation."""
        def need(ok: bool, name: str, expected: str) -> None:
            if not ok:
                raise ParamError(f"parameter {name!r} = {getattr(self, name)!r}; expected {expected}",
                                 param=name)

        for name in ("alpha1", "alpha2", "alpha3", "alpha4", "alpha5"):
            need(getattr(self, name) >= 0.0, name, "a number >= 0")
        need(self.robot_model_type in MOTION_MODELS, "robot_model_type",
             f"one of {sorted(MOTION_MODELS)}")
        need(self.laser_model_type in LASER_MODELS, "laser_model_type",
             f"one of {list(LASER_MODELS)}")
        for name in ("z_hit", "z_short", "z_max", "z_rand"):
            need(0.0 <= getattr(self, name) <= 1.0, name, "a number in [0, 1]")
        need(self.sigma_hit > 0.0, "sigma_hit", "a number > 0")
        need(self.lambda_short > 0.0, "lambda_short", "a number > 0")
        # nav2 resets a negative laser_likelihood_max_dist to 2.0 with a warning; we refuse it.
        need(self.laser_likelihood_max_dist > 0.0, "laser_likelihood_max_dist", "a number > 0")
        need(self.max_beams >= 2, "max_beams", "an integer >= 2 (nav2 skips the laser below 2)")
        need(self.beam_skip_distance >= 0.0, "beam_skip_distance", "a number >= 0")
        need(0.0 <= self.beam_skip_threshold <= 1.0, "beam_skip_threshold", "a number in [0, 1]")
        need(0.0 <= self.beam_skip_error_threshold <= 1.0, "beam_skip_error_threshold",
             "a number in [0, 1]")
        need(self.min_particles >= 1, "min_particles", "an integer >= 1")
        need(self.max_particles >= self.min_particles, "max_particles",
             f"an integer >= min_particles ({self.min_particles})")
        # DEPARTURE: nav2 has no upper bound; the filter starts with max_particles particles
        # (as nav2's pf_init does), so a slip of a few digits would end in a MemoryError.
        need(self.max_particles <= MAX_PARTICLES_LIMIT, "max_particles",
             f"an integer <= {MAX_PARTICLES_LIMIT} (the filter allocates max_particles "
             "particles at the start)")
        need(0.0 < self.pf_err < 1.0, "pf_err", "a number in (0, 1)")
        need(self.pf_z > 0.0, "pf_z", "a number > 0")
        need(0.0 <= self.recovery_alpha_slow <= 1.0, "recovery_alpha_slow", "a number in [0, 1]")
        need(0.0 <= self.recovery_alpha_fast <= 1.0, "recovery_alpha_fast", "a number in [0, 1]")
        need(self.resample_interval >= 1, "resample_interval", "an integer >= 1")
        need(self.update_min_d >= 0.0, "update_min_d", "a number >= 0")
        need(self.update_min_a >= 0.0, "update_min_a", "a number >= 0")
        need(self.kld_bin_xy_m > 0.0, "kld_bin_xy_m", "a number > 0")
        need(0.0 < self.kld_bin_yaw_rad <= 2.0 * math.pi, "kld_bin_yaw_rad", "a number in (0, 2 pi]")
        need(self.converged_dist_m > 0.0, "converged_dist_m", "a number > 0")
        for name in ("initial_cov_xx", "initial_cov_yy", "initial_cov_aa"):
            need(0.0 <= getattr(self, name) <= MAX_INITIAL_VAR, name,
                 f"a number in [0, {MAX_INITIAL_VAR:g}]")
        need(self.tempered_effective_beams > 0.0, "tempered_effective_beams", "a number > 0")
        need(0.0 <= self.tempered_min_ess < 1.0, "tempered_min_ess", "a number in [0, 1)")
        need(self.beam_cutoff_sigmas >= 3.0, "beam_cutoff_sigmas", "a number >= 3")
        need(self.scan_stamp_at in SCAN_STAMPS, "scan_stamp_at", f"one of {list(SCAN_STAMPS)}")
        need(str(self.scan_deskew).lower() in SCAN_DESKEW, "scan_deskew", "auto, true or false")
        return self

    @property
    def deskew_enabled(self) -> bool:
        """Whether scans with a time_increment are de-skewed (``scan_deskew`` resolved)."""
        value = str(self.scan_deskew).lower()
        if value == "auto":
            return self.laser_model_type not in NAV2_LASER_MODELS
        return value == "true"

    # ------------------------------------------------------------------ mapping I/O

    @classmethod
    def from_mapping(cls, mapping: dict[str, Any], *, source: str = "parameters",
                     sources: dict[str, str] | None = None) -> AmclParams:
        """Build from a mapping of nav2 names; unknown names and bad values raise ParamError.

        ``sources``: where each name's value came from (a file, an option), named in the error
        instead of ``source`` when that value is the one to blame."""
        where = sources or {}
        if not isinstance(mapping, dict):
            raise ParamError(f"{source}: expected a mapping of AMCL parameters, got "
                             f"{type(mapping).__name__}")
        valid = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in mapping.items():
            name = str(key)
            if name in IGNORED_NAV2_KEYS:
                continue
            if name.startswith("initial_pose.") and name[len("initial_pose."):] in (
                    "x", "y", "z", "yaw"):
                # a flattened nav2 key ("initial_pose.x: 1.0"), as `ros2 param dump` may write
                pose = kwargs.setdefault("_initial_pose_parts", {})
                pose[name[len("initial_pose."):]] = value
                continue
            if name not in valid:
                close = difflib.get_close_matches(name, list(valid) + sorted(IGNORED_NAV2_KEYS), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ParamError(f"{source}: unknown AMCL parameter {name!r}{hint}")
            kwargs[name] = _coerce(name, value, valid[name].type, where.get(name, source))
        parts = kwargs.pop("_initial_pose_parts", None)
        if parts is not None and "initial_pose" not in kwargs:
            kwargs["initial_pose"] = _coerce("initial_pose", parts, "tuple", source)
        try:
            params = cls(**kwargs)
        except TypeError as exc:  # pragma: no cover - guarded by the name check above
            raise ParamError(f"{source}: {exc}") from None
        try:
            return params.validate()
        except ParamError as exc:
            blamed = where.get(exc.param, source) if exc.param is not None else source
            raise ParamError(f"{blamed}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping (YAML/JSON friendly) that :meth:`from_mapping` reads back."""
        d = asdict(self)
        d["initial_pose"] = [float(v) for v in self.initial_pose]
        return d


def _coerce(name: str, value: Any, annotation: Any, source: str) -> Any:
    """Convert one YAML value to the field's type, with a one-line error naming the field."""
    kind = str(annotation)
    if "tuple" in kind:
        # initial_pose: nav2 writes {x, y, z, yaw}; also accept [x, y, yaw]
        try:
            if isinstance(value, dict):
                unknown = set(value) - {"x", "y", "z", "yaw"}
                if unknown:
                    raise ValueError
                return (float(value.get("x", 0.0)), float(value.get("y", 0.0)),
                        float(value.get("yaw", 0.0)))
            seq = [float(v) for v in value]
            if len(seq) != 3:
                raise ValueError
            return (seq[0], seq[1], seq[2])
        except (TypeError, ValueError):
            raise ParamError(f"{source}: parameter {name!r} = {value!r}; expected "
                             "{x, y, z, yaw} or [x, y, yaw]") from None
    if "bool" in kind:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ParamError(f"{source}: parameter {name!r} = {value!r}; expected true or false")
    if "int" in kind:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) != int(value):
            raise ParamError(f"{source}: parameter {name!r} = {value!r}; expected an integer")
        return int(value)
    if "float" in kind:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"{source}: parameter {name!r} = {value!r}; expected a number")
        v = float(value)
        if not math.isfinite(v):
            raise ParamError(f"{source}: parameter {name!r} = {value!r}; expected a finite number")
        return v
    if name == "scan_deskew" and isinstance(value, bool):  # a tri-state: auto | true | false
        return "true" if value else "false"
    if not isinstance(value, str):
        raise ParamError(f"{source}: parameter {name!r} = {value!r}; expected a string")
    return value


def extract_amcl_mapping(doc: Any, *, source: str = "parameters") -> dict[str, Any]:
    """The AMCL mapping inside a loaded YAML document.

    Accepts a plain mapping, ``{ros__parameters: {...}}``, or a nav2 parameters file with an
    ``amcl`` node (``amcl: {ros__parameters: {...}}``, possibly under a namespace ``/**`` key or
    among other nodes' sections).
    """
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ParamError(f"{source}: expected a mapping of AMCL parameters, got "
                         f"{type(doc).__name__}")
    if "ros__parameters" in doc:
        inner = doc["ros__parameters"]
        return extract_amcl_mapping(inner, source=source) if inner is not None else {}
    if "amcl" in doc and isinstance(doc["amcl"], dict):
        return extract_amcl_mapping(doc["amcl"], source=source)
    # a namespace wrapper: {"/**": {"amcl": ...}} or {"my_ns": {"amcl": ...}}
    nested = [v for v in doc.values() if isinstance(v, dict) and ("amcl" in v or "ros__parameters" in v)]
    known = {f.name for f in fields(AmclParams)} | IGNORED_NAV2_KEYS
    if nested and not any(str(k) in known for k in doc):
        return extract_amcl_mapping(nested[0], source=source)
    return doc


def load_amcl_params(path: Path | str, overrides: dict[str, Any] | None = None) -> AmclParams:
    """Read AMCL parameters from a YAML file (plain mapping or nav2 file), then apply overrides."""
    path = Path(path)
    check_input_file(path, "parameter file", ParamError)
    doc = read_yaml(path, "parameter file", ParamError)
    mapping = dict(extract_amcl_mapping(doc, source=f"parameter file {str(path)!r}"))
    if overrides:
        mapping.update(overrides)
    return AmclParams.from_mapping(mapping, source=f"parameter file {str(path)!r}")
