"""The batched ADMM solver against OSQP and Clarabel, and its statuses, batching and dtypes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from osqp.interface import OSQPException

from mpc_jax import admm
from mpc_jax.reference_solvers import clarabel_solve, osqp_solve
from tests.qp_problems import dual_infeasible_qp, primal_infeasible_qp, random_feasible_qp

# (n, m) of the random general QPs; 50 problems of each, solved as one batch.
SIZES = [(4, 6), (10, 14), (24, 16), (40, 60)]
PER_SIZE = 50
TIGHT = dict(eps_abs=1e-7, eps_rel=1e-7, max_iter=20000)


def stack(problems):
    return [np.stack(parts) for parts in zip(*problems, strict=True)]


def violation(A, x, l, u):
    Ax = A @ x
    return float(np.max(np.maximum(l - Ax, 0.0) + np.maximum(Ax - u, 0.0)))


@pytest.mark.parametrize("n, m", SIZES)
def test_random_qps_agree_with_osqp_and_clarabel(n, m):
    rng = np.random.default_rng(1000 + n)
    problems = [random_feasible_qp(rng, n, m) for _ in range(PER_SIZE)]
    P, q, A, l, u = stack(problems)
    with jax.enable_x64(True):
        sol = admm.solve(P, q, A, l, u, **TIGHT)
        assert sol.x.dtype == jnp.float64
    assert np.all(np.asarray(sol.status) == admm.Status.SOLVED)
    for i, (Pi, qi, Ai, li, ui) in enumerate(problems):
        x = np.asarray(sol.x[i])
        clarabel = clarabel_solve(Pi, qi, Ai, li, ui)
        osqp = osqp_solve(Pi, qi, Ai, li, ui, eps_abs=1e-7, eps_rel=1e-7, max_iter=20000)
        assert clarabel.status == "solved" and osqp.status == "solved"
        objective = 0.5 * x @ Pi @ x + qi @ x
        assert objective == pytest.approx(float(sol.objective[i]), rel=1e-9, abs=1e-9)
        for reference in (clarabel, osqp):
            assert abs(objective - reference.objective) <= 1e-3 * max(1.0, abs(reference.objective))
        assert violation(Ai, x, li, ui) <= 1e-5


def test_float32_agrees_with_clarabel():
    rng = np.random.default_rng(7)
    problems = [random_feasible_qp(rng, 10, 14) for _ in range(PER_SIZE)]
    P, q, A, l, u = stack(problems)
    sol = admm.solve(*(a.astype(np.float32) for a in (P, q, A, l, u)), eps_abs=1e-4,
                     eps_rel=1e-4)
    assert sol.x.dtype == jnp.float32
    assert np.mean(np.asarray(sol.status) == admm.Status.SOLVED) >= 0.95
    for i, problem in enumerate(problems):
        if int(sol.status[i]) != admm.Status.SOLVED:
            continue
        reference = clarabel_solve(*problem)
        assert abs(float(sol.objective[i]) - reference.objective) <= 1e-3 * max(
            1.0, abs(reference.objective))
        assert violation(problem[2], np.asarray(sol.x[i], np.float64), problem[3],
                         problem[4]) <= 1e-3


def test_infeasible_and_unbounded_statuses_and_finite_outputs():
    rng = np.random.default_rng(3)
    infeasible = [primal_infeasible_qp(rng, 8, 10) for _ in range(10)]
    unbounded = [dual_infeasible_qp(rng, 8) for _ in range(10)]
    for problems, status, name in ((infeasible, admm.Status.PRIMAL_INFEASIBLE,
                                    "primal_infeasible"),
                                   (unbounded, admm.Status.DUAL_INFEASIBLE, "dual_infeasible")):
        with jax.enable_x64(True):
            sol = admm.solve(*stack(problems))
        assert list(np.asarray(sol.status)) == [status] * len(problems)
        for field in (sol.x, sol.y, sol.z, sol.objective, sol.prim_res, sol.dual_res):
            assert np.all(np.isfinite(np.asarray(field)))
        for problem in problems:
            assert osqp_solve(*problem).status == name
            assert clarabel_solve(*problem).status == name


def test_without_the_certificates_infeasible_qps_run_to_max_iter_and_the_rest_is_unchanged():
    """``detect_infeasibility=False`` skips only OSQP's certificates: the infeasible and the
    unbounded QPs above end at max_iter with finite outputs, and feasible QPs take the same
    iterations to the same solution as with the certificates."""
    rng = np.random.default_rng(3)
    for problems in ([primal_infeasible_qp(rng, 8, 10) for _ in range(5)],
                     [dual_infeasible_qp(rng, 8) for _ in range(5)]):
        with jax.enable_x64(True):
            sol = admm.solve(*stack(problems), max_iter=300, detect_infeasibility=False)
        assert admm.status_name(sol.status).tolist() == ["max_iter_reached"] * 5
        assert np.all(np.asarray(sol.iterations) == 300)
        for field in (sol.x, sol.y, sol.z, sol.objective, sol.prim_res, sol.dual_res):
            assert np.all(np.isfinite(np.asarray(field)))
    feasible = stack([random_feasible_qp(rng, 10, 14) for _ in range(PER_SIZE)])
    with jax.enable_x64(True):
        with_them, without = (admm.solve(*feasible, **TIGHT, detect_infeasibility=detect)
                              for detect in (True, False))
    assert np.all(np.asarray(without.status) == admm.Status.SOLVED)
    np.testing.assert_array_equal(np.asarray(without.iterations), np.asarray(with_them.iterations))
    np.testing.assert_allclose(np.asarray(without.x), np.asarray(with_them.x), rtol=1e-12,
                               atol=1e-12)


def test_non_finite_input_and_crossed_bounds_give_statuses():
    rng = np.random.default_rng(4)
    P, q, A, l, u = stack([random_feasible_qp(rng, 5, 4) for _ in range(4)])
    P[0, 0, 0] = np.nan
    q[1, 2] = np.inf
    l[2, 0], u[2, 0] = 1.0, 0.0
    sol = admm.solve(P, q, A, l, u)
    assert admm.status_name(sol.status).tolist() == [
        "non_finite_input", "non_finite_input", "primal_infeasible", "solved"]
    assert np.all(np.isfinite(np.asarray(sol.x)))
    assert np.all(np.isfinite(np.asarray(sol.y)))


def test_non_convex_cost_is_detected_with_finite_outputs():
    """P with a negative eigenvalue: the KKT factorisation fails, as OSQP reports non-convex."""
    rng = np.random.default_rng(5)
    P, q, A, l, u = stack([random_feasible_qp(rng, 6, 8) for _ in range(3)])
    P[1] -= 50.0 * np.eye(6)                          # far from positive semidefinite
    sol = admm.solve(P, q, A, l, u)
    assert admm.status_name(sol.status).tolist() == ["solved", "non_convex", "solved"]
    assert int(sol.iterations[1]) == 0
    for field in (sol.x, sol.y, sol.z, sol.objective, sol.prim_res, sol.dual_res):
        assert np.all(np.isfinite(np.asarray(field)))
    with pytest.raises(OSQPException) as refused:     # OSQP_NONCVX_ERROR at its setup
        osqp_solve(P[1], q[1], A[1], l[1], u[1])
    assert refused.value.args[0] == 4
    shared = admm.solve(P[1], q, A[1], l, u)          # shared P and A: the whole batch
    assert admm.status_name(shared.status).tolist() == ["non_convex"] * 3
    assert np.all(np.isfinite(np.asarray(shared.x)))


def test_non_finite_warm_start_starts_cold_and_wrong_shapes_are_errors():
    rng = np.random.default_rng(6)
    P, q, A, l, u = stack([random_feasible_qp(rng, 5, 4) for _ in range(3)])
    cold = admm.solve(P, q, A, l, u)
    x0 = np.asarray(cold.x).copy()
    x0[1, 0] = np.nan
    y0 = np.asarray(cold.y).copy()
    y0[2, 1] = np.inf
    warm = admm.solve(P, q, A, l, u, warm_start=(x0, y0))
    assert np.all(np.asarray(warm.status) == admm.Status.SOLVED)
    assert np.all(np.isfinite(np.asarray(warm.x)))
    # Problems 1 and 2 ran exactly as the cold solve; problem 0 started at its solution.
    np.testing.assert_array_equal(warm.iterations[1:], cold.iterations[1:])
    np.testing.assert_allclose(warm.x[1:], cold.x[1:], rtol=1e-6, atol=1e-7)
    assert int(warm.iterations[0]) < int(cold.iterations[0])
    with pytest.raises(ValueError, match=r"warm_start x must have shape \[\.\.\., 5\]"):
        admm.solve(P, q, A, l, u, warm_start=(x0[:, :4], None))
    with pytest.raises(ValueError, match="warm_start y must broadcast"):
        admm.solve(P, q, A, l, u, warm_start=(x0, y0[:2]))
    with pytest.raises(ValueError, match="warm_start must be a pair"):
        admm.solve(P, q, A, l, u, warm_start=x0)
    with pytest.raises(ValueError, match="q must be an array, got None"):
        admm.solve(P, None, A, l, u)


def test_shape_errors_are_explicit():
    P, q, A, l, u = random_feasible_qp(np.random.default_rng(0), 3, 2)
    with pytest.raises(ValueError, match="P must have shape"):
        admm.solve(P[:2], q, A, l, u)
    with pytest.raises(ValueError, match="A must have shape"):
        admm.solve(P, q, A[:, :2], l, u)
    with pytest.raises(ValueError, match="l must have shape"):
        admm.solve(P, q, A, l[:-1], u)
    with pytest.raises(ValueError, match="do not broadcast"):
        admm.solve(P, np.zeros((2, 3)), A, np.zeros((3,) + l.shape) - 1, u)
    with pytest.raises(ValueError, match="alpha"):
        admm.solve(P, q, A, l, u, alpha=2.5)
    with pytest.raises(ValueError, match="matmul_precision must be .*DotAlgorithmPreset"):
        admm.solve(P, q, A, l, u, matmul_precision="BF16_X3")
    with pytest.raises(ValueError, match=r"large_tail_fraction must lie in \[0, 1\)"):
        admm.solve(P, q, A, l, u, large_tail_fraction=1.0)


def test_a_dot_algorithm_preset_runs_the_products_it_names():
    """'F32_F32_F32' names full float32 products: the solve is 'highest''s; a preset the
    platform lacks is an error from JAX, not a silent fallback."""
    rng = np.random.default_rng(3)
    P, q, A, l, u = (a.astype(np.float32) for a in stack(
        [random_feasible_qp(rng, 10, 14) for _ in range(8)]))
    highest = admm.solve(P, q, A, l, u, matmul_precision="highest")
    preset = admm.solve(P, q, A, l, u, matmul_precision="F32_F32_F32")
    np.testing.assert_allclose(np.asarray(preset.x), np.asarray(highest.x), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(preset.iterations), np.asarray(highest.iterations))
    if jax.devices()[0].platform == "cpu":
        with pytest.raises(Exception, match="TF32_TF32_F32_X3"):
            admm.solve(P, q, A, l, u, matmul_precision="TF32_TF32_F32_X3")


def test_batched_mode_equals_unbatched_and_shared_mode_meets_tolerances():
    rng = np.random.default_rng(5)
    problems = [random_feasible_qp(rng, 6, 5) for _ in range(6)]
    P, q, A, l, u = stack(problems)
    with jax.enable_x64(True):
        batched = admm.solve(P, q, A, l, u)
        for i, problem in enumerate(problems):
            single = admm.solve(*problem)
            np.testing.assert_allclose(batched.x[i], single.x, rtol=1e-9, atol=1e-9)
            assert int(batched.iterations[i]) == int(single.iterations)
        # Shared P and A, batched q, l, u: one factorisation for the batch.
        shared = admm.solve(P[0], q, A[0], l, u, **TIGHT)
        for i in range(len(problems)):
            alone = admm.solve(P[0], q[i], A[0], l[i], u[i], **TIGHT)
            assert float(shared.objective[i]) == pytest.approx(float(alone.objective), rel=1e-5,
                                                                abs=1e-5)
    # Leading batch dimensions broadcast and come back in the same shape.
    grid = admm.solve(P[0], q.reshape(2, 3, -1), A[0], l[0], u[0])
    assert grid.x.shape == (2, 3, 6) and grid.status.shape == (2, 3)


def test_tail_batches_at_every_level_return_what_the_whole_batch_would():
    """512 shared-mode problems: the slowest 64, then the slowest 8 of those, run as batches of
    their own (two tail levels); with ρ fixed every problem's iterations and solution are those
    of the batch run to the end without tails."""
    rng = np.random.default_rng(10)
    P, _, A, l, u = random_feasible_qp(rng, 6, 5)
    q = rng.normal(size=(512, 6)) * rng.uniform(0.1, 30.0, size=(512, 1))
    settings = dict(adaptive_rho=False, eps_abs=1e-6, eps_rel=1e-6, max_iter=5000)
    with jax.enable_x64(True):
        whole = admm.solve(P, q, A, l, u, tail_fraction=0.0, **settings)
        tails = admm.solve(P, q, A, l, u, tail_fraction=0.125, **settings)
    iterations = np.asarray(whole.iterations)
    assert np.all(np.asarray(whole.status) == admm.Status.SOLVED)
    assert np.sort(iterations)[-8] > np.sort(iterations)[-64] > np.median(iterations)
    np.testing.assert_array_equal(tails.iterations, iterations)
    np.testing.assert_array_equal(tails.status, whole.status)
    np.testing.assert_allclose(tails.x, whole.x, rtol=1e-9, atol=1e-9)


def test_a_large_batch_splits_off_halves_and_returns_what_the_whole_batch_would():
    """``LARGE_BATCH`` shared-mode problems: tails of half the batch (``large_tail_fraction``),
    then a level below ``LARGE_BATCH`` with ``tail_fraction``; with ρ fixed every problem's
    iterations and solution are those of the batch run to the end without tails."""
    rng = np.random.default_rng(11)
    P, _, A, l, u = random_feasible_qp(rng, 6, 5)
    batch = admm.LARGE_BATCH
    q = rng.normal(size=(batch, 6)) * rng.uniform(0.1, 30.0, size=(batch, 1))
    settings = dict(adaptive_rho=False, eps_abs=1e-6, eps_rel=1e-6, max_iter=5000)
    with jax.enable_x64(True):
        whole = admm.solve(P, q, A, l, u, tail_fraction=0.0, large_tail_fraction=0.0, **settings)
        tails = admm.solve(P, q, A, l, u, tail_fraction=0.125, large_tail_fraction=0.5,
                           **settings)
    iterations = np.asarray(whole.iterations)
    assert np.all(np.asarray(whole.status) == admm.Status.SOLVED)
    assert np.sort(iterations)[-batch // 16] > np.median(iterations)
    np.testing.assert_array_equal(tails.iterations, iterations)
    np.testing.assert_allclose(tails.x, whole.x, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("size, share", [(1, 1.0), (7, 0.0), (512, 0.5), (1920, 0.1)])
def test_the_stable_partition_is_the_stable_sort_that_puts_the_chosen_first(size, share):
    """``stable_partition`` against numpy's stable argsort: a permutation, the chosen entries
    first and each group in its order (none, all and some chosen)."""
    first = np.random.default_rng(size).random(size) < share
    order = np.asarray(jax.jit(admm.stable_partition)(jnp.asarray(first)))
    np.testing.assert_array_equal(order, np.argsort(~first, kind="stable"))


@pytest.mark.parametrize("max_iter", [23, 25])
def test_the_iteration_cap_holds_whether_or_not_it_ends_a_whole_check_interval(max_iter):
    """With tolerances no problem meets and ρ fixed, every problem runs exactly max_iter
    iterations, reports MAX_ITER_REACHED and ends where checking after every iteration ends:
    23 ends inside an interval of 5 (a partial last chunk), 25 on one (every chunk whole)."""
    rng = np.random.default_rng(11)
    P, _, A, l, u = random_feasible_qp(rng, 6, 5)
    q = rng.normal(size=(16, 6))
    settings = dict(eps_abs=1e-14, eps_rel=1e-14, adaptive_rho=False, tail_fraction=0.0,
                    max_iter=max_iter)
    with jax.enable_x64(True):
        chunked = admm.solve(P, q, A, l, u, check_termination=5, **settings)
        every = admm.solve(P, q, A, l, u, check_termination=1, **settings)
        shorter = admm.solve(P, q, A, l, u, check_termination=5, **dict(settings, max_iter=20))
    np.testing.assert_array_equal(chunked.iterations, max_iter)
    assert np.all(np.asarray(chunked.status) == admm.Status.MAX_ITER_REACHED)
    np.testing.assert_allclose(chunked.x, every.x, rtol=1e-12, atol=1e-12)
    assert not np.allclose(chunked.x, shorter.x, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("shared", [False, True])
def test_reported_residuals_are_those_of_the_returned_solution(shared):
    """prim_res and dual_res are ‖Ax − z‖∞ and ‖Px + q + Aᵀy‖∞ of the returned x, y, z
    (recomputed in numpy), for problems stopped at the iteration cap (ρ adapted on the way, a
    tail split off) and for converged ones; a problem stopped before its first check reports
    zeros."""
    rng = np.random.default_rng(12)
    problems = [random_feasible_qp(rng, 10, 14) for _ in range(40)]
    P, q, A, l, u = stack(problems)
    if shared:   # one feasible set, a cost per problem
        P, A, l, u = P[0], A[0], l[0], u[0]
        q = rng.normal(size=q.shape) * rng.uniform(0.1, 30.0, size=(len(problems), 1))
    q[0, 0] = np.nan
    with jax.enable_x64(True):
        sol = admm.solve(P, q, A, l, u, max_iter=60, check_termination=5,
                         adaptive_rho_interval=10, tail_fraction=0.25)
    status = admm.status_name(sol.status)
    assert status[0] == "non_finite_input"
    assert 5 <= np.sum(status == "solved") and 5 <= np.sum(status == "max_iter_reached")
    assert float(sol.prim_res[0]) == 0.0 and float(sol.dual_res[0]) == 0.0
    for i in range(1, len(problems)):
        Pi, Ai = (P, A) if shared else (P[i], A[i])
        x, y, z = (np.asarray(a[i]) for a in (sol.x, sol.y, sol.z))
        prim = np.max(np.abs(Ai @ x - z))
        dual = np.max(np.abs(Pi @ x + q[i] + Ai.T @ y))
        assert float(sol.prim_res[i]) == pytest.approx(prim, rel=1e-6, abs=1e-9)
        assert float(sol.dual_res[i]) == pytest.approx(dual, rel=1e-6, abs=1e-9)


def test_block_diagonal_constraints_match_dense():
    rng = np.random.default_rng(6)
    k, r, c = 4, 3, 2
    blocks = rng.normal(size=(k, r, c))
    dense = np.asarray(admm.BlockDiagonal(jnp.asarray(blocks)).todense())
    M = rng.normal(size=(k * c, k * c))
    P = M @ M.T + 0.1 * np.eye(k * c)
    q = rng.normal(size=(3, k * c))
    l, u = -np.ones((3, k * r)), np.ones((3, k * r))
    with jax.enable_x64(True):
        a = admm.solve(P, q, admm.BlockDiagonal(blocks), l, u)
        b = jax.jit(admm.solve)(P, q, dense, l, u)          # traced: the dense products
        c = admm.solve(P, q, dense, l, u)                   # numpy: blocks detected
    np.testing.assert_allclose(a.x, b.x, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.objective, b.objective, rtol=1e-6)
    np.testing.assert_allclose(c.x, b.x, rtol=1e-6, atol=1e-6)


def test_numpy_blocks_densify_in_float64_for_the_reference_solvers():
    """Blocks that differ from 1 by 1e-12 (lost in float32) are placed block by block, and the
    reference solvers' dense A keeps them, whether the blocks come as numpy or JAX arrays."""
    from mpc_jax import reference_solvers
    blocks = 1.0 + 1e-12 * np.random.default_rng(8).normal(size=(2, 3, 4))
    expected = np.zeros((6, 8))
    expected[:3, :4], expected[3:, 4:] = blocks
    dense = admm.BlockDiagonal(blocks).todense()
    assert isinstance(dense, np.ndarray) and dense.dtype == np.float64
    np.testing.assert_array_equal(dense, expected)
    np.testing.assert_array_equal(reference_solvers._dense(admm.BlockDiagonal(blocks)), expected)
    with jax.enable_x64(True):
        jax_blocks = admm.BlockDiagonal(jnp.asarray(blocks))
        np.testing.assert_array_equal(reference_solvers._dense(jax_blocks), expected)


def test_block_count_finds_the_finest_equal_blocks():
    rng = np.random.default_rng(7)
    blocks = rng.normal(size=(4, 6, 4))
    dense = np.asarray(admm.BlockDiagonal(jnp.asarray(blocks)).todense())
    assert admm.block_count(dense) == 4
    fine = dense.copy()
    fine[np.ix_(np.arange(3), np.arange(2, 4))] = 0.0        # block 0 splits in two …
    fine[np.ix_(np.arange(3, 6), np.arange(2))] = 0.0
    assert admm.block_count(fine) == 4                       # … but the blocks must be equal
    split = np.zeros((24, 16))
    for k in range(8):                                       # 8 equal blocks of [3, 2]
        split[3 * k:3 * k + 3, 2 * k:2 * k + 2] = rng.normal(size=(3, 2))
    assert admm.block_count(split) == 8
    leak = dense.copy()
    leak[0, -1] = 1.0                                        # one entry off the blocks
    assert admm.block_count(leak) == 1
    assert admm.block_count(rng.normal(size=(5, 3))) == 1
    batched = np.stack([dense, 2 * dense])                   # every batch entry counts
    batched[1, -1, 0] = 1.0
    assert admm.block_count(batched) == 1
    np.testing.assert_allclose(admm.BlockDiagonal.from_dense(dense, 4).blocks, blocks,
                               rtol=1e-6)


def test_warm_start_from_solution_converges_at_first_check():
    rng = np.random.default_rng(8)
    problem = random_feasible_qp(rng, 10, 8)
    with jax.enable_x64(True):
        cold = admm.solve(*problem)
        warm = admm.solve(*problem, warm_start=(cold.x, cold.y))
    assert int(warm.status) == admm.Status.SOLVED
    assert int(warm.iterations) < int(cold.iterations)
    assert int(warm.iterations) == admm.Settings().check_termination


def test_jit_and_vmap_compatible():
    """The vmapped program rounds differently in the last bits and may stop at another check
    (at eps 1e-3: after 40 instead of 45 iterations, x 5e-3 apart), so at eps 1e-5, where the
    two agree to 3e-5."""
    rng = np.random.default_rng(9)
    P, q, A, l, u = stack([random_feasible_qp(rng, 4, 3) for _ in range(3)])
    solve = functools.partial(admm.solve, eps_abs=1e-5, eps_rel=1e-5)
    direct = solve(P, q, A, l, u)
    jitted = jax.jit(solve)(P, q, A, l, u)
    mapped = jax.vmap(solve)(P, q, A, l, u)
    for other in (jitted, mapped):
        np.testing.assert_allclose(other.x, direct.x, rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(other.status, direct.status)


_BLAS_THREADS = """
import ctypes, glob, os, sys
if sys.argv[1] == "with":
    import mpc_jax  # noqa: F401
import jax.numpy as jnp
import scipy
jnp.linalg.cholesky(jnp.eye(3)).block_until_ready()   # jaxlib loads scipy's LAPACK now
libraries = glob.glob(os.path.join(os.path.dirname(scipy.__file__), os.pardir, "scipy.libs",
                                   "*openblas*"))
try:
    print(ctypes.CDLL(libraries[0]).scipy_openblas_get_num_threads())
except (IndexError, AttributeError, OSError):
    print("unknown")
"""


def test_the_package_keeps_jaxlibs_blas_on_one_thread():
    """jaxlib's CPU Cholesky and triangular solves run on scipy's OpenBLAS, whose spinning worker
    threads slowed the solver 1.7x on two cores; importing mpc_jax first leaves it one thread
    (and without the import it has more, where the machine has more than one core)."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}

    def threads(mode):
        return subprocess.run([sys.executable, "-c", _BLAS_THREADS, mode], env=env, check=True,
                              capture_output=True, text=True).stdout.strip()

    with_package = threads("with")
    if with_package == "unknown":
        pytest.skip("this scipy build does not expose its OpenBLAS thread count")
    assert with_package == "1"
    if (os.cpu_count() or 1) > 1:
        assert int(threads("without")) > 1
