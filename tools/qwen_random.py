"""Random weights for the Qwen2.5-VL checkpoints the tools/ scripts write (the tiny parity
fixtures, the 3B benchmark checkpoint): norms near 1, small biases, the rest scaled by
1/sqrt(fan_in), so many layers of random weights keep their activations in range."""
import numpy as np
import torch


def reinit(model):
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 1 and ("norm" in name or "ln_q" in name):
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            elif name.endswith("bias"):
                p.copy_(0.05 * torch.randn_like(p))
            else:
                fan_in = int(np.prod(p.shape[1:])) if p.dim() > 1 else p.shape[0]
                p.copy_(torch.randn_like(p) / np.sqrt(fan_in))
