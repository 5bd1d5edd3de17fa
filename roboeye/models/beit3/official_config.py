"""A recorded torchscale ``EncoderConfig`` (a parity fixture's ``config``) -> ``Beit3Config``.

The record is the format of ``shared/fixtures/beit3_tiny.pt`` (fixtures README section 1.2): the
``EncoderConfig`` flags of unilm's ``_get_base_config`` plus provenance. This module is the one place
that reads it. Each key is mapped to a config field, required to have the one value this
re-implementation supports, checked for consistency with the mapped ones, or known to be unused by a
vision-only eval forward (text-side sizes, dropouts, init flags, provenance). Anything else is refused
with the key named.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

# Recorded name -> Beit3Config field (and the converter applied).
_FIELDS: dict[str, tuple[str, type]] = {
    "img_size": ("img_size", int),
    "patch_size": ("patch_size", int),
    "in_chans": ("in_chans", int),
    "encoder_embed_dim": ("embed_dim", int),
    "encoder_layers": ("depth", int),
    "encoder_attention_heads": ("num_heads", int),
    "encoder_ffn_embed_dim": ("ffn_dim", int),
    "layernorm_eps": ("layernorm_eps", float),
    "pos_embed_offset": ("pos_offset", int),
    "drop_path_rate": ("drop_path_rate", float),
}
_REQUIRED_FIELDS = (
    "img_size",
    "patch_size",
    "encoder_embed_dim",
    "encoder_layers",
    "encoder_attention_heads",
)
_REQUIRED_FIELDS += ("encoder_ffn_embed_dim",)
# Recorded name -> the only value implemented.
_FIXED: dict[str, Any] = {
    "multiway": True,
    "subln": True,
    "deepnorm": False,
    "layernorm_embedding": False,
    "no_scale_embedding": True,
    "xpos_rel_pos": False,
    "rel_pos_buckets": 0,
    "max_rel_pos": 0,
    "activation_fn": "gelu",
    "encoder_normalize_before": True,
    "normalize_output": True,  # the final encoder layer_norm exists
    "no_output_layer": True,
    "heads_bias": False,  # vision_head is Linear(C, C, bias=False)
    "input_norm_mean": (0.5, 0.5, 0.5),  # the embedder's preprocessing constants
    "input_norm_std": (0.5, 0.5, 0.5),
}
# Derived values the record may carry; each must agree with the mapped fields.
_DERIVED = frozenset({"head_dim", "attn_scaling", "vision_head_dim", "num_patches", "pos_embed_A_rows"})
# Not read by a vision-only forward in eval mode, or provenance.
_UNUSED = frozenset(
    {
        "vocab_size",  # text embedding
        "official_vocab_size",
        "max_source_positions",  # text position table (expert B)
        "share_encoder_input_output_embed",
        "dropout",  # all dropouts and checkpointing are off in eval
        "attention_dropout",
        "activation_dropout",
        "checkpoint_activations",
        "bert_init",  # init only
        "dtype",
        "mode",
        "perturbation",
        "seeds",
        "source",
        "torch_version",
        "torchscale_version",
        "input_transform_eval",
    }
)


def _same(got: Any, want: Any) -> bool:
    if isinstance(want, tuple):
        return isinstance(got, (list, tuple)) and len(got) == len(want) and all(map(_same, got, want))
    if isinstance(want, float):
        return isinstance(got, (int, float)) and abs(float(got) - want) <= 1e-9 * max(1.0, abs(want))
    if isinstance(want, bool):
        return got is want or got in (0, 1) and bool(got) == want
    return bool(got == want)


def beit3_kwargs_from_official(record: Mapping[str, Any]) -> dict[str, Any]:
    """``Beit3Config`` keyword arguments for a recorded ``EncoderConfig`` dict.

    Raises:
        ValueError: naming an unknown key, an unsupported value or an inconsistent derived value.
    """
    unknown = sorted(set(record) - set(_FIELDS) - set(_FIXED) - _DERIVED - _UNUSED)
    if unknown:
        known = sorted(set(_FIELDS) | set(_FIXED) | _DERIVED | _UNUSED)
        raise ValueError(f"recorded BEiT-3 config: unknown key(s) {unknown}; known: {known}")
    missing = [k for k in _REQUIRED_FIELDS if k not in record]
    if missing:
        raise ValueError(f"recorded BEiT-3 config lacks {missing}")
    for key, want in _FIXED.items():
        if key in record and not _same(record[key], want):
            raise ValueError(
                f"unsupported BEiT-3 config: {key}={record[key]!r}, only {want!r} is implemented"
            )
    img = record["img_size"]
    if isinstance(img, (list, tuple)):
        if len(img) != 2 or img[0] != img[1]:
            raise ValueError(
                f"unsupported BEiT-3 config: img_size={img!r}, only square images are implemented"
            )
        img = img[0]
    kwargs = {attr: conv(img if key == "img_size" else record[key]) for key, (attr, conv) in _FIELDS.items()
              if key in record}  # fmt: skip

    dim, heads = kwargs["embed_dim"], kwargs["num_heads"]
    grid = kwargs["img_size"] // kwargs["patch_size"]
    derived: dict[str, Any] = {
        "vision_head_dim": dim,
        "num_patches": grid * grid,
        "pos_embed_A_rows": kwargs.get("pos_offset", 2) + 1 + grid * grid,
    }
    if dim % heads == 0:
        derived["head_dim"] = dim // heads
        derived["attn_scaling"] = float((dim // heads) ** -0.5)
    for key, want in derived.items():
        if key in record and not _same(record[key], want):
            raise ValueError(
                f"recorded BEiT-3 config: {key}={record[key]!r} disagrees with the mapped fields "
                f"(expected {want!r})"
            )
    return kwargs
