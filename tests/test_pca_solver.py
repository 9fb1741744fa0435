"""The principal directions' eigensolver: randomized subspace iteration where it converges (5× faster
than the full eigh on a training run's Gram matrix), the full eigh where it does not."""

from __future__ import annotations

import torch

from progress_model.features import subspace_eigenpairs, top_eigenpairs


def psd(n: int, spectrum: torch.Tensor, seed: int = 0) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(n, n, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)))
    return (q * spectrum) @ q.T


def exact(gram: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    evals, evecs = torch.linalg.eigh(gram)
    return evals.flip(0)[:k], evecs.flip(1)[:, :k]


def test_decaying_spectrum_is_solved_by_subspace_iteration_as_eigh_solves_it() -> None:
    """A spectrum that decays like the SPP vectors' (λ_i ∝ i^-1.3): the subspace path answers, and its
    top-k values and span are eigh's."""
    n, k = 1100, 64
    gram = psd(n, torch.arange(1, n + 1, dtype=torch.float64) ** -1.3)
    found = subspace_eigenpairs(gram, k)
    assert found is not None  # converged: the fast path, not the fallback
    lam, u = found
    lam0, u0 = exact(gram, k)
    assert torch.allclose(lam, lam0, rtol=1e-7)
    assert torch.linalg.svdvals(u0.T @ u).min() > 1 - 1e-7  # the same span
    assert torch.allclose(u.T @ u, torch.eye(k, dtype=torch.float64), atol=1e-10)


def test_flat_spectrum_falls_back_to_the_full_eigh() -> None:
    """Eigenvalues evenly spread over [0.5, 1]: each pass separates the top k from the next by a
    factor of about 0.97 only, so the residual check refuses the subspace answer and eigh gives
    the exact one."""
    n, k = 1100, 64
    gram = psd(n, torch.linspace(1.0, 0.5, n, dtype=torch.float64))
    assert subspace_eigenpairs(gram, k) is None
    lam, u = top_eigenpairs(gram, k)
    lam0, u0 = exact(gram, k)
    assert torch.equal(lam, lam0) and torch.equal(u, u0)


def test_small_matrices_use_eigh_and_the_callers_random_stream_is_untouched() -> None:
    gram = psd(200, torch.arange(200, 0, -1, dtype=torch.float64))
    assert subspace_eigenpairs(gram, 64) is None  # n < 8k: eigh is cheap
    big = psd(1100, torch.arange(1, 1101, dtype=torch.float64) ** -1.3)
    torch.manual_seed(5)
    before = torch.rand(3)
    torch.manual_seed(5)
    first = subspace_eigenpairs(big, 64)
    after = torch.rand(3)
    second = subspace_eigenpairs(big, 64)
    assert torch.equal(before, after)  # its own fixed stream
    assert first is not None and second is not None and torch.equal(first[1], second[1])  # repeatable
