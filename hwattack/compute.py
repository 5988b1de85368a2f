"""The one choice of device and threads: these machines have 2 cores and no GPU, and on them a
second torch thread makes small-batch inference and SB3 training several times slower."""

DEVICE = "cpu"


def use_one_thread() -> None:
    """torch on one thread, in this process (every command and training process calls it)."""
    import torch

    torch.set_num_threads(1)


def trim_sb3_overhead(model) -> None:
    """Two cuts of SB3's per-step Python overhead in ``model``, a built or loaded SB3 model, that
    change no number (tests/test_compute.py checks the weights after training bit for bit):

    - ``policy.set_training_mode``, which the off-policy algorithms call at every env step and every
      gradient step, walks the module tree through ``nn.Module.train`` (about a seventh of TD3's time under cProfile); here it
      sets the same flags on the same modules, found once by watching what SB3's own call changes.
      No module of these policies reads the flag (no dropout, no batch norm), but the flags stay exact.
    - the optimizers run torch's multi-tensor (``foreach``) implementation, which torch picks by
      default on GPUs only; on CPU it takes the same per-tensor arithmetic with fewer Python calls.
    """
    import functools

    import torch
    from stable_baselines3.common.save_util import recursive_getattr

    policy = model.policy
    sb3_call = policy.set_training_mode
    was = policy.training
    sb3_call(True)
    set_by_true = {id(m) for m in policy.modules() if m.training}
    sb3_call(False)
    switched = [m for m in policy.modules() if id(m) in set_by_true and not m.training]
    sb3_call(was)
    if all(type(m).train is torch.nn.Module.train for m in switched):  # else a module does more than set its flag
        policy._switched_modules = switched  # kept on the policy: a copy of it then switches its own modules
        policy.set_training_mode = functools.partial(_set_training_mode, policy)  # a partial pickles, a bound method does not
    for name in model._get_torch_save_params()[0]:
        optimizer = recursive_getattr(model, name)
        if isinstance(optimizer, torch.optim.Optimizer):
            for group in optimizer.param_groups:
                if group.get("foreach") is None and not group.get("fused"):  # a user's explicit choice stands
                    group["foreach"] = True


def _set_training_mode(policy, mode: bool) -> None:
    for module in policy._switched_modules:
        module.__dict__["training"] = mode  # what nn.Module.train sets, without its walk of the tree
