"""The XLA CPU thread-pool deadlock of batched LAPACK calls (issue #16, "Stack Blocks on the CPU").

jaxlib's batched Cholesky (``lapack_spotrf_ffi``) splits a large batch into chunks on XLA's
intra-op pool and blocks its worker until they finish; with one worker per core, as many
independent factorisations as cores starting together left no worker to run the chunks, and the
process slept forever (``mjx-hj bench env --task stack_blocks_3 --batch 64`` on 2 cores).
``mjx_hj._xla`` sizes the pool above that; the smallest program that hung must now finish.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from mjx_hj import _xla

# The smallest program that hung: `chains` independent chains of (a host kernel XLA runs in
# parallel, then a batched Cholesky big enough to be split: 1024 x 27^3/3 FLOP > 2e5), so the
# factorisations start on pool workers at the same moment. Stack Blocks' 27-DoF mass matrix.
HANG_SCRIPT = r"""
import sys
import mjx_hj  # noqa: F401  (sizes the CPU pool before jax makes its client)
import jax, jax.numpy as jnp
import numpy as np

chains, batch, n = int(sys.argv[1]), 1024, 27

def f(xs):
    out = []
    for x in xs:
        for _ in range(3):
            x = x + 1e-3 * jnp.tanh(jnp.sin(x) * jnp.cos(x))
            x = x + 1e-6 * jnp.linalg.cholesky(x)
        out.append(jnp.linalg.cholesky(x))
    return out

keys = jax.random.split(jax.random.PRNGKey(0), chains)
def spd(key):
    m = jax.random.normal(key, (batch, n, n))
    return m @ jnp.swapaxes(m, -1, -2) + n * jnp.eye(n)
xs = [spd(k) for k in keys]
g = jax.jit(f).lower(xs).compile()
for _ in range(20):  # the deadlock is a race: give it many chances
    out = jax.block_until_ready(g(xs))
l = np.asarray(out[0][0])
assert np.all(np.isfinite(l)) and np.allclose(np.triu(l, 1), 0.0)
print("finished", chains)
"""


def _hang_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in (*_xla.POOL_ENV_VARS, "MJX_HJ_KEEP_XLA_FLAGS")}
    return {**env, "JAX_PLATFORMS": "cpu"}


def test_concurrent_batched_cholesky_finishes_on_the_cpu():
    # As many concurrent factorisations as the unfixed pool had workers (one per core), which
    # hung every time on 2 cores; capped below the fixed pool size, which it must fit.
    chains = min(max(2, _xla.schedulable_cores()), _xla.MIN_CPU_POOL_THREADS - 1)
    try:
        done = subprocess.run(
            [sys.executable, "-c", HANG_SCRIPT, str(chains)], env=_hang_env(),
            capture_output=True, text=True, timeout=240,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"{chains} concurrent batched Cholesky chains deadlocked the XLA CPU pool")
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"finished {chains}" in done.stdout


def test_pool_size_only_raised_where_it_can_deadlock():
    assert _xla.cpu_pool_threads(cores=2, environ={}) == _xla.MIN_CPU_POOL_THREADS
    assert _xla.cpu_pool_threads(cores=1, environ={}) == _xla.MIN_CPU_POOL_THREADS
    assert _xla.cpu_pool_threads(cores=_xla.MIN_CPU_POOL_THREADS, environ={}) is None  # big hosts: XLA's default
    assert _xla.cpu_pool_threads(cores=2, environ={"PJRT_NPROC": "2"}) is None  # the user's choice wins
    assert _xla.cpu_pool_threads(cores=2, environ={"NPROC": "4"}) is None


def test_import_sets_the_pool_size_and_keep_flag_opts_out():
    probe = "import os, mjx_hj; print(os.environ.get('PJRT_NPROC'))"
    expected = _xla.cpu_pool_threads(environ={})
    out = subprocess.run([sys.executable, "-c", probe], env=_hang_env(), capture_output=True,
                         text=True, timeout=120, check=True).stdout.split()[-1]
    assert out == str(expected)
    kept = subprocess.run([sys.executable, "-c", probe], env={**_hang_env(), "MJX_HJ_KEEP_XLA_FLAGS": "1"},
                          capture_output=True, text=True, timeout=120, check=True).stdout.split()[-1]
    assert kept == "None"
