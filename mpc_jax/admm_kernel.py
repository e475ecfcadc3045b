"""The ADMM iterations between two termination checks as one GPU kernel (Pallas on Triton).

Run by XLA, one iteration of :mod:`mpc_jax.admm` is a chain of kernels (the clip, the Aᵀ
product, the KKT product, the A product, the updates), each of which reads its operands from
and writes its result to the device memory; at the planner's batch sizes the chain is
launch-bound, at large batches memory-bound. Here the ``check_termination`` iterations of a
shared-mode solve with a block-diagonal A run in one kernel: each program takes ``block``
problems (columns), keeps their iterate (x, v) on the chip for all the iterations and writes it
once, before the last iteration and after it (the checks need both).

Layout. With A = blockdiag(Ā_0, …, Ā_{K-1}) of blocks [r, c], variable j·… of block k is
x[k·c + j] and row i of block k is v[k·r + i]. The kernel works on the planes x_j = x[j::c]
and v_i = v[i::r], each [K, block]: the A products are then 2·r·c multiply-adds of planes
scaled by the [K] entries Ā[:, i, j], and the KKT product is c² matrix products of [K, K]
blocks of the inverse with [K, block] planes. K must be a power of two of at least 16
(Triton's block shapes; the paper's horizon gives K = 4 feet × 16 steps = 64).

The arithmetic is that of ``admm._admm_step`` term by term; only the summation order of the
KKT product differs, so the iterates agree to float32 rounding, not bit for bit.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pallas_triton

MIN_BLOCKS = 16           # Triton's smallest matrix-product dimension
BLOCK = 32                # problems (columns) per program
WARPS = 4
PRELOAD = False           # q, l, u read at every iteration


def supported(kkt_inv: jax.Array, blocks: jax.Array) -> str | None:
    """Why the kernel cannot run this solve (None: it can).

    Args:
      kkt_inv: [B', n, n] KKT inverse (shared: B' = 1).
      blocks: [K, r, c, B'] the scaled diagonal blocks of A.
    """
    k = blocks.shape[0]
    if kkt_inv.shape[0] != 1 or blocks.shape[-1] != 1:
        return "P and A are batched (the kernel shares one KKT inverse)"
    if kkt_inv.dtype != jnp.float32:
        return f"dtype {kkt_inv.dtype} (the kernel computes in float32)"
    if k < MIN_BLOCKS or k & (k - 1):
        return f"{k} blocks in A (the kernel needs a power of two of at least {MIN_BLOCKS})"
    return None


def precision(name: str):
    """The ``jax.lax`` precision of the kernel's matrix products for a ``matmul_precision``
    name of ``admm.Settings`` ('highest': full float32; 'default'/'high': TF32 tensor cores;
    a ``DotAlgorithmPreset`` name such as 'TF32_TF32_F32_X3': that algorithm)."""
    if name in ("default", "high", "highest"):
        return jax.lax.Precision[name.upper()]
    return jax.lax.DotAlgorithmPreset[name]


def _index(i: int) -> jax.Array:
    """A plane index as a scalar array (Pallas's interpreter takes no Python ints in .at)."""
    return jnp.asarray(i, jnp.int32)


def _kernel(active_ref, kkt_ref, a_ref, rho_ref, q_ref, l_ref, u_ref, x_ref, v_ref,
            x_before_ref, v_before_ref, x_after_ref, v_after_ref, *, batch: int, steps: int,
            alpha: float, sigma: float, dot_precision, preload: bool):
    """One program: ``steps`` iterations of its ``block`` problems (columns; those past
    ``batch`` are neither read nor written), of which the first ``active_ref[0]`` take
    effect. Column refs are [K, width, block] views of the [K·width, B] vectors; q, l and u
    are read once (``preload``) or at every iteration (from the cache: fewer registers)."""
    r, c = a_ref.shape[0], a_ref.shape[1]
    block = x_ref.shape[-1]
    inside = (pl.program_id(0) * block + jnp.arange(block) < batch)[None, :]

    def load(ref, plane):                          # [K, block] plane of a column ref
        return pallas_triton.load(ref.at[:, _index(plane), :], mask=inside, other=0.0)

    def store(ref, planes):
        for index, plane in enumerate(planes):
            pallas_triton.store(ref.at[:, _index(index), :], plane, mask=inside)

    def a(i, j):                                   # [K, 1] entries (i, j) of the blocks
        return a_ref[i, j, :][:, None]

    def bounds():
        return ([load(q_ref, j) for j in range(c)], [load(l_ref, i) for i in range(r)],
                [load(u_ref, i) for i in range(r)])

    kept = bounds() if preload else None

    def step(t, state):
        x, v = state
        q, l, u = kept or bounds()
        z = [jnp.minimum(jnp.maximum(v[i], l[i]), u[i]) for i in range(r)]
        w = [rho_ref[i, :][:, None] * (2.0 * z[i] - v[i]) for i in range(r)]
        rhs = []
        for j in range(c):
            total = sigma * x[j] - q[j]
            for i in range(r):
                total = total + a(i, j) * w[i]
            rhs.append(total)
        x_tilde = []
        for j in range(c):
            total = None
            for jj in range(c):
                part = jnp.dot(kkt_ref[j, jj], rhs[jj], precision=dot_precision,
                               preferred_element_type=jnp.float32)
                total = part if total is None else total + part
            x_tilde.append(total)
        keep = t < active_ref[0]
        new_x = [jnp.where(keep, alpha * x_tilde[j] + (1.0 - alpha) * x[j], x[j])
                 for j in range(c)]
        new_v = []
        for i in range(r):
            z_tilde = a(i, 0) * x_tilde[0]
            for j in range(1, c):
                z_tilde = z_tilde + a(i, j) * x_tilde[j]
            new_v.append(jnp.where(keep, v[i] + alpha * (z_tilde - z[i]), v[i]))
        return new_x, new_v

    state = ([load(x_ref, j) for j in range(c)], [load(v_ref, i) for i in range(r)])
    state = jax.lax.fori_loop(0, steps - 1, step, state)
    store(x_before_ref, state[0])
    store(v_before_ref, state[1])
    state = step(steps - 1, state)
    store(x_after_ref, state[0])
    store(v_after_ref, state[1])


@functools.partial(jax.jit, static_argnames=("steps", "alpha", "sigma", "matmul_precision",
                                             "interpret", "block", "warps", "preload"))
def iterate(kkt_inv: jax.Array, blocks: jax.Array, rho_vec: jax.Array, q: jax.Array,
            l: jax.Array, u: jax.Array, x: jax.Array, v: jax.Array, active: jax.Array, *,
            steps: int, alpha: float, sigma: float, matmul_precision: str = "highest",
            interpret: bool = False, block: int = BLOCK, warps: int = WARPS,
            preload: bool = PRELOAD):
    """``steps`` ADMM iterations (``admm._admm_step``) of a shared-mode batch in one kernel.

    Args:
      kkt_inv: [1, n, n] the shared inverse of P̄ + σI + Āᵀdiag(ρ)Ā (n = K·c).
      blocks: [K, r, c, 1] the scaled diagonal blocks of Ā (m = K·r).
      rho_vec: [m, 1] per-row ρ.
      q: [n, B], l, u: [m, B] the scaled bounds; x: [n, B], v: [m, B] the iterate.
      active: [] int32, the iterations that take effect (the rest leave the iterate as is).
      steps: iterations (at least 1); alpha, sigma: ``admm.Settings``.
      matmul_precision: see :func:`precision`. interpret: run the kernel in Pallas's
        interpreter (any device; for tests). block, warps, preload: problems per program,
        warps per program and whether q, l, u stay in registers (GPU tuning choices).

    Returns:
      (x, v) after ``steps`` − 1 iterations and (x, v) after ``steps``, each [n | m, B].
    """
    k, r, c, _ = blocks.shape
    batch = x.shape[1]
    kkt = kkt_inv[0].reshape(k, c, k, c).transpose(1, 3, 0, 2)       # [c, c, K, K]
    a_planes = blocks[..., 0].transpose(1, 2, 0)                      # [r, c, K]
    rho_planes = rho_vec[:, 0].reshape(k, r).T                        # [r, K]
    inputs = (jnp.reshape(active, (1,)).astype(jnp.int32), kkt, a_planes, rho_planes,
              *(a.reshape(k, -1, batch) for a in (q, l, u, x, v)))

    def whole(shape):
        return pl.BlockSpec(shape, lambda p: (0,) * len(shape))

    def columns(width):
        return pl.BlockSpec((k, width, block), lambda p: (0, 0, p))

    out_shape = [jax.ShapeDtypeStruct((k, width, batch), x.dtype) for width in (c, r, c, r)]
    kernel = functools.partial(_kernel, batch=batch, steps=steps, alpha=alpha, sigma=sigma,
                               dot_precision=precision(matmul_precision), preload=preload)
    x_before, v_before, x_after, v_after = pl.pallas_call(
        kernel, out_shape=out_shape, grid=(pl.cdiv(batch, block),),
        in_specs=[whole((1,)), whole(kkt.shape), whole(a_planes.shape), whole(rho_planes.shape),
                  columns(c), columns(r), columns(r), columns(c), columns(r)],
        out_specs=[columns(c), columns(r), columns(c), columns(r)],
        compiler_params=pallas_triton.CompilerParams(num_warps=warps, num_stages=1),
        interpret=interpret)(*inputs)
    return ((x_before.reshape(k * c, batch), v_before.reshape(k * r, batch)),
            (x_after.reshape(k * c, batch), v_after.reshape(k * r, batch)))
