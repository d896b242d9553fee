"""One BLAS thread per process, unless the user asks for more.

Our matrices are small (N x 3 point blocks, 6 x 6 covariances): a second OpenBLAS thread never makes them faster,
and between calls its idle threads spin-wait on a core. Measured on a 20 s young drive in graph mode
(``bench/blas_threads.py``): the same wall time and the same trajectory to the bit, with half the CPU. On the
2-core target that spinning core is what the service's query threads and the graph back end need.

numpy and scipy each bring an OpenBLAS of their own. A child interpreter gets ``OPENBLAS_NUM_THREADS=1`` in its
environment (read when OpenBLAS loads); a running process limits the copies it has loaded with ``threadpoolctl``.
Either is skipped when the user set one of ``USER_VARIABLES``: their choice wins.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

USER_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Variables through which a user chooses BLAS threads (OpenBLAS reads the first, then the second)."""

_limited = False


def user_chose_threads(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether ``environ`` sets the BLAS thread count itself."""
    return any(environ.get(name) for name in USER_VARIABLES)


def child_environment(environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The environment for a child interpreter: ``environ`` with one OpenBLAS thread, unless the user chose."""
    env = dict(environ)
    if not user_chose_threads(environ):
        env["OPENBLAS_NUM_THREADS"] = "1"
    return env


def environment_with_threads(threads: int | None, environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """``environ`` without the user's BLAS choice, then ``OPENBLAS_NUM_THREADS=threads`` if given (benchmarks' peers).

    With ``threads`` None the child gets treeslam's default; with the core count it gets OpenBLAS's own."""
    env = {name: value for name, value in environ.items() if name not in USER_VARIABLES}
    if threads:
        env["OPENBLAS_NUM_THREADS"] = str(threads)
    return env


def limit_blas_threads() -> bool:
    """Limit every BLAS this process has loaded (numpy's, and scipy's, which this loads) to one thread, once.

    Returns whether threadpoolctl holds the limit (False when the environment sets the count: the user's choice, or
    the one thread that ``child_environment`` gave a child interpreter)."""
    global _limited
    if user_chose_threads():
        return False
    if not _limited:
        import numpy  # noqa: F401  (loads numpy's OpenBLAS)
        import scipy.linalg  # noqa: F401  (loads scipy's)
        from threadpoolctl import threadpool_limits

        threadpool_limits(1, user_api="blas")
        _limited = True
    return True
