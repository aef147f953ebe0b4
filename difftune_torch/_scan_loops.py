"""Whole time loops as compiled programs (private): torch's ``scan`` under inductor's C++ wrapper.

A loop over samples written with ``scan`` is lowered by inductor to a while-loop; with
``cpp_wrapper`` the loop itself runs in C++, so a sample costs its arithmetic and a few
kernel calls, not a Python iteration, a dispatch per operation and a guard check.
"""

from __future__ import annotations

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
    """``function`` (which calls :data:`scan`) compiled for static shapes with the C++ wrapper."""
    compiled = torch.compile(function, dynamic=False, options={"cpp_wrapper": True})

    def run(*args):
        # inductor turns scan into a while-loop that indexes with a tensor's .item()
        with torch._dynamo.config.patch(capture_scalar_outputs=True):
            return compiled(*args)

    return run
