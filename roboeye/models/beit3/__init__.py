"""BEiT-3 vision tower (vision expert only) with the retrieval heads RoboEye uses.

Paper: "Image as a Foreign Language: BEiT Pretraining for All Vision and Vision-Language Tasks",
Wang et al. 2022, https://arxiv.org/abs/2208.10442. RoboEye (2D stage): https://arxiv.org/abs/2509.14966.

An independent re-implementation, written from the facts in ``shared/notes/official-code-facts.md`` and
``shared/fixtures/README.md`` (section 1), which describe torchscale 0.2.0 ``BEiT3`` as called by
``microsoft/unilm`` ``beit3/modeling_finetune.py::BEiT3ForRetrieval``. No code was copied.

The official model is a *multiway* transformer: every attention projection, layer norm and FFN exists twice,
expert ``A`` for image tokens and expert ``B`` for text tokens. A vision-only forward runs only ``A``, so this
package keeps one copy and ``checkpoint_filter_fn`` drops the ``.A`` segment and prunes ``B``.

Conventions that must be matched (each one breaks parity when flipped):
  * position table rows start at 2 (fairseq offset): token t of ``[cls; patches]`` adds row ``t + 2``;
  * sub-LN: LayerNorm on the attention output before ``out_proj`` (``inner_attn_ln``) and on the FFN hidden
    layer before ``fc2`` (``ffn_layernorm``), plus pre-norm residual blocks and a final ``layer_norm``;
  * exact GELU and attention softmax computed in float32;
  * the position table is resized at load time only: keep the first 3 rows (2 offset rows + cls), bicubic
    ``align_corners=False`` without antialias on the patch grid.

Legend: B batch, S views, P tokens (1 cls + patches), C channels, H/W pixels, N patches.
"""

from .checkpoint import (
    LANGUAGE_ONLY_PATTERNS,
    MULTIVIEW_HEAD_PATTERNS,
    checkpoint_filter_fn,
    load_checkpoint_into,
    resize_pos_table,
    to_checkpoint_key,
)
from .config import VARIANTS, Beit3Config
from .model import Beit3MultiViewHead, Beit3Output, Beit3Retrieval, create_model

__all__ = [
    "Beit3Config",
    "Beit3Output",
    "Beit3Retrieval",
    "Beit3MultiViewHead",
    "checkpoint_filter_fn",
    "to_checkpoint_key",
    "resize_pos_table",
    "load_checkpoint_into",
    "create_model",
    "VARIANTS",
    "LANGUAGE_ONLY_PATTERNS",
    "MULTIVIEW_HEAD_PATTERNS",
]
