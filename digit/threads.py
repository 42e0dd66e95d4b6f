"""The threads a control loop runs on.

Every numerical library here sizes its own pool to all of the machine's cores: torch's
intra-op pool (the students, the legged WBC's policy), OpenBLAS / MKL / OpenMP under numpy
and scipy, ONNX Runtime's sessions (they take torch's count), numba's parallel pool. A control
loop works on batch-1 problems that gain nothing from a second thread, and a robot's computer
is always shared: an oversubscribed loop then waits on threads that spin for a core another
process holds. Measured with ``recal bench sim --wbc legged`` on a 2-core machine, the other
core busy: the policy's step took 9.6 ms on torch's default pool against 2.0 ms on one thread.

:func:`use_threads` sets every pool of the process at once; ``recal`` does it with
``--threads`` (default 1) in every process that runs a control loop, its workers included.
"""

from __future__ import annotations


def use_threads(n: int = 1) -> dict:
    """Run this process's torch, BLAS / OpenMP and numba pools on ``n`` threads each (the
    limits stay until changed); returns :func:`threads_in_use`. ``ValueError`` names
    ``threads`` unless ``n`` is an integer >= 1."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"threads: expected an integer >= 1, got {n!r}")
    import numba
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(n)
    threadpool_limits(limits=n)  # every BLAS and OpenMP library loaded now, kept after the call
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    return threads_in_use()


def threads_in_use() -> dict:
    """The pool sizes of this process: torch's intra-op threads, each loaded BLAS / OpenMP
    library's (by its internal API name, the largest where several are loaded), numba's."""
    import numba
    import torch
    from threadpoolctl import threadpool_info

    out = {"torch": torch.get_num_threads(), "numba": numba.get_num_threads()}
    for pool in threadpool_info():
        api = pool["internal_api"]
        out[api] = max(out.get(api, 0), int(pool["num_threads"]))
    return out
