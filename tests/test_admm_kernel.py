"""The ADMM iterations as one Pallas kernel (run in Pallas's interpreter on the CPU): the same
iterates as the solver's XLA iterations, the same solutions as OSQP, and clear refusals."""

import jax.numpy as jnp
import numpy as np
import pytest

from mpc_jax import admm, admm_kernel
from mpc_jax.admm import BlockDiagonal
from mpc_jax.reference_solvers import osqp_solve


def random_chunk(rng, blocks=16, rows=5, cols=3, batch=40):
    """A scaled shared-mode problem and iterate, float32: (kkt_inv, data, rho_vec, bounds, it);
    a quarter of the rows have an infinite lower bound, a quarter an infinite upper one."""
    n, m = blocks * cols, blocks * rows

    def f32(a):
        return jnp.asarray(a, jnp.float32)

    root = rng.standard_normal((n, n)) / np.sqrt(n)
    P = root @ root.T / n
    l = -rng.uniform(0.0, 1.0, (m, batch))
    u = rng.uniform(0.0, 1.0, (m, batch))
    l[rng.random(m) < 0.25] = -admm.INFINITY
    u[rng.random(m) < 0.25] = admm.INFINITY
    q = f32(rng.standard_normal((n, batch)))
    scaling = admm._Scaling(f32(rng.uniform(0.5, 2.0, (n, 1))), f32(rng.uniform(0.5, 2.0, (m, 1))),
                            f32([0.7]))
    A = BlockDiagonal(f32(rng.standard_normal((blocks, rows, cols, 1))))
    data = admm._Data(f32(P)[None], A, scaling)
    bounds = admm._Bounds(q, f32(l), f32(u), 0.7 * admm._inf(q), admm._inf(q))
    it = admm._Iterate(f32(rng.standard_normal((n, batch))), f32(rng.standard_normal((m, batch))))
    return (f32(np.linalg.inv(P + np.eye(n)))[None], data, f32(rng.uniform(0.1, 2.0, (m, 1))),
            bounds, it)


@pytest.mark.parametrize("active, reread", [(10, False), (3, True)])
def test_the_kernel_runs_the_iterations_and_the_norms_of_the_solver(active, reread, monkeypatch):
    """10 iterations of 40 problems in programs of 16 (the last one partly outside the batch),
    of which the first ``active`` take effect and only for the running problems: the new
    iterate and the 19 norms of the check are ``admm``'s XLA ones to float32 rounding, with
    the KKT inverse read once or at every iteration (``reread``)."""
    kkt_inv, data, rho_vec, bounds, it = random_chunk(np.random.default_rng(0))
    settings = admm.Settings()
    running = jnp.arange(40) % 5 != 0
    # The reference computes the two products it otherwise skips where no problem needs them.
    monkeypatch.setattr(admm, "_unless_needed", lambda needed, norm, like: norm())
    iterates = [it]
    for _ in range(10):
        iterates.append(admm._admm_step(data, kkt_inv, rho_vec, bounds, iterates[-1], settings))
    before, after = iterates[min(active, 9)], iterates[active]
    want_it = admm._masked(running, after, it)
    want_norms = admm._norms(data, rho_vec, bounds, before, after, settings)
    (x, v), norms = admm_kernel.chunk(kkt_inv, data, rho_vec, bounds, it, running,
                                      jnp.int32(active), steps=10, alpha=settings.alpha,
                                      sigma=settings.sigma, eps_dual_inf=settings.eps_dual_inf,
                                      interpret=True, block=16, reread=reread)
    for got, want in ((x, want_it.x), (v, want_it.v)):
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6 * float(jnp.abs(want).max()))
    np.testing.assert_array_equal(x[:, ~np.asarray(running)], it.x[:, ~np.asarray(running)])
    assert norms.shape == (len(admm._Norms._fields), 40)
    for name, got, want in zip(admm._Norms._fields, norms, want_norms, strict=True):
        scale = max(1.0, float(jnp.abs(want).max()))
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * scale, err_msg=name)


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
    auto = admm.solve(P, q, few, l, u, iteration_kernel="auto")
    plain = admm.solve(P, q, few, l, u, iteration_kernel="xla")
    np.testing.assert_array_equal(auto.x, plain.x)


def test_the_tuning_benchmark_times_each_choice_and_reports_the_ones_that_fail():
    """`bench all`'s kernel tuning on 40 rollout QPs in Pallas's interpreter: each tuning that
    runs gives XLA's iterate to float32 rounding of these ill-conditioned problems (the
    solver's own scaling and factorisation), one the CPU has no dot for is reported with its
    error, and a malformed tuning name is refused."""
    from mcts_gait import bench_qp
    from mpc_jax.mpc import MPCSetup

    report = bench_qp.kernel_tuning(MPCSetup(), batch=40, repeats=1, interpret=True,
                                    tunings=("highest:16:4", "highest:16:4:reread",
                                             "TF32_TF32_F32_X3:16:4"))
    timed, failed = report["rows"][:2], report["rows"][2]
    for row in timed:
        assert row["us"] > 0 and row["speedup_over_xla"] > 0
        assert row["iterate_difference"] < 1e-2 and row["primal_norm_difference"] < 1e-2
    assert "TF32_TF32_F32_X3" in failed["error"] and "us" not in failed
    assert report["best"] in ("highest:16:4", "highest:16:4:reread")
    with pytest.raises(ValueError, match="precision:block:warps"):
        bench_qp.kernel_tuning_keywords("highest:16:4:fast")
