"""The benchmarks' helpers: programs compiled in parallel are the ones the timed calls run; the
kernel profile sums a trace's kernel runs."""

import dataclasses
import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcts_gait import bench_profile, bench_qp


def _compiles(caplog, fn, *args) -> list[str]:
    """The 'Compiling …' records JAX logs while ``fn(*args)`` runs."""
    caplog.clear()
    with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax"):
        jax.block_until_ready(fn(*args))
    return [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]


def test_programs_compiled_in_parallel_serve_the_later_calls(caplog):
    square = jax.jit(lambda x: x @ x.T)
    shift = jax.jit(lambda x, y: x + y)
    a = jnp.arange(12.0).reshape(3, 4)
    b = jax.ShapeDtypeStruct((5, 2), jnp.float32)
    jobs = [(square, (a,)), (shift, (a, a)), (square, (b,)), (square, (a,))]
    ready = []
    results = bench_qp.compile_in_parallel(jobs, lambda job, seconds: ready.append(job))
    assert len(results) == 4
    assert sorted(map(jobs.index, ready)) == [0, 1, 2]  # each distinct program, once it is ready
    assert results[0][0] is results[3][0]              # the same job, compiled once
    assert results[0][0] is not results[2][0]          # another shape, its own program
    np.testing.assert_allclose(results[0][0](a), np.asarray(a) @ np.asarray(a).T)
    assert _compiles(caplog, square, a) == []
    assert _compiles(caplog, shift, a, a) == []
    assert _compiles(caplog, square, jnp.ones((5, 2))) == []
    assert _compiles(caplog, square, jnp.ones((6, 2)))  # not compiled before: it compiles


def test_jobs_with_static_keywords_compile_the_program_of_those_keywords(caplog):
    scale = jax.jit(lambda x, *, factor: factor * x, static_argnames=("factor",))
    a = jnp.arange(3.0)
    results = bench_qp.compile_in_parallel([(scale, (a,), {"factor": 2.0}),
                                            (scale, (a,), {"factor": 3.0}),
                                            (scale, (a,), {"factor": 2.0})])
    assert results[0][0] is results[2][0] and results[0][0] is not results[1][0]
    np.testing.assert_allclose(results[1][0](a), 3.0 * np.arange(3.0))
    assert _compiles(caplog, functools.partial(scale, factor=2.0), a) == []
    assert _compiles(caplog, functools.partial(scale, factor=3.0), a) == []
    assert _compiles(caplog, functools.partial(scale, factor=4.0), a)   # not compiled before


def test_a_job_that_does_not_compile_is_returned_as_its_error():
    mismatched = jax.jit(lambda x: x @ jnp.ones((3, 3)))
    fine = jax.jit(jnp.sin)
    (error, seconds), (program, _) = bench_qp.compile_in_parallel(
        [(mismatched, (jnp.ones((2, 2)),)), (fine, (jnp.ones(2),))])
    assert isinstance(error, TypeError) and seconds >= 0
    np.testing.assert_allclose(program(jnp.ones(2)), np.sin(np.ones(2)), rtol=1e-6)
    with pytest.raises(TypeError):
        bench_qp.compile_all([(mismatched, (jnp.ones((2, 2)),))])


def _all_args(argv):
    from mcts_gait import cli
    return cli._parser().parse_args(["bench", "all", *argv])


def test_bench_all_fills_left_out_arguments_with_the_platforms_defaults():
    from mcts_gait import bench_all, bench_objective
    gpu = bench_all.with_defaults(_all_args([]), "gpu")
    assert (gpu.parallel, gpu.planner_repeats, gpu.generate_robots, gpu.numerics) == (
        (4, 8), 3, 256, True)
    assert bench_objective.planner_config(gpu.set).rollout_buckets == (120, 480, 960)
    cpu = bench_all.with_defaults(_all_args([]), "cpu")
    assert (cpu.parallel, cpu.planner_repeats, cpu.generate_robots, cpu.numerics) == (
        (1, 2, 4, 8), 5, 0, True)
    assert bench_objective.planner_config(cpu.set) == bench_objective.planner_config([])
    # What a run gives wins, the same key of --set included.
    mine = bench_all.with_defaults(_all_args(["--parallel", "2", "--generate-robots", "0",
                                              "--no-numerics", "--set",
                                              "planner.rollout_buckets=[64]"]), "gpu")
    assert (mine.parallel, mine.generate_robots, mine.repeats, mine.numerics) == ([2], 0, 3, False)
    assert not bench_all.with_defaults(_all_args(["--no-numerics"]), "cpu").numerics
    assert bench_objective.planner_config(mine.set).rollout_buckets == (64,)


def test_robots_that_do_not_split_over_the_devices_are_refused():
    from train.generate import robot_sharding
    device = jax.devices()[0]
    with pytest.raises(ValueError, match="3 robots do not split over 2 devices"):
        robot_sharding(3, [device, device])
    assert robot_sharding(3).mesh.size == len(jax.devices())


def test_the_planner_programs_compiled_first_serve_the_benchmarks_calls(caplog):
    from mcts_gait import bench_planner
    from mcts_jax import search
    from mpc_jax.condensed import MPCConfig
    from mpc_jax.mpc import MPCSetup
    setup = MPCSetup(mpc=MPCConfig(horizon=6))                 # a 0.24 s tree: less to compile
    config = search.PlannerConfig(horizon=0.24, rollouts=5, child_buckets=(16,),
                                  rollout_buckets=(16,), max_expansions=2)
    jobs = bench_planner.compile_jobs(config, setup, ("b",), (1,), {}, with_optimality=False)
    assert [job[0] for job in jobs] == [search._plan_jit, search._search_jit]
    bench_qp.compile_all(jobs)
    problem, timers = bench_qp.walking_root(setup, bench_planner.PUSH_VELOCITY)
    caplog.clear()
    with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax"):
        row = bench_planner.run_case("b M=5", config, None, setup, search.Root(problem, timers),
                                     repeats=1, budget=10.0)
    compiled = {r.getMessage().split()[1] for r in caplog.records
                if r.getMessage().startswith("Compiling")}
    assert row["expansions_median"] >= 1
    assert "jit(_start)" in compiled                   # small programs still compile here
    assert not compiled & {"jit(plan)", "jit(_search)"}, compiled


# A GPU trace as jax.profiler writes it: two streams of kernel runs and the plane's summary line
# (which covers the same kernels) of two calls; a host plane, which is not summed.
_TRACE = """
planes {
  name: "/device:GPU:0"
  lines { name: "Stream #13(Compute)"
    events { metadata_id: 1 offset_ps: 0 duration_ps: 5000000 }
    events { metadata_id: 2 offset_ps: 6000000 duration_ps: 1000000 }
    events { metadata_id: 1 offset_ps: 8000000 duration_ps: 3000000 } }
  lines { name: "Stream #14(MemcpyD2H)"
    events { metadata_id: 3 offset_ps: 9000000 duration_ps: 1000000 } }
  lines { name: "XLA Ops"
    events { metadata_id: 1 offset_ps: 0 duration_ps: 9000000 } }
  event_metadata { key: 1 value { id: 1 name: "loop_fusion" } }
  event_metadata { key: 2 value { id: 2 name: "gemm" } }
  event_metadata { key: 3 value { id: 3 name: "memcpy" } }
}
planes {
  name: "/host:CPU"
  lines { name: "python" events { metadata_id: 1 offset_ps: 0 duration_ps: 70000000 } }
  event_metadata { key: 1 value { id: 1 name: "block_until_ready" } }
}
"""


def test_the_kernel_profile_sums_the_streams_kernel_runs_a_call(capsys):
    from jax.profiler import ProfileData
    report = bench_profile.device_kernels(ProfileData.from_text_proto(_TRACE), calls=2)
    assert report["device_planes"] == ["/device:GPU:0"]
    assert report["kernels_per_call"] == 2.0                  # 4 runs over 2 calls
    assert report["device_us_per_call"] == pytest.approx(5.0)   # (5 + 1 + 3 + 1) µs / 2
    rows = [(r["name"], r["runs_per_call"], r["us_per_call"]) for r in report["rows"]]
    assert rows[0] == ("loop_fusion", 1.0, pytest.approx(4.0))  # longest first
    assert {r[0] for r in rows} == {"loop_fusion", "gemm", "memcpy"}
    assert sum(r["share"] for r in report["rows"]) == pytest.approx(1.0)
    assert bench_profile.device_kernels(ProfileData.from_text_proto(_TRACE), 2, top=1)[
        "rows"][0]["name"] == "loop_fusion"
    bench_profile.print_profile(dict(report, batch=2, iterations_median=40, iterations_max=160))
    printed = capsys.readouterr().out
    assert "2 kernel runs, 5 µs" in printed and " 80.0 %       4.0 µs" in printed, printed


def test_a_solve_traced_on_the_cpu_reports_no_device_kernels():
    from mpc_jax.mpc import MPCSetup
    report = bench_qp.kernel_profile(MPCSetup(), batch=4, calls=1)
    assert report["device_planes"] == [] and report["rows"] == []
    assert report["kernels_per_call"] == 0 and report["iterations_max"] >= 10


def test_the_breakdown_prices_the_solves_own_iterations_at_the_fitted_rate():
    from mpc_jax.mpc import MPCSetup
    setup = MPCSetup()
    row = bench_qp.breakdown(setup, batch=8, repeats=1)
    solved = bench_qp.jit_solve(dataclasses.asdict(setup.solver))(bench_qp.rollout_qps(setup, 8))
    iterations = np.asarray(solved.iterations)
    assert row["iterations_mean"] == pytest.approx(iterations.mean())
    assert row["iterations_median"] == np.median(iterations)
    assert row["iterations_median"] <= row["iterations_p99"] <= row["iterations_max"]
    per_iteration_ms = row["per_iteration_us"] / 1e3
    for key, count in (("ms_if_all_stopped_at_median", row["iterations_median"]),
                       ("ms_at_mean_iterations", row["iterations_mean"])):
        assert row[key] == pytest.approx(row["setup_ms"] + count * per_iteration_ms)


def test_the_first_pass_starts_the_planners_first_and_times_each_distinct_program(
        monkeypatch, capsys):
    """``bench all``'s compile pass hands the planner programs to its threads before the QP
    benchmark's short ones, reports each distinct program once (slowest first, by part), and
    raises a compile error (the compiler is replaced: what is checked is the pass around it)."""
    from mcts_gait import bench_all
    from mcts_jax import search
    from mpc_jax.condensed import MPCConfig
    from mpc_jax.mpc import MPCSetup
    seen = []

    def fake_compile(jobs, done):
        seen.extend(jobs)
        programs = {}                                   # one program a function, as deduplicated
        done(jobs[0], 10.0)
        return [(programs.setdefault(job[0], object()), 10.0 if job[0] is search._plan_jit else 1.0)
                for job in jobs]
    monkeypatch.setattr(bench_qp, "compile_in_parallel", fake_compile)
    setup = MPCSetup(mpc=MPCConfig(horizon=6))
    config = search.PlannerConfig(horizon=0.24, rollouts=5, max_expansions=2)
    args = bench_all.with_defaults(_all_args(["--batch", "4", "--exact-count", "2", "--cases",
                                              "b", "--parallel", "1"]), "cpu")
    report = bench_all.compile_every_part(args, setup, config, None)
    functions = [job[0] for job in seen]
    planner = [i for i, job in enumerate(seen) if job[0] in (search._plan_jit, search._search_jit)]
    assert planner == list(range(len(planner))) and planner       # every planner job first
    rows = report["programs"]
    assert {k: rows[0][k] for k in ("part", "program", "seconds")} == {
        "part": "planner", "program": "_plan", "seconds": 10.0}
    assert len(rows) == len(set(functions)) and {row["part"] for row in rows} == {"planner", "qp"}
    assert [row["seconds"] for row in rows] == sorted((row["seconds"] for row in rows),
                                                      reverse=True)
    out = capsys.readouterr().out
    assert f"slowest: planner _plan {rows[0]['first_input']} 10 s" in out
    assert f"compiled planner _plan {rows[0]['first_input']} in 10 s" in out
    monkeypatch.setattr(bench_qp, "compile_in_parallel", lambda jobs, done: [
        (RuntimeError("out of memory"), 0.0)] * len(jobs))
    with pytest.raises(RuntimeError, match="out of memory"):
        bench_all.compile_every_part(args, setup, config, None)


def test_side_by_side_times_ours_and_osqp_in_turns_and_takes_the_rounds_median_ratio(
        monkeypatch):
    """Each round is one solve of ours, then OSQP on its QPs restarted at each, then OSQP
    carrying ρ over; each ratio is the median of the rounds' ratios (slow spells of a shared
    machine fall on all); OSQP's costs are P̃ of its own optimum (here checked against
    Clarabel's)."""
    from mpc_jax import admm
    from mpc_jax.reference_solvers import clarabel_solve
    rng = np.random.default_rng(0)
    batch, n = 6, 3
    M = rng.normal(size=(n, n))
    P = M @ M.T + np.eye(n)
    blocks = rng.normal(size=(1, 2, n))                        # one block: A is 2 × 3
    qps = type("QPs", (), dict(P=jnp.asarray(P), q=jnp.asarray(rng.normal(size=(batch, n))),
                               A=admm.BlockDiagonal(jnp.asarray(blocks)),
                               l=-jnp.ones((batch, 2)), u=jnp.ones((batch, 2)),
                               constant=jnp.full(batch, 2.0)))()
    # Seconds per round of ours, OSQP restarted and OSQP carried: the clock reads their sums.
    durations = [(1.0, 1.0, 2.0), (2.0, 1.0, 4.0), (4.0, 8.0, 2.0)]
    readings, now = [], 0.0
    for seconds in (d for round_ in durations for d in round_):
        readings += [now, now + seconds]
        now += seconds
    clock = iter(readings)
    events = []
    monkeypatch.setattr(bench_qp, "time", type("Clock", (), dict(
        perf_counter=staticmethod(lambda: next(clock)))))

    def solve(qps):
        events.append("ours")
        return qps.q
    original = bench_qp.OSQPSolver.solve
    monkeypatch.setattr(bench_qp.OSQPSolver, "solve",
                        lambda self, *a: events.append("osqp") or original(self, *a))
    timed = bench_qp.side_by_side(solve, qps, 4, admm.Settings(eps_abs=1e-8, eps_rel=1e-8), 3)
    assert events == ["ours"] + (["ours"] + ["osqp"] * 8) * 3
    # Rounds' ratios (6 QPs / ours) / (4 QPs / OSQP's), restarted: 1.5, 0.75 and 3; the ratio of
    # the medians (6 / 2) / (4 / 1) would be 0.75. Carried: 3, 3 and 0.75.
    assert timed["ratio"] == 1.5 and timed["ratio_range"] == [0.75, 3.0]
    assert timed["solve_s"] == 2.0 and timed["osqp_qps_per_s"] == 4.0
    assert timed["carried"]["ratio"] == 3.0 and timed["carried"]["ratio_range"] == [0.75, 3.0]
    assert timed["carried"]["osqp_qps_per_s"] == 2.0
    for i in range(4):
        reference = clarabel_solve(P, np.asarray(qps.q[i]), blocks[0], -np.ones(2), np.ones(2))
        for costs in (timed["osqp_costs"], timed["carried"]["osqp_costs"]):
            np.testing.assert_allclose(costs[i], reference.objective + 2.0, rtol=1e-5)


def _small_qps(rng, batch: int):
    """``batch`` QPs of 6 variables sharing P and a block-diagonal A (two 3 × 3 blocks), their
    linear costs of scales 1 to 10^(batch - 1), so that OSQP's ρ adaptation moves ρ differently
    for each."""
    from mpc_jax import admm
    M = rng.normal(size=(6, 6))
    scales = 10.0 ** np.arange(batch)[:, None]
    return type("QPs", (), dict(P=jnp.asarray(M @ M.T + 0.1 * np.eye(6)),
                                q=jnp.asarray(scales * rng.normal(size=(batch, 6))),
                                A=admm.BlockDiagonal(jnp.asarray(rng.normal(size=(2, 3, 3)))),
                                l=-jnp.ones((batch, 6)), u=jnp.ones((batch, 6)),
                                constant=jnp.zeros(batch)))()


def test_the_osqp_reference_restarted_carries_nothing_from_one_qp_to_the_next():
    """OSQP shares one workspace over a batch's QPs: set up (scaled, factorised) for the first,
    then updated to each. Restarted, a QP's answer does not depend on the QPs solved between
    the first and it; carried over, the ρ one QP ended with starts the next and changes its
    answer (these QPs' linear costs differ by powers of 10, so each moves ρ elsewhere)."""
    from mpc_jax import admm
    qps = _small_qps(np.random.default_rng(1), 5)
    settings = admm.Settings()

    def rows(*index):
        index = np.asarray(index)
        return type("QPs", (), {name: getattr(qps, name)[index] for name in ("q", "l", "u",
                                                                              "constant")}
                    | dict(P=qps.P, A=qps.A))()
    for restart in (True, False):
        _, in_turn, iterations = bench_qp._osqp_runner(qps, 5, settings, restart)()
        after_the_first = [bench_qp._osqp_runner(rows(0, i), 2, settings, restart)()[1][1]
                           for i in range(1, 5)]
        assert np.all(iterations < settings.max_iter)      # each one solved, not cut off
        assert np.array_equal(in_turn[1:], after_the_first) == restart
