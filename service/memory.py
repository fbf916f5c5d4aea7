"""Resident memory of a long-running process (the API, a job worker): what it sets once at start and does after a
job, so that what a job allocated goes back to the system. Figures: ``docs/decisions/cold-start.md``.

- glibc's allocator: at most two arenas (one per thread by default, each keeping its own free pages), and
  :func:`release` (a collection, then ``malloc_trim``) after each job, which hands every free page back. The trim
  threshold and the mmap threshold keep their defaults: setting either (``mallopt``) also fixes the mmap threshold,
  and then every large temporary is a fresh mapping whose pages fault in again (the exact metrics on a 50k-face
  receptacle took twice as long; ``docs/decisions/cold-start.md``).
- torch's optimisers without the compiler: ``torch.optim`` wraps a few methods so that they import ``torch._dynamo``
  (and sympy with it, about 70 MiB) on first call, only to switch the compiler off for them or to mark graph breaks
  around ``step``; eager code never compiles, so those wrappers are resolved to the plain methods beforehand and
  Adam's ``step`` runs without the graph-break calls (:func:`eager_optimisers`).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import logging
import types

log = logging.getLogger("service.memory")

M_ARENA_MAX = -8  # mallopt's parameter (malloc.h)
ARENA_MAX = 2


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    with contextlib.suppress(OSError):
        lib = ctypes.CDLL(name or "libc.so.6")
        if hasattr(lib, "mallopt") and hasattr(lib, "malloc_trim"):
            return lib
    return None


def configure_process(*, optimisers: bool = True) -> bool:
    """Bound the allocator's arenas (see the module docstring) and, with ``optimisers``, resolve torch's optimiser
    wrappers (a process that may never need torch leaves :func:`eager_optimisers` to whoever brings it in); False
    where the C library is not glibc (nothing changed there but the optimisers)."""
    if optimisers:
        eager_optimisers()
    lib = _libc()
    if lib is None:
        return False
    ok = lib.mallopt(M_ARENA_MAX, ARENA_MAX) == 1
    if not ok:
        log.warning("mallopt refused a setting; the allocator keeps its defaults")
    return ok


def release() -> None:
    """After a job: collect its cyclic garbage and give the allocator's free pages back to the system."""
    gc.collect()
    lib = _libc()
    if lib is not None:
        lib.malloc_trim(0)


def eager_optimisers() -> int:
    """Resolve ``torch._disable_dynamo`` wrappers of ``torch.optim``'s optimiser base class and Adam to the functions
    they wrap, and Adam's ``step`` to the same step without its graph breaks, so that calling them does not import the
    compiler; returns how many were resolved. Eager code runs the same functions either way (the wrappers only switch
    compilation off or mark graph breaks, and nothing compiles here)."""
    import torch.optim.adam as adam
    import torch.optim.optimizer as optimizer

    seen: set[int] = set()
    resolved = 0
    for owner in (optimizer.Optimizer, adam.Adam, adam):
        for value in vars(owner).values():
            resolved += _resolve(value, seen, depth=2)
    return resolved + _eager_step(adam.Adam)


def _eager_step(cls: type) -> int:
    """``cls.step`` is ``_use_grad_for_differentiable(step)`` (and, once an optimiser was made, wrapped again by
    ``profile_hook_step``); the ``_use_grad`` layer imports the compiler to call its graph breaks. Rebuild that layer
    with the same gradient-mode switch and no compiler."""
    import functools

    import torch
    from torch.optim.optimizer import Optimizer

    current = vars(cls).get("step")
    hooked = bool(getattr(current, "hooked", False))
    layer = getattr(current, "__wrapped__", None) if hooked else current
    step = getattr(layer, "__wrapped__", None)
    if getattr(layer, "_eager", False) or step is None or layer.__code__.co_name != "_use_grad":
        return 0

    @functools.wraps(step)
    def use_grad(self: Optimizer, *args: object, **kwargs: object) -> object:
        previous = torch.is_grad_enabled()
        try:
            torch.set_grad_enabled(self.defaults["differentiable"])
            return step(self, *args, **kwargs)
        finally:
            torch.set_grad_enabled(previous)

    use_grad._eager = True
    if hooked:
        use_grad = Optimizer.profile_hook_step(use_grad)
        use_grad.hooked = True
    cls.step = use_grad
    return 1


def _resolve(value: object, seen: set[int], depth: int) -> int:
    """Mark ``torch._disable_dynamo``'s lazy wrapper (found in ``value`` or its closure, ``depth`` levels down) as
    resolved to the function it wraps."""
    if not isinstance(value, types.FunctionType) or id(value) in seen:
        return 0
    seen.add(id(value))
    code = value.__code__
    if code.co_name == "inner" and code.co_filename.endswith("_compile.py") and "fn" in code.co_freevars:
        fn = value.__closure__[code.co_freevars.index("fn")].cell_contents
        if getattr(fn, "__dynamo_disable", None) is None:
            fn.__dynamo_disable = fn
            return 1
        return 0
    if depth == 0 or not value.__closure__:
        return 0
    total = 0
    for cell in value.__closure__:
        with contextlib.suppress(ValueError):  # an empty cell
            total += _resolve(cell.cell_contents, seen, depth - 1)
    return total
