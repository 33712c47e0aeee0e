"""Hammersley point sets: exact small cases and low discrepancy against scipy's qmc."""
import numpy as np
import pytest
from scipy.stats import qmc

from kneesim.surrogate.hammersley import first_primes, hammersley, radical_inverse, scale_to_box


def test_radical_inverse_base2_exact():
    got = radical_inverse(np.arange(1, 9), 2)
    want = np.array([1, 1, 3, 1, 5, 3, 7, 1]) / np.array([2, 4, 4, 8, 8, 8, 8, 16])
    assert np.array_equal(got, want)


def test_radical_inverse_base3_exact():
    # 1 -> 1/3, 2 -> 2/3, 3 = 10_3 -> 1/9, 4 = 11_3 -> 1/3 + 1/9, 5 = 12_3 -> 2/3 + 1/9
    got = radical_inverse(np.arange(1, 6), 3)
    want = np.array([1 / 3, 2 / 3, 1 / 9, 1 / 3 + 1 / 9, 2 / 3 + 1 / 9])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_first_primes():
    assert first_primes(8).tolist() == [2, 3, 5, 7, 11, 13, 17, 19]


def test_small_set_exact_and_skip():
    u = hammersley(4, 3, skip=0)
    want = np.array([[0, 0, 0], [0.25, 0.5, 1 / 3], [0.5, 0.25, 2 / 3], [0.75, 0.75, 1 / 9]])
    np.testing.assert_allclose(u, want, rtol=0, atol=1e-15)
    u1 = hammersley(4, 3)  # default skip=1 shifts the radical-inverse columns by one index
    np.testing.assert_allclose(u1[:, 0], want[:, 0], atol=0)
    np.testing.assert_allclose(u1[:3, 1:], want[1:, 1:], atol=1e-15)
    assert np.all(u1[:, 1:] > 0) and np.all(u1 < 1)


def test_low_discrepancy_n5000_d6():
    n, d = 5000, 6
    ham = qmc.discrepancy(hammersley(n, d))
    rand = qmc.discrepancy(np.random.default_rng(0).random((n, d)))
    halton = qmc.discrepancy(qmc.Halton(d, scramble=False).random(n))
    # measured: Hammersley 6.6e-6, unscrambled Halton 1.1e-5, random 4.5e-4 (centred L2)
    assert ham < rand / 20
    assert ham < 0.8 * halton


def test_nested_prefix_is_spread():
    n, d, m = 5000, 6, 500
    classic = hammersley(n, d)
    nested = hammersley(n, d, nested=True)
    # same multiset of column-0 values, so the full set keeps the k/n stratification
    np.testing.assert_array_equal(np.sort(nested[:, 0]), classic[:, 0])
    np.testing.assert_array_equal(nested[:, 1:], classic[:, 1:])
    prefix_nested = qmc.discrepancy(nested[:m])
    prefix_classic = qmc.discrepancy(classic[:m])
    rand = qmc.discrepancy(np.random.default_rng(1).random((m, d)))
    # measured: nested prefix 3.8e-4, classic prefix 0.40, random 3.3e-3
    assert prefix_nested < rand / 3
    assert prefix_classic > 10 * rand
    assert qmc.discrepancy(nested) < 0.8 * qmc.discrepancy(qmc.Halton(d, scramble=False).random(n))


def test_scale_to_box():
    u = hammersley(16, 2)
    x = scale_to_box(u, [-1.0, 10.0], [1.0, 10.0])
    np.testing.assert_allclose(x[:, 0], -1 + 2 * u[:, 0])
    assert np.all(x[:, 1] == 10.0)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: hammersley(0, 2), "n must be"),
        (lambda: hammersley(5, 0), "d must be"),
        (lambda: hammersley(5, 2, skip=-1), "skip"),
        (lambda: scale_to_box(np.zeros((3, 2)), [0, 0, 0], [1, 1, 1]), "shape"),
        (lambda: scale_to_box(np.zeros((3, 2)), [0, 1], [1, 0]), "upper < lower"),
        (lambda: scale_to_box(np.zeros((3, 2)), [0, np.nan], [1, 1]), "finite"),
    ],
)
def test_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()
