import numpy as np
import pytest

from grasp_twin.model.reference import reference_from_seed, sample_reference


def test_reproducible_from_seed():
    assert reference_from_seed(7) == reference_from_seed(7)
    assert reference_from_seed(7) != reference_from_seed(8)
    t = np.linspace(0, 3, 301)
    assert np.array_equal(reference_from_seed(7)(t), reference_from_seed(7)(t))


def test_parameters_lie_in_the_papers_ranges():
    # model reference §5
    rng = np.random.default_rng(0)
    refs = [sample_reference(rng) for _ in range(2000)]
    f = np.array([r.frequencies for r in refs])
    a = np.abs(np.array([r.amplitudes for r in refs]))
    assert f[:, 0].min() >= 0.4 and f[:, 0].max() <= 1.0
    assert np.all((f[:, 1] / f[:, 0] >= 1.5) & (f[:, 1] / f[:, 0] < 2.5))
    assert np.all((f[:, 2] / f[:, 0] >= 2.5) & (f[:, 2] / f[:, 0] < 3.5))
    assert a[:, 0].min() >= 0.05 and a[:, 0].max() <= 0.15
    assert np.all((a[:, 1] / a[:, 0] >= 0.15) & (a[:, 1] / a[:, 0] <= 0.35))
    assert np.all((a[:, 2] / a[:, 0] >= 0.03) & (a[:, 2] / a[:, 0] <= 0.12))
    signs = np.sign(np.array([r.amplitudes for r in refs]))
    assert np.abs(signs.mean(axis=0)).max() < 0.1  # each sign flipped with probability ½
    fam = np.array([r.family == "sin" for r in refs])
    assert 0.45 < fam.mean() < 0.55
    phases = np.array([r.phase for r in refs])
    assert phases.min() >= 0 and phases.max() < 2 * np.pi
    for r in refs[:50]:
        assert r.offset == pytest.approx(-sum(r.amplitudes))


def test_rate_is_the_derivative():
    r = reference_from_seed(3)
    t = np.linspace(0.1, 2.9, 50)
    h = 1e-6
    assert r.rate(t) == pytest.approx((r(t + h) - r(t - h)) / (2 * h), rel=1e-6, abs=1e-8)
