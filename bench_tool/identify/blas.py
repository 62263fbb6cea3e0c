"""Run dense linear algebra single-threaded while fitting.

The fit alternates batches of numba-parallel simulations (OpenMP threads on
both cores, which spin a while after each batch) with small dense problems
(SVD / QR of a Jacobian of ~10^4 x 15). Multi-threaded OpenBLAS then fights
the spinning OpenMP threads: measured on this 2-core machine, one SVD that
takes 4 ms single-threaded takes 5-200 ms multi-threaded, and 40 % of a fit's
time went there. :func:`single_threaded_blas` sets every loaded OpenBLAS
(numpy's and scipy's) to one thread for the duration and restores it.

Only OpenBLAS builds that export ``*openblas_set_num_threads*`` are touched;
anything else is left alone (the fit is then only slower).
"""

from __future__ import annotations

import ctypes
from contextlib import contextmanager
from typing import Iterator

_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_", "openblas_set_num_threads")
_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
            "openblas_get_num_threads64_", "openblas_get_num_threads")


def _openblas_libraries() -> list[tuple[object, object]]:
    """(set, get) function pairs of every OpenBLAS mapped into this process."""
    paths: set[str] = set()
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as maps:
            for line in maps:
                part = line.rsplit(None, 1)[-1] if line.strip() else ""
                if "openblas" in part.lower() and part.startswith("/"):
                    paths.add(part)
    except OSError:
        return []
    pairs = []
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        setter = next((getattr(lib, n) for n in _SETTERS if hasattr(lib, n)), None)
        getter = next((getattr(lib, n) for n in _GETTERS if hasattr(lib, n)), None)
        if setter is not None and getter is not None:
            getter.restype = ctypes.c_int
            setter.argtypes = [ctypes.c_int]
            pairs.append((setter, getter))
    return pairs


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Context in which OpenBLAS uses one thread (restored afterwards)."""
    pairs = _openblas_libraries()
    saved = []
    for setter, getter in pairs:
        try:
            saved.append((setter, int(getter())))
            setter(1)
        except Exception:  # noqa: BLE001 - a foreign BLAS build: leave it as it is
            continue
    try:
        yield
    finally:
        for setter, n in saved:
            try:
                setter(max(n, 1))
            except Exception:  # noqa: BLE001
                pass
