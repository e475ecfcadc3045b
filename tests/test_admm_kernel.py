"""The Pallas kernels (run in Pallas's interpreter on the CPU): the step kernel's iterate and
right-hand side are those of the solver's XLA iteration, the norms kernel's those of XLA's
check, and with both the chunks and solutions are the same (those of OSQP); clear refusals."""

import jax.numpy as jnp
import numpy as np
import pytest

from mpc_jax import admm, admm_kernel
from mpc_jax.admm import BlockDiagonal
from mpc_jax.reference_solvers import osqp_solve


def random_chunk(rng, blocks=12, rows=5, cols=3, batch=40, batched=False):
    """A scaled problem and iterate, float32: (kkt_inv, data, rho_vec, bounds, it); A and ρ
    shared or, with ``batched``, one per problem; a quarter of the rows have an infinite lower
    bound, a quarter an infinite upper one."""
    n, m = blocks * cols, blocks * rows
    width = batch if batched else 1

    def f32(a):
        return jnp.asarray(a, jnp.float32)

    root = rng.standard_normal((n, n)) / np.sqrt(n)
    P = root @ root.T / n
    l = -rng.uniform(0.0, 1.0, (m, batch))
    u = rng.uniform(0.0, 1.0, (m, batch))
    l[rng.random(m) < 0.25] = -admm.INFINITY
    u[rng.random(m) < 0.25] = admm.INFINITY
    q = f32(rng.standard_normal((n, batch)))
    scaling = admm._Scaling(f32(rng.uniform(0.5, 2.0, (n, width))),
                            f32(rng.uniform(0.5, 2.0, (m, width))), f32(np.full(width, 0.7)))
    A = BlockDiagonal(f32(rng.standard_normal((blocks, rows, cols, width))))
    data = admm._Data(f32(np.broadcast_to(P, (width, n, n))), A, scaling)
    bounds = admm._Bounds(q, f32(l), f32(u), 0.7 * admm._inf(q), admm._inf(q))
    it = admm._Iterate(f32(rng.standard_normal((n, batch))), f32(rng.standard_normal((m, batch))))
    kkt_inv = f32(np.broadcast_to(np.linalg.inv(P + np.eye(n)), (width, n, n)))
    return kkt_inv, data, f32(rng.uniform(0.1, 2.0, (m, width))), bounds, it


@pytest.mark.parametrize("batched", [False, True])
def test_the_kernel_makes_the_iterate_and_next_right_hand_side_of_the_solvers_step(batched):
    """40 problems in programs of 16 (the last one partly outside the batch), 12 blocks of
    5 × 3, A shared or batched: from the KKT product of the right-hand side, the kernel gives
    ``admm._admm_step``'s new iterate and ``admm._rhs`` of it, to float32 rounding."""
    kkt_inv, data, rho_vec, bounds, it = random_chunk(np.random.default_rng(0), batched=batched)
    settings = admm.Settings()
    want = admm._admm_step(data, kkt_inv, rho_vec, bounds, it, settings)
    want_rhs = admm._rhs(data, rho_vec, bounds, want, settings)
    x_tilde = admm._matmul(kkt_inv, admm._rhs(data, rho_vec, bounds, it, settings))
    (x, v), rhs = admm_kernel.step(x_tilde, data.A.blocks, rho_vec, bounds, it,
                                   alpha=settings.alpha, sigma=settings.sigma, interpret=True,
                                   block=16)
    for got, expected in ((x, want.x), (v, want.v), (rhs, want_rhs)):
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, rtol=0,
                                   atol=1e-6 * float(jnp.abs(expected).max()))


@pytest.mark.parametrize("batched", [False, True])
def test_the_norms_kernel_makes_the_checks_norms_of_xlas_pass(batched):
    """The check's norms of a step (40 problems in programs of 16, a quarter of the rows with
    an infinite bound on one side, A, ρ and the scaling shared or batched): the kernel's are
    XLA's, field by field, to float32 rounding."""
    kkt_inv, data, rho_vec, bounds, it = random_chunk(np.random.default_rng(3), batched=batched)
    after = admm._admm_step(data, kkt_inv, rho_vec, bounds, it, admm.Settings())
    Px = admm._matmul(data.P, after.x)
    want = admm._step_norms(data, rho_vec, bounds, it, after, Px)
    got = admm_kernel.norms(Px, data.A.blocks, data.scaling, rho_vec, bounds, it, after,
                            infinity=admm.INFINITY, interpret=True, block=16)
    assert got.shape == (admm_kernel.NORMS, 40) == (len(want), 40)
    assert admm._Norms._fields[:admm_kernel.NORMS] == admm_kernel.NORM_FIELDS
    for name, values, expected in zip(admm_kernel.NORM_FIELDS, got, want,
                                      strict=True):
        assert np.all(np.isfinite(expected)), name
        np.testing.assert_allclose(values, expected, rtol=0,
                                   atol=1e-6 * float(jnp.abs(expected).max()), err_msg=name)


def test_a_chunk_with_the_kernel_is_the_chunk_of_xla_iterations():
    """Ten iterations of which the first three take effect, for the running problems only:
    the same iterate and the same check norms with the kernel as with XLA's iterations."""
    kkt_inv, data, rho_vec, bounds, it = random_chunk(np.random.default_rng(1))
    settings = admm.Settings(check_termination=10, adaptive_rho_interval=10)
    running = jnp.arange(40) % 5 != 0
    chunks = [admm._chunk(data, kkt_inv, rho_vec, bounds, it, running, jnp.int32(3), settings,
                          kernel) for kernel in (False, True)]
    (plain, plain_norms), (kernel, kernel_norms) = chunks
    np.testing.assert_array_equal(kernel.x[:, ~np.asarray(running)],
                                  it.x[:, ~np.asarray(running)])
    for got, want in ((kernel.x, plain.x), (kernel.v, plain.v)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * float(jnp.abs(want).max()))
    for name, got, want in zip(admm._Norms._fields, kernel_norms, plain_norms, strict=True):
        scale = max(1.0, float(jnp.abs(want).max()))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * scale, err_msg=name)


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


def test_with_the_kernels_infeasible_and_unbounded_qps_get_their_certificates():
    """Friction pyramids (16 blocks of 5 × 3) in shared mode: two QPs whose first block also
    asks f_z ≤ −1 (with |f_x| ≤ 0.6 f_z, primal infeasible), two with no cost on the first f_z
    and a negative linear one (the pyramid's axis is a ray: unbounded), two feasible. The
    kernels' checks give each its status at the check XLA's do."""
    rng = np.random.default_rng(4)
    blocks, rows, cols = 16, 5, 3
    n = blocks * cols
    block = np.array([[1, 0, -0.6], [-1, 0, -0.6], [0, 1, -0.6], [0, -1, -0.6], [0, 0, 1.0]])
    A = BlockDiagonal(jnp.asarray(np.broadcast_to(block, (blocks, rows, cols)), jnp.float32))
    P = np.eye(n)
    P[2, 2] = 0.0                                        # the first block's f_z costs nothing
    q = rng.standard_normal((6, n))
    q[:, 2] = [1.0, 1.0, 1.0, 1.0, -1.0, -1.0]
    l = np.tile(np.r_[[-np.inf] * 4, 0.0], (6, blocks))
    u = np.tile(np.r_[[0.0] * 4, 2.0], (6, blocks))
    u[:, 4] = [2.0, 2.0, -1.0, -1.0, np.inf, np.inf]
    l[2:4, 4] = -np.inf
    want = [admm.Status.SOLVED] * 2 + [admm.Status.PRIMAL_INFEASIBLE] * 2 + [
        admm.Status.DUAL_INFEASIBLE] * 2
    f32 = [np.asarray(a, np.float32) for a in (P, q, l, u)]
    solutions = [admm.solve(f32[0], f32[1], A, f32[2], f32[3], iteration_kernel=kernel,
                            max_iter=2000) for kernel in ("pallas", "xla")]
    for solution in solutions:
        np.testing.assert_array_equal(solution.status, want)
    np.testing.assert_array_equal(solutions[0].iterations, solutions[1].iterations)


def test_the_kernel_is_refused_where_it_cannot_run_and_auto_falls_back():
    rng = np.random.default_rng(2)
    P = np.eye(48, dtype=np.float32)
    q = rng.standard_normal((4, 48)).astype(np.float32)
    l, u = -np.ones(80, np.float32), np.ones(80, np.float32)
    blocks = BlockDiagonal(jnp.ones((16, 5, 3), jnp.float32))
    dense = np.asarray(blocks.todense()).copy()
    dense[0, -1] = 1.0                                               # no block structure
    with pytest.raises(ValueError, match="dense"):
        admm.solve(P, q, jnp.asarray(dense), l, u, iteration_kernel="pallas")
    with pytest.raises(ValueError, match="iteration_kernel"):
        admm.Settings(iteration_kernel="triton")
    # 'auto' off a GPU: the XLA iterations, the same result as asking for them.
    auto = admm.solve(P, q, blocks, l, u, iteration_kernel="auto")
    plain = admm.solve(P, q, blocks, l, u, iteration_kernel="xla")
    np.testing.assert_array_equal(auto.x, plain.x)


def test_auto_runs_the_kernel_on_a_gpu_only_for_large_block_diagonal_levels(monkeypatch):
    """'auto' picks the kernel for a level of at least ``LARGE_BATCH`` problems with a
    block-diagonal float32 A on a GPU, and XLA's iterations for a smaller level, a dense A or
    another device; 'pallas' and 'xla' pick what they name."""
    shared = admm._Data(None, BlockDiagonal(jnp.ones((16, 5, 3, 1), jnp.float32)), None)
    dense = admm._Data(None, jnp.ones((1, 80, 48), jnp.float32), None)
    auto, xla, pallas = (admm.Settings(iteration_kernel=k) for k in ("auto", "xla", "pallas"))
    large = admm.LARGE_BATCH
    assert not admm._use_kernel(auto, shared, large)                  # this CPU
    monkeypatch.setattr(admm.jax, "default_backend", lambda: "gpu")
    assert admm._use_kernel(auto, shared, large)
    assert not admm._use_kernel(auto, shared, large - 1)
    assert not admm._use_kernel(auto, dense, large)
    assert not admm._use_kernel(xla, shared, large)
    assert admm._use_kernel(pallas, shared, 1)


def test_the_kernel_refuses_float64():
    import jax

    with jax.enable_x64(True):
        blocks = BlockDiagonal(jnp.ones((16, 5, 3), jnp.float64))
        with pytest.raises(ValueError, match="float64"):
            admm.solve(np.eye(48), np.ones((2, 48)), blocks, -np.ones(80), np.ones(80),
                       iteration_kernel="pallas")


def test_the_kernel_benchmark_times_both_iterations_on_the_same_qps():
    """`bench all`'s comparison on 40 rollout QPs, the kernel in Pallas's interpreter: both
    solve the same QPs to the same P̃ (to float32 rounding) in the same iterations."""
    from mcts_gait import bench_qp
    from mpc_jax.mpc import MPCSetup

    (row,) = bench_qp.iteration_kernels(MPCSetup(), batches=(40,), repeats=1)
    assert row["batch"] == 40 and row["xla_qps_per_s"] > 0 and row["pallas_qps_per_s"] > 0
    assert row["speedup"] > 0
    assert row["cost_difference_max"] < 1e-3 and row["iterations_difference_max"] <= 10
