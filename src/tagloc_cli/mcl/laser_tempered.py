"""tagloc's tempered laser models: Probabilistic Robotics' product of per-beam likelihoods, with an
exponent for the correlation between beams (the textbook's own remedy), built on nav2's ``pz``.

* ``likelihood_field_tempered``: ``log p = kappa * sum log pz`` with the likelihood field's ``pz``
  (``likelihood_field_prob``'s product, tempered);
* ``beam_tempered`` (tagloc's default): ``log p = kappa * sum log pz`` with the beam model's ``pz``.

``kappa = min(1, tempered_effective_beams / beams used)``, optionally lowered to keep a minimum
effective sample size (``tempered_min_ess``). nav2's three models, in :mod:`tagloc_cli.mcl.laser`,
keep their formulas exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.mcl.laser import F64, LaserObservation, LikelihoodFieldProbModel
from tagloc_cli.mcl.laser_beam import BeamModel


class LikelihoodFieldTemperedModel(LikelihoodFieldProbModel):
    """tagloc's ``likelihood_field_tempered``: Probabilistic Robotics' likelihood field (a product
    of per-beam likelihoods, ``log p = sum log pz`` with nav2's ``pz``), tempered for the
    correlation between beams.

    The product treats every beam as independent evidence; on a real map the beams' errors are
    not independent (a wall drawn 5 cm off, a row of chairs the map lacks, the same unmapped person
    seen by ten neighbouring beams), so the untempered product is far too sure of itself: the
    cloud collapses onto whatever pose fits the map's errors best and cannot come back (nav2's
    ``likelihood_field_prob`` on real logs). Probabilistic Robotics (sec. 6.3 and 6.4, "in
    practice") dampens the product by an exponent; here it is ``log p = kappa * sum log pz`` with

    * ``kappa = min(1, tempered_effective_beams / B)``: a scan of ``B`` used beams weighs as much as
      ``tempered_effective_beams`` independent ones. More beams then average the map's errors out
      instead of sharpening the weights (more beams at the same confidence).
    * and, when ``tempered_min_ess > 0``, ``kappa`` is lowered further (never raised) until the
      effective sample size of the update's weights is at least ``tempered_min_ess * N``
      (adaptive tempering as in sequential Monte Carlo samplers): one scan may not discard more
      than that share of the cloud, so a scan that the map explains badly (a wrong pose hypothesis
      fitting slightly better than the truth) cannot wipe out the true one in a single update.

    DEPARTURE (from the textbook product): both dampings above; beam skipping is nav2's (off by
    default). ``pz`` keeps nav2's unnormalized Gaussian ``z_hit exp(-d^2 / 2 sigma_hit^2) + z_rand /
    range_max``: the normalizing constant is the same for every particle and cancels.
    With ``tempered_effective_beams >= max_beams`` and ``tempered_min_ess = 0`` the model is
    nav2's ``likelihood_field_prob`` exactly.
    """

    def log_likelihood(self, poses: F64, scan: LaserObservation,
                       converged: bool | None = None, *, cos_sin: F64 | None = None
                       ) -> F64 | None:
        ll = super().log_likelihood(poses, scan, converged, cos_sin=cos_sin)
        if ll is None:
            return None
        used = int(np.count_nonzero(self.last_beam_mask))
        kappa = tempering_factor(used, self.params.tempered_effective_beams)
        self.last_kappa = adaptive_tempering(ll, kappa, self.params.tempered_min_ess)
        return ll * self.last_kappa

    last_kappa: float = 1.0


def tempering_factor(used_beams: int, effective_beams: float) -> float:
    """``min(1, effective_beams / used_beams)``: the exponent that makes ``used_beams``
    correlated beams weigh as ``effective_beams`` independent ones."""
    if used_beams <= 0:
        return 1.0
    return min(1.0, float(effective_beams) / float(used_beams))


def ess_fraction(log_weights: F64) -> float:
    """Kish's effective sample size of normalized ``exp(log_weights)``, as a fraction of N."""
    lw = np.asarray(log_weights, dtype=np.float64)
    if lw.size == 0:
        return 1.0
    w = np.subtract(lw, lw.max())
    np.exp(w, out=w)
    # PERF: a pairwise sum of squares, not np.dot: from 1e4 elements OpenBLAS hands a dot
    # product to its thread pool, which waits for a free core when other jobs share the
    # machine (and the bisection below calls this up to 30 times per update). Rounding only.
    total = float(w.sum())
    return float(total**2 / (lw.size * float(np.multiply(w, w, out=w).sum())))


def adaptive_tempering(ll: F64, kappa: float, min_ess: float, iterations: int = 30) -> float:
    """The largest exponent ``k <= kappa`` whose weights ``exp(k * ll)`` keep an effective sample
    size of at least ``min_ess * N`` (bisection; the ESS falls as ``k`` grows)."""
    if min_ess <= 0.0 or ess_fraction(kappa * ll) >= min_ess:
        return kappa
    lo, hi = 0.0, kappa  # ess(lo * ll) = 1 >= min_ess; ess(hi * ll) < min_ess
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if ess_fraction(mid * ll) >= min_ess:
            lo = mid
        else:
            hi = mid
    return lo


class BeamTemperedModel(BeamModel):
    """tagloc's ``beam_tempered``: Probabilistic Robotics' beam model (sec. 6.3) as a product of
    per-beam likelihoods, ``log p = kappa * sum log pz`` with nav2's beam ``pz`` (hit, short, max,
    random), tempered as ``likelihood_field_tempered`` (``kappa = min(1,
    tempered_effective_beams / B)``, then lowered to keep ``tempered_min_ess`` when set).

    Against the likelihood field it keeps the ray cast: a reading short of the expected range
    (a person, furniture the map lacks) is explained by ``z_short`` instead of pulling the pose
    toward the nearest wall, and a max-range reading by ``z_max``.
    DEPARTURE (from nav2's ``beam``): nav2 uses ``1 + sum pz^3``, not the product; both dampings
    above are not in the textbook either (see LikelihoodFieldTemperedModel).
    """

    last_kappa: float = 1.0

    def log_likelihood(self, poses: F64, scan: LaserObservation) -> F64 | None:
        p = self.params
        used = self.beams_used(scan)
        if used is None:
            return None
        prep, beams, obs, rmax = used
        ll = self.cast(poses, prep, beams, obs, rmax, self._log_pz_sums(obs, rmax))
        kappa = tempering_factor(beams.size, p.tempered_effective_beams)
        self.last_kappa = adaptive_tempering(ll, kappa, p.tempered_min_ess)
        return ll * self.last_kappa

    def _log_pz_sums(self, obs: F64, rmax: float) -> Callable[[F64], F64]:
        """``expected (rows, B) -> sum_beams log pz``, pz the beam model's (hit, short, max,
        random); pz > 0 is floored (z_rand = 0) so that one beam no term explains cannot zero
        a particle.

        PERF (rounding changes, measured: see the commit that made them): with every beam's
        constant term ``c`` at least the smallest normal double (``z_rand > 0``), pz lies in
        ``[c_min, pz_max]``, so a product of up to K beams' pz stays within 1e+-290: ``sum log
        pz = sum over segments of log prod pz``, one log per segment of <= K beams (one per
        particle with nav2's defaults) instead of one per beam. And where ``c_min >= 1e-30
        z_hit`` (nav2's defaults: 0.05 / range_max) the Gaussian's exp() runs in float32
        (numpy's SIMD loop; float64's is libm's, ~5x slower here): rounding the exponent to
        float32 and float32's exp err by about ``(|q| + 2) 2^-24`` relative on the hit term,
        and the hit term is then either negligible beside c (below float32's normal range) or
        near it: at most ~2e-6 on a beam's log, 1.4e-7 at nav2's defaults. Otherwise the
        exp() stays float64; without a normal floor under pz, today's per-beam logs.
        """
        b = obs.size
        terms = self._beam_terms(obs, rmax)
        short, const = terms
        c_min = float(const.min()) if b else 0.0
        if not c_min >= _TINY:  # z_rand = 0, or a subnormal c the reference's floor would lift
            return self._log_pz_sums_per_beam(obs, rmax, terms)
        p = self.params
        pz_max = p.z_hit + float(short.max()) + float(const.max())
        worst = max(-math.log(c_min), math.log(pz_max), 1e-300)
        seg = max(1, min(b, int(_LOG_RANGE / worst)))  # beams per product
        per_row = -(-b // seg)
        pz_pass = self._pz_pass(obs, rmax, exp32=c_min >= _EXP32_MIN_C * p.z_hit, terms=terms)
        starts: list[NDArray[np.intp]] = [np.zeros(0, dtype=np.intp)]  # grown as rows grow

        def log_sums(expected: F64) -> F64:
            q, _, rows = pz_pass(expected)
            m = rows * per_row
            if starts[0].size < m:
                starts[0] = (np.arange(rows)[:, None] * b + np.arange(0, b, seg)[None, :]).ravel()
            prods = np.multiply.reduceat(q, starts[0][:m])
            np.log(prods, out=prods)
            return prods if per_row == 1 else prods.reshape(rows, per_row).sum(axis=1)

        return log_sums

    def _log_pz_sums_per_beam(self, obs: F64, rmax: float,
                              terms: tuple[F64, F64] | None = None) -> Callable[[F64], F64]:
        """:meth:`_log_pz_sums` as one float64 log per beam, pz floored at the smallest positive
        double: pz from ``BeamModel._pz_pass`` (tiled terms, in-place passes: with ``exact``, the
        same bits as the plain broadcast form)."""
        b = obs.size
        pz_pass = self._pz_pass(obs, rmax, terms=terms)

        def log_sums(expected: F64) -> F64:
            q, _, rows = pz_pass(expected)
            np.maximum(q, _TINY, out=q)
            np.log(q, out=q)
            return q.reshape(rows, b).sum(axis=1)

        return log_sums


# |log| of the largest and smallest product of pz that _log_pz_sums forms: 1e+-290, clear of
# float64's overflow and of its subnormals (below 2.2e-308)
_LOG_RANGE = 290.0 * math.log(10.0)
_TINY = float(np.finfo(np.float64).tiny)
# the float32 exp only where c_min >= this times z_hit: a hit term below float32's normal range
# (1.2e-38 z_hit) is then under 1.2e-8 of c (see _log_pz_sums)
_EXP32_MIN_C = 1e-30
