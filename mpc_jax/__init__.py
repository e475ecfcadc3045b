"""mpc_jax: single-rigid-body model, condensed MPC QP and a batched ADMM QP solver, in JAX.

CPU threads. On the CPU, jaxlib runs Cholesky factorisations and triangular solves (the solver's
KKT inverse, at the start and at every ρ update) through scipy's OpenBLAS, whose worker threads
keep spinning after each call and take the cores from XLA's own threads: on a 2-core machine a
batch of 1,920 rollout QPs solved in 294 ms instead of 178 ms. The solver's matrices (a few
hundred rows) gain nothing from OpenBLAS threads, so importing this package sets
``OPENBLAS_NUM_THREADS=1`` unless the process set it already. It takes effect only if scipy's
linear algebra is not loaded yet (jaxlib loads it at its first LAPACK call); otherwise a warning
says so, and the fix is to set the variable before starting Python.
"""

import os
import sys
import warnings

if "OPENBLAS_NUM_THREADS" not in os.environ:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    if "scipy.linalg" in sys.modules:
        warnings.warn("scipy.linalg was imported before mpc_jax, so its OpenBLAS keeps one thread "
                      "per core, which slows the QP solver's factorisations on the CPU (see the "
                      "mpc_jax docstring); set OPENBLAS_NUM_THREADS=1 before starting Python",
                      RuntimeWarning, stacklevel=2)
