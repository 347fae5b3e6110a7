"""How a recipe's update step is accelerated: ``torch.compile`` (``compile.enabled``, after a
warm-up call, as TorchRL's ``compile_with_warmup``) and CUDA graphs (``compile.cudagraphs``,
tensordict's ``CudaGraphModule``), the way TorchRL's ``sota-implementations`` wrap theirs.

A step wrapped here takes only the sampled batch (a tensordict of fixed keys and batch size)
and returns a detached tensordict: no Python value that changes between calls may enter it,
since a CUDA graph replays what it captured. What does change (TD3's delayed actor step, DQN's
hard target update every N updates) stays outside, in the recipe's ``update``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import CudaGraphModule
from torchrl._utils import compile_with_warmup

Step = Callable[[TensorDictBase], TensorDictBase]


def check_compile(cfg: DictConfig, device: torch.device) -> None:
    """Reject an unknown ``compile.mode`` (the update compiles only after the first batches:
    the error came after ``init_random_frames`` frames of collection), and
    ``compile.cudagraphs=true`` where no CUDA device runs the update.

    Raises:
        ValueError: naming ``compile.mode`` and torch's modes, or ``compile.cudagraphs`` and
            what it needs (``device=cuda`` on a machine with CUDA).
    """
    mode = cfg.compile.get("mode")
    if mode:
        import torch._inductor as inductor  # torch.compile's documented list of modes

        modes = tuple(inductor.list_mode_options())
        if mode not in modes:
            raise ValueError(
                f"compile.mode={mode} is unknown; valid choices: {', '.join(modes)} (or null: "
                "TorchRL's default for the device)"
            )
    if not cfg.compile.get("cudagraphs", False):
        return
    if device.type != "cuda" or not torch.cuda.is_available():
        found = "no CUDA device is available" if not torch.cuda.is_available() else "a CPU"
        raise ValueError(
            f"compile.cudagraphs=true needs the update on a CUDA device: set device=cuda (or "
            f"device=auto) on a machine with CUDA; got device={cfg.device} and {found}. "
            f"Use compile.cudagraphs=false (compile.enabled=true still compiles the update)"
        )
    if int(cfg.compile.warmup) < 1:
        raise ValueError(f"compile.warmup={cfg.compile.warmup} must be at least 1")


def compile_mode(cfg: DictConfig) -> str | None:
    """``compile.mode``, or TorchRL's default: ``reduce-overhead`` (inductor's own CUDA graphs)
    on CUDA without ``compile.cudagraphs``, ``default`` with it (one capture, not two) and on
    the CPU."""
    if cfg.compile.mode:
        return str(cfg.compile.mode)
    if cfg.compile.get("cudagraphs", False) or cfg.device == "cpu":
        return "default"
    return "reduce-overhead" if torch.cuda.is_available() else "default"


def accelerate(step: Step, cfg: DictConfig) -> Step:
    """``step`` compiled (``compile.enabled``) and captured as a CUDA graph
    (``compile.cudagraphs``), or ``step`` itself when both are off.

    The compiled step runs eagerly once first (TorchRL's ``compile_with_warmup``): lazy modules
    and optimizer states exist before tracing. The CUDA graph is captured after
    ``compile.warmup`` calls on a side stream; each later call copies the sample into the
    graph's static inputs, replays it and returns a clone of its outputs. Every call marks a
    new step for inductor's CUDA-graph trees (``torch.compiler.cudagraph_mark_step_begin``), so
    an output of the previous call is never overwritten while the loop still reads it.
    """
    if not traced(cfg):
        return step
    fn: Step = step
    if cfg.compile.enabled:
        fn = compile_with_warmup(step, mode=compile_mode(cfg), warmup=1)
    if cfg.compile.get("cudagraphs", False):
        fn = CudaGraphModule(fn, warmup=int(cfg.compile.warmup))

    def accelerated(sample: TensorDictBase) -> TensorDictBase:
        torch.compiler.cudagraph_mark_step_begin()
        return fn(sample)

    return accelerated


def traced(cfg: DictConfig) -> bool:
    """Whether :func:`accelerate` compiles or captures the step: then a Python value the step
    reads (the loss's ``log_diagnostics``) must not change between calls."""
    return bool(cfg.compile.enabled or cfg.compile.get("cudagraphs", False))


def capturable(cfg: DictConfig) -> bool:
    """Whether optimizers must keep their step counters on the device (``capturable=True``), which
    a CUDA-graph capture of ``optimizer.step()`` requires."""
    return bool(cfg.compile.get("cudagraphs", False))


def with_priority(out: TensorDictBase, sample: TensorDictBase) -> TensorDictBase:
    """``out`` with the ``td_error`` priorities the loss wrote into ``sample``, when it wrote any:
    writes into a captured step's input never reach the caller's sample, so the priorities of a
    prioritized buffer travel in the step's output."""
    td_error = sample.get("td_error", None)
    if td_error is not None:
        out.set("td_error", td_error.detach())
    return out
