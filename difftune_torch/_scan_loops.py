"""Whole time loops as compiled programs (private): torch's ``scan`` under inductor's C++ wrapper.

A loop over samples written with ``scan`` is lowered by inductor to a while-loop; with
``cpp_wrapper`` the loop itself runs in C++, so a sample costs its arithmetic and a few
kernel calls, not a Python iteration, a dispatch per operation and a guard check.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch


def _import_scan():
    try:
        from torch._higher_order_ops.scan import scan
    except ImportError:  # a torch without the scan operator: callers fall back to a Python loop
        return None
    return scan


#: ``torch._higher_order_ops.scan.scan``, or ``None`` where this torch has none.
scan = _import_scan()


def compile_loop(function: Callable) -> Callable:
    """``function`` (which calls :data:`scan`) compiled for static shapes with the C++ wrapper.

    ``scan`` is a prototype operator: where this torch cannot compile the program
    (an older inductor, say), the first call warns and from then on ``function``
    runs uncompiled (``scan`` then loops in Python: the same numbers, slower).
    An error that the uncompiled function raises too is the caller's and propagates.
    """
    compiled = torch.compile(function, dynamic=False, options={"cpp_wrapper": True})
    state = {"compiled": True, "built": False}

    def run(*args):
        if not state["compiled"]:
            return function(*args)
        try:
            # inductor turns scan into a while-loop that indexes with a tensor's .item()
            with torch._dynamo.config.patch(capture_scalar_outputs=True):
                result = compiled(*args)
        except Exception as error:
            if state["built"]:
                raise
            result = function(*args)  # raises the caller's own errors
            state["compiled"] = False
            warnings.warn(
                f"compile=True: torch {torch.__version__} could not compile the {function.__name__} loop "
                f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}); "
                "it runs uncompiled instead",
                RuntimeWarning,
                stacklevel=2,
            )
            return result
        state["built"] = True
        return result

    return run
