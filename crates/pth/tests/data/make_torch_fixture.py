"""Writes torch-2.5.1.pth beside this file with real torch.save (run once by hand:
the tests read the committed file and check it against the values below)."""
import collections
from pathlib import Path

import torch

w = torch.arange(6, dtype=torch.float32).reshape(2, 3) * 0.5
state = collections.OrderedDict()
state["linear.weight"] = w
state["linear.weight_t"] = w.t()  # a strided view of the same storage
state["linear.bias"] = torch.tensor([10.0, -2.0, 0.25, 4.0])[1:3]  # offset 1
state["norm.weight"] = torch.tensor([1.0, -2.5], dtype=torch.float16)
state["norm.bias"] = torch.tensor([3.0], dtype=torch.bfloat16)
state["norm.num_batches_tracked"] = torch.tensor(12)
state["conv.weight"] = torch.nn.Parameter(torch.linspace(-1, 1, 8).reshape(2, 1, 2, 2))
torch.save(state, Path(__file__).with_name(f"torch-{torch.__version__.split('+')[0]}.pth"))
