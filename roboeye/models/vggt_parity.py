"""Parity of our VGGT aggregator + track head against the official outputs.

The fixture format is ``shared/fixtures/vggt_tiny.pt`` (README section 2.3): seeded weights, inputs,
and what the official code produced. Every stored case is run: the main non-square case, each
``extra_cases`` entry, and ``float64_reference`` (model and inputs cast to float64). Tolerances are
the README's (section 2.5): float32 tokens 2e-5, tracker iterations [1e-5, 1e-4, 1e-3, 5e-3] px,
vis/conf 1e-3, DPT feature maps rtol 1e-5 + atol 1e-3. float64 bounds are per output, below.
"""

from __future__ import annotations

import copy
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from roboeye.models.vggt.config import VGGTMatcherConfig
from roboeye.models.vggt.model import VGGTMatcher
from roboeye.models.vggt.official_config import config_from_official

TOKENS_ATOL = 2e-5
COORDS_ATOL = (1e-5, 1e-4, 1e-3, 5e-3)
VIS_CONF_ATOL = 1e-3
FMAP_RTOL, FMAP_ATOL = 1e-5, 1e-3
# float64 everywhere but the official code's float32 islands (the pos-embed's bicubic interpolation
# among them), whose rounding depends on the kernel path: on the AVX2 kernels the fixture was made with
# every output agrees to 1.2e-14; on torch's plain kernels the islands round otherwise and the tokens
# move by up to 8.7e-8, vis/conf by 2.2e-7 and the tracker's iterations by 3.7e-9 / 2.3e-8 / 1.9e-7 /
# 1.9e-6 px (it amplifies ~10x an iteration). The bounds are ~4x those; a float32 op anywhere else
# would show at the float32 level (tokens 3e-6, coords 4e-5 to 6e-4 px, vis/conf 1e-4).
FLOAT64_TOKENS_ATOL = 4e-7
FLOAT64_COORDS_ATOL = (2e-8, 1e-7, 1e-6, 1e-5)
FLOAT64_VIS_CONF_ATOL = 1e-6


@dataclass
class Check:
    name: str
    max_abs: float
    tol: float  # allowed max |ours - ref| (for fmaps: atol + rtol * max|ref|, elementwise)
    ok: bool


@dataclass
class CaseReport:
    case: str
    dtype: str
    checks: list[Check] = field(default_factory=list)
    shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)  # inputs and outputs of this case

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)


def _check(name: str, ours: torch.Tensor, ref: torch.Tensor, atol: float, rtol: float = 0.0) -> Check:
    if tuple(ours.shape) != tuple(ref.shape):
        raise ValueError(f"{name}: our shape {tuple(ours.shape)} != fixture shape {tuple(ref.shape)}")
    ours, ref = ours.detach().double(), ref.detach().double()
    diff = (ours - ref).abs()
    ok = bool((diff <= atol + rtol * ref.abs()).all())
    return Check(name, float(diff.max()), atol + rtol * float(ref.abs().max()), ok)


def config_from_fixture(cfg: dict[str, Any]) -> VGGTMatcherConfig:
    """The model the fixture's recorded official config describes (``config_from_official``)."""
    return config_from_official(cfg)


@torch.no_grad()
def run_case(
    model: VGGTMatcher,
    case: dict[str, Any],
    name: str,
    reference: dict[str, Any] | None = None,
    float64: bool = False,
) -> CaseReport:
    """Run one case. ``reference`` holds the expected outputs (defaults to ``case`` itself)."""
    ref = case if reference is None else reference
    dtype = torch.float64 if float64 else torch.float32
    images = case["images"].to(dtype)
    points = case["query_points"].to(dtype)
    tok_tol = FLOAT64_TOKENS_ATOL if float64 else TOKENS_ATOL
    rep = CaseReport(name, str(dtype).replace("torch.", ""))
    H, W = images.shape[-2:]
    tokens, psi = model.aggregator(images)
    if psi != case.get("patch_start_idx", psi):
        raise ValueError(f"patch_start_idx {psi} != fixture {case['patch_start_idx']}")
    ref_tokens = ref["aggregated_tokens_list"]
    if len(ref_tokens) != len(tokens):
        raise ValueError(f"fixture has {len(ref_tokens)} aggregator layers, our model {len(tokens)}")
    rep.shapes["images"] = tuple(images.shape)
    rep.shapes["query_points"] = tuple(points.shape)
    for i, (o, r) in enumerate(zip(tokens, ref_tokens, strict=True)):
        if r is None:  # the official aggregator returns only its cached_layer_indices
            continue
        assert o is not None  # all layers were requested
        rep.checks.append(_check(f"aggregated_tokens[{i}]", o, r, tok_tol))
        rep.shapes.setdefault("aggregated_tokens", tuple(o.shape))
    inter = ref.get("intermediates", {})
    if "dino_x_norm_patchtokens" in inter:
        B, S = images.shape[:2]
        x = (images - model.aggregator._resnet_mean) / model.aggregator._resnet_std
        dino = model.aggregator.patch_embed(x.reshape(B * S, 3, H, W))
        rep.checks.append(_check("dino_x_norm_patchtokens", dino, inter["dino_x_norm_patchtokens"], tok_tol))
    if "track_feature_maps" in inter:  # DPT alone, from the fixture's tokens
        fm = model.track_head.feature_extractor(
            [None if t is None else t.to(dtype) for t in ref_tokens], (H, W), psi
        )
        rep.checks.append(
            _check(
                "track_feature_maps (fixture tokens)", fm, inter["track_feature_maps"], FMAP_ATOL, FMAP_RTOL
            )
        )
    coords, vis, conf, _ = model.track_head(tokens, (H, W), psi, points)
    for k, (o, r) in enumerate(zip(coords, ref["track_coords"], strict=True)):
        coords_atol = FLOAT64_COORDS_ATOL if float64 else COORDS_ATOL
        tol = coords_atol[min(k, len(coords_atol) - 1)]
        rep.checks.append(_check(f"track_coords[iter {k}]", o, r, tol))
    vc_tol = FLOAT64_VIS_CONF_ATOL if float64 else VIS_CONF_ATOL
    rep.checks.append(_check("track_vis", vis, ref["track_vis"], vc_tol))
    if conf is not None or ref.get("track_conf") is not None:
        if conf is None:
            raise ValueError("fixture has track_conf but the recorded config has predict_conf=False")
        rep.checks.append(_check("track_conf", conf, ref["track_conf"], vc_tol))
    rep.shapes["track_coords"] = (len(coords), *coords[-1].shape)
    rep.shapes["track_vis"] = tuple(vis.shape)
    return rep


def describe_config(cfg: VGGTMatcherConfig) -> str:
    """One line naming the hyper-parameters that vary between fixtures."""
    a, d, t = cfg.aggregator, cfg.aggregator.dino, cfg.track_head
    return (
        f"model: aggregator embed {a.embed_dim} depth {a.depth} heads {a.num_heads} img {a.img_size}; "
        f"dino depth {d.depth} heads {d.num_heads}; dpt layers {list(t.intermediate_layer_idx)} "
        f"out {list(t.dpt_out_channels)} features {t.features}; tracker iters {t.iters} "
        f"corr levels {t.corr_levels} radius {t.corr_radius} hidden {t.hidden_size}"
    )


def run_fixture(path: str | Path | dict[str, Any]) -> list[CaseReport]:
    """All cases of a fixture (file or loaded dict): main (float32), every extra case (float32),
    float64_reference. The model is built from the fixture's recorded config and loaded strictly.
    """
    fx = path if isinstance(path, dict) else torch.load(path, map_location="cpu", weights_only=True)
    cfg = config_from_fixture(fx["config"])
    model = VGGTMatcher(cfg).eval()
    model.load_state_dict(fx["state_dict"], strict=True)
    reports = [run_case(model, fx, "main")]
    for name, case in fx.get("extra_cases", {}).items():
        reports.append(run_case(model, case, name))
    if "float64_reference" in fx:
        m64 = copy.deepcopy(model).double()
        reports.append(run_case(m64, fx, "main", reference=fx["float64_reference"], float64=True))
    return reports


def format_reports(reports: list[CaseReport]) -> str:
    lines = []
    for rep in reports:
        lines.append(f"== case {rep.case} ({rep.dtype}): {'PASS' if rep.ok else 'FAIL'}")
        if rep.shapes:
            lines.append("  shapes: " + ", ".join(f"{k} {list(v)}" for k, v in rep.shapes.items()))
        for c in rep.checks:
            lines.append(
                f"  {c.name:<40s} max|diff| {c.max_abs:.3e}  tol {c.tol:.1e}  {'ok' if c.ok else 'FAIL'}"
            )
    return "\n".join(lines)


def run_parity(fixture: Path, threads: int = 2) -> int:
    """Print max differences per output and tracker iteration; 0 if all within tolerance, 1 if not,
    2 if the fixture is unusable (a missing one raises FileNotFoundError, as any missing input)."""
    torch.set_num_threads(threads)
    try:
        fx = torch.load(fixture, map_location="cpu", weights_only=True)
        print(describe_config(config_from_fixture(fx["config"])))
        reports = run_fixture(fx)
    except (KeyError, ValueError, RuntimeError) as exc:  # unsupported config, wrong shapes, bad keys
        print(f"cannot run parity on {fixture}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print(format_reports(reports))
    ok = all(r.ok for r in reports)
    print("PARITY OK" if ok else "PARITY FAILED")
    return 0 if ok else 1
