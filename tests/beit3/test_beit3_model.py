"""BEiT-3 config validation, pooling modes, the multi-view head, seeded variants."""

from __future__ import annotations

import pytest
import torch

from roboeye.models.beit3 import Beit3Config, Beit3MultiViewHead, create_model


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="pooling"):
        Beit3Config(pooling="max")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"embed_dim \(100\).*num_heads \(12\)"):
        Beit3Config(embed_dim=100)
    with pytest.raises(ValueError, match="deepnorm"):
        Beit3Config.from_official(
            {"img_size": 32, "patch_size": 16, "encoder_embed_dim": 64, "encoder_layers": 2,
             "encoder_attention_heads": 4, "encoder_ffn_embed_dim": 128, "deepnorm": True}
        )  # fmt: skip
    model = create_model("beit3_tiny_patch16_32", seed=0)
    with pytest.raises(ValueError, match="expected 32x32 input, got 48x48"):
        model(torch.zeros(1, 3, 48, 48))


def test_pooling_modes() -> None:
    torch.manual_seed(0)
    images = torch.randn(3, 3, 32, 32)
    cls_model = create_model("beit3_tiny_patch16_32", seed=0).eval()
    mean_model = create_model("beit3_tiny_patch16_32", seed=0, pooling="mean_patch").eval()
    with torch.no_grad():
        mean_model.fc_norm.weight.normal_()
        mean_model.fc_norm.bias.normal_()
        a, b = cls_model(images), mean_model(images)
    assert torch.equal(a.encoder_out, b.encoder_out)  # same seed, same tower
    # the model against the same ops written out (64-d reductions): equal to 6e-8 on every kernel path
    assert torch.allclose(a.pooled, a.encoder_out[:, 0] @ cls_model.vision_head.weight.T, atol=1e-6)
    expect = torch.nn.functional.layer_norm(
        b.encoder_out[:, 1:].mean(1), (64,), mean_model.fc_norm.weight, mean_model.fc_norm.bias, 1e-5
    )
    assert torch.allclose(b.pooled, expect, atol=1e-6)
    for out in (a, b):
        assert out.embedding.shape == (3, 64)
        assert torch.allclose(out.embedding.norm(dim=-1), torch.ones(3), atol=1e-6)
    assert not torch.allclose(a.embedding, b.embedding, atol=1e-2)


def test_multiview_head_forward() -> None:
    torch.manual_seed(0)
    head = Beit3MultiViewHead(dim=8, num_views=3).eval()
    cls = torch.randn(2, 3, 8)
    with torch.no_grad():
        out = head(cls)
        pooled = [torch.tanh(getattr(head, f"vision_pooler_{i}").dense(
            torch.nn.functional.layer_norm(cls[:, i], (8,)))) for i in range(3)]  # fmt: skip
        h = head.head
        x = torch.cat(pooled, -1)
        x = h.dense1(torch.nn.functional.layer_norm(x, (24,)))
        expect = h.dense2(torch.nn.functional.gelu(torch.nn.functional.layer_norm(x, (24,))))
    assert out.shape == (2, 8)
    assert torch.allclose(out, expect, atol=1e-6)
    assert head.forward_reference(cls[:, 0]).shape == (2, 8)
    with pytest.raises(ValueError, match=r"\(B, 3, C\), got \(2, 2, 8\)"):
        head(cls[:, :2])


def test_seeded_tiny_variant_is_reproducible() -> None:
    a = create_model("beit3_tiny_patch16_32", seed=7).state_dict()
    b = create_model("beit3_tiny_patch16_32", seed=7).state_dict()
    c = create_model("beit3_tiny_patch16_32", seed=8).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(
        a["beit3.encoder.embed_positions.weight"], c["beit3.encoder.embed_positions.weight"]
    )
    with pytest.raises(ValueError, match="unknown BEiT-3 variant 'nope'"):
        create_model("nope")
