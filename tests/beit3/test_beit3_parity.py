"""BEiT-3 parity with the official code (fixture and CLI) and the full-size checkpoint keys."""

from __future__ import annotations

import ast
import csv
from pathlib import Path

import pytest
import torch
from beit3_helpers import FIXTURE, KEYS_DIR, needs_shared, pos_table_atol, tiny_model
from shared_data import SHARED

from roboeye.models.beit3 import (
    Beit3MultiViewHead,
    checkpoint_filter_fn,
    create_model,
    load_checkpoint_into,
    resize_pos_table,
    to_checkpoint_key,
)
from roboeye.models.beit3_parity import compare_to_fixture
from roboeye_cli.main import main as roboeye_main


def _read_tsv(name: str) -> list[dict[str, str]]:
    with open(KEYS_DIR / name, newline="") as f:
        return list(csv.DictReader(f, delimiter="\t"))


def _shape(text: str) -> tuple[int, ...]:
    return tuple(ast.literal_eval(text))


# ---------------------------------------------------------------------------------------------------
# Parity with the official implementation
# ---------------------------------------------------------------------------------------------------


# The tolerances (1e-5; cls_normalized 1e-6); the fixture README measured 1 vs 2 threads at
# 8e-7 on encoder_out and 1.1e-7 on cls_normalized.
@pytest.mark.numerics
@needs_shared
def test_parity_against_official_fixture(fixture: dict) -> None:
    rows = {r.name: r for r in compare_to_fixture(fixture)}
    expected = {"encoder_out", "cls", "cls_normalized", "pos_interp.table", "pos_interp.encoder_out"}
    assert expected <= rows.keys()
    assert {f"intermediates.{k}" for k in fixture["intermediates"]} <= rows.keys()
    for name, row in rows.items():
        assert row.max_abs_diff <= row.atol, f"{name}: {row.max_abs_diff:.3e} > {row.atol:.0e}"
    assert rows["cls_normalized"].atol == 1e-6
    assert rows["encoder_out"].atol == 1e-5


@pytest.mark.numerics
@needs_shared
def test_position_offset_and_interpolation_matter(fixture: dict) -> None:
    """Negative controls: the checks above would catch a wrong fairseq offset or a wrong resize."""
    model = tiny_model(fixture, pos_offset=0)
    table = fixture["state_dict"]["beit3.encoder.embed_positions.A.weight"]
    sd = dict(fixture["state_dict"])
    sd["beit3.encoder.embed_positions.A.weight"] = table[:5]  # rows the offset-0 model expects
    load_checkpoint_into(model, {"model": sd})
    with torch.no_grad():
        out = model(fixture["input"]).encoder_out
    assert (out - fixture["encoder_out"]).abs().max() > 1e-2

    ours = resize_pos_table(table, 9)
    assert torch.equal(ours[:3], table[:3])
    expected = fixture["pos_interp"]["embed_positions_A_weight"]
    torch.testing.assert_close(ours, expected, rtol=0, atol=pos_table_atol(expected))
    corners = torch.nn.functional.interpolate(
        table[3:].reshape(1, 2, 2, -1).permute(0, 3, 1, 2), size=(3, 3), mode="bicubic", align_corners=True
    )
    corners = corners.permute(0, 2, 3, 1).reshape(9, -1)
    assert (corners - fixture["pos_interp"]["embed_positions_A_weight"][3:]).abs().max() > 1e-2


def test_parity_cli_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert roboeye_main(["parity", "beit3", "--fixture", str(tmp_path / "absent.pt")]) == 2
    if not FIXTURE.exists():
        pytest.skip(f"shared fixtures not found at {SHARED}")
    assert roboeye_main(["parity", "beit3", "--fixture", str(FIXTURE)]) == 0
    printed = capsys.readouterr().out
    assert "pos_interp.encoder_out" in printed and "parity ok" in printed
    # A corrupted fixture must fail the check.
    bad = torch.load(FIXTURE, map_location="cpu", weights_only=True)
    bad["encoder_out"] = bad["encoder_out"] + 1e-3
    torch.save(bad, tmp_path / "bad.pt")
    assert roboeye_main(["parity", "beit3", "--fixture", str(tmp_path / "bad.pt")]) == 1
    assert "FAIL" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------------
# Full-size keys on the meta device
# ---------------------------------------------------------------------------------------------------


@needs_shared
def test_base_model_on_meta_has_exactly_the_vision_path_keys() -> None:
    rows = _read_tsv("beit3_base_state_dict_keys.tsv")
    want = {r["key"]: _shape(r["shape"]) for r in rows if r["vision_path"].startswith("yes")}
    assert len(want) == 246
    with torch.device("meta"):
        model = create_model("beit3_base_patch16_224")
    ours = {
        to_checkpoint_key(k): tuple(v.shape) for k, v in model.state_dict().items() if k.startswith("beit3.")
    }
    assert ours == want
    assert tuple(model.vision_head.weight.shape) == (768, 768)
    # The forward key map sends every checkpoint key back onto our names (no leftover ".A.").
    mapped = checkpoint_filter_fn({"model": {r["key"]: torch.empty(0) for r in rows}})
    assert set(mapped) == {k for k in model.state_dict() if k.startswith("beit3.")}


@needs_shared
def test_multiview_head_keys_match_roboeye() -> None:
    rows = _read_tsv("roboeye_heads_keys.tsv")
    want = {
        r["key"]: _shape(r["shape"])
        for r in rows
        if r["key"].startswith(("vision_pooler_", "head.", "ref_vision_pooler."))
    }
    with torch.device("meta"):
        head = Beit3MultiViewHead(dim=768, num_views=3)
    assert {k: tuple(v.shape) for k, v in head.state_dict().items()} == want
    fc = {r["key"]: _shape(r["shape"]) for r in rows if r["key"].startswith("fc_norm.")}
    with torch.device("meta"):
        pick1 = create_model("beit3_base_patch16_224", pooling="mean_patch")
    assert {k: tuple(v.shape) for k, v in pick1.state_dict().items() if k.startswith("fc_norm.")} == fc
    assert pick1.vision_head is None
