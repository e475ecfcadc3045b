"""The element-wise parts of an ADMM chunk as GPU kernels (Pallas on Triton).

Run by XLA, an iteration of :mod:`mpc_jax.admm` is a chain of kernels: the right-hand side
(the clip, the Aᵀ product), the KKT product, the A product and the updates, each of which reads
its operands from and writes its result to the device memory. At large batches the chain is
memory-bound, and XLA's fusions move about twice the bytes the arithmetic needs. Here an
iteration is two kernels: the KKT product x̃ = K̃ rhs (XLA's, a cuBLAS product), then
:func:`step`, which reads x̃, the iterate and the bounds once and writes the new iterate (over
the old one) and the next iteration's right-hand side. On an H200 (JAX 0.11.2, batch 122,880,
192 variables and 320 rows) it runs at 2.2 TB/s, as fast as a plain copy of the same bytes
there, against 1.4–1.5 TB/s for XLA's fusions of the same arithmetic. The check that ends a
chunk is P̄x (XLA's product), then :func:`norms`, one pass over the last step for every norm
and sum the termination test, the ρ update and the infeasibility certificates need: 0.5 ms at
245,760 QPs on the H200, where XLA's reductions took about 3.9 ms. At the planner's batches (a
few thousand QPs) the chunk is launch-bound and the kernels buy nothing, so
``admm.Settings.iteration_kernel='auto'`` uses them only from ``admm.LARGE_BATCH`` problems up.

Layout. With A = blockdiag(Ā_0, …, Ā_{K-1}) of blocks [r, c], variable j of block k is
x[k·c + j] and row i of block k is v[k·r + i]; the vectors are [K, width, B] (a free reshape of
the [K·width, B] vectors). A program of :func:`step` takes one block k and ``block`` problems
(columns), whose r + c planes of each vector are contiguous [block] rows; one of :func:`norms`
takes ``block`` problems and loops over the K blocks. The A products are then
2·r·c multiply-adds of planes by the block's entries (scalars when A is shared, planes when it
is batched). Any K, r, c; float32.

The arithmetic is that of ``admm._admm_step`` and ``admm._rhs`` (and of ``admm._step_norms``)
term by term and in the same order, so the results agree with XLA's to float32 rounding: bit
for bit for the step on a CPU (Pallas's interpreter, which the tests use) and on H100 and H200
GPUs; the norms' sums are summed in another order.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pallas_triton

BLOCK = 512               # problems (columns) per program
WARPS = 4


def _index(i: int) -> jax.Array:
    """A plane index as a scalar array (Pallas's interpreter takes no Python ints in .at)."""
    return jnp.asarray(i, jnp.int32)


def _slack(v: list, l: list, u: list) -> list:
    """z = Π_[l,u](v), plane by plane."""
    return [jnp.minimum(jnp.maximum(vi, li), ui) for vi, li, ui in zip(v, l, u, strict=True)]


def _times_a(a, x: list, r: int, c: int) -> list:
    """A x of a block-diagonal A as r planes of the c planes x; ``a(i, j)``: the blocks'
    entries (i, j), a scalar or a plane that broadcasts against x's."""
    return [sum((a(i, j) * x[j] for j in range(1, c)), a(i, 0) * x[0]) for i in range(r)]


def _times_a_transposed(a, y: list, r: int, c: int) -> list:
    """Aᵀ y as c planes of the r planes y (``a`` as in :func:`_times_a`)."""
    return [sum((a(i, j) * y[i] for i in range(1, r)), a(0, j) * y[0]) for j in range(c)]


def _kernel(a_ref, rho_ref, x_tilde_ref, x_ref, v_ref, q_ref, l_ref, u_ref, x_out_ref,
            v_out_ref, rhs_out_ref, *, batch: int, alpha: float, sigma: float):
    """One program: ``block`` problems (columns; those past ``batch`` are neither read nor
    written) of one diagonal block k of A. Refs of vectors are [1, width, block] views of the
    [K, width, B] vectors; ``a_ref`` is the block's entries [1, r, c] (shared) or their
    planes [1, r, c, block] (batched), ``rho_ref`` [1, r] or [1, r, block] likewise."""
    r, c = a_ref.shape[1], a_ref.shape[2]
    block = x_ref.shape[-1]
    inside = pl.program_id(1) * block + jnp.arange(block) < batch

    def plane(ref, *index):                        # a [block] plane of a ref
        return pallas_triton.load(ref.at[(_index(0), *map(_index, index), slice(None))],
                                  mask=inside, other=0.0)

    def load(ref, width):                          # the planes of a vector ref
        return [plane(ref, i) for i in range(width)]

    def store(ref, planes):
        for i, values in enumerate(planes):
            pallas_triton.store(ref.at[_index(0), _index(i), :], values, mask=inside)

    def entry(ref, *index):                        # a shared scalar or a batched plane
        return ref[(0, *index)] if ref.ndim == len(index) + 1 else plane(ref, *index)

    entries = [[entry(a_ref, i, j) for j in range(c)] for i in range(r)]

    def a(i, j):
        return entries[i][j]

    rho = [entry(rho_ref, i) for i in range(r)]
    x_tilde, x, q = load(x_tilde_ref, c), load(x_ref, c), load(q_ref, c)
    v, l, u = load(v_ref, r), load(l_ref, r), load(u_ref, r)
    z = _slack(v, l, u)
    z_tilde = _times_a(a, x_tilde, r, c)
    x_new = [alpha * x_tilde[j] + (1.0 - alpha) * x[j] for j in range(c)]
    v_new = [v[i] + alpha * (z_tilde[i] - z[i]) for i in range(r)]
    z_next = _slack(v_new, l, u)
    w = [rho[i] * (2.0 * z_next[i] - v_new[i]) for i in range(r)]
    rhs = [sigma * x_new[j] - q[j] + aty for j, aty in
           enumerate(_times_a_transposed(a, w, r, c))]
    store(x_out_ref, x_new)
    store(v_out_ref, v_new)
    store(rhs_out_ref, rhs)


def supported(blocks: jax.Array) -> str | None:
    """Why :func:`step` cannot run a solve with these blocks [K, r, c, B'] of Ā (None: it
    can)."""
    if blocks.dtype != jnp.float32:
        return f"dtype {blocks.dtype} (the kernel computes in float32)"
    return None


@functools.partial(jax.jit, static_argnames=("alpha", "sigma", "interpret", "block", "warps"))
def step(x_tilde: jax.Array, blocks: jax.Array, rho_vec: jax.Array, bounds, it, *,
         alpha: float, sigma: float, interpret: bool = False, block: int = BLOCK,
         warps: int = WARPS):
    """What follows the KKT product x̃ = (P̄ + σI + ĀᵀρĀ)⁻¹ rhs in an iteration of
    ``admm._admm_step``, and the right-hand side of the next one, in one kernel:

    z = Π(v), z̃ = Āx̃, x ← αx̃ + (1 − α)x, v ← v + α(z̃ − z), rhs ← σx − q̄ + Āᵀρ(2Π(v) − v).

    Args:
      x_tilde: [n, B] the KKT product's result (n = K·c).
      blocks: [K, r, c, 1 | B] the scaled diagonal blocks of Ā (m = K·r), shared or batched.
      rho_vec: [m, 1 | B] per-row ρ.
      bounds: ``admm._Bounds``: the scaled q [n, B], l and u [m, B].
      it: ``admm._Iterate``, x [n, B] and v [m, B].
      alpha, sigma: ``admm.Settings``. interpret: run in Pallas's interpreter (any device;
        for tests). block, warps: problems (columns) per program and warps per program.

    Returns:
      ((x [n, B], v [m, B]) the new iterate, rhs [n, B] the next iteration's right-hand side).
    """
    k, r, c, _ = blocks.shape
    batch = it.x.shape[1]

    def planes(a, width):                                     # [K·width, B] -> [K, width, B]
        return a.reshape(k, width, batch)

    def columns(width):
        return pl.BlockSpec((1, width, block), lambda kk, p: (kk, 0, p))

    kernel = functools.partial(_kernel, batch=batch, alpha=alpha, sigma=sigma)
    if blocks.shape[-1] == 1:                                 # shared
        entries = (blocks[..., 0], rho_vec[:, 0].reshape(k, r))
        entry_specs = [pl.BlockSpec((1, r, c), lambda kk, p: (kk, 0, 0)),
                       pl.BlockSpec((1, r), lambda kk, p: (kk, 0))]
    else:
        entries = (blocks, planes(rho_vec, r))
        entry_specs = [pl.BlockSpec((1, r, c, block), lambda kk, p: (kk, 0, 0, p)), columns(r)]
    x, v, rhs = pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct((k, c, batch), it.x.dtype),
                   jax.ShapeDtypeStruct((k, r, batch), it.x.dtype),
                   jax.ShapeDtypeStruct((k, c, batch), it.x.dtype)],
        grid=(k, pl.cdiv(batch, block)),
        in_specs=[*entry_specs, columns(c), columns(c), columns(r), columns(c), columns(r),
                  columns(r)],
        out_specs=[columns(c), columns(r), columns(c)],
        # x and v are written over their inputs: a program reads its planes before it writes
        # them, and no other program touches them. Without the aliases the loop that carries
        # the iterate copies both outputs into its buffers after every iteration.
        input_output_aliases={3: 0, 4: 1},
        compiler_params=pallas_triton.CompilerParams(num_warps=warps, num_stages=1),
        interpret=interpret)(*entries, planes(x_tilde, c), planes(it.x, c), planes(it.v, r),
                             planes(bounds.q, c), planes(bounds.l, r), planes(bounds.u, r))
    return (x.reshape(k * c, batch), v.reshape(k * r, batch)), rhs.reshape(k * c, batch)


# ---------------------------------------------------------------------------------------------
# The check's norms.

# The fields of admm._Norms that :func:`norms` gives (all but the last two), in their order.
NORM_FIELDS = ("primal", "dual", "ax", "z", "px", "aty", "scaled_primal", "scaled_ax",
               "scaled_z", "scaled_dual", "scaled_px", "scaled_aty", "dy", "support", "dx",
               "q_dx", "adx_max", "adx_min", "objective")
NORMS = len(NORM_FIELDS)


def _norms_kernel(a_ref, rho_ref, d_ref, e_ref, px_ref, x_ref, x_before_ref, q_ref, v_ref,
                  v_before_ref, l_ref, u_ref, out_ref, *, batch: int, infinity: float):
    """One program: the norms of ``block`` problems (columns past ``batch`` are neither read
    nor written), a loop over the K diagonal blocks of A. Vector refs are [K, width, block]
    views; ``a_ref`` [K, r, c] (shared) or [K, r, c, block]; ``rho_ref`` and ``e_ref`` [K, r]
    or [K, r, block], ``d_ref`` [K, c] or [K, c, block]; ``out_ref`` [NORMS, block]."""
    k_blocks, r, c = a_ref.shape[:3]
    block = out_ref.shape[-1]
    inside = pl.program_id(0) * block + jnp.arange(block) < batch

    def plane(ref, *index):
        return pallas_triton.load(ref.at[(*index, slice(None))], mask=inside, other=0.0)

    def entry(ref, *index):                        # a shared scalar or a batched plane
        return ref[index] if ref.ndim == len(index) else plane(ref, *index)

    def one(k, norms):
        norms = dict(norms)

        def largest(name, values):
            norms[name] = jnp.maximum(norms[name], values)

        def residual_norms(named, scale):          # ‖·/scale‖∞ and ‖·‖∞ (``scaled_``)
            for name, values in named:
                largest(name, jnp.abs(values / scale))
                largest("scaled_" + name, jnp.abs(values))

        entries = [[entry(a_ref, k, _index(i), _index(j)) for j in range(c)] for i in range(r)]

        def a(i, j):
            return entries[i][j]

        def load(ref, width):
            return [plane(ref, k, _index(i)) for i in range(width)]

        x, x_before, px, q = (load(ref, c) for ref in (x_ref, x_before_ref, px_ref, q_ref))
        v, v_before, l, u = (load(ref, r) for ref in (v_ref, v_before_ref, l_ref, u_ref))
        d = [entry(d_ref, k, _index(j)) for j in range(c)]
        e = [entry(e_ref, k, _index(i)) for i in range(r)]
        rho = [entry(rho_ref, k, _index(i)) for i in range(r)]
        z, z_before = _slack(v, l, u), _slack(v_before, l, u)
        y = [rho[i] * (v[i] - z[i]) for i in range(r)]
        dx = [x[j] - x_before[j] for j in range(c)]
        ax, adx = _times_a(a, x, r, c), _times_a(a, dx, r, c)
        aty = _times_a_transposed(a, y, r, c)
        for i in range(r):
            residual_norms((("primal", ax[i] - z[i]), ("ax", ax[i]), ("z", z[i])), e[i])
            upper_inf, lower_inf = u[i] >= infinity, l[i] <= -infinity
            # δy = ρ((v − z) − (v₀ − z₀)) on the polar of the recession cone (admm._dual_step)
            step = rho[i] * ((v[i] - z[i]) - (v_before[i] - z_before[i]))
            dy = jnp.where(upper_inf & lower_inf, 0.0,
                           jnp.where(upper_inf, jnp.minimum(step, 0.0),
                                     jnp.where(lower_inf, jnp.maximum(step, 0.0), step)))
            largest("dy", jnp.abs(e[i] * dy))
            norms["support"] = norms["support"] + (
                jnp.where(upper_inf, 0.0, u[i]) * jnp.maximum(dy, 0.0)
                + jnp.where(lower_inf, 0.0, l[i]) * jnp.minimum(dy, 0.0))
            scaled_adx = adx[i] / e[i]
            largest("adx_max", jnp.where(upper_inf, -jnp.inf, scaled_adx))
            norms["adx_min"] = jnp.minimum(norms["adx_min"],
                                           jnp.where(lower_inf, jnp.inf, scaled_adx))
        for j in range(c):
            residual_norms((("dual", px[j] + q[j] + aty[j]), ("px", px[j]), ("aty", aty[j])),
                           d[j])
            largest("dx", jnp.abs(d[j] * dx[j]))
            norms["q_dx"] = norms["q_dx"] + q[j] * dx[j]
            norms["objective"] = norms["objective"] + (0.5 * x[j] * px[j] + q[j] * x[j])
        return norms

    zero = jnp.zeros((block,), out_ref.dtype)
    start = dict.fromkeys(NORM_FIELDS, zero) | {"adx_max": zero - jnp.inf,
                                                "adx_min": zero + jnp.inf}
    result = jax.lax.fori_loop(0, k_blocks, one, start)
    for index, name in enumerate(NORM_FIELDS):
        pallas_triton.store(out_ref.at[_index(index), :], result[name], mask=inside)


@functools.partial(jax.jit, static_argnames=("infinity", "interpret", "block", "warps"))
def norms(px: jax.Array, blocks: jax.Array, scaling, rho_vec: jax.Array, bounds, before,
          after, *, infinity: float, interpret: bool = False, block: int = BLOCK,
          warps: int = WARPS) -> jax.Array:
    """What a check needs of a chunk's last step ``before`` → ``after`` in one pass: each
    problem's (column's) norms and sums of ``admm._Norms`` but the two products that only the
    infeasibility certificates' last tests need, in the order of its fields.

    Args:
      px: [n, B] P̄x of ``after.x`` (a matrix product, XLA's).
      blocks: [K, r, c, 1 | B] the scaled diagonal blocks of Ā.
      scaling: ``admm._Scaling``: D [n, 1 | B] and E [m, 1 | B].
      rho_vec: [m, 1 | B] per-row ρ.
      bounds: ``admm._Bounds``: q̄ [n, B], l̄ and ū [m, B].
      before, after: ``admm._Iterate``: x [n, B] and v [m, B] of the last step.
      infinity: bounds at or beyond ±infinity are infinite. interpret, block, warps: as in
        :func:`step`.

    Returns:
      [NORMS, B]: the 12 residual norms, then ‖Eδy‖∞ of δy projected on the polar of the
      bounds' recession cone, uᵀ(δy)₊ + lᵀ(δy)₋, ‖Dδx‖∞, q̄ᵀδx, the largest Āδx/E over rows
      with a finite upper bound and the smallest over rows with a finite lower bound, and the
      scaled objective ½xᵀP̄x + q̄ᵀx. Maxima are exact; the sums are summed in another order
      than XLA's, so they agree with ``admm``'s to float32 rounding.
    """
    k, r, c, _ = blocks.shape
    batch = after.x.shape[1]

    def planes(a, width):                                   # [K·width, B'] -> [K, width, B']
        return a.reshape(k, width, a.shape[-1])

    def columns(width):
        return pl.BlockSpec((k, width, block), lambda p: (0, 0, p))

    def entries(a, width):                                  # [K, width] shared, else planes
        a = planes(a, width)
        if a.shape[-1] == 1:
            return a[..., 0], pl.BlockSpec((k, width), lambda p: (0, 0))
        return a, columns(width)

    if blocks.shape[-1] == 1:
        a, a_spec = blocks[..., 0], pl.BlockSpec((k, r, c), lambda p: (0, 0, 0))
    else:
        a, a_spec = blocks, pl.BlockSpec((k, r, c, block), lambda p: (0, 0, 0, p))
    (rho, rho_spec), (d, d_spec), (e, e_spec) = (
        entries(rho_vec, r), entries(scaling.D, c), entries(scaling.E, r))
    vectors = [planes(px, c), planes(after.x, c), planes(before.x, c), planes(bounds.q, c),
               planes(after.v, r), planes(before.v, r), planes(bounds.l, r),
               planes(bounds.u, r)]
    return pl.pallas_call(
        functools.partial(_norms_kernel, batch=batch, infinity=infinity),
        out_shape=jax.ShapeDtypeStruct((NORMS, batch), after.x.dtype),
        grid=(pl.cdiv(batch, block),),
        in_specs=[a_spec, rho_spec, d_spec, e_spec, *[columns(c)] * 4, *[columns(r)] * 4],
        out_specs=pl.BlockSpec((NORMS, block), lambda p: (0, p)),
        compiler_params=pallas_triton.CompilerParams(num_warps=warps, num_stages=1),
        interpret=interpret)(a, rho, d, e, *vectors)
