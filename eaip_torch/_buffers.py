"""Modules whose learned state has data-dependent shapes.

A model's buffers are empty until ``fit`` sees the data, so a fresh module must accept a
state_dict whose tensors have other shapes. The mixin resizes each registered buffer to the
incoming tensor before the usual copy.
"""

from __future__ import annotations

import torch
from torch import nn


class ResizableBuffers(nn.Module):
    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors
    ):
        for name, buf in list(self._buffers.items()):
            key = prefix + name
            if (
                key in state_dict
                and buf is not None
                and name not in self._non_persistent_buffers_set
            ):
                incoming = state_dict[key]
                if not isinstance(incoming, torch.Tensor):
                    errors.append(f"{key} must be a tensor, got {type(incoming).__name__}")
                    continue
                if incoming.shape != buf.shape or incoming.dtype != buf.dtype:
                    self._buffers[name] = torch.empty_like(incoming, device=buf.device)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing, unexpected, errors
        )
