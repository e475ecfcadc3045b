"""The ADMM iterations as one Pallas kernel (run in Pallas's interpreter on the CPU): the same
iterates as the solver's XLA iterations, the same solutions as OSQP, and clear refusals."""

import jax.numpy as jnp
import numpy as np
import pytest

from mpc_jax import admm, admm_kernel
from mpc_jax.admm import BlockDiagonal
from mpc_jax.reference_solvers import osqp_solve


def random_chunk(rng, blocks=16, rows=5, cols=3, batch=40):
    """A scaled shared-mode iterate: (kkt_inv, blocks, rho_vec, q, l, u, x, v), float32."""
    n, m = blocks * cols, blocks * rows
    root = rng.standard_normal((n, n)) / np.sqrt(n)

    def f32(a):
        return jnp.asarray(a, jnp.float32)

    return (f32(root @ root.T / n)[None], f32(rng.standard_normal((blocks, rows, cols, 1))),
            f32(rng.uniform(0.1, 2.0, (m, 1))), f32(rng.standard_normal((n, batch))),
            f32(-rng.uniform(0.0, 1.0, (m, batch))), f32(rng.uniform(0.0, 1.0, (m, batch))),
            f32(rng.standard_normal((n, batch))), f32(rng.standard_normal((m, batch))))


@pytest.mark.parametrize("active", [10, 3])
def test_the_kernel_runs_the_iterations_of_the_solver(active):
    """10 iterations of 40 problems in programs of 16 (the last one partly outside the batch):
    the iterate after 9 and after 10 iterations, of which the first ``active`` take effect, are
    ``admm._admm_step``'s to float32 rounding."""
    kkt_inv, blocks, rho_vec, q, l, u, x, v = random_chunk(np.random.default_rng(0))
    settings = admm.Settings()
    data = admm._Data(None, BlockDiagonal(blocks), None)
    bounds = admm._Bounds(q, l, u, None)
    iterates = [admm._Iterate(x, v)]
    for _ in range(10):
        iterates.append(admm._admm_step(data, kkt_inv, rho_vec, bounds, iterates[-1], settings))
    before, after = admm_kernel.iterate(kkt_inv, blocks, rho_vec, q, l, u, x, v,
                                        jnp.int32(active), steps=10, alpha=settings.alpha,
                                        sigma=settings.sigma, interpret=True, block=16)
    for got, want in ((before, iterates[min(active, 9)]), (after, iterates[active])):
        for got_part, want_part in zip(got, want, strict=True):
            scale = float(jnp.abs(want_part).max())
            np.testing.assert_allclose(got_part, want_part, rtol=0, atol=2e-6 * scale)
    assert not np.allclose(after[0], iterates[active - 1].x, atol=1e-3)


def test_a_solve_with_the_kernel_meets_osqps_optimum():
    """24 shared-mode QPs with friction-pyramid-like blocks (16 blocks of 5 × 3, a box on every
    row), solved with the kernel: each optimum within the tolerance of OSQP's."""
    rng = np.random.default_rng(1)
    blocks, rows, cols = 16, 5, 3
    n = blocks * cols
    root = rng.standard_normal((n, n)) / np.sqrt(n)
    P = root @ root.T + 0.1 * np.eye(n)
    block = np.array([[1, 0, -0.6], [-1, 0, -0.6], [0, 1, -0.6], [0, -1, -0.6], [0, 0, 1.0]])
    A = BlockDiagonal(jnp.asarray(np.broadcast_to(block, (blocks, rows, cols)), jnp.float32))
    dense = np.kron(np.eye(blocks), block)
    q = rng.standard_normal((24, n)) * 5.0
    l = np.tile(np.r_[[-np.inf] * 4, 0.0], blocks)
    u = np.tile(np.r_[[0.0] * 4, 2.0], blocks)
    settings = dict(eps_abs=1e-5, eps_rel=1e-5, max_iter=4000, check_termination=10,
                    adaptive_rho_interval=10)
    f32 = [np.asarray(a, np.float32) for a in (P, q, l, u)]
    kernel = admm.solve(f32[0], f32[1], A, f32[2], f32[3], iteration_kernel="pallas", **settings)
    plain = admm.solve(f32[0], f32[1], A, f32[2], f32[3], iteration_kernel="xla", **settings)
    assert np.all(np.asarray(kernel.status) == admm.Status.SOLVED)
    for i in range(len(q)):
        reference = osqp_solve(P, q[i], dense, l, u, eps_abs=1e-8, eps_rel=1e-8, max_iter=20000)
        assert reference.status == "solved"
        scale = max(1.0, abs(reference.objective))
        assert abs(float(kernel.objective[i]) - reference.objective) <= 2e-3 * scale
        assert abs(float(kernel.objective[i]) - float(plain.objective[i])) <= 2e-3 * scale


def test_the_kernel_is_refused_where_it_cannot_run_and_auto_falls_back():
    rng = np.random.default_rng(2)
    P = np.eye(48, dtype=np.float32)
    q = rng.standard_normal((4, 48)).astype(np.float32)
    l, u = -np.ones(80, np.float32), np.ones(80, np.float32)
    few = BlockDiagonal(jnp.ones((8, 10, 6), jnp.float32))          # 8 blocks: too few
    with pytest.raises(ValueError, match="8 blocks"):
        admm.solve(P, q, few, l, u, iteration_kernel="pallas")
    dense = np.asarray(BlockDiagonal(jnp.ones((16, 5, 3), jnp.float32)).todense()).copy()
    dense[0, -1] = 1.0                                               # no block structure
    with pytest.raises(ValueError, match="dense"):
        admm.solve(P, q, jnp.asarray(dense), l, u, iteration_kernel="pallas")
    with pytest.raises(ValueError, match="iteration_kernel"):
        admm.Settings(iteration_kernel="triton")
    # 'auto' off a GPU: the XLA iterations, the same result as asking for them.
    auto = admm.solve(P, q, few, l, u)
    plain = admm.solve(P, q, few, l, u, iteration_kernel="xla")
    np.testing.assert_array_equal(auto.x, plain.x)
