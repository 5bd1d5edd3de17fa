"""A recorded official VGGT config (a parity fixture's ``config``) -> ``VGGTMatcherConfig``.

The record is the format of ``shared/fixtures/vggt_tiny.pt`` (fixtures README section 2.2/2.3): the
``Aggregator``, DINOv2 patch-embed and ``TrackHead`` constructor arguments, the LayerNorm eps of each
part, the image normalisation, plus provenance (seeds, source, torch version). This module is the one
place that reads it. Every key is either mapped to a config field, required to have the one value
this re-implementation supports, or known provenance; anything else is refused with the key named,
so a fixture made with an option we do not implement fails loudly instead of comparing the wrong
model.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .config import AggregatorConfig, DinoConfig, TrackHeadConfig, VGGTMatcherConfig

# Top-level keys that describe how the outputs were produced, not the model.
_PROVENANCE_KEYS = frozenset(
    {
        "dtype",
        "fused_attn",  # SDPA vs manual softmax: numerically equivalent within the tolerances
        "images_range",
        "mha_fastpath",
        "mode",
        "patch_embed_note",
        "perturbation",
        "query_points",
        "seeds",
        "source",
        "torch_version",
        "track_head_note",
    }
)
_SECTIONS = frozenset({"aggregator", "dino_patch_embed", "track_head"})
_TOP_LEVEL = frozenset(
    {"aggregator_norm_eps", "dino_norm_eps", "dpt_norm_eps", "qk_norm_eps", "image_norm_inside_aggregator"}
)

# Recorded name -> AggregatorConfig field.
_AGGREGATOR_FIELDS = {
    "img_size": "img_size",
    "patch_size": "patch_size",
    "embed_dim": "embed_dim",
    "depth": "depth",
    "num_heads": "num_heads",
    "mlp_ratio": "mlp_ratio",
    "num_register_tokens": "num_register_tokens",
    "qkv_bias": "qkv_bias",
    "proj_bias": "proj_bias",
    "ffn_bias": "ffn_bias",
    "qk_norm": "qk_norm",
    "rope_freq": "rope_freq",
    "init_values": "init_values",
}
# Recorded name -> the only value implemented.
_AGGREGATOR_FIXED: dict[str, Any] = {"aa_block_size": 1, "aa_order": ["frame", "global"]}
# Checked, not mapped: ``patch_embed`` (must be a DINOv2 factory name) and ``cached_layer_indices``
# (which layers the official aggregator returned; the rest are ``None`` in the fixture).
_AGGREGATOR_CHECKED = frozenset({"patch_embed", "cached_layer_indices"})

_DINO_FIELDS = {
    "embed_dim": "embed_dim",
    "depth": "depth",
    "num_heads": "num_heads",
    "mlp_ratio": "mlp_ratio",
    "num_register_tokens": "num_register_tokens",
    "init_values": "init_values",
    "norm_eps": "norm_eps",
    "interpolate_antialias": "interpolate_antialias",
}
_DINO_FIXED: dict[str, Any] = {"block_chunks": 0, "ffn_layer": "mlp", "interpolate_offset": 0.0}
# Without xFormers every block variant is the plain pre-LN block.
_DINO_BLOCK_FNS = frozenset(
    {"Block", "NestedTensorBlock", "partial(NestedTensorBlock, attn_class=MemEffAttention)"}
)

_TRACK_FIELDS = {
    "dim_in": "dim_in",
    "features": "features",
    "dpt_out_channels": "dpt_out_channels",
    "dpt_intermediate_layer_idx": "intermediate_layer_idx",
    "dpt_down_ratio": "down_ratio",
    "iters": "iters",
    "stride": "stride",
    "corr_levels": "corr_levels",
    "corr_radius": "corr_radius",
    "hidden_size": "hidden_size",
    "tracker_depth": "depth",
    "tracker_max_scale": "max_scale",
    "updateformer_num_heads": "num_heads",
    "updateformer_num_virtual_tracks": "num_virtual_tracks",
    "updateformer_mlp_ratio": "mlp_ratio",
    "predict_conf": "predict_conf",
}
_TRACK_FIXED: dict[str, Any] = {"dpt_feature_only": True, "dpt_pos_embed": False}
_TUPLE_FIELDS = frozenset({"dpt_out_channels", "intermediate_layer_idx"})

_IMAGE_NORM = {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}
_LN_EPS = 1e-5  # DPT norm and aggregator qk-norm are torch-default LayerNorms


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return (
            isinstance(a, (int, float))
            and isinstance(b, (int, float))
            and abs(a - b) <= 1e-12 * max(1.0, abs(b))
        )
    return bool(a == b)


def _read_section(
    record: Mapping[str, Any],
    name: str,
    fields: Mapping[str, str],
    fixed: Mapping[str, Any],
    checked: frozenset[str] = frozenset(),
) -> dict[str, Any]:
    """Mapped fields of one section; refuses unknown keys and unsupported fixed values."""
    section = record.get(name)
    if not isinstance(section, Mapping):
        raise ValueError(f"recorded VGGT config has no {name!r} section (got {type(section).__name__})")
    unknown = sorted(set(section) - set(fields) - set(fixed) - checked)
    if unknown:
        known = sorted(set(fields) | set(fixed) | checked)
        raise ValueError(f"recorded VGGT config: unknown key(s) {unknown} in {name!r}; known: {known}")
    for key, want in fixed.items():
        if key in section and not _same(section[key], want):
            raise ValueError(
                f"recorded VGGT config: {name}.{key}={section[key]!r} is not supported, only {want!r}"
            )
    out: dict[str, Any] = {}
    for key, attr in fields.items():
        if key in section:
            value = section[key]
            out[attr] = tuple(int(v) for v in value) if attr in _TUPLE_FIELDS else value
    return out


def _require_value(what: str, got: Any, want: Any) -> None:
    if not _same(got, want):
        raise ValueError(f"recorded VGGT config: {what}={got!r} is not supported, only {want!r}")


def config_from_official(record: Mapping[str, Any]) -> VGGTMatcherConfig:
    """Build the matcher config a recorded official config describes (adapters off).

    Raises:
        ValueError: naming an unknown key, an unsupported value, or an inconsistent combination.
    """
    unknown = sorted(set(record) - _PROVENANCE_KEYS - _SECTIONS - _TOP_LEVEL)
    if unknown:
        known = sorted(_PROVENANCE_KEYS | _SECTIONS | _TOP_LEVEL)
        raise ValueError(f"recorded VGGT config: unknown top-level key(s) {unknown}; known: {known}")

    agg = _read_section(record, "aggregator", _AGGREGATOR_FIELDS, _AGGREGATOR_FIXED, _AGGREGATOR_CHECKED)
    raw_agg = record["aggregator"]
    patch_embed = raw_agg.get("patch_embed", "dinov2_vitl14_reg")
    if not (isinstance(patch_embed, str) and patch_embed.startswith("dinov2_")):
        raise ValueError(
            f"recorded VGGT config: aggregator.patch_embed={patch_embed!r} is not supported, "
            "only a DINOv2 factory ('dinov2_*'; its dims are read from 'dino_patch_embed')"
        )
    if "aggregator_norm_eps" in record:
        agg["norm_eps"] = float(record["aggregator_norm_eps"])
    if "qk_norm_eps" in record:
        _require_value("qk_norm_eps", record["qk_norm_eps"], _LN_EPS)
    if "dpt_norm_eps" in record:
        _require_value("dpt_norm_eps", record["dpt_norm_eps"], _LN_EPS)
    if "image_norm_inside_aggregator" in record:
        norm = record["image_norm_inside_aggregator"]
        for key in ("mean", "std"):
            _require_value(f"image_norm_inside_aggregator.{key}", list(norm.get(key, [])), _IMAGE_NORM[key])
        extra = sorted(set(norm) - {"mean", "std"})
        if extra:
            raise ValueError(
                f"recorded VGGT config: unknown key(s) {extra} in 'image_norm_inside_aggregator'"
            )

    raw_dino = record.get("dino_patch_embed")
    dino_checked = frozenset({"block_fn", "patch_size", "img_size"})
    dino = _read_section(record, "dino_patch_embed", _DINO_FIELDS, _DINO_FIXED, dino_checked)
    assert isinstance(raw_dino, Mapping)  # _read_section checked it
    if "block_fn" in raw_dino and raw_dino["block_fn"] not in _DINO_BLOCK_FNS:
        raise ValueError(
            f"recorded VGGT config: dino_patch_embed.block_fn={raw_dino['block_fn']!r} is not supported, "
            f"only one of {sorted(_DINO_BLOCK_FNS)}"
        )
    base = AggregatorConfig(**agg)
    # The official __build_patch_embed__ passes the aggregator's image size, patch size and
    # register count to the DINO factory.
    for key, want in (("patch_size", base.patch_size), ("img_size", base.img_size)):
        if key in raw_dino:
            _require_value(f"dino_patch_embed.{key} (must equal the aggregator's)", raw_dino[key], want)
    dino.setdefault("num_register_tokens", base.num_register_tokens)
    if "dino_norm_eps" in record:
        if "norm_eps" in dino:
            _require_value(
                "dino_norm_eps (must equal dino_patch_embed.norm_eps)",
                record["dino_norm_eps"],
                dino["norm_eps"],
            )
        dino["norm_eps"] = float(record["dino_norm_eps"])
    dino_cfg = DinoConfig(pretrain_img_size=base.img_size, **dino)

    th = _read_section(record, "track_head", _TRACK_FIELDS, _TRACK_FIXED, frozenset({"patch_size"}))
    if "patch_size" in record["track_head"]:
        _require_value(
            "track_head.patch_size (must equal aggregator.patch_size)",
            record["track_head"]["patch_size"],
            base.patch_size,
        )
    th.setdefault("dim_in", 2 * base.embed_dim)
    cfg = VGGTMatcherConfig(
        aggregator=AggregatorConfig(**{**agg, "dino": dino_cfg}),
        track_head=TrackHeadConfig(**th),
    )

    cached = raw_agg.get("cached_layer_indices")
    if cached is not None:
        missing = sorted(set(cfg.track_head.intermediate_layer_idx) - {int(i) for i in cached})
        if missing:
            raise ValueError(
                f"recorded VGGT config: aggregator.cached_layer_indices {list(cached)} lacks the DPT "
                f"layers {missing}"
            )
        bad = sorted(int(i) for i in cached if not 0 <= int(i) < base.depth)
        if bad:
            raise ValueError(
                f"recorded VGGT config: cached_layer_indices {bad} out of range for depth {base.depth}"
            )
    return cfg
