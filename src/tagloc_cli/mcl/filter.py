"""The particle filter core (nav2's pf.c behaviour): it knows nothing about robots, maps or logs.

State: ``poses (N, 3)`` and normalized ``log_weights (N,)`` (logsumexp == 0). Stochastic steps use
the one ``numpy.random.Generator`` given at construction, so a seed reproduces a run bit for bit.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.errors import ParamError
from tagloc_cli.geometry import wrap_angle
from tagloc_cli.mcl.cluster import cluster_labels
from tagloc_cli.mcl.kld import bin_columns, kld_keep
from tagloc_cli.mcl.laser import set_converged
from tagloc_cli.mcl.motion import MotionModel
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.mcl.resample import systematic_resample

F64 = NDArray[np.float64]
FreeSpaceSampler = Callable[[int, np.random.Generator], F64]


@dataclass
class Estimate:
    """What nav2 publishes on ``amcl_pose``, plus filter diagnostics.

    ``pose``: weighted mean of the heaviest cluster (circular mean for yaw), as nav2.
    ``cov``: the covariance nav2 publishes: of the *whole* set (amcl_node.cpp publishAmclPose:
    "Report the overall filter covariance, rather than the covariance for the highest-weight
    cluster"): x/y block from weighted moments, yaw variance ``-2 ln R`` (R the mean resultant
    length), cross terms 0 as nav2. ``cluster_cov``: the same for the heaviest cluster alone.
    """

    pose: F64
    cov: F64
    cluster_cov: F64
    cluster_weight: float
    n_particles: int
    n_eff: float
    n_clusters: int


def _log_normalize(log_w: F64, in_place: bool = False) -> tuple[F64, float]:
    """``log_w - logsumexp(log_w)`` and the logsumexp; ``in_place``: ``log_w`` is the caller's
    fresh array and becomes the result (the same bits, one temporary less; ufunc reductions)."""
    m = float(np.maximum.reduce(log_w))
    if not math.isfinite(m):
        return log_w, m
    t = np.subtract(log_w, m)
    total = m + math.log(float(np.add.reduce(np.exp(t, out=t))))
    if in_place:
        log_w -= total
        return log_w, total
    return log_w - total, total


def _moments(xycs: F64, w: F64, wn: F64 | float | None = None) -> tuple[F64, F64]:
    """Weighted mean (circular yaw) and nav2-style covariance for weights ``w`` (any scale);
    ``xycs (4, N)``: the rows x, y, cos yaw, sin yaw (made C-contiguous first: an F-ordered
    block's rows would not sum pairwise).

    PERF: weighted sums are numpy's pairwise sums of products, not BLAS dot products: from
    ~10^4 elements OpenBLAS runs a dot product on its thread pool, and with the cores shared
    one waits for a thread that is not scheduled (24 ms wall for a 10^5 dot instead of 0.1 ms);
    the pairwise sum is as accurate and the same on any core count. The rows are reduced
    together (``sum(axis=1)`` of a C-contiguous block sums each row pairwise, as a 1-D sum: the
    same bits in 10 numpy calls instead of 20). ``wn``: ``w / w.sum()`` when the caller has it
    (one float for uniform weights: every share is the same quotient, broadcast to the same bits).
    """
    xycs = np.ascontiguousarray(xycs)
    if wn is None:
        wn = w / float(w.sum())
    prod = np.multiply(xycs, wn)
    mx, my, c, s = prod.sum(axis=1).tolist()
    d = xycs[:2] - np.array([[mx], [my]])  # dx, dy
    wdx = np.multiply(wn, d[0])
    sq = prod[:3]
    np.multiply(wdx, d, out=sq[:2])  # wdx dx, wdx dy
    np.multiply(wn, d[1], out=wdx)
    np.multiply(wdx, d[1], out=sq[2])  # (wn dy) dy
    cxx, cxy, cyy = sq.sum(axis=1).tolist()
    cov = np.zeros((3, 3))
    cov[0, 0] = cxx
    cov[0, 1] = cov[1, 0] = cxy
    cov[1, 1] = cyy
    r = math.hypot(c, s)
    # pf.c: -2 log(R) "correct formula for circular statistics". DEPARTURE: pf.c forgets to
    # normalize a cluster's sums by the cluster weight first; we normalize (exact for the set).
    cov[2, 2] = -2.0 * math.log(r) if r > 0.0 else math.inf
    return np.array([mx, my, math.atan2(s, c)]), cov


@functools.lru_cache(maxsize=16)
def _uniform_sums(value: float, n: int) -> tuple[float, float]:
    """Of n weights equal to ``value`` (uniform weights, as after every resampling): their sum
    added in order from 0 (``cumsum(w)[-1]``, as bincount's one bin adds them) and their one
    share ``value / w.sum()`` (``w / w.sum()`` is n copies of it: the pairwise sum, then one
    division per element), the same bits as from the array itself. PERF: cached per (value, n),
    ~15 us of sequential and elementwise passes an estimate at 2 000 particles (the 16 latest:
    a KLD run's counts vary)."""
    w = np.full(n, value)
    return float(w.cumsum()[-1]), value / float(w.sum())


@functools.lru_cache(maxsize=16)
def _uniform_n_eff(log_weight: float, n: int) -> float:
    """``1 / sum(exp(2 lw))`` of n log-weights equal to ``log_weight``: every term is
    ``exp(2 lw[0])`` (the same bits as the elementwise exp, tested), summed as np.sum sums
    the array. PERF: cached per (value, n), ~6 us an estimate at 2 000 particles."""
    return float(1.0 / np.full(n, float(np.exp(np.array([2.0 * log_weight]))[0])).sum())


class ParticleFilter:
    """KLD-adaptive MCL particle set with nav2's recovery (w_slow / w_fast) logic."""

    def __init__(self, params: AmclParams, rng: np.random.Generator,
                 free_space_sampler: FreeSpaceSampler | None = None) -> None:
        self.params = params
        self.rng = rng
        self.free_space_sampler = free_space_sampler
        self.poses: F64 = np.zeros((0, 3))
        self.log_weights: F64 = np.zeros(0)
        # nav2 keeps w_slow / w_fast; 0 means "not set yet". We keep their logs (-inf = unset)
        # because a likelihood_field_prob average can underflow a double.
        self.log_w_slow = -math.inf
        self.log_w_fast = -math.inf
        self._converged = False
        self._converged_of: tuple[F64, float] | None = None  # set: not tested yet (converged)
        self.last_w_diff = 0.0
        self.last_n_random = 0
        # exp(log_weights) and n_eff of the current log_weights object (log_weights is always
        # replaced, never changed in place): resample and estimate each needed both
        self._w_cache: tuple[F64, F64] | None = None
        self._n_eff_cache: tuple[F64, float] | None = None
        self._uniform: tuple[F64, F64] | None = None  # the last uniform (log_weights, weights)
        self._est_buf = np.empty((4, 0))  # estimate's (x, y, cos, sin) rows, reused
        # PERF: the poses array whose yaw column is known to be wrap_angle's output. wrap_angle
        # is idempotent on its outputs (the same bits: tested), so such yaws are not wrapped
        # again (resampling and the cluster bins each re-wrapped the motion model's yaws)
        self._wrapped: F64 | None = None
        # the KLD bin columns of the poses array they were computed for, reused by the
        # clustering of the estimate (the same bins: the same yaws, see _wrapped)
        self._bins: tuple[F64, tuple[NDArray[np.int64], ...]] | None = None
        # cos and sin of the yaws of one poses array: (poses, (2, M) block, index or None); with
        # an index, the poses' rows are the block's columns taken at it (resampled particles)
        self._trig: tuple[F64, F64, NDArray[np.int64] | None] | None = None

    # ------------------------------------------------------------------ state

    @property
    def converged(self) -> bool:
        """pf.c's flag: every particle within converged_dist_m of the mean in x and y at the last
        resampling (False after an initialisation). PERF: tested when first read (the poses are
        read-only: the same answer): only beam skipping reads it (~15 us an update less)."""
        if self._converged_of is not None:
            self._converged = set_converged(*self._converged_of)
            self._converged_of = None
        return self._converged

    @converged.setter
    def converged(self, value: bool) -> None:
        self._converged = bool(value)
        self._converged_of = None

    _uniform_lw = property(lambda self: self._uniform and self._uniform[0])  # _set_uniform's or None

    @property
    def n(self) -> int:
        return int(self.poses.shape[0])

    @property
    def weights(self) -> F64:
        return self._weights().copy()

    def _weights(self) -> F64:
        """exp(log_weights), computed once per log_weights array; callers must not modify it."""
        lw = self.log_weights
        c = self._w_cache
        if c is None or c[0] is not lw:
            c = self._w_cache = (lw, np.exp(lw))
        return c[1]

    @property
    def n_eff(self) -> float:
        if self.n == 0:
            return 0.0
        lw = self.log_weights
        c = self._n_eff_cache
        if c is None or c[0] is not lw:
            if lw is self._uniform_lw:
                n_eff = _uniform_n_eff(float(lw[0]), lw.size)
            else:
                n_eff = float(1.0 / np.sum(np.exp(2.0 * lw)))
            c = self._n_eff_cache = (lw, n_eff)
        return c[1]

    def cos_sin(self) -> F64:
        """``(2, N)``: cos and sin of the particles' yaws; callers must not modify it.

        PERF: computed once per poses array and carried through resampling (a resampled
        particle's yaw is its parent's, bit for bit, so its cos and sin are the parent's: one
        gather instead of two trigonometric passes, ~10 ns per element each): the likelihood
        field's end points and the estimate's circular mean read the same block.
        """
        t = self._trig
        if t is None or t[0] is not self.poses:
            yaw = self.poses[:, 2]
            cs = np.empty((2, yaw.shape[0]))
            np.cos(yaw, out=cs[0])
            np.sin(yaw, out=cs[1])
            t = self._trig = (self.poses, cs, None)
        elif t[2] is not None:
            t = self._trig = (self.poses, t[1].take(t[2], axis=1), None)
        return t[1]

    def set_particles(self, poses: ArrayLike, log_weights: ArrayLike | None = None) -> None:
        self._own_particles(np.array(poses, dtype=np.float64).reshape(-1, 3), log_weights)

    def _own_particles(self, p: F64, log_weights: ArrayLike | None = None,
                       yaw_wrapped: bool = False) -> None:
        """:meth:`set_particles` for a fresh C-contiguous ``(N, 3)`` array it may keep and
        change (no copy); ``yaw_wrapped``: ``p[:, 2]`` is already wrap_angle's output."""
        if not yaw_wrapped:
            p[:, 2] = wrap_angle(p[:, 2])
        p.setflags(write=False)  # replaced, never changed in place: the caches key on it
        self.poses = self._wrapped = p
        if log_weights is None:
            self._set_uniform(p.shape[0])
        else:
            lw = np.asarray(log_weights, dtype=np.float64).reshape(-1)
            if lw.size != p.shape[0]:
                raise ValueError(f"{lw.size} log-weights for {p.shape[0]} particles")
            self.log_weights, _ = _log_normalize(lw.copy())

    def _set_uniform(self, n: int) -> None:
        """log_weights = n copies of -log n. PERF: the last count's (log_weights, weights) pair,
        read-only, shared: two np.full less, and n_eff's and estimate's fast paths (tested)."""
        u = self._uniform
        if u is None or u[0].shape[0] != n:
            lw = np.full(n, -math.log(max(n, 1)))
            # exp of a constant array is exp of its value everywhere (same bits, tested)
            u = self._uniform = (lw, np.full(n, float(np.exp(lw[:1])[0]) if n else 0.0))
            lw.flags.writeable = u[1].flags.writeable = False
        self.log_weights = u[0]
        self._w_cache = u

    # ------------------------------------------------------------------ initialisation

    def init_gaussian(self, mean: ArrayLike, cov: ArrayLike) -> None:
        """max_particles poses from N(mean, cov) (pf_init), equal weights, recovery reset."""
        mu = np.asarray(mean, dtype=np.float64).reshape(3)
        c = np.asarray(cov, dtype=np.float64).reshape(3, 3)
        c = 0.5 * (c + c.T)
        evals, evecs = np.linalg.eigh(c)
        if np.any(evals < -1e-12 * max(1.0, float(np.abs(evals).max()))):
            raise ParamError(f"initial covariance {c.tolist()} is not positive semi-definite")
        z = self.rng.standard_normal((self.params.max_particles, 3))
        self.set_particles(mu + (z * np.sqrt(np.clip(evals, 0.0, None))) @ evecs.T)
        self.reset_recovery()
        self.converged = False

    def init_uniform(self) -> None:
        """max_particles poses uniform over free space (pf_init_model with the map sampler)."""
        if self.free_space_sampler is None:
            raise ParamError("global initialisation needs a free-space sampler (a map with free cells)")
        self.set_particles(self.free_space_sampler(self.params.max_particles, self.rng))
        self.reset_recovery()
        self.converged = False

    # ------------------------------------------------------------------ filter steps

    def predict(self, motion_model: MotionModel, odom_prev: ArrayLike, odom_now: ArrayLike) -> None:
        self.poses = motion_model.sample(self.poses, odom_prev, odom_now, self.rng)
        self.poses.setflags(write=False)
        if getattr(motion_model, "wraps_yaw", False):  # its yaws are wrap_angle's output
            self._wrapped = self.poses

    def update(self, log_likelihoods: ArrayLike) -> bool:
        """Multiply the weights by the likelihoods (add in log space) and normalize.

        Updates w_slow / w_fast from the average *non-normalized* weight, as pf_update_sensor:
        ``w_avg = sum(w_i * p_i) / N`` with the previous weights normalized; in logs
        ``log w_avg = logsumexp(log_w + log_p) - log N``. Returns False (weights reset to uniform,
        averages untouched, as nav2 does for a zero total) when no particle has a finite
        likelihood.
        """
        ll = np.asarray(log_likelihoods, dtype=np.float64).reshape(-1)
        if ll.size != self.n:
            raise ValueError(f"{ll.size} log-likelihoods for {self.n} particles")
        new, log_total = _log_normalize(self.log_weights + ll, in_place=True)
        if not math.isfinite(log_total):
            self._set_uniform(self.n)
            return False
        self.log_weights = new
        log_w_avg = log_total - math.log(self.n)
        p = self.params
        self.log_w_slow = self._running(self.log_w_slow, log_w_avg, p.recovery_alpha_slow)
        self.log_w_fast = self._running(self.log_w_fast, log_w_avg, p.recovery_alpha_fast)
        return True

    @staticmethod
    def _running(log_w: float, log_avg: float, alpha: float) -> float:
        # nav2: w = w_avg if w == 0 else w + alpha (w_avg - w) == (1 - alpha) w + alpha w_avg
        if log_w == -math.inf:
            return log_avg
        # np.logaddexp of the two terms is what np.logaddexp.reduce of their list computed
        # (a reduce of one term is the term), without building an array
        if alpha <= 0.0:
            return math.log1p(-alpha) + log_w
        if alpha >= 1.0:
            return math.log(alpha) + log_avg
        return float(np.logaddexp(math.log1p(-alpha) + log_w, math.log(alpha) + log_avg))

    @property
    def w_ratio(self) -> float:
        """w_fast / w_slow; NaN while the averages are unset (before the first update, after an
        injection: both are set and reset together)."""
        if self.log_w_slow == -math.inf:
            return math.nan
        return math.exp(self.log_w_fast - self.log_w_slow)

    @property
    def w_diff(self) -> float:
        """Probability that a resampled particle is a random one: max(0, 1 - w_fast / w_slow)."""
        ratio = self.w_ratio
        if math.isnan(ratio):
            return 0.0  # nav2 divides 0 by 0 here: NaN, which never injects
        return max(0.0, 1.0 - ratio)

    def reset_recovery(self) -> None:
        """w_slow = w_fast = 0 (the tag fusion calls this after injecting poses)."""
        self.log_w_slow = -math.inf
        self.log_w_fast = -math.inf

    def resample(self, force: bool = False) -> bool:
        """KLD-adaptive systematic resampling with random free-space recovery particles.

        DEPARTURE from pf_update_resample (same distribution, O(N) instead of O(N^2)): we draw
        max_particles candidates at once by systematic resampling, shuffle them (a prefix of a
        shuffled systematic sample is an unbiased sample of any length), replace each by a
        free-space pose with probability w_diff, then keep the prefix nav2's one-by-one loop would
        keep (``kld_cut``, as ``kld_keep``). Returns False when skipped by selective resampling (n_eff > N / 2).
        """
        p = self.params
        if self.n == 0:
            return False
        if p.selective_resampling and not force and self.n_eff > 0.5 * self.n:
            return False
        m = p.max_particles
        idx = systematic_resample(self._weights(), m, self.rng)
        # take(axis=0): the rows poses[i] copies, 7x faster than fancy indexing at 10^5
        wrapped = self._wrapped is self.poses
        trig = self._trig if self._trig is not None and self._trig[0] is self.poses else None
        # in place: idx.take(rng.permutation(m)) with the same draws and swaps (tested)
        self.rng.shuffle(idx)
        cand = self.poses.take(idx, axis=0)
        w_diff = self.w_diff
        self.last_w_diff = w_diff
        self.last_n_random = 0
        if w_diff > 0.0 and self.free_space_sampler is not None:
            rand = self.rng.random(m) < w_diff
            n_rand = int(np.count_nonzero(rand))
            if n_rand:
                cand[rand] = self.free_space_sampler(n_rand, self.rng)
                wrapped = False  # the sampler's yaws are not wrap_angle's
                trig = None
            self.last_n_random = n_rand
        if w_diff > 0.0:
            # nav2: "Reset averages, to avoid spiraling off into complete randomness."
            self.reset_recovery()
        if p.min_particles >= p.max_particles:
            # a fixed count: no bins to count (kld_cut would keep all)
            self._own_particles(cand, yaw_wrapped=wrapped)
            n_keep = m
        else:
            # the yaw set_particles stores is the one the KLD bins read: wrapped once for both
            if not wrapped:
                cand[:, 2] = wrap_angle(cand[:, 2])
            n_keep, cols = self._kld_cut(cand)
            self._own_particles(cand[:n_keep], yaw_wrapped=True)
            self._bins = (self.poses, tuple(c[:n_keep] for c in cols))
        if trig is not None and wrapped:  # the kept yaws are the parents' bits
            at = idx[:n_keep] if trig[2] is None else trig[2].take(idx[:n_keep])
            self._trig = (self.poses, trig[1], at)
        self._converged_of = (self.poses, p.converged_dist_m)  # tested when read (converged)
        return True

    def _kld_cut(self, cand: F64) -> tuple[int, tuple[NDArray[np.int64], ...]]:
        """How many of the candidates (in draw order) nav2's loop keeps (``kld_keep``), and the
        bin columns of at least that many first candidates.

        PERF: the loop stops at the first draw n with n > limit(k_n), and k_n depends on the
        first n draws only, so the bins of a prefix decide the cut whenever it falls inside it
        (a cut at the prefix's end is not taken as decided: the next draw might not stop); the
        prefix is :meth:`_kld_guess` long, the whole set otherwise. The same cut, bins computed
        for ~1 000 of the 2 000 candidates of a converged cloud.
        """
        p = self.params
        m = cand.shape[0]
        guess = self._kld_guess()
        cols: tuple[NDArray[np.int64], ...] = ()
        for size in (guess, m) if guess < m else (m,):
            head = cand[:size]
            # bins are row by row: when the prefix did not decide, only the rest is binned
            done = cols[0].shape[0] if cols else 0
            rest = cand[done:size]
            more = bin_columns(rest, p.kld_bin_xy_m, p.kld_bin_yaw_rad, rest[:, 2])
            cols = tuple(np.concatenate(ab) for ab in zip(cols, more, strict=True)) if cols else more
            n_keep = kld_keep(head, p.kld_bin_xy_m, p.kld_bin_yaw_rad, p.pf_err, p.pf_z,
                              p.min_particles, p.max_particles, cols=cols)
            if n_keep < size or size == m:
                break
        return n_keep, cols

    def _kld_guess(self) -> int:
        """The prefix :meth:`_kld_cut` bins first: twice the current count (after a resampling,
        its cut: the next cut is usually near it), at least twice min_particles."""
        return 2 * max(self.n, self.params.min_particles)

    def inject(self, poses: ArrayLike, log_weights: ArrayLike | None = None) -> NDArray[np.int64]:
        """Replace the lowest-weight particles by ``poses (M, 3)``; returns the replaced indices.

        Each new particle gets the mean weight 1/N unless ``log_weights`` (M,) (relative to the
        mean: 0 == mean weight) is given; the set is renormalized. Ties in weight (as right after
        resampling) are broken at random, so no part of the set is favoured. The recovery
        averages are left alone: call :meth:`reset_recovery` if the injection should not count
        as "the filter was lost".
        """
        new = np.array(poses, dtype=np.float64).reshape(-1, 3)
        m = new.shape[0]
        if m > self.n:
            raise ValueError(f"cannot inject {m} poses into {self.n} particles")
        if m == 0:
            return np.zeros(0, dtype=np.int64)
        order = np.lexsort((self.rng.random(self.n), self.log_weights))
        slots = np.sort(order[:m])
        new[:, 2] = wrap_angle(new[:, 2])
        wrapped = self._wrapped is self.poses
        poses = self.poses.copy()
        poses[slots] = new
        poses.setflags(write=False)
        self.poses = poses
        if wrapped:  # the kept rows' yaws were wrap_angle's, and the new rows' are
            self._wrapped = self.poses
        lw = self.log_weights.copy()
        mean_lw = -math.log(self.n)
        extra = 0.0 if log_weights is None else np.asarray(log_weights, dtype=np.float64).reshape(m)
        lw[slots] = mean_lw + extra
        self.log_weights, _ = _log_normalize(lw)
        return slots

    # ------------------------------------------------------------------ output

    def estimate(self) -> Estimate:
        p = self.params
        w = self._weights()
        bins = self._bins
        if bins is None or bins[0] is not self.poses:
            yaw = self.poses[:, 2] if self._wrapped is self.poses else None
            bins = (self.poses, bin_columns(self.poses, p.kld_bin_xy_m, p.kld_bin_yaw_rad, yaw))
        labels, n_clusters = cluster_labels(self.poses, p.kld_bin_xy_m, p.kld_bin_yaw_rad,
                                            cols=bins[1])
        n = self.n
        if self._est_buf.shape[1] != n:
            self._est_buf = np.empty((4, n))
        xycs = self._est_buf  # rows x, y, cos yaw, sin yaw; nothing returned refers to it
        xycs[:2] = self.poses[:, :2].T
        t = self._trig
        if t is not None and t[0] is self.poses and t[2] is not None:
            t[1].take(t[2], axis=1, out=xycs[2:])  # the resampled particles' parents'
        else:
            xycs[2:] = self.cos_sin()
        # PERF: uniform weights, as after every resampling, are n copies of one value: their
        # running sum and share are cached per (value, n), see _uniform_sums
        uniform = _uniform_sums(float(w[0]), n) if self.log_weights is self._uniform_lw else None
        share = None if uniform is None else uniform[1]
        if n_clusters == 1:
            # bincount's one bin: the weights added in order from 0, as cumsum adds them
            cluster_weight = float(w.cumsum()[-1]) if uniform is None else uniform[0]
            pose, cov = _moments(xycs, w, share)
            cluster_cov = cov.copy()
        else:
            cw = np.bincount(labels, weights=w, minlength=n_clusters)
            best = int(np.argmax(cw))
            cluster_weight = float(cw[best])
            sel = labels == best
            # compress, not xycs[:, sel]: that is F-ordered, whose rows would not sum pairwise
            pose, cluster_cov = _moments(xycs.compress(sel, axis=1), w[sel])
            _, cov = _moments(xycs, w, share)
        return Estimate(pose=pose, cov=cov, cluster_cov=cluster_cov,
                        cluster_weight=cluster_weight, n_particles=self.n,
                        n_eff=self.n_eff, n_clusters=n_clusters)
