"""``roboeye parity`` and ``roboeye train``: the deep models (they load torch)."""

from __future__ import annotations

import argparse

from roboeye.models import beit3_parity, beit3_train, vggt_parity, vggt_train


def add_commands(commands: argparse._SubParsersAction) -> None:
    parity = commands.add_parser("parity", help="check a model against official-code fixtures")
    parity_models = parity.add_subparsers(dest="model", required=True)
    beit3 = parity_models.add_parser(
        "beit3", help="BEiT-3 vision path against a beit3_tiny.pt-format fixture"
    )
    beit3_parity.add_parity_arguments(beit3)
    beit3.set_defaults(func=beit3_parity.run_parity)
    vggt = parity_models.add_parser(
        "vggt", help="VGGT aggregator + track head against a vggt_tiny.pt fixture"
    )
    vggt_parity.add_parity_arguments(vggt)
    vggt.set_defaults(func=vggt_parity.run_parity)

    train_models = commands.add_parser("train", help="fine-tune a deep backend").add_subparsers(
        dest="model", required=True
    )
    embedder = train_models.add_parser("embedder", help="contrastive fine-tuning of the BEiT-3 embedder")
    beit3_train.add_train_embedder_arguments(embedder)
    embedder.set_defaults(func=beit3_train.run_train_embedder)
    matcher = train_models.add_parser("matcher", help="train the VGGT matcher's bottleneck adapters")
    vggt_train.add_train_matcher_arguments(matcher)
    matcher.set_defaults(func=vggt_train.run_train_matcher)
