"""The BEiT-3 and VGGT backends on tiny seeded weights, through the default backends' bundle, engine, CLI."""

from pathlib import Path

import pytest
import torch
from shared_data import SHARED

import roboeye_cli.main as cli
from indexer.evaluate import local_engine
from roboeye.answers import IdentifyRequest, RerankPolicy
from roboeye.backends.beit3_embedder import Beit3Embedder
from roboeye.backends.vggt_scorer import VGGTScorer
from roboeye.errors import CheckpointError
from roboeye.identify import IdentifyCatalog
from roboeye.rerank import RerankCatalog

FIXTURES = SHARED / "fixtures"


@pytest.fixture(scope="module")
def tiny_checkpoints(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    if not (FIXTURES / "beit3_tiny.pt").is_file() or not (FIXTURES / "vggt_tiny.pt").is_file():
        pytest.skip(f"parity fixtures not found in {FIXTURES}")
    folder = tmp_path_factory.mktemp("weights")
    beit3 = torch.load(FIXTURES / "beit3_tiny.pt", weights_only=True)["state_dict"]
    vggt = torch.load(FIXTURES / "vggt_tiny.pt", weights_only=True)["state_dict"]
    torch.save({"model": beit3}, folder / "beit3_tiny.pth")
    torch.save(vggt, folder / "vggt_tiny.pt")
    return folder / "beit3_tiny.pth", folder / "vggt_tiny.pt"


@pytest.fixture(scope="module")
def deep_root(tmp_path_factory, tiny_checkpoints, coil_protocol) -> Path:
    beit3, vggt = tiny_checkpoints
    root = tmp_path_factory.mktemp("deep_bundle")
    args = [
        "index", "build", "--catalog", str(coil_protocol[0]), "--out", str(root), "--text-reader", "none",
        "--embedder", "beit3", "--embedder-option", f"checkpoint={beit3}",
        "--embedder-option", "variant=beit3_tiny_patch16_32",
        "--scorer", "vggt", "--scorer-option", f"checkpoint={vggt}", "--scorer-option", "variant=vggt_tiny",
        "--scorer-option", "device=cpu", "--pool-size", "4",
    ]  # fmt: skip
    assert cli.main(args) == 0
    return root


def test_deep_backends_serve_through_the_same_engine(deep_root, coil_protocol):
    engine = local_engine(deep_root)
    assert isinstance(engine.catalog.embedder, Beit3Embedder)
    query = Path(coil_protocol[2].read_text().splitlines()[1].split(",")[2])
    answer = engine.identify(IdentifyRequest(views=[query.read_bytes()], policy=RerankPolicy.ALWAYS))
    assert answer.reranked and len(answer.matches) == 5
    geometric = [m.geometric_score for m in answer.matches if m.geometric_score is not None]
    assert geometric and all(0.0 <= g <= 1.0 for g in geometric)
    content = engine.catalog.manifest.content
    assert content.embedder.backend == "beit3" and content.scorer.backend == "vggt"
    assert len(content.embedder.config["checkpoint_sha256"]) == 64


def test_a_changed_checkpoint_is_refused(deep_root, tiny_checkpoints):
    beit3, vggt = tiny_checkpoints
    original = vggt.read_bytes()
    weights = torch.load(vggt, weights_only=True)
    weights[next(iter(weights))] += 1.0
    torch.save(weights, vggt)
    try:
        with pytest.raises(CheckpointError, match="the bundle was built with"):
            RerankCatalog.load(deep_root)
        # the 2D side is unaffected
        assert isinstance(IdentifyCatalog.load(deep_root).embedder, Beit3Embedder)
    finally:
        vggt.write_bytes(original)
    assert isinstance(RerankCatalog.load(deep_root).scorer, VGGTScorer)
