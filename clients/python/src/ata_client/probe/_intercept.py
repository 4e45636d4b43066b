"""Reading the query and key a model hands to its own attention function.

transformers' attention modules end in one call, ``attention_interface(self, query, key, value,
attention_mask, scaling=..., ...)``, where ``attention_interface`` is looked up at call time: in
``ALL_ATTENTION_FUNCTIONS`` (``sdpa``, ``flash_attention_2``, ...) or, for ``eager``, the
``eager_attention_forward`` of the module's own file.  By then the model has done everything
that is specific to it (projections, q/k norms before or after RoPE, RoPE or none on this layer,
clipping, position-dependent query scales, multimodal RoPE).  :func:`intercept` wraps those
functions while a probe is active; the wrapper calls the probe's callback for the probed
modules only and then the original function, unchanged.
"""

from __future__ import annotations

import inspect
import threading
import types
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from torch import nn


@dataclass
class AttentionCall:
    """One call of an attention function, as the model made it."""

    #: the function called (unwrapped)
    function: Callable[..., Any]
    #: positional arguments after ``module``: ``(query, key, value, attention_mask, ...)``
    args: tuple[Any, ...]
    kwargs: dict[str, Any]
    #: every argument by name, the function's defaults filled in, ``**kwargs`` flattened
    arguments: dict[str, Any]
    query: Any
    key: Any
    value: Any
    attention_mask: Any


#: ``callback(module, call)``
Callback = Callable[[nn.Module, AttentionCall], None]

_lock = threading.RLock()
_active: dict[int, list[Callback]] = {}
#: (id(owner dict), key) -> [owner dict, key, original, users]
_patches: dict[tuple[int, str], list[Any]] = {}
_ORIGINAL = "_ata_probe_original"


def _signature(fn: Callable[..., Any]) -> inspect.Signature | None:
    try:
        return inspect.signature(fn)
    except (TypeError, ValueError):
        return None


def _wrap(original: Callable[..., Any]) -> Callable[..., Any]:
    sig = _signature(original)

    def wrapper(module: Any, *args: Any, **kwargs: Any) -> Any:
        callbacks = _active.get(id(module))
        if callbacks:
            arguments: dict[str, Any] = {}
            positional: list[Any] = [module, *args]
            if sig is not None:
                try:
                    bound = sig.bind(module, *args, **kwargs)
                    bound.apply_defaults()
                    arguments = dict(bound.arguments)
                    positional = list(arguments.values())
                except TypeError:
                    arguments = {}
            if not arguments:
                arguments = dict(kwargs)
            for name, p in sig.parameters.items() if sig is not None else ():
                if p.kind is inspect.Parameter.VAR_KEYWORD and isinstance(arguments.get(name), dict):
                    arguments.update(arguments.pop(name))
            # (module, query, key, value, attention_mask) by position, whatever the function names them
            call = AttentionCall(
                function=original,
                args=args,
                kwargs=kwargs,
                arguments=arguments,
                query=arguments.get("query", positional[1] if len(positional) > 1 else None),
                key=arguments.get("key", positional[2] if len(positional) > 2 else None),
                value=arguments.get("value", positional[3] if len(positional) > 3 else None),
                attention_mask=arguments.get("attention_mask", positional[4] if len(positional) > 4 else None),
            )
            for cb in callbacks:
                cb(module, call)
        return original(module, *args, **kwargs)

    setattr(wrapper, _ORIGINAL, original)
    wrapper.__name__ = getattr(original, "__name__", "attention_forward")
    return wrapper


_GLOBALS_CACHE: dict[type, list[tuple[dict[str, Any], list[str]]]] = {}


def _forward_globals(module: nn.Module) -> list[tuple[dict[str, Any], list[str]]]:
    """Cached :func:`_find_forward_globals` per module class."""
    cls = type(module)
    found = _GLOBALS_CACHE.get(cls)
    if found is None:
        found = _GLOBALS_CACHE[cls] = _find_forward_globals(cls)
    return found


def _find_forward_globals(module_cls: type) -> list[tuple[dict[str, Any], list[str]]]:
    """The globals of each ``forward`` in the module's class hierarchy, and the names there that
    are attention functions (``*attention_forward*``, or named in ``forward``'s code)."""
    out = []
    seen: set[int] = set()
    for cls in module_cls.__mro__:
        fwd = cls.__dict__.get("forward")
        if fwd is None:
            continue
        fn = inspect.unwrap(fwd)
        g = getattr(fn, "__globals__", None)
        if not isinstance(g, dict) or id(g) in seen:
            continue
        seen.add(id(g))
        code_names = set(getattr(getattr(fn, "__code__", None), "co_names", ()))
        names = [
            k
            for k, v in g.items()
            if isinstance(v, types.FunctionType)
            and "attention" in k.lower()
            and (k.endswith("attention_forward") or k in code_names)
            and not k.startswith("_")
            and k not in ("create_causal_mask", "create_sliding_window_causal_mask")
        ]
        if names:
            out.append((g, names))
    return out


def _interface_dicts() -> list[dict[str, Any]]:
    try:
        from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS, AttentionInterface
    except ImportError:  # transformers is not installed: only module globals
        return []
    dicts: list[dict[str, Any]] = [AttentionInterface._global_mapping]
    local = getattr(ALL_ATTENTION_FUNCTIONS, "_local_mapping", None)
    if isinstance(local, dict):
        dicts.append(local)
    return dicts


def _patch(d: dict[str, Any], key: str) -> tuple[int, str] | None:
    value = d.get(key)
    if not callable(value):
        return None
    ident = (id(d), key)
    entry = _patches.get(ident)
    if entry is None:
        original = getattr(value, _ORIGINAL, value)
        d[key] = _wrap(original)
        _patches[ident] = [d, key, original, 1]
    else:
        entry[3] += 1
    return ident


def _unpatch(ident: tuple[int, str]) -> None:
    entry = _patches.get(ident)
    if entry is None:
        return
    entry[3] -= 1
    if entry[3] <= 0:
        d, key, original, _ = entry
        if getattr(d.get(key), _ORIGINAL, None) is original:
            d[key] = original
        del _patches[ident]


@contextmanager
def intercept(callbacks: Mapping[nn.Module, Callback]) -> Iterator[None]:
    """Call ``callbacks[module]`` with the query/key each module hands to its attention function."""
    idents: list[tuple[int, str]] = []
    with _lock:
        for d in _interface_dicts():
            for key in list(d):
                ident = _patch(d, key)
                if ident is not None:
                    idents.append(ident)
        for module in callbacks:
            for g, names in _forward_globals(module):
                for name in names:
                    ident = _patch(g, name)
                    if ident is not None:
                        idents.append(ident)
        for module, cb in callbacks.items():
            _active.setdefault(id(module), []).append(cb)
    try:
        yield
    finally:
        with _lock:
            for module, cb in callbacks.items():
                lst = _active.get(id(module), [])
                if cb in lst:
                    lst.remove(cb)
                if not lst:
                    _active.pop(id(module), None)
            for ident in reversed(idents):
                _unpatch(ident)


def eager_function_of(module: nn.Module) -> Callable[..., Any] | None:
    """The model's own eager attention function for ``module`` (unwrapped), if its file has one."""
    for g, _names in _forward_globals(module):
        fn = g.get("eager_attention_forward")
        if callable(fn):
            return getattr(fn, _ORIGINAL, fn)
    return None
