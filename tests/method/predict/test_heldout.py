"""The calibration on held-out windows (tracelab.method.predict.heldout) and the mixture's 95 %
region it rests on (tracelab.method.predict.mixture.Region)."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.method.predict import heldout
from tracelab.method.predict.mixture import Region, mixture_scores

CHI2_95 = -2.0 * np.log(0.05)  # the 95 % quantile of chi-square with 2 degrees of freedom


def _mixtures(seed, W=200, M=4, H=3, dead=3):
    rng = np.random.default_rng(seed)
    w = rng.random((W, M))
    w[:, M - 1] = 0.0  # a mode that is not there
    w[:dead] = 0.0  # windows without any prediction
    mean = rng.normal(size=(W, M, H, 2))
    A = rng.normal(size=(W, M, H, 2, 2))
    cov = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(2)
    truth = 1.5 * rng.normal(size=(W, H, 2))
    truth[5, 1] = np.nan  # no truth there
    return w, mean, cov, truth


@pytest.mark.parametrize("scale", [0.5, 1.0, 3.0])
def test_region_is_the_scored_region_at_any_factor(scale):
    # the same construction and samples as the scoring's region: equal window by window
    w, mean, cov, truth = _mixtures(0)
    H = mean.shape[2]
    got = Region(w, mean, cov, truth, seed=4).inside(np.full(H, scale))
    ref = mixture_scores(w, mean, cov * scale, truth, seed=4)["inside95"]
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    assert np.isnan(got[:3]).all() and np.isnan(got[5, 1])
    ok = ~np.isnan(ref)
    assert np.array_equal(got[ok], ref[ok])


def test_critical_scale_is_where_the_truth_enters_the_region():
    w, mean, cov, truth = _mixtures(1)
    r = Region(w, mean, cov, truth, seed=0)
    crit = r.critical_scale(0.5, 64.0, iters=10)
    ok = ~np.isnan(crit)
    assert np.array_equal(ok, ~np.isnan(r.inside()))
    # every factor: the windows whose critical factor is below it are inside, those above outside
    for f in (0.7, 1.0, 2.0, 5.0, 20.0):
        ins = r.inside(np.full(crit.shape[1], f))[ok].astype(bool)
        c = crit[ok]
        assert ins[c < f / 1.01].all()
        assert not ins[c > f * 1.01].any()
    # inside already at the smallest factor: that factor; outside even at the largest: inf
    H = crit.shape[1]
    assert np.array_equal(crit[ok] == 0.5, r.inside(np.full(H, 0.5))[ok].astype(bool))
    assert np.array_equal(np.isinf(crit[ok]), ~r.inside(np.full(H, 64.0))[ok].astype(bool))
    assert np.any(crit[ok] == 0.5) and np.all(crit[ok] >= 0.5)


def test_critical_scale_of_one_gaussian_is_its_mahalanobis_radius():
    # one mode: the 95 % region is the ellipse d' S^-1 d <= chi2_95, so the factor that puts the
    # truth on its edge is d' S^-1 d / chi2_95. The region's threshold is the 5 % quantile of
    # 256 samples' densities: the chi-square quantile it implies has a standard deviation of
    # sqrt(0.05 * 0.95 / 256) / f(5.99) = 9 % (f the chi-square density there), so the factor
    # is within 9 % (median |log| about 6 %), unbiased, and within 4 standard deviations
    rng = np.random.default_rng(2)
    W, H = 300, 2
    w = np.ones((W, 1))
    mean = rng.normal(size=(W, 1, H, 2))
    A = rng.normal(size=(W, 1, H, 2, 2))
    cov = A @ np.swapaxes(A, -1, -2) + 0.2 * np.eye(2)
    truth = mean[:, 0] + rng.normal(size=(W, H, 2)) * 2.0
    crit = Region(w, mean, cov, truth, seed=0).critical_scale(1e-3, 1e3, iters=14)
    d = truth - mean[:, 0]
    m2 = np.einsum("whi,whij,whj->wh", d, np.linalg.inv(cov[:, 0]), d)
    want = m2 / CHI2_95
    inner = (want > 2e-3) & (want < 5e2)
    err = np.log(crit[inner] / want[inner])
    assert inner.sum() > 500
    assert np.median(np.abs(err)) < 0.09
    assert abs(np.mean(err)) < 0.03
    assert np.all(np.abs(err) < 0.36)


@pytest.mark.parametrize("true_factor", [1.0, 4.0])
def test_fit_factors_recovers_how_much_wider_the_truth_is(true_factor):
    # truths drawn from the predicted Gaussian widened by true_factor: the fitted factor is it
    rng = np.random.default_rng(3)
    W, H = 2000, 2
    w = np.ones((W, 1))
    mean = np.zeros((W, 1, H, 2))
    cov = np.broadcast_to(np.array([[2.0, 0.5], [0.5, 1.0]]), (W, 1, H, 2, 2)).copy()
    L = np.linalg.cholesky(cov[:, 0] * true_factor)
    truth = np.einsum("whij,whj->whi", L, rng.normal(size=(W, H, 2)))
    fit = heldout.fit_factors(heldout.critical_scales([(w, mean, cov, truth)]))
    assert np.all(np.abs(np.log(fit["factor"] / true_factor)) < 0.15), fit["factor"]
    assert np.all(np.abs(fit["coverage"] - 0.95) < 0.01)
    assert np.array_equal(fit["windows"], [W, W]) and not fit["saturated"].any()
    # unscaled, the regions hold the chi-square share of a Gaussian widened by the factor
    want = 1.0 - np.exp(-CHI2_95 / (2.0 * true_factor))
    assert np.all(np.abs(fit["unscaled"] - want) < 0.03)


def test_fit_factors_says_when_no_factor_is_enough():
    W = 100
    w = np.ones((W, 1))
    mean = np.zeros((W, 1, 1, 2))
    cov = np.broadcast_to(np.eye(2) * 1e-4, (W, 1, 1, 2, 2)).copy()
    truth = np.full((W, 1, 2), 10.0)  # 1000 standard deviations away
    fit = heldout.fit_factors(heldout.critical_scales([(w, mean, cov, truth)]))
    assert fit["saturated"].all() and fit["factor"][0] == heldout.LARGEST and fit["coverage"][0] == 0.0


def test_best_temperature_pools_the_folds():
    # two "folds" whose true class is always the less likely component at temperature 1: the
    # pooled negative log-probability is lowest at the smallest temperature tried
    lp = np.log(np.array([[0.9, 0.1]] * 50)) - np.log([0.5, 0.5])
    terms = (lp, np.log([0.5, 0.5]), np.array([0, 1]), np.ones(50, dtype=np.int64))
    b, nll = heldout.best_temperature([terms, terms], 2)
    assert b == min(heldout.BETAS) and nll > 0
    right = (lp, np.log([0.5, 0.5]), np.array([0, 1]), np.zeros(50, dtype=np.int64))
    assert heldout.best_temperature([right], 2)[0] == max(heldout.BETAS)
    assert heldout.best_temperature([None], 2) == (1.0, None)


def test_tempering_the_posterior_keeps_the_most_probable_class():
    # likelihoods tempered alone drift to the prior's favourite; the posterior tempered as a
    # whole keeps its argmax (and so the most probable mode) at every temperature
    lp = np.log(np.array([[0.2, 0.8]] * 40)) - np.log([0.9, 0.1])  # evidence for class 1 against the prior
    log_prior = np.log([0.9, 0.1])
    for b in heldout.BETAS:
        z = b * (lp + log_prior)
        assert np.all(np.argmax(z, axis=1) == 1)
        assert np.all(np.argmax(b * lp + log_prior, axis=1) == (1 if b * np.log(0.8 / 0.2 * 0.9 / 0.1) > np.log(9) else 0))
    y = np.ones(40, dtype=np.int64)
    terms = (lp, log_prior, np.array([0, 1]), y)
    assert heldout.best_temperature([terms], 2, posterior=True)[0] == max(heldout.BETAS)


def test_standing_windows_get_their_own_temperature():
    # moving windows whose evidence is right, standing ones whose evidence points the wrong
    # way: one pooled temperature is a compromise; split, each group gets its own extreme
    log_prior = np.log([0.5, 0.5])
    lp = np.log(np.array([[0.9, 0.1]] * 100)) - log_prior
    y = np.r_[np.zeros(60), np.ones(40)].astype(np.int64)  # the last 40 (standing) are class 1
    st = np.r_[np.zeros(60, dtype=bool), np.ones(40, dtype=bool)]
    run = {"terms": (lp, log_prior, np.array([0, 1]), y), "standing": st}
    b, b_s, nll, n_st = heldout._temperatures([run], 2, split=True)
    assert (b, b_s, n_st) == (max(heldout.BETAS), min(heldout.BETAS), 40)
    pooled = heldout.best_temperature([run["terms"]], 2, posterior=True)
    assert nll < pooled[1]  # the split fits the held-out windows better
    assert heldout._temperatures([run], 2, split=False)[:2] == (pooled[0], pooled[0])
    few = {**run, "standing": np.r_[np.zeros(100 - heldout.MIN_GROUP + 1, dtype=bool), np.ones(heldout.MIN_GROUP - 1, dtype=bool)]}
    b, b_s, _, _ = heldout._temperatures([few], 2, split=True)  # too few standing windows: the pooled temperature
    assert b == b_s == heldout.best_temperature([few["terms"]], 2, posterior=True)[0]
