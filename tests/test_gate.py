import numpy as np
import pytest
import torch

from roboeye.errors import BundleError
from roboeye.gate import (
    GateNet,
    GateTrainingConfig,
    MarginRule,
    TrainedGate,
    gate_input,
    gate_input_dim,
    margin_2d,
    mrr_label,
    reciprocal_rank,
    train_gate,
)


def test_gate_architecture_matches_the_paper():
    gate = GateNet(768)
    shapes = {k: tuple(v.shape) for k, v in gate.state_dict().items()}
    assert shapes == {
        "norm.weight": (768,),
        "norm.bias": (768,),
        "classifier.0.weight": (64, 768),
        "classifier.0.bias": (64,),
        "classifier.2.weight": (2, 64),
        "classifier.2.bias": (2,),
    }
    assert gate(torch.zeros(3, 768)).shape == (3, 2)


@pytest.mark.parametrize(
    "ranked, true, expected",
    [(["a", "b", "c"], "a", 1.0), (["a", "b", "c"], "c", 1 / 3), (["a", "b"], "z", 0.0), ([], "a", 0.0)],
)
def test_reciprocal_rank(ranked, true, expected):
    assert reciprocal_rank(ranked, true) == pytest.approx(expected)


@pytest.mark.parametrize(
    "before, after, label",
    [
        (["b", "a"], ["a", "b"], 1),  # 1/2 -> 1: helps
        (["a", "b"], ["b", "a"], 0),  # 1 -> 1/2: hurts
        (["a", "b"], ["a", "b"], 0),  # unchanged: no gain
        (["x", "y"], ["y", "x"], 0),  # true item absent in both
        (["x", "y", "a"], ["x", "a", "y"], 1),  # 1/3 -> 1/2: any gain counts, not only at rank 1
    ],
)
def test_mrr_label_rule(before, after, label):
    assert mrr_label(before, after, "a") == label


@pytest.mark.numerics
def test_training_separates_a_learnable_rule_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    features = rng.normal(size=(300, 16)).astype(np.float32)
    labels = (features[:, 0] > 0.8).astype(np.int64)  # a minority class, as re-rank gains are
    gate = train_gate(features, labels, GateTrainingConfig(epochs=40, input_kind="embedding"))
    probabilities = np.array([gate.probability(f) for f in features])
    fire = probabilities >= gate.threshold
    # gate training runs on one thread; on torch's default and AVX2 kernels alike the loss fell from
    # 0.690 to 0.180 (seeds 1-3 of the features: to 0.23, 0.20, 0.11), recall 0.966, negatives fired 0.104
    assert gate.stats["loss_last"] < 0.5 * gate.stats["loss_first"]
    assert (fire & (labels == 1)).sum() / labels.sum() > 0.9  # the 4:1 weight favours recall
    assert fire[labels == 0].mean() < 0.3
    path = tmp_path / "gate.pt"
    path.write_bytes(gate.to_bytes())
    loaded = TrainedGate.load(path, embedding_dim=16)
    # the same weights and kernels after a file round trip: equal (the abs only spares the layout)
    assert loaded.probability(features[0]) == pytest.approx(gate.probability(features[0]), abs=1e-6)
    with pytest.raises(BundleError, match="takes 16-d .embedding. input"):
        TrainedGate.load(path, embedding_dim=32)


def test_training_refuses_mismatched_inputs():
    with pytest.raises(ValueError, match="matching non-empty"):
        train_gate(np.zeros((3, 4), np.float32), np.zeros(2, np.int64), GateTrainingConfig())


def test_gate_input_kinds():
    embedding = np.array([0.6, 0.8], np.float32)
    assert gate_input("embedding", embedding, [0.9, 0.5]).tolist() == pytest.approx([0.6, 0.8])
    assert gate_input("embedding+margin", embedding, [0.9, 0.5]).tolist() == pytest.approx(
        [0.6, 0.8, 9.0, 4.0]
    )
    assert gate_input("embedding+margin", embedding, [0.9]).tolist() == pytest.approx([0.6, 0.8, 9.0, 9.0])
    # the profile: the top score, then its lead over each of the next 7 items (missing ones score 0)
    profile = gate_input("embedding+profile", embedding, [0.9, 0.8, 0.5]).tolist()
    assert profile == pytest.approx([0.6, 0.8, 9.0, 1.0, 4.0, 9.0, 9.0, 9.0, 9.0, 9.0])
    assert gate_input_dim("embedding+profile", 2) == len(profile)


def test_gate_settings_name_their_allowed_values():
    known = "embedding, embedding[+]margin, embedding[+]profile, profile"
    with pytest.raises(ValueError, match=f"unknown gate input 'pixels'; known: {known}"):
        GateTrainingConfig(input_kind="pixels")
    with pytest.raises(ValueError, match="unknown label rule 'top1'; known: mrr, topk"):
        GateTrainingConfig(label_rule="top1")


def test_margin_rule_fires_on_a_small_lead():
    rule = MarginRule(max_margin=0.05, stats={})
    assert rule.fires([0.80, 0.77, 0.5]) == (True, pytest.approx(0.03))
    assert rule.fires([0.80, 0.70]) == (False, pytest.approx(0.10))
    assert margin_2d([0.8]) == 1.0 and not rule.fires([0.8])[0]  # a lone item is no look-alike


def test_small_training_sets_are_cross_fitted_for_the_threshold():
    rng = np.random.default_rng(1)
    features = rng.normal(size=(40, 6)).astype(np.float32)
    helps = features[:, 0] > 0.3
    never, always = (~helps).astype(np.int64), np.ones(40, np.int64)
    gate = train_gate(features, helps.astype(np.int64), GateTrainingConfig(epochs=60), (never, always))
    assert gate.stats["held_out"] == 0 and gate.stats["cross_fitted_folds"] == 4
    assert gate.stats["threshold_selection"]["on"].startswith("out-of-fold")
    # out-of-fold probabilities still separate this rule: the gate fires and beats never re-ranking
    assert 0 < gate.stats["threshold_selection"]["fire_rate"] <= 0.5
    assert gate.stats["threshold_selection"]["recall@1"] > gate.stats["threshold_selection"]["recall@1_never"]
