"""The one choice of device and threads: these machines have 2 cores and no GPU, and on them a
second torch thread makes small-batch inference and SB3 training several times slower."""

DEVICE = "cpu"


def use_one_thread() -> None:
    """torch on one thread, in this process (every command and training process calls it)."""
    import torch

    torch.set_num_threads(1)
