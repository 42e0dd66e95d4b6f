"""The one piece of state Coal carries from query to query, and how an episode starts without it.

Coal 3.0 (3.0.3 here; still so in its main branch) computes the support point of a
``coal.Box`` with a function-local static (``src/narrowphase/support_functions.cpp``)::

    static const CoalScalar inflate = (dir.array() == 0).any() ? 1 + 1e-10 : 1.;

meant to give the box a preferred side in edge cases, but set once per process, by the first
Box support query (one static per template instantiation: without and with swept sphere). If
that query's direction has an exactly zero component (an axis-aligned box as GJK's first shape:
its first direction is (1, 0, 0)), every later box's negative half-sides are larger by 1e-10 of
themselves for the rest of the process; if not (a capsule against a turned box), never. A
distance then differs by about 1e-10 of a box's size (3.6e-11 m seen), which barrier rows and
the dynamics can grow into millimetres: the first distance query of one episode changed every
later episode of the process (issue 42: a carrying episode recorded after a frozen-arm one ran
628 steps instead of 619).

The statics and their guard variables are exported symbols of ``libcoal.so`` (C++ gives an
inline function's statics one copy per process). :func:`forget_first_box_query` sets the guards
back to "not initialised", so that the next Box support query sets ``inflate`` again, as the
first one of a fresh process does: an episode that calls it before its first query is answered
as in a process of its own. Nothing else in Coal outlives a query: requests, results and GJK
solvers are per call (``recal.safety`` passes a fresh or cleared ``DistanceResult``).
"""

from __future__ import annotations

import ctypes
import importlib
import os
from functools import lru_cache

#: ``coal::details::getShapeSupport<OPTIONS>(coal::Box const*, Vec3s const&, Vec3s&, int&,
#: ShapeSupportData&)::inflate`` as the Itanium ABI names it (the static is ``_ZZ`` + this, its
#: guard ``_ZGVZ`` + this); OPTIONS 0: no swept sphere, 1: with.
_INFLATE = ("N4coal7details15getShapeSupportILi{}EEEvPKNS_3BoxERKN5Eigen6MatrixIdLi3ELi1ELi0ELi3ELi1EEERS7_"
            "RiRNS0_16ShapeSupportDataEE7inflate")


def _loaded_libcoal() -> str | None:
    """The path of the ``libcoal`` this process has loaded (the one ``coal`` and pinocchio
    share), or None where ``/proc/self/maps`` does not say (not Linux, a static build)."""
    importlib.import_module("coal")  # loads it, if nothing has yet
    try:
        with open("/proc/self/maps") as maps:
            for line in maps:
                path = line[line.find("/"):].rstrip("\n") if "/" in line else ""
                if os.path.basename(path).startswith("libcoal.so"):
                    return path
    except OSError:
        pass
    return None


@lru_cache(maxsize=1)
def _box_support_guards() -> tuple[ctypes.c_uint64, ...]:
    """The guard variables of the Box support statics (empty: a Coal without them)."""
    path = _loaded_libcoal()
    if path is None:
        return ()
    library = ctypes.CDLL(path)  # the loaded library again (dlopen counts a reference)
    guards = []
    for options in (0, 1):
        try:
            # x86-64 and AArch64 guards are 64 bits; libstdc++ keeps "done" and its waiters there
            guards.append(ctypes.c_uint64.in_dll(library, "_ZGVZ" + _INFLATE.format(options)))
        except ValueError:  # not exported: another build, or a Coal without the static
            pass
    return tuple(guards)


def forget_first_box_query() -> int:
    """Make the next Box support query set Coal's ``inflate`` as the first query of a fresh
    process does (see the module docstring). Call it where an episode begins, before its first
    Coal query, and not while another thread of the process queries Coal. Returns the number of
    statics reset: 2 with Coal 3.0, 0 with a Coal that does not export them."""
    guards = _box_support_guards()
    for guard in guards:
        guard.value = 0
    return len(guards)
