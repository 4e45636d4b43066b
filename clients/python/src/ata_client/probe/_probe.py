"""The probe: hooks, query position, spans, early exit, and the self-check against eager attention."""

from __future__ import annotations

import inspect
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ._intercept import AttentionCall, intercept
from ._layers import attention_of, check_layers, family_of, find_decoder_layers
from ._rows import keep_from_4d, left_padding, recompute_row, row_from_call
from ._types import ImageSpan, ProbeCapture, ProbeError, ProbeResult, VerifyReport, _EarlyExit

#: default self-check tolerance (max absolute difference of attention probabilities) per dtype.
TOLERANCE = {torch.float64: 1e-6, torch.float32: 1e-4, torch.bfloat16: 3e-2, torch.float16: 1e-2}


@dataclass
class _Pending:
    """What the attention pre-hook saw for one call of a probed layer (prefill only)."""

    bound: dict[str, Any]
    q_pos: torch.Tensor
    keep: torch.Tensor | None
    seq: int


@dataclass
class _RunState:
    spans: tuple[ImageSpan, ...]
    query_position: int | None
    stop: bool
    once: bool
    last: int
    done: set[int] = field(default_factory=set)
    layers_entered: int = 0
    outer_mask: torch.Tensor | None = None
    decoder_mask: torch.Tensor | None = None
    pending: dict[int, _Pending] = field(default_factory=dict)
    results: dict[int, list[ProbeResult]] = field(default_factory=dict)
    error: ProbeError | None = None
    rerun: bool = False


def _hidden_of(bound: Mapping[str, Any], args: tuple[Any, ...]) -> torch.Tensor | None:
    h = bound.get("hidden_states", None)
    if isinstance(h, torch.Tensor):
        return h
    for a in (*args, *bound.values()):
        if isinstance(a, torch.Tensor) and a.dim() == 3:
            return a
    return None


class AttentionProbe:
    """Attention of the last query token to the image tokens at decoder layer ``layer``.

    >>> probe = AttentionProbe(model, layer=20)
    >>> res = probe.run(inputs, [ImageSpan(offset=1, count=256, grid=(16, 16))])
    >>> res.maps["image"]          # [B, 16, 16] head-mean attention
    >>> res.layers_run             # 21: early exit inside layer 20's attention
    >>> probe.verify(inputs).ok    # the probe's row equals eager attention on this model

    ``layers`` overrides the automatic search for the decoder layers
    (:func:`find_decoder_layers`).  After :meth:`verify` finds a layer above tolerance, runs at
    that layer raise :class:`ProbeError` (refusal) with the family, the layer and the error.
    """

    def __init__(self, model: nn.Module, layer: int, *, layers: nn.ModuleList | None = None) -> None:
        self.model = model
        self.family = family_of(model)
        if layers is None:
            name, layers = find_decoder_layers(model)
        else:
            layers = check_layers(model, layers)
            name = next((n for n, m in model.named_modules() if m is layers), "")
        self.layers = layers
        n = len(layers)
        if not -n <= layer < n:
            raise ProbeError(f"{self.family}: layer {layer} out of range for {n} decoder layers")
        self.layer = layer % n
        found = [attention_of(item) for item in layers]
        #: the layers that have self-attention (all, except in hybrid stacks)
        self.attention_layers = [i for i, a in enumerate(found) if a is not None]
        self.attns: list[nn.Module] = [a if a is not None else nn.Identity() for a in found]
        self._check_layer(self.layer)
        self.attn: nn.Module = self.attns[self.layer]
        # the module that owns the layers (the decoder model): its inputs carry the 2D padding mask
        parent = name.rsplit(".", 1)[0] if "." in name else ""
        self.decoder: nn.Module = model.get_submodule(parent) if name else model
        #: layer -> why the self-check refused it
        self.refused: dict[int, str] = {}
        self._signatures: dict[int, tuple[inspect.Signature, str | None]] = {}

    def _check_layer(self, i: int) -> None:
        if i not in self.attention_layers:
            raise ProbeError(
                f"{self.family}: layer {i} ({type(self.layers[i]).__name__}) has no self-attention module; "
                f"the layers with attention are {self.attention_layers}"
            )

    @property
    def num_layers(self) -> int:
        """Number of decoder layers."""
        return len(self.layers)

    # -- running --------------------------------------------------------------------------------

    def run(
        self,
        inputs: Mapping[str, Any],
        spans: Sequence[ImageSpan],
        *,
        early_exit: bool = True,
        query_position: int | None = None,
    ) -> ProbeResult:
        """Run ``model(**inputs)`` and return the attention at the probed layer.

        ``query_position=None`` takes the last non-padding token of each row
        (the last position under left padding); an int picks that index in
        every row (negative counts from the end).  ``use_cache`` defaults
        to False.
        """
        return self.run_layers(inputs, spans, [self.layer], early_exit=early_exit, query_position=query_position)[
            self.layer
        ]

    __call__ = run

    def run_layers(
        self,
        inputs: Mapping[str, Any],
        spans: Sequence[ImageSpan],
        layers: Sequence[int],
        *,
        early_exit: bool = True,
        query_position: int | None = None,
    ) -> dict[int, ProbeResult]:
        """Like :meth:`run` for several layers in one forward pass (early exit after the last)."""
        wanted = sorted({int(i) % self.num_layers for i in layers})
        if not wanted:
            raise ProbeError("no layers to probe")
        for i in wanted:
            self._check_layer(i)
            if i in self.refused:
                raise ProbeError(self.refused[i])
        kwargs = dict(inputs)
        kwargs.setdefault("use_cache", False)
        state = _RunState(
            spans=tuple(spans), query_position=query_position, stop=early_exit, once=True, last=wanted[-1]
        )
        output = None
        with torch.no_grad(), self._hooks(state, wanted):
            try:
                output = self.model(**kwargs)
            except _EarlyExit:
                pass
        if state.error is not None:
            raise state.error
        out: dict[int, ProbeResult] = {}
        for i in wanted:
            if not state.results.get(i):
                raise ProbeError(
                    f"{self.family}: layer {i}'s attention never ran (is the model a decoder with these layers?)"
                )
            res = state.results[i][0]
            res.layers_run = state.layers_entered
            res.early_exit = early_exit
            res.output = output
            out[i] = res
        return out

    @contextmanager
    def capture(self, spans: Sequence[ImageSpan], *, query_position: int | None = None) -> Iterator[ProbeCapture]:
        """Record the probed attention during the caller's own forward passes (no early exit).

        Every prefill pass (the probed layer's cache is empty) through the
        layer adds one result, e.g. the first step of ``model.generate``;
        decode steps are ignored.
        """
        if self.layer in self.refused:
            raise ProbeError(self.refused[self.layer])
        cap = ProbeCapture()
        state = _RunState(spans=tuple(spans), query_position=query_position, stop=False, once=False, last=self.layer)
        state.results[self.layer] = cap.results
        with self._hooks(state, [self.layer]):
            yield cap
        if state.error is not None:
            raise state.error

    # -- the self-check -----------------------------------------------------------------------

    def verify(
        self,
        inputs: Mapping[str, Any],
        spans: Sequence[ImageSpan] = (),
        *,
        layers: Sequence[int] | None = None,
        tolerance: float | None = None,
        query_position: int | None = None,
        refuse: bool = True,
    ) -> VerifyReport:
        """Check the probe on this model: its row against the model's own eager attention weights.

        Two short passes on ``inputs``: the probe (as it runs when serving, early exit after the
        last checked layer) and an eager pass of the same model up to that layer, reading the
        attention weights layer by layer returns.  ``layers`` defaults to the probed layer.
        ``tolerance`` defaults to :data:`TOLERANCE` for the model's dtype.  With ``refuse``,
        layers above tolerance (or that could not be checked) are refused by later runs.
        """
        t0 = time.perf_counter()
        wanted = sorted({int(i) % self.num_layers for i in (layers if layers is not None else [self.layer])})
        if tolerance is None:
            p = next(self.layers.parameters(), None)
            tolerance = TOLERANCE.get(p.dtype if p is not None else torch.float32, 3e-2)
        report = VerifyReport(family=self.family, errors={}, tolerance=float(tolerance))
        for i in wanted:
            self.refused.pop(i, None)
        results: dict[int, ProbeResult] = {}
        try:
            results = self.run_layers(inputs, spans, wanted, early_exit=True, query_position=query_position)
            report.layers_run = next(iter(results.values())).layers_run
        except ProbeError as e:
            for i in wanted:
                report.failures[i] = str(e)
        if results:
            try:
                refs, entered = self._eager_weights(inputs, wanted)
                report.layers_run += entered
            except ProbeError as e:
                refs = {}
                for i in wanted:
                    report.failures[i] = f"cannot check against eager attention: {e}"
            for i in wanted:
                if i in report.failures:
                    continue
                ref = refs.get(i)
                res = results[i]
                if ref is None:
                    report.failures[i] = "the layer returned no eager attention weights to check against"
                    continue
                err = 0.0
                for b in range(res.row.shape[0]):
                    q = int(res.query_positions[b])
                    want = ref[b, :, q, : res.row.shape[-1]].float()
                    if want.shape != res.row[b].shape:
                        report.failures[i] = (
                            f"eager weights {tuple(ref.shape)} do not match the row {tuple(res.row.shape)}"
                        )
                        break
                    d = (res.row[b].float() - want).abs()
                    err = max(err, float(torch.nan_to_num(d, nan=float("inf")).max()))
                report.errors[i] = err
        report.seconds = time.perf_counter() - t0
        if refuse and not report.ok:
            msg = report.message()
            for i in wanted:
                if i in report.failures or report.errors.get(i, 0.0) > report.tolerance:
                    self.refused[i] = f"refused after the self-check: {msg}"
        return report

    def _eager_weights(self, inputs: Mapping[str, Any], wanted: Sequence[int]) -> tuple[dict[int, torch.Tensor], int]:
        """The eager attention weights ``[B, H, S, S]`` of the wanted layers (early exit after the last)."""
        refs: dict[int, torch.Tensor] = {}
        entered = [0]
        last = max(wanted)

        def grab(i: int) -> Any:
            def hook(module: nn.Module, args: Any, output: Any) -> None:
                outs = output if isinstance(output, (tuple, list)) else (output,)
                for o in outs[1:] if len(outs) > 1 else outs:
                    if isinstance(o, torch.Tensor) and o.dim() == 4:
                        refs[i] = o.detach()
                        break
                if i == last:
                    raise _EarlyExit()

            return hook

        def count(module: nn.Module, args: Any) -> None:
            entered[0] += 1

        kwargs = dict(inputs)
        kwargs.setdefault("use_cache", False)
        if _accepts(self.model, "output_attentions"):
            kwargs["output_attentions"] = True
        with ExitStack() as stack, torch.no_grad():
            stack.enter_context(_eager_mode(self.model, self.attns[last]))
            for i in wanted:
                stack.callback(self.attns[i].register_forward_hook(grab(i)).remove)
            for layer in self.layers:
                stack.callback(layer.register_forward_pre_hook(count).remove)
            try:
                self.model(**kwargs)
            except _EarlyExit:
                pass
            except Exception as e:
                raise ProbeError(f"the eager pass failed: {type(e).__name__}: {e}") from e
        return refs, entered[0]

    # -- hooks ----------------------------------------------------------------------------------

    def _bind(self, i: int, args: tuple[Any, ...], kwargs: dict[str, Any]) -> dict[str, Any]:
        if i not in self._signatures:
            sig = inspect.signature(self.attns[i].forward)
            var_kw = next((p.name for p in sig.parameters.values() if p.kind is inspect.Parameter.VAR_KEYWORD), None)
            self._signatures[i] = (sig, var_kw)
        sig, var_kw = self._signatures[i]
        try:
            bound = dict(sig.bind_partial(*args, **kwargs).arguments)
        except TypeError:
            bound = dict(kwargs)
        extra = bound.pop(var_kw, None) if var_kw else None
        if isinstance(extra, dict):
            bound.update(extra)
        return bound

    @contextmanager
    def _hooks(self, state: _RunState, wanted: Sequence[int]) -> Iterator[None]:
        handles = []
        index = {id(self.attns[i]): i for i in wanted}
        inner = {id(m): i for i in wanted for m in self.attns[i].modules()}

        def fail(e: ProbeError) -> None:
            state.error = e
            state.done.update(wanted)
            if state.stop:
                raise _EarlyExit() from e

        def on_outer(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
            m = kwargs.get("attention_mask", None)
            state.outer_mask = m if isinstance(m, torch.Tensor) and m.dim() == 2 else None

        def on_decoder(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
            m = kwargs.get("attention_mask", None)
            state.decoder_mask = m if isinstance(m, torch.Tensor) and m.dim() == 2 else None
            state.layers_entered = 0

        def on_layer(module: nn.Module, args: tuple[Any, ...]) -> None:
            state.layers_entered += 1

        def on_attn(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
            if state.rerun:
                return
            i = index[id(module)]
            if i in state.done:
                return
            try:
                bound = self._bind(i, args, kwargs)
                hidden = _hidden_of(bound, args)
                if hidden is None or hidden.dim() != 3:
                    raise ProbeError(
                        f"{self.family}: layer {i}: could not find hidden_states [B, S, D] among the inputs"
                    )
                if not self._is_prefill(bound, i):
                    return
                bound["hidden_states"] = hidden
                state.pending[i] = self._pending(bound, hidden, state)
            except ProbeError as e:
                fail(e)

        def on_function(module: nn.Module, call: AttentionCall) -> None:
            i = inner[id(module)]
            p = state.pending.pop(i, None)
            if p is None:
                return
            try:
                query = call.query
                if not isinstance(query, torch.Tensor) or query.dim() != 4 or query.shape[-2] != p.seq:
                    raise ProbeError(
                        f"{self.family}: layer {i}: the attention function got a query of shape "
                        f"{tuple(getattr(query, 'shape', ()))} for a sequence of {p.seq}"
                    )
                if call.arguments.get("softcap") and getattr(call.function, "__name__", "") == "sdpa_attention_forward":
                    raise ProbeError(
                        f"{self.family}: layer {i}: the model runs SDPA, which drops its attention soft-cap "
                        f"({call.arguments.get('softcap')}): its attention is not the model's; load it with eager"
                    )
                row = row_from_call(module, i, call, p.q_pos, p.keep)[..., : p.seq]
                self._record(state, i, row, p, "intercepted")
            except ProbeError as e:
                fail(e)
            except Exception as e:
                fail(ProbeError(f"{self.family}: layer {i}: {type(e).__name__}: {e}"))
            if state.stop and i == state.last:
                raise _EarlyExit()

        def on_attn_done(module: nn.Module, args: Any, kwargs: dict[str, Any], output: Any) -> None:
            if state.rerun:
                return
            i = index[id(module)]
            p = state.pending.pop(i, None)
            if p is not None:  # the module never called an attention function
                try:
                    row = self._own_weights(state, module, args, kwargs, p)
                    if row is not None:
                        self._record(state, i, row, p, "module-weights")
                    else:
                        row = recompute_row(module, i, p.bound, p.q_pos, p.keep, self.decoder)
                        self._record(state, i, row, p, "recomputed")
                except ProbeError as e:
                    fail(ProbeError(f"{self.family}: layer {i}: {e}"))
                except Exception as e:
                    fail(ProbeError(f"{self.family}: layer {i}: {type(e).__name__}: {e}"))
            if state.stop and i == state.last and i in state.done:
                raise _EarlyExit()

        handles.append(self.model.register_forward_pre_hook(on_outer, with_kwargs=True))
        if self.decoder is not self.model:
            handles.append(self.decoder.register_forward_pre_hook(on_decoder, with_kwargs=True))
        for layer in self.layers:
            handles.append(layer.register_forward_pre_hook(on_layer))
        for i in wanted:
            handles.append(self.attns[i].register_forward_pre_hook(on_attn, with_kwargs=True))
            handles.append(self.attns[i].register_forward_hook(on_attn_done, with_kwargs=True))
        try:
            # the function may be called by the attention module or by a module inside it (BERT's `self`)
            routes = {m: on_function for i in wanted for m in self.attns[i].modules()}
            with intercept(routes):
                yield
        finally:
            for h in handles:
                h.remove()

    def _own_weights(
        self, state: _RunState, module: nn.Module, args: Any, kwargs: dict[str, Any], p: _Pending
    ) -> torch.Tensor | None:
        """For a module that calls no attention function: its own weights, from running it once more
        with ``output_attentions=True`` (old-style attention classes compute them eagerly then).
        None when it cannot (a cache would be written twice, or no weights come back)."""
        for key in ("cache", "past_key_values", "past_key_value", "layer_past"):
            if p.bound.get(key) is not None:
                return None
        try:
            params = inspect.signature(module.forward).parameters
        except (TypeError, ValueError):
            return None
        if "output_attentions" not in params:
            return None
        kw = dict(kwargs)
        kw["output_attentions"] = True
        state.rerun = True
        try:
            with torch.no_grad():
                out = module(*args, **kw)
        except Exception:
            return None
        finally:
            state.rerun = False
        outs = out if isinstance(out, (tuple, list)) else (out,)
        w = next((o for o in outs[1:] if isinstance(o, torch.Tensor) and o.dim() == 4 and o.shape[-2] == p.seq), None)
        if w is None:
            return None
        b = torch.arange(w.shape[0], device=w.device)
        return w[b, :, p.q_pos.to(w.device)].to(torch.float64 if w.dtype == torch.float64 else torch.float32)

    def _is_prefill(self, bound: Mapping[str, Any], i: int) -> bool:
        for key in ("cache", "past_key_values", "past_key_value", "layer_past"):
            cache = bound.get(key, None)
            if cache is None:
                continue
            get_len = getattr(cache, "get_seq_length", None)
            if get_len is not None:
                try:
                    return int(get_len(i)) == 0
                except Exception:
                    return True
        return True

    def _pending(self, bound: dict[str, Any], hidden: torch.Tensor, state: _RunState) -> _Pending:
        batch, seq, _ = hidden.shape
        device = hidden.device
        keep = None
        for m in (state.decoder_mask, state.outer_mask):
            if m is not None and m.shape[-1] == seq:
                keep = m.to(device).bool().expand(batch, seq)
                break
        if keep is None:
            keep = keep_from_4d(bound.get("attention_mask", None), batch, seq)
            if keep is not None:
                keep = keep.to(device)
        if state.query_position is not None:
            p = state.query_position % seq
            q_pos = torch.full((batch,), p, dtype=torch.long, device=device)
        elif keep is not None:
            idx = torch.arange(seq, device=device).expand(batch, seq)
            q_pos = torch.where(keep, idx, torch.full_like(idx, -1)).max(dim=-1).values
            q_pos = torch.where(q_pos < 0, torch.full_like(q_pos, seq - 1), q_pos)
        else:
            q_pos = torch.full((batch,), seq - 1, dtype=torch.long, device=device)
        return _Pending(bound=bound, q_pos=q_pos, keep=keep, seq=seq)

    def _record(self, state: _RunState, i: int, row: torch.Tensor, p: _Pending, method: str) -> None:
        res = _result(i, row, p, state.spans)
        res.method = method
        state.results.setdefault(i, []).append(res)
        if state.once:
            state.done.add(i)


def _result(layer: int, row: torch.Tensor, p: _Pending, spans: tuple[ImageSpan, ...]) -> ProbeResult:
    batch, seq, device = row.shape[0], p.seq, row.device
    lead = left_padding(p.keep, batch, device)
    offsets = []
    for span in spans:
        if isinstance(span.offset, int):
            off = torch.full((batch,), int(span.offset), dtype=torch.long, device=device)
        else:
            vals = [int(o) for o in span.offset]
            if len(vals) != batch:
                raise ProbeError(f"span {span.name!r}: {len(vals)} offsets for a batch of {batch}")
            off = torch.tensor(vals, dtype=torch.long, device=device)
        if span.relative_to == "first_token":
            off = off + lead
        elif span.relative_to != "sequence":
            raise ProbeError(f"span {span.name!r}: unknown relative_to {span.relative_to!r}")
        if bool((off < 0).any()) or bool((off + span.count > seq).any()):
            raise ProbeError(
                f"span {span.name!r} ({span.count} tokens at {off.tolist()}) exceeds the sequence of {seq}"
            )
        offsets.append(off)
    n_heads = row.shape[1]
    per_head_parts = []
    maps: dict[str, torch.Tensor] = {}
    maps_per_head: dict[str, torch.Tensor] = {}
    for span, off in zip(spans, offsets, strict=True):
        gh, gw = span.resolved_grid()
        cols = off[:, None] + torch.arange(span.count, device=device)[None, :]  # [B, N]
        part = row.gather(-1, cols[:, None, :].expand(batch, n_heads, span.count))  # [B, H, N]
        per_head_parts.append(part)
        if span.name in maps:
            raise ProbeError(f"two spans are named {span.name!r}")
        maps_per_head[span.name] = part.reshape(batch, n_heads, gh, gw)
        maps[span.name] = part.mean(dim=1).reshape(batch, gh, gw)
    per_head = torch.cat(per_head_parts, dim=-1) if per_head_parts else row[..., :0]
    span_offsets = torch.stack(offsets, dim=-1) if offsets else torch.zeros(batch, 0, dtype=torch.long)
    return ProbeResult(
        layer=layer,
        per_head=per_head,
        row=row,
        query_positions=p.q_pos,
        span_offsets=span_offsets,
        spans=spans,
        maps=maps,
        maps_per_head=maps_per_head,
    )


def _accepts(model: nn.Module, name: str) -> bool:
    try:
        params = inspect.signature(model.forward).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


@contextmanager
def _eager_mode(model: nn.Module, attn: nn.Module) -> Iterator[None]:
    """Switch the transformers model(s) that own ``attn`` to eager attention, and back."""
    owners = []
    for m in model.modules():
        if callable(getattr(m, "set_attn_implementation", None)) and any(x is attn for x in m.modules()):
            owners.append(m)
            break  # the outermost one switches its sub-models too
    saved = []
    for m in owners:
        cfg: Any = getattr(m, "config", None)
        impl = getattr(cfg, "_attn_implementation", None)
        if impl not in (None, "eager"):
            saved.append((m, impl))
            m.set_attn_implementation("eager")  # type: ignore[operator]
    try:
        yield
    finally:
        for m, impl in reversed(saved):
            m.set_attn_implementation(impl)  # type: ignore[operator]


def probe_attention(
    model: nn.Module,
    inputs: Mapping[str, Any],
    layer: int,
    spans: Sequence[ImageSpan],
    *,
    early_exit: bool = True,
    query_position: int | None = None,
    layers: nn.ModuleList | None = None,
) -> ProbeResult:
    """One-shot :class:`AttentionProbe` run."""
    return AttentionProbe(model, layer, layers=layers).run(
        inputs, spans, early_exit=early_exit, query_position=query_position
    )
