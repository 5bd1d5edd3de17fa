"""BEiT-3 vision tower (vision expert only) with the retrieval heads RoboEye uses.

Paper: "Image as a Foreign Language: BEiT Pretraining for All Vision and Vision-Language Tasks",
Wang et al. 2022, https://arxiv.org/abs/2208.10442. RoboEye (2D stage): https://arxiv.org/abs/2509.14966.

An independent re-implementation, written from the facts in ``shared/notes/official-code-facts.md`` and
``shared/fixtures/README.md`` (section 1), which describe torchscale 0.2.0 ``BEiT3`` as called by
``microsoft/unilm`` ``beit3/modeling_finetune.py::BEiT3ForRetrieval``. No code was copied.

The official model is a *multiway* transformer: every attention projection, layer norm and FFN exists twice,
expert ``A`` for image tokens and expert ``B`` for text tokens. A vision-only forward runs only ``A``, so this
module keeps one copy and ``checkpoint_filter_fn`` drops the ``.A`` segment and prunes ``B``.

Conventions that must be matched (each one breaks parity when flipped):
  * position table rows start at 2 (fairseq offset): token t of ``[cls; patches]`` adds row ``t + 2``;
  * sub-LN: LayerNorm on the attention output before ``out_proj`` (``inner_attn_ln``) and on the FFN hidden
    layer before ``fc2`` (``ffn_layernorm``), plus pre-norm residual blocks and a final ``layer_norm``;
  * exact GELU and attention softmax computed in float32;
  * the position table is resized at load time only: keep the first 3 rows (2 offset rows + cls), bicubic
    ``align_corners=False`` without antialias on the patch grid.

Legend: B batch, S views, P tokens (1 cls + patches), C channels, H/W pixels, N patches.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from roboeye.errors import CheckpointError

__all__ = [
    "Beit3Config",
    "Beit3Output",
    "Beit3Retrieval",
    "Beit3MultiViewHead",
    "checkpoint_filter_fn",
    "to_checkpoint_key",
    "resize_pos_table",
    "load_checkpoint_into",
    "read_checkpoint_file",
    "create_model",
    "VARIANTS",
    "LANGUAGE_ONLY_PATTERNS",
    "MULTIVIEW_HEAD_PATTERNS",
]

Pooling = Literal["cls", "mean_patch"]


# ----------------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Beit3Config:
    """Hyper-parameters of the vision tower and its pooling head (defaults: BEiT-3 base, 224 px)."""

    # backbone
    img_size: int = 224  # square input side in pixels; the official loader resizes the position table to it
    patch_size: int = 16  # Conv2d kernel and stride of the patch embedding
    in_chans: int = 3  # RGB
    embed_dim: int = 768  # C, token width
    depth: int = 12  # number of encoder layers
    num_heads: int = 12  # attention heads; embed_dim must divide evenly
    ffn_dim: int = 3072  # FFN hidden width
    layernorm_eps: float = 1e-5  # every LayerNorm of the tower (torchscale EncoderConfig default)
    pos_offset: int = 2  # fairseq position offset: rows 0 and 1 of the table are never read
    drop_path_rate: float = 0.0  # stochastic depth, linear over layers; training only (RoboLLM recipe: 0.2)

    # head
    pooling: Pooling = "cls"  # "cls": vision_head([CLS]); "mean_patch": fc_norm(mean of patch tokens)
    fc_norm_eps: float = 1e-5  # eps of fc_norm (torch LayerNorm default, as unilm's heads use)

    def __post_init__(self) -> None:
        if self.pooling not in ("cls", "mean_patch"):
            raise ValueError(f"pooling must be 'cls' or 'mean_patch', got {self.pooling!r}")
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})"
            )
        if self.img_size % self.patch_size:
            raise ValueError(
                f"img_size ({self.img_size}) must be divisible by patch_size ({self.patch_size})"
            )
        if self.depth < 1:
            raise ValueError(f"depth must be at least 1, got {self.depth}")

    @property
    def grid_size(self) -> int:
        """Patches per side."""
        return self.img_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid_size**2

    @property
    def pos_rows(self) -> int:
        """Rows of the position table: offset rows + cls + patches (199 for base at 224 px)."""
        return self.pos_offset + 1 + self.num_patches

    @classmethod
    def from_official(cls, cfg: Mapping[str, Any], **overrides: Any) -> Beit3Config:
        """Build from a torchscale ``EncoderConfig``-style dict (as stored in the parity fixtures).

        Flags this re-implementation does not support are rejected with the offending value.
        """
        required = {
            "multiway": True,
            "subln": True,
            "deepnorm": False,
            "layernorm_embedding": False,
            "no_scale_embedding": True,
            "xpos_rel_pos": False,
        }
        for key, want in required.items():
            if key in cfg and bool(cfg[key]) != want:
                raise ValueError(f"unsupported BEiT-3 config: {key}={cfg[key]!r}, only {want} is implemented")
        if cfg.get("rel_pos_buckets", 0):
            raise ValueError(f"unsupported BEiT-3 config: rel_pos_buckets={cfg['rel_pos_buckets']}, want 0")
        if cfg.get("activation_fn", "gelu") != "gelu":
            raise ValueError(f"unsupported activation_fn {cfg['activation_fn']!r}, only 'gelu' is supported")
        kwargs: dict[str, Any] = {
            "img_size": int(cfg["img_size"]),
            "patch_size": int(cfg["patch_size"]),
            "in_chans": int(cfg.get("in_chans", 3)),
            "embed_dim": int(cfg["encoder_embed_dim"]),
            "depth": int(cfg["encoder_layers"]),
            "num_heads": int(cfg["encoder_attention_heads"]),
            "ffn_dim": int(cfg["encoder_ffn_embed_dim"]),
            "layernorm_eps": float(cfg.get("layernorm_eps", 1e-5)),
            "pos_offset": int(cfg.get("pos_embed_offset", 2)),
            "drop_path_rate": float(cfg.get("drop_path_rate", 0.0)),
        }
        kwargs.update(overrides)
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ----------------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------------


class DropPath(nn.Module):
    """Per-sample stochastic depth; identity in eval mode or at rate 0."""

    def __init__(self, rate: float) -> None:
        super().__init__()
        self.rate = rate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep


class VisionEmbed(nn.Module):
    """Patch convolution plus a learned [CLS] token; checkpoint prefix ``beit3.vision_embed``."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.img_size = cfg.img_size
        self.proj = nn.Conv2d(cfg.in_chans, cfg.embed_dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.embed_dim))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W), already normalised -> tokens (B, P, C) = [cls; patches (row-major)]."""
        if images.ndim != 4 or images.shape[1] != self.proj.in_channels:
            raise ValueError(
                f"expected images of shape (B, {self.proj.in_channels}, H, W), got {tuple(images.shape)}"
            )
        h, w = images.shape[-2:]
        if (h, w) != (self.img_size, self.img_size):
            raise ValueError(f"expected {self.img_size}x{self.img_size} input, got {h}x{w}")
        x = self.proj(images).flatten(2).transpose(1, 2)  # (B, N, C)
        cls = self.cls_token.expand(x.shape[0], -1, -1)  # (B, 1, C)
        return torch.cat([cls, x], dim=1)  # (B, P, C)


class SelfAttention(nn.Module):
    """Multi-head self-attention with sub-LN (``inner_attn_ln``) before the output projection."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        c = cfg.embed_dim
        self.num_heads = cfg.num_heads
        self.head_dim = c // cfg.num_heads
        self.q_proj = nn.Linear(c, c)
        self.k_proj = nn.Linear(c, c)
        self.v_proj = nn.Linear(c, c)
        self.out_proj = nn.Linear(c, c)
        self.inner_attn_ln = nn.LayerNorm(c, eps=cfg.layernorm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, P, C) -> (B, P, C)."""
        b, p, c = x.shape

        def heads(t: torch.Tensor) -> torch.Tensor:
            return t.view(b, p, self.num_heads, self.head_dim).transpose(1, 2)  # (B, heads, P, C/heads)

        q, k, v = heads(self.q_proj(x)), heads(self.k_proj(x)), heads(self.v_proj(x))
        if x.dtype == torch.float32:
            attn = F.scaled_dot_product_attention(q, k, v)  # scale head_dim^-0.5, as the official q scaling
        else:
            # Half precision: the official softmax runs in float32; keep that island.
            weights = (q * self.head_dim**-0.5) @ k.transpose(-2, -1)  # (B, heads, P, P)
            attn = weights.softmax(dim=-1, dtype=torch.float32).type_as(v) @ v
        attn = attn.transpose(1, 2).reshape(b, p, c)  # (B, P, C)
        return self.out_proj(self.inner_attn_ln(attn))


class FeedForward(nn.Module):
    """fc1 -> GELU (in float32) -> sub-LN ``ffn_layernorm`` -> fc2."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.embed_dim, cfg.ffn_dim)
        self.fc2 = nn.Linear(cfg.ffn_dim, cfg.embed_dim)
        self.ffn_layernorm = nn.LayerNorm(cfg.ffn_dim, eps=cfg.layernorm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, P, C) -> (B, P, C)."""
        h = self.fc1(x)  # (B, P, ffn_dim)
        h = F.gelu(h.float()).type_as(h)
        return self.fc2(self.ffn_layernorm(h))


class EncoderLayer(nn.Module):
    """Pre-norm block: ``x + attn(LN x)`` then ``x + ffn(LN x)``."""

    def __init__(self, cfg: Beit3Config, drop_path: float = 0.0) -> None:
        super().__init__()
        self.self_attn_layer_norm = nn.LayerNorm(cfg.embed_dim, eps=cfg.layernorm_eps)
        self.self_attn = SelfAttention(cfg)
        self.final_layer_norm = nn.LayerNorm(cfg.embed_dim, eps=cfg.layernorm_eps)
        self.ffn = FeedForward(cfg)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, P, C) -> (B, P, C)."""
        x = x + self.drop_path(self.self_attn(self.self_attn_layer_norm(x)))
        return x + self.drop_path(self.ffn(self.final_layer_norm(x)))


class Encoder(nn.Module):
    """Position table, layers and the output LayerNorm; checkpoint prefix ``beit3.encoder``."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.pos_offset = cfg.pos_offset
        self.embed_positions = nn.Embedding(cfg.pos_rows, cfg.embed_dim)
        # linear stochastic-depth schedule, computed in Python so construction works on the meta device
        rates = [cfg.drop_path_rate * i / max(cfg.depth - 1, 1) for i in range(cfg.depth)]
        self.layers = nn.ModuleList(EncoderLayer(cfg, rate) for rate in rates)
        self.layer_norm = nn.LayerNorm(cfg.embed_dim, eps=cfg.layernorm_eps)

    def forward(
        self, tokens: torch.Tensor, keep_intermediates: bool = False
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """tokens (B, P, C) -> encoder_out (B, P, C) and, if asked, ``layer{i}_in/_out`` (B, P, C) each."""
        p = tokens.shape[1]
        if p + self.pos_offset > self.embed_positions.num_embeddings:
            raise ValueError(
                f"{p} tokens need {p + self.pos_offset} position rows, table has "
                f"{self.embed_positions.num_embeddings}"
            )
        pos = self.embed_positions.weight[self.pos_offset : self.pos_offset + p]  # (P, C), fairseq offset
        x = tokens + pos.to(tokens.dtype)  # (B, P, C)
        inter: dict[str, torch.Tensor] = {}
        for i, layer in enumerate(self.layers):
            if keep_intermediates:
                inter[f"layer{i}_in"] = x
            x = layer(x)
            if keep_intermediates:
                inter[f"layer{i}_out"] = x
        return self.layer_norm(x), inter


class VisionTower(nn.Module):
    """The ``beit3`` sub-module: vision embedding and encoder, expert A only."""

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.vision_embed = VisionEmbed(cfg)
        self.encoder = Encoder(cfg)

    def forward(
        self, images: torch.Tensor, keep_intermediates: bool = False
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        tokens = self.vision_embed(images)  # (B, P, C)
        out, inter = self.encoder(tokens, keep_intermediates)
        if keep_intermediates:
            inter["vision_embed_out"] = tokens
        return out, inter


# ----------------------------------------------------------------------------------------------------
# Models
# ----------------------------------------------------------------------------------------------------


@dataclass
class Beit3Output:
    """What ``Beit3Retrieval.forward`` returns.

    encoder_out: (B, P, C) float, tokens after the final ``layer_norm``; index 0 is [CLS].
    pooled: (B, C) float, the head output before normalisation (``vision_head([CLS])`` or
        ``fc_norm(mean(patches))``); this is what RoboEye's code compares by raw dot product.
    embedding: (B, C) float, ``pooled`` L2-normalised (unit rows).
    intermediates: ``vision_embed_out`` and ``layer{i}_in/_out``, each (B, P, C); empty unless requested.
    """

    encoder_out: torch.Tensor
    pooled: torch.Tensor
    embedding: torch.Tensor
    intermediates: dict[str, torch.Tensor] = field(default_factory=dict)


class Beit3Retrieval(nn.Module):
    """Vision tower + one pooling head. Attribute names follow the official retrieval checkpoints.

    ``vision_head`` (Linear, no bias) exists only for ``pooling="cls"``; ``fc_norm`` (LayerNorm) only for
    ``pooling="mean_patch"`` (RoboEye's single-view ``armbenchpick1`` model); the other is ``None``.
    """

    def __init__(self, cfg: Beit3Config) -> None:
        super().__init__()
        self.cfg = cfg
        self.beit3 = VisionTower(cfg)
        c = cfg.embed_dim
        self.vision_head = nn.Linear(c, c, bias=False) if cfg.pooling == "cls" else None
        self.fc_norm = nn.LayerNorm(c, eps=cfg.fc_norm_eps) if cfg.pooling == "mean_patch" else None
        self.init_weights()

    @property
    def dim(self) -> int:
        return self.cfg.embed_dim

    def init_weights(self) -> None:
        """Official-style init: trunc-normal(0.02) Linear/Conv weights, zero biases, unit LayerNorms.

        The tower is initialised before the heads, so a seed gives the same tower whatever the pooling.
        """
        for part in (self.beit3, self.vision_head, self.fc_norm):
            for m in part.modules() if part is not None else ():
                if isinstance(m, nn.Linear | nn.Conv2d):
                    nn.init.trunc_normal_(m.weight, std=0.02, a=-0.02, b=0.02)
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)
                elif isinstance(m, nn.LayerNorm):
                    nn.init.ones_(m.weight)
                    nn.init.zeros_(m.bias)
            if part is self.beit3:
                nn.init.zeros_(self.beit3.vision_embed.cls_token)
                nn.init.normal_(self.beit3.encoder.embed_positions.weight)

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) normalised -> encoder_out (B, P, C)."""
        return self.beit3(images)[0]

    def pool(self, encoder_out: torch.Tensor) -> torch.Tensor:
        """encoder_out (B, P, C) -> pooled (B, C), before L2 normalisation."""
        if self.vision_head is not None:
            return self.vision_head(encoder_out[:, 0])
        assert self.fc_norm is not None
        return self.fc_norm(encoder_out[:, 1:].mean(dim=1))

    def forward(self, images: torch.Tensor, keep_intermediates: bool = False) -> Beit3Output:
        encoder_out, inter = self.beit3(images, keep_intermediates)  # (B, P, C)
        pooled = self.pool(encoder_out)  # (B, C)
        return Beit3Output(encoder_out, pooled, F.normalize(pooled, dim=-1), inter)


class Pooler(nn.Module):
    """LayerNorm -> Linear -> tanh on one token (unilm ``Pooler``)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, eps=eps)
        self.dense = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.dense(self.norm(x)))


class TwoLayerMLP(nn.Module):
    """LayerNorm -> Linear -> LayerNorm -> GELU -> Linear (unilm ``TwoLayerMLP``)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(in_dim, eps=eps)
        self.dense1 = nn.Linear(in_dim, hidden_dim)
        self.norm2 = nn.LayerNorm(hidden_dim, eps=eps)
        self.dense2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dense2(F.gelu(self.norm2(self.dense1(self.norm1(x)))))


class Beit3MultiViewHead(nn.Module):
    """RoboEye ``armbench3t1`` fusion: per-view poolers on [CLS], concatenation, then a two-layer MLP.

    Keys (top level of the RoboEye checkpoint): ``vision_pooler_{i}.{norm,dense}``,
    ``head.{norm1,dense1,norm2,dense2}`` and ``ref_vision_pooler.{norm,dense}`` for reference images.
    """

    def __init__(self, dim: int = 768, num_views: int = 3, eps: float = 1e-5) -> None:
        super().__init__()
        if num_views < 1:
            raise ValueError(f"num_views must be at least 1, got {num_views}")
        self.num_views = num_views
        for i in range(num_views):
            self.add_module(f"vision_pooler_{i}", Pooler(dim, eps))
        self.head = TwoLayerMLP(dim * num_views, dim * num_views, dim, eps)
        self.ref_vision_pooler = Pooler(dim, eps)

    def forward(self, cls_tokens: torch.Tensor) -> torch.Tensor:
        """cls_tokens (B, S, C) -> fused query vector (B, C), unnormalised."""
        if cls_tokens.ndim != 3 or cls_tokens.shape[1] != self.num_views:
            raise ValueError(
                f"expected [CLS] tokens of shape (B, {self.num_views}, C), got {tuple(cls_tokens.shape)}"
            )
        pooled = [getattr(self, f"vision_pooler_{i}")(cls_tokens[:, i]) for i in range(self.num_views)]
        return self.head(torch.cat(pooled, dim=-1))  # (B, S*C) -> (B, C)

    def forward_reference(self, cls_tokens: torch.Tensor) -> torch.Tensor:
        """cls_tokens (B, C) of reference images -> (B, C), unnormalised."""
        return self.ref_vision_pooler(cls_tokens)


# ----------------------------------------------------------------------------------------------------
# Checkpoint key map
# ----------------------------------------------------------------------------------------------------

# Checkpoint keys the vision path never reads; dropped by name before the strict comparison.
LANGUAGE_ONLY_PATTERNS: tuple[str, ...] = (
    r"\.B\.",  # language expert of every multiway module
    r"^beit3\.text_embed\.",  # text token embedding
    r"^beit3\.vision_embed\.mask_token$",  # MIM mask token, pretraining only
    r"^language_head\.",  # text retrieval head
    r"^logit_scale$",  # contrastive temperature, training only
)
# Keys of RoboEye's 3-view fusion head (loaded into ``Beit3MultiViewHead``, not the tower).
MULTIVIEW_HEAD_PATTERNS: tuple[str, ...] = (r"^vision_pooler_\d+\.", r"^head\.", r"^ref_vision_pooler\.")

# Ordered renames, checkpoint name -> our name.
_RENAME_RULES: tuple[tuple[str, str], ...] = (
    (r"^module\.", ""),  # DistributedDataParallel prefix, if the keys carry one
    (r"^(beit3\..*)\.A\.", r"\1."),  # keep expert A: "...q_proj.A.weight" -> "...q_proj.weight"
)
# Our multiway module names (each gets ".A" back in checkpoint naming).
_MULTIWAY = r"q_proj|k_proj|v_proj|out_proj|inner_attn_ln|self_attn_layer_norm|final_layer_norm|layer_norm|"
_MULTIWAY += r"embed_positions|ffn"
_POS_KEY = "beit3.encoder.embed_positions.weight"


def to_checkpoint_key(name: str) -> str:
    """Our parameter name -> the official checkpoint key (inverse of the renames)."""
    if not name.startswith("beit3."):
        return name
    return re.sub(rf"\.({_MULTIWAY})\.", r".\1.A.", name)


def unwrap_checkpoint(checkpoint: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The state dict inside a checkpoint file: under ``model``, ``module``, or the mapping itself."""
    for key in ("model", "module", "state_dict"):
        inner = checkpoint.get(key)
        if isinstance(inner, Mapping):
            return dict(inner)
    if not all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        bad = [k for k, v in checkpoint.items() if not isinstance(v, torch.Tensor)][:5]
        raise CheckpointError(f"checkpoint has no 'model'/'module' state dict and non-tensor entries {bad}")
    return dict(checkpoint)


def resize_pos_table(table: torch.Tensor, num_patches: int, num_extra: int = 3) -> torch.Tensor:
    """Resize a (extra + M*M, C) position table to (extra + num_patches, C) as the official loader does.

    The first ``num_extra`` rows (2 fairseq offset rows + cls) are kept; the M x M patch grid goes through
    ``F.interpolate(mode="bicubic", align_corners=False)`` without antialias, in float32.
    """
    old = table.shape[0] - num_extra
    old_side, new_side = math.isqrt(old), math.isqrt(num_patches)
    if old_side**2 != old or new_side**2 != num_patches:
        raise CheckpointError(
            f"position table with {table.shape[0]} rows ({old} patches after {num_extra} extra rows) "
            f"cannot be resized to {num_patches} patches: both must be square grids"
        )
    if old_side == new_side:
        return table
    extra, grid = table[:num_extra], table[num_extra:]
    c = table.shape[1]
    grid = grid.float().reshape(1, old_side, old_side, c).permute(0, 3, 1, 2)  # (1, C, M, M)
    grid = F.interpolate(grid, size=(new_side, new_side), mode="bicubic", align_corners=False)
    grid = grid.permute(0, 2, 3, 1).reshape(new_side * new_side, c).to(table.dtype)  # (N, C)
    return torch.cat([extra, grid], dim=0)


def checkpoint_filter_fn(
    checkpoint: Mapping[str, Any],
    model: nn.Module | None = None,
    ignore: Iterable[str] = LANGUAGE_ONLY_PATTERNS,
) -> dict[str, torch.Tensor]:
    """Official BEiT-3 checkpoint -> our state dict (a pure dict-to-dict function).

    Steps, in order: unwrap ``model``/``module``; prune keys matching ``ignore`` (the language-only keys);
    apply ``_RENAME_RULES``; if ``model`` is given and its position table has another size, resize the
    table (``resize_pos_table``).
    """
    state = unwrap_checkpoint(checkpoint)
    # 1. strip the DDP prefix first so the prune patterns see canonical names
    state = {re.sub(_RENAME_RULES[0][0], _RENAME_RULES[0][1], k): v for k, v in state.items()}
    # 2. prune what the vision path never reads
    patterns = [re.compile(p) for p in ignore]
    state = {k: v for k, v in state.items() if not any(p.search(k) for p in patterns)}
    # 3. remaining renames
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        for old, new in _RENAME_RULES[1:]:
            key = re.sub(old, new, key)
        out[key] = value
    # 4. shape fix: the position table follows the model's image size
    if model is not None and _POS_KEY in out:
        want = model.state_dict()[_POS_KEY].shape
        table = out[_POS_KEY]
        if table.ndim == 2 and table.shape[1] == want[1] and table.shape[0] != want[0]:
            extra = getattr(getattr(model, "cfg", None), "pos_offset", 2) + 1
            out[_POS_KEY] = resize_pos_table(table, want[0] - extra, num_extra=extra)
    return out


def _describe(keys: Iterable[str], limit: int = 8) -> str:
    keys = sorted(keys)
    shown = ", ".join(to_checkpoint_key(k) for k in keys[:limit])
    return shown + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def load_checkpoint_into(
    model: nn.Module,
    checkpoint: Mapping[str, Any],
    *,
    ignore: Iterable[str] = LANGUAGE_ONLY_PATTERNS,
    allow_missing: Iterable[str] = (),
) -> list[str]:
    """Strictly load an official checkpoint (or a ``state_dict`` in it) into ``model``.

    Every key the model has must be present with the right shape, except keys matching ``allow_missing``
    (regexes; e.g. a head trained from scratch). Keys matching ``ignore`` are dropped by name; any other
    extra key is an error. Returns the model keys that were left at their initial values.

    Raises:
        CheckpointError: naming the missing, unexpected or mismatched keys (in checkpoint naming).
    """
    state = checkpoint_filter_fn(checkpoint, model, ignore)
    own = model.state_dict()
    allowed = [re.compile(p) for p in allow_missing]
    missing = [k for k in own if k not in state]
    left_out = [k for k in missing if any(p.search(k) for p in allowed)]
    missing = [k for k in missing if k not in left_out]
    unexpected = [k for k in state if k not in own]
    mismatched = [k for k in state if k in own and tuple(state[k].shape) != tuple(own[k].shape)]
    problems = []
    if missing:
        problems.append(f"missing keys: {_describe(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_describe(unexpected)}")
    if mismatched:
        shapes = ", ".join(
            f"{to_checkpoint_key(k)} (checkpoint {tuple(state[k].shape)}, model {tuple(own[k].shape)})"
            for k in sorted(mismatched)[:8]
        )
        problems.append(f"shape mismatches: {shapes}")
    if problems:
        raise CheckpointError("BEiT-3 checkpoint does not fit the model: " + "; ".join(problems))
    model.load_state_dict(state, strict=False)
    return left_out


def read_checkpoint_file(path: str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """``torch.load`` a checkpoint with ``weights_only=True``, turning failures into CheckpointError."""
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint file not found: {path}") from exc
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means the file is unusable
        raise CheckpointError(f"cannot read checkpoint {path}: {type(exc).__name__}: {exc}") from exc
    if not isinstance(ckpt, Mapping):
        raise CheckpointError(f"checkpoint {path} holds a {type(ckpt).__name__}, expected a dict")
    return dict(ckpt)


# ----------------------------------------------------------------------------------------------------
# Named variants
# ----------------------------------------------------------------------------------------------------


def _base(**kw: Any) -> Beit3Config:
    return Beit3Config(**kw)


def _large(**kw: Any) -> Beit3Config:
    return Beit3Config(**{"embed_dim": 1024, "depth": 24, "num_heads": 16, "ffn_dim": 4096, **kw})


def _tiny(**kw: Any) -> Beit3Config:
    # The parity fixture's shape: 64 dims, 2 layers, 4 heads, FFN 128, 32 px (2x2 patches).
    return Beit3Config(**{"img_size": 32, "embed_dim": 64, "depth": 2, "num_heads": 4, "ffn_dim": 128, **kw})


VARIANTS: dict[str, Callable[..., Beit3Config]] = {
    "beit3_base_patch16_224": _base,
    "beit3_large_patch16_224": _large,
    "beit3_tiny_patch16_32": _tiny,  # seeded test variant, never a real checkpoint
}


def create_model(variant: str, seed: int | None = None, **overrides: Any) -> Beit3Retrieval:
    """Build a named variant; ``overrides`` replace config fields (``pooling``, ``img_size``, ...).

    ``seed`` makes the random init reproducible (used for the tiny test variant and benchmarks).
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown BEiT-3 variant {variant!r}; known: {sorted(VARIANTS)}")
    cfg = VARIANTS[variant]()
    cfg = replace(cfg, **overrides)
    if seed is None:
        return Beit3Retrieval(cfg)
    with torch.random.fork_rng(devices=[]):
        model = Beit3Retrieval(cfg)
        torch.manual_seed(seed)  # re-seed after construction so the tower does not depend on the heads
        model.init_weights()
    return model
