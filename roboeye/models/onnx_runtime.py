"""A torch module's forward on ONNX Runtime (CPU): exported once by torch's exporter, run by onnxruntime.

On the CPU at batch 1 and one thread, onnxruntime runs the EfficientNet-Lite0 embedding in about
half torch's time (13.9 against 28.2 ms a photo; README, Backends). The export
(``torch.onnx.export(dynamo=True)``, which needs ``onnx`` and ``onnxscript``) takes seconds and gives
the same bytes for the same weights, so a bundle stores the file it embedded its catalog with and a
service runs that file without exporting.

Legend: N images, C channels.
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
import torch
from torch import nn

INPUT, OUTPUT = "images", "features"


def export_onnx(module: nn.Module, example: torch.Tensor) -> bytes:
    """The serialised ONNX model of ``module.forward`` on one (N, ...) float32 input whose first
    dimension may vary (the batch); the other dimensions are fixed to ``example``'s."""
    batch = torch.export.Dim("batch", min=1, max=4096)
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)  # not its lines about optional torchvision ops, on every export
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                module.eval(),
                (example,),
                dynamo=True,
                input_names=[INPUT],
                output_names=[OUTPUT],
                dynamic_shapes=({0: batch},),
                verbose=False,
            )
    finally:
        logger.setLevel(level)
    return program.model_proto.SerializeToString()


class OnnxForward:
    """One onnxruntime CPU session over a model from ``export_onnx``: float32 (N, ...) in, the
    module's output out. Thread-safe (onnxruntime's ``run`` is)."""

    def __init__(self, model: bytes, threads: int) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = max(1, threads), 1
        options.log_severity_level = 3  # errors only
        self.session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.session.run([OUTPUT], {INPUT: np.ascontiguousarray(x, np.float32)})[0]
