"""Tests run torch on one thread, as every hwattack command does (2-core machines, no GPU)."""

import torch

torch.set_num_threads(1)
