"""Configuration of EfficientNet-Lite: the stem, the MBConv stages and the head.

Values are those of the official builder (``tensorflow/tpu``:
``models/official/efficientnet/lite/efficientnet_lite_builder.py``): ReLU6, no squeeze-and-excitation,
stem and head widths not scaled, BatchNorm epsilon 1e-3. One named variant: ``efficientnet_lite0()``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class StageConfig:
    """``repeats`` MBConv blocks; the first one strides and changes the width."""

    repeats: int
    kernel_size: int
    stride: int  # of the first block; the others keep the resolution
    expand_ratio: int  # inverted-bottleneck width = input channels x this (1: no expansion conv)
    in_channels: int
    out_channels: int


# Lite0's stages, the official block strings r1_k3_s11_e1_i32_o16 ... r1_k3_s11_e6_i192_o320.
LITE0_STAGES = (
    StageConfig(1, 3, 1, 1, 32, 16),
    StageConfig(2, 3, 2, 6, 16, 24),
    StageConfig(2, 5, 2, 6, 24, 40),
    StageConfig(3, 3, 2, 6, 40, 80),
    StageConfig(3, 5, 1, 6, 80, 112),
    StageConfig(4, 5, 2, 6, 112, 192),
    StageConfig(1, 3, 1, 6, 192, 320),
)


@dataclass(frozen=True)
class EfficientNetLiteConfig:
    # backbone
    stem_channels: int = 32  # 3x3 stride-2 convolution
    stages: tuple[StageConfig, ...] = LITE0_STAGES
    head_channels: int = 1280  # 1x1 convolution over the last stage: the feature map's C
    # normalisation
    bn_eps: float = 1e-3
    # input
    img_size: int = 224  # the resolution the weights were trained at (a square side)

    def __post_init__(self) -> None:
        if not self.stages:
            raise ValueError("an EfficientNet-Lite needs at least one stage")
        for i, (before, after) in enumerate(zip(self.stages[:-1], self.stages[1:], strict=True)):
            if after.in_channels != before.out_channels:
                raise ValueError(
                    f"stage {i + 1} takes {after.in_channels} channels, "
                    f"but stage {i} gives {before.out_channels}"
                )
        if self.stages[0].in_channels != self.stem_channels:
            raise ValueError(
                f"stage 0 takes {self.stages[0].in_channels} channels, the stem gives {self.stem_channels}"
            )

    @property
    def num_blocks(self) -> int:
        return sum(stage.repeats for stage in self.stages)


def efficientnet_lite0() -> EfficientNetLiteConfig:
    """EfficientNet-Lite0 (width and depth coefficients 1.0, 224 px): 16 blocks, 1280 channels."""
    return EfficientNetLiteConfig()
