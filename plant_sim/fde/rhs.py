"""The one right-hand-side signature of every system solved by :mod:`plant_sim.fde`.

.. code-block:: python

    @njit(cache=True)
    def rhs(t: float, u: float64[::1], du_out: float64[::1], params: float64[::1]) -> None:
        # u: (d,) state at time t; writes F(t, u) into du_out (d,); params: (p,) packed parameters

Kernels take the rhs as a numba first-class function of type :data:`RHS_TYPE`, so they are
compiled once and cached on disk independently of which rhs they are given (a kernel typed on
the rhs *dispatcher* would be recompiled in every process). The call costs an indirect jump
(a few ns).
"""

from __future__ import annotations

from typing import Any

from numba import types
from numba.core.types.function_type import WrapperAddressProtocol

from plant_sim.fde.errors import FdeInitializationError

RHS_SIGNATURE = types.void(types.float64, types.float64[::1], types.float64[::1], types.float64[::1])
RHS_TYPE = types.FunctionType(RHS_SIGNATURE)


class RhsPointer(WrapperAddressProtocol):
    """A compiled rhs as a first-class function, its address resolved once.

    Passing the dispatcher itself to a kernel makes numba look the address up on every call
    (tens of µs); this object hands over the cached address instead. It keeps the dispatcher alive.
    """

    def __init__(self, rhs: Any) -> None:
        cres = rhs.get_compile_result(RHS_SIGNATURE)
        self._addr = int(cres.library.get_pointer_to_function(cres.fndesc.llvm_cfunc_wrapper_name))
        self.rhs = rhs

    def __wrapper_address__(self) -> int:
        return self._addr

    def signature(self) -> Any:
        return RHS_SIGNATURE


def check_rhs(rhs: Any) -> RhsPointer:
    """Compile ``rhs`` for :data:`RHS_SIGNATURE` and return it as a :class:`RhsPointer`.

    Raises:
        FdeInitializationError: ``rhs`` is not a numba ``@njit`` function or does not compile for the
            signature ``rhs(float64, float64[::1], float64[::1], float64[::1]) -> None``.
    """
    if not hasattr(rhs, "py_func") or not hasattr(rhs, "compile"):
        raise FdeInitializationError(f"rhs={rhs!r} must be a numba @njit function rhs(t, u, du_out, params)")
    try:
        rhs.compile(RHS_SIGNATURE.args)
    except Exception as err:
        raise FdeInitializationError(
            f"rhs={getattr(rhs, '__name__', rhs)!r} does not compile for rhs(t, u, du_out, params) "
            f"with float64 scalars/arrays returning None: {err}"
        ) from err
    return RhsPointer(rhs)
