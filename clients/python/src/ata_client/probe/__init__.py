"""FlashAttention-compatible attention probe for Hugging Face decoder models.

ATA's attention guidance needs, at decoder layer ``L``, the attention weights of the *last
query token* over the image tokens, per head and averaged over heads.  ``output_attentions=True``
only works with the eager attention implementation; SDPA and FlashAttention never materialise
the weights.  The probe computes the one attention row it needs:

1. a forward pre-hook on ``layers[L]``'s attention module records its inputs (hidden states,
   cache, mask) and picks the query token (the last non-padding token of each row, or
   ``query_position``);
2. the exact path: while the probe runs, transformers' attention functions (the
   ``ALL_ATTENTION_FUNCTIONS`` entries and each module file's ``eager_attention_forward``) are
   wrapped, and the wrapper hands the probe the *query and key the model itself computed*
   (:mod:`._intercept`), after every model-specific step: q/k norms under any name and in any
   order, RoPE or no RoPE on this layer (per-layer ``use_rope``, NoPE layers, global vs sliding
   layers), clipped q/k/v, position-dependent query scales, multimodal RoPE, one-tensor rotary
   functions.  What remains is the function's own part, done here in float32 for the one query
   row: the scaling it was given, soft-capping, GQA/MQA head grouping, the mask it was given
   (causal, padding, sliding window, prefix-LM; 4D, 2D or none) and attention sinks;
3. the fallback, for attention modules that call no such function: the row is recomputed from
   the layer's projections, norms and the model's ``apply_rotary_pos_emb``; modules with
   known features the recomputation cannot reproduce are refused (:class:`ProbeError`);
4. the image columns (``ImageSpan``: offset + count per camera) are gathered and reshaped to
   each camera's patch grid.

With ``early_exit=True`` (the default) the probe raises a private exception as soon as the row
is computed, inside layer ``L``'s attention: layers after ``L``, the final norm and the LM head
never run.  ``ProbeResult.layers_run`` counts the decoder layers entered (``L + 1``).

Never silently wrong: :meth:`AttentionProbe.verify` runs the probe and one eager pass of the same
model up to the checked layers, compares the row with the model's own eager attention weights,
and refuses (``ProbeError`` naming the family, the layer and the error) the layers above
tolerance.  The torch backend runs it at start-up.
"""

from ._layers import attention_of, find_decoder_layers, spans_from_token_id
from ._probe import TOLERANCE, AttentionProbe, probe_attention
from ._types import ImageSpan, ProbeCapture, ProbeError, ProbeResult, VerifyReport

__all__ = [
    "TOLERANCE",
    "AttentionProbe",
    "ImageSpan",
    "ProbeCapture",
    "ProbeError",
    "ProbeResult",
    "VerifyReport",
    "attention_of",
    "find_decoder_layers",
    "probe_attention",
    "spans_from_token_id",
]
