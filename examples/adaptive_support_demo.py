"""An AdaptiveSupport (the paper's AHL-Gaussian) on a stream of Bellman-like targets that
grows, then settles.

    .venv/bin/python examples/adaptive_support_demo.py

Targets are drawn around a "value" that grows from 0 to 400 over the first 1,500 updates and
then stays; the support starts at [-1, 1]. Every 250 updates the script prints the interval, the
fraction of the batch inside it (the batch the support was just updated with) and the mean
absolute projection error, in bin widths.

What it shows is the method's known limit: the interval grows to cover the targets, stays
centred on its start (0) and keeps growing slowly after the stream settles (about [-611, 611]
for targets around 400 +- 50: three quarters of the bins unused). TwoSidedAdaptiveSupport
follows and shrinks to the targets instead (README, "Supports: no range to choose").
"""

import torch

from torchrl_ahl import AdaptiveSupport


def main() -> None:
    torch.manual_seed(0)
    support = AdaptiveSupport(-1.0, 1.0, num_bins=51, lr=0.01)
    print(f"{'update':>6} {'v_min':>9} {'v_max':>9} {'covered':>8} {'|eps|/w':>9}")
    for step in range(3001):
        value = 400.0 * min(step, 1500) / 1500
        target = value + 50.0 * torch.randn(256)
        support.update(target)
        if step % 250 == 0:
            inside = (~support.out_of_range(target)).float().mean().item()
            error = (support.projection_error(target).abs().mean() / support.bin_width).item()
            print(
                f"{step:6d} {support.v_min.item():9.1f} {support.v_max.item():9.1f} "
                f"{inside:8.3f} {error:9.4f}"
            )


if __name__ == "__main__":
    main()
