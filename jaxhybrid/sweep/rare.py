"""Rare-event estimators of a failure probability p = P[g(Z) < 0], Z ~ N(0, I_d) (issue 33):
subset simulation (Au & Beck 2001) and cross-entropy importance sampling (Rubinstein 1999; the
adaptive form of O'Kelly et al. 2018), beside plain Monte Carlo.

The limit state is any host callable on a batch, ``evaluate(tag, Z) -> g``: Z (n, d) float64
standard normals, g (n,) margins (negative: failed; a NaN counts as failed, as -inf). The sweep
maps Z to draws through the inverse CDFs of its ``[uncertainty]`` distributions
(:func:`jaxhybrid.sweep.uncertainty.values_from_normals`) and g is a draw's failure margin
(:mod:`jaxhybrid.loop.metrics`); here it is any function. ``tag`` names the batch
(``"level 02 step 05"``, ``"iteration 03"``): the caller may cache batches by it, and since
every random number comes from numpy's PCG64 seeded with ``seed`` in an order fixed by the
margins alone, a run that replays cached batches reaches the identical result (resume).

Each estimator returns an :class:`Estimate`: the probability, its coefficient of variation (the
estimator's own), a ``confidence`` interval (lognormal: p exp(+-z sqrt(ln(1 + cov^2))), which
stays positive), the simulations used, the per-level (or per-iteration) record that the report
draws, and the failing samples found. Nothing here prints or writes.

Subset simulation. Levels b_1 > b_2 > ... > b_m = 0: level 0 draws N samples iid; each next
threshold is the level's p0-quantile of g; its N p0 samples below it seed N p0 Markov chains
of length 1/p0 conditional on g <= b (``chain``: "pcn", the adaptive conditional sampler of
Papaioannou et al. 2015, a preconditioned Crank-Nicolson step per component, z' = rho z +
sqrt(1 - rho^2) xi, which leaves N(0, I) invariant, so a candidate is accepted iff g(z') <= b; or
"metropolis", Au & Beck's component-wise modified Metropolis). All chains of a level step
together: one batch of N p0 evaluations per step. The spread adapts between steps towards an
acceptance of 0.44 (lambda <- lambda exp((a - 0.44) / sqrt(t)), Papaioannou's rule). Then
p = p0^(m-1) n_F / N. Per level delta_i^2 = (1 - p_i)/(N p_i) (1 + gamma_i) with gamma_i the
chains' correlation factor of the level's indicator (Au & Beck eqs. 27-29; 0 at level 0).

Cross-entropy. A Gaussian proposal N(mu, I) in the standard space, from N(0, I): draw N samples,
take the elite fraction's level gamma = max(quantile, 0), refit mu to the elite samples weighted
by w = phi(z) / q(z); once the quantile is at or below 0 the batch itself (drawn from the proposal
fitted before it was seen) gives the estimate p = mean(1[g < 0] w), cov = std(1[g < 0] w) /
(sqrt(N) p). The covariance stays I: refitting it to the weighted elite samples degenerated
(measured, 10 dimensions, 100 elite samples: the variance along the failure direction fell ~5x
per iteration, and at p = 3e-5 the estimate converged in 4 of 100 seeds; a diagonal one missed
the curved test case's p by 13 % on average, with 50 % coverage). The mean shift alone reached a
CoV of ~0.09 with 2,300-3,900 simulations on every known-answer case.

Subset simulation's CoV is the family jackknife (:func:`family_jackknife_cov`); each level's
record keeps Au & Beck's delta_i and gamma_i as well. On the known-answer cases (200 seeds) it
was within 10 % of the spread over seeds, where Au & Beck's independent-level sum was 10-35 %
low, and the intervals covered the true p in 92-97 % of seeds (85-94 % with Au & Beck's).
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np

from ..errors import ConfigError
from .statistics import clopper_pearson_upper

METHODS = ("mc", "subset", "ce")
CHAINS = ("pcn", "metropolis")
TARGET_ACCEPTANCE = 0.44  # Papaioannou et al. 2015 (and Roberts & Rosenthal's one-dimensional optimum)
QUANTILE_LEVELS = (0.05, 0.25, 0.5, 0.75, 0.95)  # the margin quantiles a level records

Evaluate = Callable[[str, np.ndarray], np.ndarray]


class Level(NamedTuple):
    """One level of subset simulation (one iteration of cross-entropy): its threshold (0 at the
    last), the conditional probability and its delta, the chains' correlation factor, the mean
    acceptance of its chains (NaN where no chain ran), the margin quantiles of its samples
    (QUANTILE_LEVELS), and the simulations it ran."""

    threshold: float
    probability: float
    cov: float
    gamma: float
    acceptance: float
    quantiles: tuple
    simulations: int
    mean: tuple = ()  # cross-entropy: the proposal mean this iteration drew from


class Estimate(NamedTuple):
    """A failure-probability estimate. ``upper_bound``: where nothing failed, the one-sided
    ``confidence`` bound (else None). ``failures`` (k, d): the distinct failing samples found,
    most failed first, with their ``failure_margins``."""

    method: str
    probability: float
    cov: float
    interval: tuple
    confidence: float
    simulations: int
    converged: bool
    upper_bound: float | None
    levels: tuple
    failures: np.ndarray
    failure_margins: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready (summary.json's ``rare`` table; failures as counts, the samples go to the table)."""
        clean = lambda x: None if x is None or not np.isfinite(x) else float(x)
        return {"method": self.method, "probability": clean(self.probability), "cov": clean(self.cov),
                "interval": [clean(x) for x in self.interval], "confidence": self.confidence,
                "simulations": int(self.simulations), "converged": bool(self.converged),
                "upper_bound": clean(self.upper_bound), "failures_found": int(len(self.failure_margins)),
                "levels": [{"threshold": clean(lv.threshold), "probability": clean(lv.probability),
                            "cov": clean(lv.cov), "gamma": clean(lv.gamma), "acceptance": clean(lv.acceptance),
                            "quantiles": [clean(q) for q in lv.quantiles], "simulations": int(lv.simulations),
                            **({"mean": [float(m) for m in lv.mean]} if lv.mean else {})}
                           for lv in self.levels]}


class SubsetSettings(NamedTuple):
    samples_per_level: int = 1000
    level_probability: float = 0.1
    chain: str = "pcn"
    max_levels: int = 12
    spread: float = 0.6      # the chains' initial lambda (pcn: sigma = lambda * the seeds' std)
    seed: int = 0
    confidence: float = 0.95


class CESettings(NamedTuple):
    samples: int = 1000      # per iteration
    elite_fraction: float = 0.1
    iterations: int = 20
    seed: int = 0
    confidence: float = 0.95


def check_subset(s: SubsetSettings, where: str = "rare") -> None:
    """The rules of the subset settings (N p0 whole and dividing N, p0 in (0, 0.5], ...)."""
    if not 0.0 < s.level_probability <= 0.5:
        raise ConfigError(f"{where}.level_probability = {s.level_probability!r}: allowed 0 < p0 <= 0.5",
                          field=f"{where}.level_probability")
    nc = s.samples_per_level * s.level_probability
    if s.samples_per_level < 10 or abs(nc - round(nc)) > 1e-9 or round(nc) < 1 \
            or s.samples_per_level % round(nc):
        raise ConfigError(f"{where}.samples_per_level = {s.samples_per_level!r}: must be >= 10 with "
                          f"samples_per_level x level_probability a whole number of chains that divides it "
                          f"(level_probability = {s.level_probability:g})", field=f"{where}.samples_per_level")
    if s.chain not in CHAINS:
        raise ConfigError(f"{where}.chain = {s.chain!r}: allowed: {', '.join(CHAINS)}", field=f"{where}.chain")
    if not 1 <= s.max_levels <= 50:
        raise ConfigError(f"{where}.max_levels = {s.max_levels!r}: allowed 1..50", field=f"{where}.max_levels")
    if not 0.0 < s.spread <= 1.0:
        raise ConfigError(f"{where}.spread = {s.spread!r}: allowed 0 < spread <= 1", field=f"{where}.spread")


def check_ce(s: CESettings, where: str = "rare") -> None:
    if s.samples < 10:
        raise ConfigError(f"{where}.ce_samples = {s.samples!r}: allowed >= 10", field=f"{where}.ce_samples")
    if not 0.0 < s.elite_fraction <= 0.5 or s.samples * s.elite_fraction < 2:
        raise ConfigError(f"{where}.elite_fraction = {s.elite_fraction!r}: allowed 0 < rho <= 0.5 with at least "
                          f"2 elite samples", field=f"{where}.elite_fraction")
    if not 1 <= s.iterations <= 200:
        raise ConfigError(f"{where}.ce_iterations = {s.iterations!r}: allowed 1..200", field=f"{where}.ce_iterations")


def margins(g) -> np.ndarray:
    """float64 margins with NaN read as -inf (a non-finite draw is the most failed)."""
    g = np.asarray(g, np.float64).reshape(-1)
    return np.where(np.isnan(g), -np.inf, g)


def lognormal_interval(p: float, cov: float, confidence: float) -> tuple:
    """p exp(-+z s), s^2 = ln(1 + cov^2): the two-sided ``confidence`` interval of a positive
    estimator with that coefficient of variation (lognormal approximation)."""
    if not p > 0 or not np.isfinite(cov):
        return (0.0, float("nan"))
    from statistics import NormalDist
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    s = math.sqrt(math.log1p(cov * cov))
    return (p * math.exp(-z * s), p * math.exp(z * s))


def _quantiles(g) -> tuple:
    finite = g[np.isfinite(g)]
    q = np.quantile(finite, QUANTILE_LEVELS) if finite.size else np.full(len(QUANTILE_LEVELS), np.nan)
    lo = np.mean(g == -np.inf)  # the failed-and-non-finite share sits at -inf
    return tuple(float(-np.inf) if level < lo else float(v) for level, v in zip(QUANTILE_LEVELS, q))


def _failures(batches) -> tuple:
    """The distinct failing samples of all batches, most failed first."""
    Z = np.concatenate([z[g < 0] for z, g in batches]) if batches else np.zeros((0, 0))
    G = np.concatenate([g[g < 0] for _, g in batches]) if batches else np.zeros(0)
    if not len(G):
        return np.zeros((0, batches[0][0].shape[1] if batches else 0)), G
    Z, first = np.unique(Z, axis=0, return_index=True)
    G = G[first]
    order = np.argsort(G, kind="stable")
    return Z[order], G[order]


def monte_carlo(Z, g, confidence: float = 0.95) -> Estimate:
    """Plain Monte Carlo over iid samples: p = n_F / N, cov = sqrt((1 - p) / (N p)), the
    Clopper-Pearson upper bound where nothing failed (the interval: Wilson's)."""
    from .statistics import wilson_interval
    from statistics import NormalDist
    g = margins(g)
    n, k = len(g), int(np.sum(g < 0))
    p = k / n
    cov = math.sqrt((1 - p) / (n * p)) if k else float("inf")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    interval = wilson_interval(k, n, z)
    failures, fm = _failures([(np.asarray(Z, float), g)])
    level = Level(0.0, p, cov, 0.0, float("nan"), _quantiles(g), n)
    return Estimate("mc", p, cov, interval, confidence, n, k > 0,
                    None if k else clopper_pearson_upper(0, n, confidence), (level,), failures, fm)


def _gamma(indicator: np.ndarray) -> float:
    """Au & Beck's correlation factor of an indicator over chains (nc, ns): gamma = 2 sum_{tau >= 1}
    (1 - tau / ns) rho(tau), rho(tau) = R(tau) / R(0), R(tau) the lag-tau covariance estimated over
    all chains (eq. 29)."""
    nc, ns = indicator.shape
    x = indicator.astype(np.float64)
    p = x.mean()
    r0 = p * (1 - p)
    if ns < 2 or r0 <= 0:
        return 0.0
    gamma = 0.0
    for tau in range(1, ns):
        r = np.sum(x[:, :ns - tau] * x[:, tau:]) / (nc * (ns - tau)) - p * p
        gamma += 2.0 * (1.0 - tau / ns) * r / r0
    return float(max(gamma, 0.0))


def family_jackknife_cov(record, n0: int) -> float:
    """The coefficient of variation of p = prod_i K_i / N_i by a delete-one jackknife over the
    level-0 ancestors (the "Eve" genealogies of Lee & Whiteley 2018's particle-filter variance
    estimator; subset simulation is such a sampler): every sample descends from one level-0
    sample, families evolve independently given the thresholds, and a family that did well at one
    level seeds the next, so grouping by family carries the chains' correlation within a level
    and the levels' correlation through the seeds (which Au & Beck's sum of delta_i^2 neglects).
    ``record``: per level (the samples' family, the indicator of the next level)."""
    theta = np.zeros(n0)
    total = 0.0
    for family, indicator in record:
        n_f = np.bincount(family, minlength=n0).astype(float)
        k_f = np.bincount(family, weights=indicator.astype(float), minlength=n0)
        K, M = k_f.sum(), n_f.sum()
        total += math.log(K / M)
        with np.errstate(divide="ignore"):
            theta += np.log(np.maximum(K - k_f, 0.0)) - np.log(M - n_f)
    if not np.all(np.isfinite(theta)):  # one family holds every failure: no spread to estimate from
        return float("inf")
    var = (n0 - 1) / n0 * np.sum((theta - theta.mean()) ** 2)
    return float(math.sqrt(math.expm1(var)))


def _candidates(rng, chain: str, Z, sigma):
    """One proposal per chain: pcn (per component z' = rho z + sigma xi, rho = sqrt(1 - sigma^2)),
    or metropolis (per component xi ~ N(z, sigma^2), kept with probability min(1, phi(xi)/phi(z)))."""
    xi = rng.standard_normal(Z.shape)
    if chain == "pcn":
        return np.sqrt(1.0 - sigma ** 2) * Z + sigma * xi
    cand = Z + sigma * xi
    keep = rng.random(Z.shape) < np.exp(np.minimum(0.0, 0.5 * (Z ** 2 - cand ** 2)))
    return np.where(keep, cand, Z)


def subset_simulation(evaluate: Evaluate, dim: int, settings: SubsetSettings = SubsetSettings(),
                      progress: Callable | None = None) -> Estimate:
    """Subset simulation of p = P[g(Z) < 0] (module docstring). ``progress(level, simulations,
    threshold)`` after each batch."""
    check_subset(settings)
    rng = np.random.default_rng(settings.seed)
    N, p0 = settings.samples_per_level, settings.level_probability
    nc = int(round(N * p0))
    ns = N // nc
    Z = rng.standard_normal((N, dim))
    G = margins(evaluate("level 00", Z))
    sims, batches, levels = N, [(Z, G)], []
    chains = None  # (nc, ns) sample indices of the level's chains; None: iid (level 0)
    family = np.arange(N)  # each sample's ancestor at level 0 (its genealogy's root)
    record = []            # per level (family, indicator): the family jackknife's input
    acceptance = float("nan")
    lam = settings.spread
    prob = 1.0
    if progress is not None:
        progress(0, sims, float("nan"))
    for level in range(settings.max_levels + 1):
        order = np.argsort(G, kind="stable")
        n_fail = int(np.sum(G < 0))
        b = 0.5 * (G[order[nc - 1]] + G[order[nc]]) if n_fail < nc else 0.0
        last = n_fail >= nc or level == settings.max_levels or not b > 0
        indicator = G < 0 if last else G <= b
        p_i = float(np.mean(indicator))
        if not last and p_i == 1.0:  # the margin is flat at b (every sample is at or below it): no next level
            last, indicator = True, G < 0
            p_i = float(np.mean(indicator))
        gamma = 0.0 if chains is None else _gamma(indicator[chains])
        record.append((family, indicator))
        delta = math.sqrt((1 - p_i) / (N * p_i) * (1 + gamma)) if p_i > 0 else float("inf")
        levels.append(Level(0.0 if last else float(b), p_i, delta, gamma, acceptance, _quantiles(G), N))
        prob *= p_i
        if last:
            break
        # the seeds: the nc samples below b; chains of ns states each (the seed is the first)
        seeds = order[:nc]
        family = np.repeat(family[seeds], ns)  # chain j's ns states descend from seed j
        Zc, Gc = Z[seeds], G[seeds]
        sd = np.std(Zc, axis=0)
        states, values, accepted = [Zc], [Gc], []
        for step in range(1, ns):
            sigma = np.minimum(lam * (sd if settings.chain == "pcn" else 1.0), 1.0)
            cand = _candidates(rng, settings.chain, Zc, sigma)
            Gn = margins(evaluate(f"level {level + 1:02d} step {step:02d}", cand))
            sims += nc
            ok = Gn <= b
            Zc, Gc = np.where(ok[:, None], cand, Zc), np.where(ok, Gn, Gc)
            states.append(Zc), values.append(Gc), accepted.append(float(np.mean(ok)))
            lam = float(np.clip(lam * math.exp((accepted[-1] - TARGET_ACCEPTANCE) / math.sqrt(step)), 1e-3, 1.0))
            batches.append((cand, Gn))
            if progress is not None:
                progress(level + 1, sims, float(b))
        Z = np.stack(states, axis=1).reshape(N, dim)  # chain-major: chain j is rows j*ns .. j*ns + ns - 1
        G = np.stack(values, axis=1).reshape(N)
        chains = np.arange(N).reshape(nc, ns)
        acceptance = float(np.mean(accepted)) if accepted else float("nan")
    cov = family_jackknife_cov(record, N) if prob > 0 else float("inf")
    converged = int(np.sum(G < 0)) >= nc  # the last level's own failures, not the level cap, ended it
    upper = None
    if prob == 0:  # nothing failed at the last level: the prefix times the bound over its N iid samples
        # (level 0) or its nc independent chains
        prefix = float(np.prod([lv.probability for lv in levels[:-1]]))
        upper = prefix * clopper_pearson_upper(0, N if chains is None else nc, settings.confidence)
    failures, fm = _failures(batches)
    return Estimate("subset", prob, cov, lognormal_interval(prob, cov, settings.confidence), settings.confidence,
                    sims, converged, upper, tuple(levels), failures, fm)


def _log_normal_pdf(Z, mu, L):
    """log N(Z; mu, L L^T) per row."""
    d = Z.shape[1]
    y = np.linalg.solve(L, (Z - mu).T)
    return -0.5 * np.sum(y * y, axis=0) - np.sum(np.log(np.diag(L))) - 0.5 * d * math.log(2 * math.pi)


def cross_entropy(evaluate: Evaluate, dim: int, settings: CESettings = CESettings(),
                  progress: Callable | None = None) -> Estimate:
    """Cross-entropy importance sampling of p = P[g(Z) < 0] with a Gaussian proposal (module
    docstring). ``progress(iteration, simulations, level)`` after each batch."""
    check_ce(settings)
    rng = np.random.default_rng(settings.seed)
    N = settings.samples
    mu, L = np.zeros(dim), np.eye(dim)
    standard = np.zeros(dim), np.eye(dim)
    n_elite = max(int(math.ceil(settings.elite_fraction * N)), 2)
    sims, batches, levels = 0, [], []
    estimate = None
    for it in range(settings.iterations):
        Z = mu + rng.standard_normal((N, dim)) @ L.T
        G = margins(evaluate(f"iteration {it:02d}", Z))
        sims += N
        batches.append((Z, G))
        logw = _log_normal_pdf(Z, *standard) - _log_normal_pdf(Z, mu, L)
        q = float(np.sort(G)[n_elite - 1])  # the elite fraction's level (-inf safe)
        level = max(q, 0.0)
        fail = G < 0
        w = np.where(fail, np.exp(logw), 0.0)
        p_it = float(np.mean(w))
        cov_it = float(np.std(w, ddof=1) / (math.sqrt(N) * p_it)) if p_it > 0 else float("inf")
        levels.append(Level(level, p_it, cov_it, 0.0, float("nan"), _quantiles(G), N, tuple(mu.tolist())))
        if progress is not None:
            progress(it, sims, level)
        if q <= 0 or it == settings.iterations - 1:
            estimate = (p_it, cov_it, q <= 0)
            break
        elite = G <= level
        lw = logw[elite] - np.max(logw[elite])
        wn = np.exp(lw) / np.sum(np.exp(lw))
        mu = wn @ Z[elite]
    p, cov, converged = estimate
    failures, fm = _failures(batches)
    # No upper bound where nothing failed: a proposal that missed the failure domain bounds nothing.
    return Estimate("ce", p, cov, lognormal_interval(p, cov, settings.confidence), settings.confidence, sims,
                    converged and p > 0, None, tuple(levels), failures, fm)
