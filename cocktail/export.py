"""ONNX export of controllers: input ``state`` float32 [B, n], output ``u`` float32 [B, m]."""

from __future__ import annotations

import io
from pathlib import Path

import torch
from torch import nn

from cocktail.io import save_bytes


def export_onnx(controller: nn.Module, state_dim: int, path: str | Path) -> Path:
    """Write ``controller`` as ONNX with a dynamic batch dimension (atomically)."""
    buffer = io.BytesIO()
    example = torch.zeros(2, state_dim)
    torch.onnx.export(
        controller.eval(),
        (example,),
        buffer,
        input_names=["state"],
        output_names=["u"],
        dynamic_axes={"state": {0: "batch"}, "u": {0: "batch"}},
        dynamo=False,  # the TorchScript exporter handles these small MLPs without extra dependencies
    )
    return save_bytes(buffer.getvalue(), path)
