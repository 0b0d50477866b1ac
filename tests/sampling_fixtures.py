"""Shared by the tests of the host's batch draws and the device's: two-sample checks of mask
laws with fixed seeds and large samples (so a correct sampler passes deterministically)."""
import numpy as np
from scipy import stats

P_MIN = 1e-4  # fixed seeds: a correct sampler passes at this level deterministically


def runs_of_zeros(m):
    d = np.diff(np.concatenate([[1.0], m, [1.0]]))
    return np.flatnonzero(d > 0) - np.flatnonzero(d < 0)


def same_distribution(a, b, bins):
    """Chi-square two-sample test on integer samples a, b over `bins` values."""
    ca = np.bincount(a, minlength=bins)
    cb = np.bincount(b, minlength=bins)
    keep = (ca + cb) > 0
    return stats.chi2_contingency(np.stack([ca[keep], cb[keep]]))[1]


def assert_same_mask_laws(ref, got, n, T):
    """(count, T) masks over their first n frames: the same distribution of masked counts, of
    run counts, of run lengths and of which frames are masked."""
    for f in (lambda m: int((m[:n] == 0).sum()), lambda m: len(runs_of_zeros(m[:n]))):
        a = np.array([f(m) for m in ref])
        b = np.array([f(m) for m in got])
        if a.max() == a.min() == b.max() == b.min():
            assert a[0] == b[0]  # both constant: the same constant
            continue
        assert same_distribution(a, b, T + 1) > P_MIN
    ra = np.concatenate([runs_of_zeros(m[:n]) for m in ref])
    rb = np.concatenate([runs_of_zeros(m[:n]) for m in got])
    if len(ra) or len(rb):
        assert same_distribution(ra, rb, T + 1) > P_MIN
    table = np.stack([(ref[:, :n] == 0).sum(0), (got[:, :n] == 0).sum(0)])
    if table.sum():
        assert stats.chi2_contingency(table).pvalue > P_MIN
