"""TorchScript replays of inference functions: the same aten operations without the Python around them.

At batch 1 the sampler's networks are per-operation overhead, not arithmetic: a ``torch.jit.trace`` of a
no-grad forward replays the operations it recorded (no fusion on CPU, so every output is bit-identical to
the eager one; tests/test_fast_paths.py checks), 1.3-1.5x faster on 1 thread. A trace fixes the Python
control flow and the shapes it saw, so one is made per input signature, and only after ``TRACE_AFTER``
eager calls with it (short-lived policies never pay the ~1 s of tracing). A trace references the live
parameter tensors, so in-place updates (the EMA, ``load_state_dict``) reach it; if a parameter object is
replaced, the trace is remade. Anything a trace cannot do (autocast, grad, another device, a failure to
trace or to replay) runs the eager function instead, which computes the same outputs.
"""

from __future__ import annotations

import warnings
import weakref
from collections.abc import Callable, Hashable
from typing import Any

import torch
from torch import nn

# eager calls per input signature before it is traced; None = never trace (eager everywhere)
TRACE_AFTER: int | None = 2


class _Entry:
    """One input signature's state: eager calls so far and its trace (None: not yet; False: failed)."""

    def __init__(self, params: list[tuple[dict, str, torch.Tensor]]) -> None:
        # (owning module's parameter dict, name, the tensor the trace references); nothing here refers
        # to the module itself, which would keep it alive as a key of _ENTRIES
        self.params = params
        self.calls = 0
        self.traced: Any = None

    def params_unchanged(self) -> bool:
        return all(owner.get(name) is tensor for owner, name, tensor in self.params)


# per module, kept beside it rather than on it, so deepcopy and state_dict never meet a trace
_ENTRIES: weakref.WeakKeyDictionary[nn.Module, dict[Hashable, _Entry]] = weakref.WeakKeyDictionary()


def traceable(*tensors: torch.Tensor) -> bool:
    """Whether a call on these inputs may use a trace: CPU tensors, no grad, no autocast."""
    return (
        TRACE_AFTER is not None
        and not torch.is_grad_enabled()
        and not torch.is_autocast_enabled("cpu")  # a trace holds the dtypes it was recorded with
        and all(t.device.type == "cpu" for t in tensors)
    )


def replay(module: nn.Module, key: Hashable, make: Callable[[], nn.Module]) -> Callable[..., Any] | None:
    """The replay of ``make()``'s forward for input signature ``key``, or None: run the eager function.

    ``module`` owns the parameters that ``make()`` (a small wrapper around it) uses. None for the first
    ``TRACE_AFTER`` calls with ``key`` and wherever tracing failed; else a callable that traces the
    wrapper at its first call (with those inputs as examples) and replays the trace afterwards, falling
    back to the wrapper itself if a replay raises. Call only where ``traceable`` holds.
    """
    entries = _ENTRIES.setdefault(module, {})
    entry = entries.get(key)
    if entry is None or not entry.params_unchanged():
        params = [
            (m._parameters, name, p)
            for m in module.modules()
            for name, p in m._parameters.items()
            if p is not None
        ]
        entry = entries[key] = _Entry(params)
    entry.calls += 1
    if TRACE_AFTER is None or entry.calls <= TRACE_AFTER or entry.traced is False:
        return None
    wrapper = make()  # what is traced, and what runs where its trace cannot

    def call(*args: Any) -> Any:
        if entry.traced is None:
            entry.traced = _trace(wrapper, args)
        if entry.traced is not False:
            try:
                return entry.traced(*args)
            except RuntimeError:  # whatever the trace cannot replay, the eager wrapper computes
                entry.traced = False
        return wrapper(*args)

    return call


def _trace(wrapper: nn.Module, args: tuple) -> Any:
    """A trace of ``wrapper`` at ``args``, or False where torch cannot make one."""
    try:
        with warnings.catch_warnings(), torch.no_grad():
            # shapes recorded as constants and torch.jit's deprecation notice are expected here
            warnings.simplefilter("ignore")
            return torch.jit.trace(wrapper, args, strict=False, check_trace=False)
    except Exception:  # noqa: BLE001 - a function that cannot be traced keeps its eager path
        return False
