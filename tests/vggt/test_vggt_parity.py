"""Numerical parity of our VGGT aggregator + track head with the official outputs (vggt_tiny.pt)."""

from __future__ import annotations

import pytest
import torch
from numerics import thread_count, use_threads
from shared_data import require
from vggt_helpers import VGGT_FIXTURE

from roboeye.models import vggt_parity
from roboeye.models.vggt.layers import rope
from roboeye_cli.main import main as roboeye_main


@pytest.fixture(scope="module")
def reports() -> list[vggt_parity.CaseReport]:
    require(VGGT_FIXTURE)
    use_threads(2)
    return vggt_parity.run_fixture(VGGT_FIXTURE)


def test_every_case_is_run(reports: list[vggt_parity.CaseReport]) -> None:
    assert [(r.case, r.dtype) for r in reports] == [
        ("main", "float32"),
        ("square_70x70", "float32"),
        ("main", "float64"),
    ]
    for r in reports:
        names = [c.name for c in r.checks]
        assert sum(n.startswith("aggregated_tokens") for n in names) == 4
        assert sum(n.startswith("track_coords") for n in names) == 4
        assert "track_conf" in names and "track_vis" in names


# The fixture README's float32 tolerances (section 2.5: tokens 2e-5, coords 1e-5..5e-3 px, vis/conf 1e-3).
# Across kernel paths and 1/2 threads the largest share of them used is 0.42 (track_coords[iter 1],
# ATEN_CPU_CAPABILITY=default on 2 threads: 4.2e-5 px).
@pytest.mark.numerics
@pytest.mark.parametrize("case", ["main/float32", "square_70x70/float32"])
def test_case_within_readme_tolerances(reports: list[vggt_parity.CaseReport], case: str) -> None:
    name, dtype = case.split("/")
    rep = next(r for r in reports if r.case == name and r.dtype == dtype)
    failing = [(c.name, c.max_abs, c.tol) for c in rep.checks if not c.ok]
    assert not failing, f"{case}: {failing}"


@pytest.mark.numerics
def test_float64_is_strict(reports: list[vggt_parity.CaseReport]) -> None:
    """float64 within the runner's per-output bounds (their reasons: vggt_parity.FLOAT64_*)."""
    rep = next(r for r in reports if r.dtype == "float64")
    assert len(rep.checks) == 10
    failing = [(c.name, c.max_abs, c.tol) for c in rep.checks if not c.ok]
    assert not failing, failing
    assert max(c.tol for c in rep.checks) <= vggt_parity.FLOAT64_COORDS_ATOL[-1]


def test_negative_control_rope_base(monkeypatch: pytest.MonkeyPatch) -> None:
    """A flipped convention (RoPE base 10000 instead of 100) must break parity."""
    require(VGGT_FIXTURE)
    orig = rope.RotaryPositionEmbedding2D.__init__

    def wrong_base(self: rope.RotaryPositionEmbedding2D, frequency: float = 100.0) -> None:
        orig(self, 10000.0)

    monkeypatch.setattr(rope.RotaryPositionEmbedding2D, "__init__", wrong_base)
    fx = torch.load(VGGT_FIXTURE, weights_only=True)
    model = vggt_parity.VGGTMatcher(vggt_parity.config_from_fixture(fx["config"])).eval()
    model.load_state_dict(fx["state_dict"])
    rep = vggt_parity.run_case(model, fx, "main")
    assert not rep.ok
    assert max(c.max_abs for c in rep.checks if c.name.startswith("aggregated")) > 0.1


@pytest.mark.numerics
def test_cli_exit_codes(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    require(VGGT_FIXTURE)
    fx = torch.load(VGGT_FIXTURE, weights_only=True)
    fx.pop("extra_cases"), fx.pop("float64_reference")  # main case only, to keep the test short
    main_case = tmp_path / "main.pt"
    torch.save(fx, main_case)
    threads = ["--threads", str(thread_count(2))]
    assert roboeye_main(["parity", "vggt", "--fixture", str(main_case), *threads]) == 0
    out = capsys.readouterr().out
    assert "track_coords[iter 3]" in out and "PARITY OK" in out
    # a fixture whose expected conf is shifted must fail with a non-zero exit code
    fx["track_conf"] = fx["track_conf"] + 0.01
    bad = tmp_path / "bad.pt"
    torch.save(fx, bad)
    assert roboeye_main(["parity", "vggt", "--fixture", str(bad), *threads]) == 1
    assert "PARITY FAILED" in capsys.readouterr().out
    assert roboeye_main(["parity", "vggt", "--fixture", str(tmp_path / "missing.pt")]) == 2
