import pytest
import torch

from crfstereo.crf import (
    FullCompatibility,
    ToeplitzCompatibility,
    apply_compatibility,
    paper_compatibility,
    toeplitz_matrix,
)
from crfstereo.errors import InputError


def test_paper_rule():
    mu = paper_compatibility(12)
    for i in range(12):
        for j in range(12):
            expected = -1 + 0.2 * abs(i - j) if abs(i - j) <= 4 else 0.0
            assert mu[i, j].item() == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("num_labels", [5, 40, 260])
def test_toeplitz_equals_full_with_the_same_matrix(num_labels):
    torch.manual_seed(0)
    toeplitz = ToeplitzCompatibility(6, initial=torch.randn(7))
    full = FullCompatibility(num_labels, initial=toeplitz.as_matrix(num_labels).detach())
    message = torch.rand(3, 50, num_labels)
    torch.testing.assert_close(toeplitz(message), full(message), rtol=1e-5, atol=1e-5)
    reference = torch.einsum("ab,nmb->nma", toeplitz_matrix(toeplitz.prior, num_labels), message)
    torch.testing.assert_close(toeplitz(message), reference, rtol=1e-5, atol=1e-5)


def test_toeplitz_default_is_the_paper_matrix():
    torch.testing.assert_close(ToeplitzCompatibility(4).as_matrix(30), paper_compatibility(30))
    torch.testing.assert_close(FullCompatibility(30).matrix.detach(), paper_compatibility(30))


def test_gradcheck_toeplitz_prior():
    message = torch.rand(2, 4, 45, dtype=torch.float64)
    prior = torch.randn(4, dtype=torch.float64, requires_grad=True)
    from crfstereo.crf.compatibility import banded_compatibility

    assert torch.autograd.gradcheck(lambda p: banded_compatibility(message, p, block=8), (prior,))


def test_bad_input():
    with pytest.raises(InputError, match=r"expected a \(4, 4\) compatibility"):
        apply_compatibility(torch.rand(2, 4), torch.rand(3, 3))
    with pytest.raises(InputError, match="max_offset >= 0"):
        ToeplitzCompatibility(-1)
    with pytest.raises(InputError, match="num_labels >= 1"):
        paper_compatibility(0)
