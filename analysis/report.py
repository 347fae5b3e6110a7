"""Plots and tables from the logs of any number of runs.

    .venv/bin/python -m analysis.report multirun/sac/Pendulum-v1 [more dirs] [--out report/]

Finds every run (a directory with ``run.json``) under the given directories, groups runs by
(algorithm, environment, loss) and writes into ``--out``:

- ``returns.png``: evaluation return versus frames, one panel per task, the mean over seeds of
  each method with a 95% bootstrap confidence band;
- ``interval.png``: ``v_min`` and ``v_max`` versus frames for every method with a support;
- ``projection_error.png``: mean absolute projection error of the targets versus frames;
- ``results.md``: final evaluation returns per task and method: mean, 95% bootstrap interval,
  interquartile mean (IQM) and number of seeds (Agarwal et al. 2021, "Deep RL at the Edge of the
  Statistical Precipice").
"""

from __future__ import annotations

import argparse
import json
import zlib
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.stats import trim_mean  # noqa: E402

BOOTSTRAP_SAMPLES = 2000


def read_scalar(run_dir: Path, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(steps, values) of one logged scalar, the last value kept for a repeated step."""
    path = run_dir / "logs" / "scalars" / f"{name}.csv"
    if not path.is_file():
        return None
    rows: dict[int, float] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            step, value = line.split(",")[:2]
            rows[int(float(step))] = float(value)
    if not rows:
        return None
    steps = np.array(sorted(rows))
    return steps, np.array([rows[s] for s in steps])


def find_runs(roots: list[Path]) -> dict[tuple[str, str, str], list[Path]]:
    """The runs under ``roots`` grouped by ``(algo, env, label)``; a directory reached through
    two roots (``report runs runs/Toy-v0``) counts once.

    Raises:
        ValueError: when two different runs of one group have the same seed (two copies of a
            run, or runs of other settings under one label): a seed would count twice.
    """
    groups: dict[tuple[str, str, str], list[Path]] = defaultdict(list)
    seen: set[Path] = set()
    seeds: dict[tuple[str, str, str, object], Path] = {}
    for root in roots:
        for info_path in sorted(root.rglob("run.json")):
            run = info_path.parent.resolve()
            if run in seen:
                continue
            seen.add(run)
            info = json.loads(info_path.read_text())
            tag = info.get("config", {}).get("tag") or ""
            label = info.get("label") or f"{info['loss']}{tag}"
            key = (info["algo"], info["env"], label)
            seed = info.get("seed", info.get("config", {}).get("seed"))
            if (*key, seed) in seeds:
                raise ValueError(
                    f"runs {seeds[(*key, seed)]} and {info_path.parent} are both seed {seed} of "
                    f"{'/'.join(key)}: report one copy of each run (or give the other settings "
                    "their own tag=)"
                )
            seeds[(*key, seed)] = info_path.parent
            groups[key].append(info_path.parent)
    return groups


def _info(run: Path) -> dict:
    return json.loads((run / "run.json").read_text())


def total_frames(info: dict) -> int | None:
    """The frames a run was launched for: ``collector.total_frames`` in its config or, in runs
    that predate that key, its preset's ``env.budget.<preset>.total_frames``."""
    config = info.get("config", {})
    total = config.get("collector", {}).get("total_frames")
    if total is None:
        total = config.get("env", {}).get("budget", {}).get(info.get("preset"), {})
        total = total.get("total_frames") if isinstance(total, dict) else None
    return None if total is None else int(total)


def final_frame(run: Path) -> int | None:
    """The frame of a run's last logged evaluation (``None`` if it logged none)."""
    path = run / "logs" / "scalars" / "eval" / "return.csv"
    if not path.is_file():
        return None
    rows = [line for line in path.read_text().splitlines() if line.strip()]
    return int(float(rows[-1].split(",")[0])) if rows else None


def complete(
    groups: dict[tuple[str, str, str], list[Path]],
) -> tuple[dict[tuple[str, str, str], list[Path]], list[Path]]:
    """The runs whose last evaluation is at their total frames (they finished), and the others
    (killed, still running, or of unknown length): a run cut short would otherwise enter the
    tables with an early return as its "final" one."""
    done: dict[tuple[str, str, str], list[Path]] = defaultdict(list)
    unfinished = []
    for key, runs in groups.items():
        lengths: dict[int, Path] = {}
        for run in runs:
            total, last = total_frames(_info(run)), final_frame(run)
            if total is not None and last is not None and last >= total:
                done[key].append(run)
                lengths.setdefault(total, run)
            else:
                unfinished.append(run)
        if len(lengths) > 1:  # their "final" returns would be taken at different frames
            named = ", ".join(f"{run} ({total} frames)" for total, run in sorted(lengths.items()))
            raise ValueError(
                f"the finished runs of {'/'.join(key)} have different lengths: {named}; report "
                "runs of one length together (or give the others their own tag=)"
            )
    return dict(done), unfinished


def bootstrap_ci(values: np.ndarray, rng: np.random.Generator, stat=np.mean) -> tuple[float, float]:
    """Nominal 95% percentile bootstrap interval of ``stat`` over the first axis (seeds).

    With few seeds a percentile bootstrap covers less than its nominal level (on normal data
    about 76% at 3 seeds and 83% at 5): read it as a description of the seeds' spread, not as
    a 95% confidence interval."""
    if len(values) < 2:
        return float(stat(values, axis=0)), float(stat(values, axis=0))
    idx = rng.integers(0, len(values), size=(BOOTSTRAP_SAMPLES, len(values)))
    stats = stat(values[idx], axis=1)
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def iqm(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50% of the values (``trim_mean`` with 25% cut
    at each end, whole values only: with fewer than 4 values nothing is cut, the mean)."""
    return trim_mean(values, 0.25, axis=axis)


def on_common_frames(
    series: list[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(frames, runs x frames)`` of ``(frames, values)`` series on the frames every one of
    them logged (``None`` when there are none): stacking them by row would put the values of
    different frames in one column."""
    if not series:
        return None
    common = sorted(set.intersection(*(set(f.tolist()) for f, _ in series)))
    if not common:
        return None
    grid = np.array(common)
    return grid, np.stack([np.interp(grid, f, v) for f, v in series])


def curves(runs: list[Path], name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Seeds x steps on the steps every run logged (runs of one group share their schedule)."""
    return on_common_frames([s for s in (read_scalar(r, name) for r in runs) if s is not None])


def _band(ax, grid, values, label, rng, color=None, linestyle="-"):
    """Mean over seeds with its 95% bootstrap band; returns the line's colour."""
    mean = values.mean(0)
    lo_hi = np.array([bootstrap_ci(values[:, i], rng) for i in range(values.shape[1])])
    (line,) = ax.plot(grid, mean, label=label, color=color, linestyle=linestyle)
    ax.fill_between(grid, lo_hi[:, 0], lo_hi[:, 1], alpha=0.2, color=line.get_color())
    return line.get_color()


def _tasks(groups):
    tasks: dict[tuple[str, str], dict[str, list[Path]]] = defaultdict(dict)
    for (algo, env, loss), runs in sorted(groups.items()):
        tasks[(algo, env)][loss] = runs
    return tasks


def _figure(n: int, height: float = 3.6):
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, height * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    return fig, list(axes.flat)


#: a panel with more labelled lines than this gets its legend beside it, in columns of at
#: most twice this many: inside, a long legend covers the curves (Q3 of part two had 33
#: lines in one panel)
LEGEND_INSIDE = 10


def _finish_panel(ax, title: str, ylabel: str, legend_size: float) -> None:
    ax.set_title(title)
    ax.set_xlabel("environment frames")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    labelled = len(ax.get_legend_handles_labels()[1])
    if labelled > LEGEND_INSIDE:
        # beside the panel, in the layout: tight_layout narrows the panel to make room, so a
        # legend never covers the next panel of the row
        ax.legend(fontsize=legend_size, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                  ncol=-(-labelled // (2 * LEGEND_INSIDE)))
    else:
        ax.legend(fontsize=legend_size)


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_metric(tasks, name: str, ylabel: str, path: Path, rng, *, log: bool = False,
                lower: str | None = None, title: str = "") -> bool:
    """One panel per task, one band per method; ``lower`` adds a dashed second metric in the
    method's colour (``v_min`` under ``v_max``)."""
    panels = [
        (task, methods)
        for task, methods in tasks.items()
        if any(curves(runs, name) is not None for runs in methods.values())
    ]
    if not panels:
        return False
    fig, axes = _figure(len(panels))
    for ax, ((algo, env), methods) in zip(axes, panels, strict=False):
        if len(methods) > len(plt.rcParams["axes.prop_cycle"]):  # 10 colours; tab20 has 20
            ax.set_prop_cycle(color=plt.get_cmap("tab20").colors)
        for loss, runs in methods.items():
            c = curves(runs, name)
            if c is None:
                continue
            if log:
                c = (c[0], np.maximum(np.abs(c[1]), 1e-12))
            color = _band(ax, *c, f"{loss} (n={len(c[1])})", rng)
            second = curves(runs, lower) if lower else None
            if second is not None:
                _band(ax, *second, None, rng, color=color, linestyle="--")
        if log:
            ax.set_yscale("log")
        elif lower:
            ax.set_yscale("symlog", linthresh=1.0)
        _finish_panel(ax, f"{algo.upper()} on {env}{title}", ylabel, 8)
    _save(fig, path)
    return True


def final_table(tasks, rng, row_seed: int | None = None) -> str:
    """The final evaluation return of every method per task, with its bootstrap interval drawn
    from ``rng``, or, with ``row_seed``, from a generator of the row's own (seeded by
    ``row_seed`` and the row's name), so that a row does not change when rows are added.
    Seeds whose final return is not finite (diverged) are left out of the statistics and
    counted in the seeds column (``4 (+1 diverged)``); the row order stays defined."""
    lines = [
        "| algorithm | environment | method | seeds | final return: mean [95% CI] | IQM |",
        "| --- | --- | --- | ---: | ---: | ---: |",
    ]
    for (algo, env), methods in tasks.items():
        rows = []
        for loss, runs in methods.items():
            finals = []
            for r in runs:
                s = read_scalar(r, "eval/return")
                if s is not None:
                    finals.append(s[1][-1])
            if not finals:
                continue
            every = np.array(finals)
            x = every[np.isfinite(every)]  # a diverged seed (NaN or inf return) is counted apart
            diverged = f" (+{len(every) - len(x)} diverged)" if len(x) < len(every) else ""
            if not len(x):
                rows.append((-np.inf, f"| {algo} | {env} | {loss} | 0{diverged} | - | - |"))
                continue
            row_rng = rng
            if row_seed is not None:
                row_rng = np.random.default_rng(
                    [row_seed, zlib.crc32(f"{algo}/{env}/{loss}".encode())]
                )
            lo, hi = bootstrap_ci(x, row_rng)
            rows.append(
                (
                    x.mean(),
                    f"| {algo} | {env} | {loss} | {len(x)}{diverged} | "
                    f"{x.mean():.1f} [{lo:.1f}, {hi:.1f}] | {float(iqm(x)):.1f} |",
                )
            )
        lines += [row for _, row in sorted(rows, key=lambda r: -r[0])]
    return "\n".join(lines) + "\n"


def plot_runs(tasks, out: Path, rng) -> list[Path]:
    """The report's figures of ``tasks`` (``_tasks``' grouping) into ``out``: returns, the
    support interval and the projection error, each written where some run logged it."""
    figures = [
        ("returns.png", "eval/return", "evaluation return", {}),
        ("interval.png", "train/v_max", "v_max (solid), v_min (dashed)",
         {"lower": "train/v_min", "title": ": support interval"}),
        ("projection_error.png", "train/projection_error", "mean |projection error|",
         {"log": True}),
    ]
    return [
        out / name
        for name, metric, ylabel, options in figures
        if plot_metric(tasks, metric, ylabel, out / name, rng, **options)
    ]


def make_report(
    roots: list[Path],
    out: Path,
    seed: int = 0,
    groups: dict[tuple[str, str, str], list[Path]] | None = None,
    stable_rows: bool = False,
    plots: bool = True,
) -> list[Path]:
    """Write the plots and the table for the runs under ``roots`` (or the runs of ``groups``,
    as :func:`find_runs` returns them) into ``out``; with ``stable_rows`` each row of the table
    draws its interval from its own generator (see :func:`final_table`); ``plots=False``
    writes the table only (a caller that plots another grouping, :func:`plot_runs`)."""
    groups = find_runs(roots) if groups is None else groups
    if not groups:
        raise SystemExit(f"no runs (directories with run.json) under {', '.join(map(str, roots))}")
    groups, unfinished = complete(groups)
    if not groups:
        raise SystemExit(f"no finished run among the {len(unfinished)} found")
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    tasks = _tasks(groups)
    written = plot_runs(tasks, out, rng) if plots else []
    table = final_table(tasks, rng, seed if stable_rows else None)
    if unfinished:
        table += (
            f"\nLeft out, not finished ({len(unfinished)}: last evaluation before the run's "
            "total frames): " + ", ".join(str(r) for r in unfinished) + "\n"
        )
    (out / "results.md").write_text(table)
    written.append(out / "results.md")
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+", type=Path, help="run or multirun directories")
    parser.add_argument("--out", type=Path, default=Path("report"))
    args = parser.parse_args()
    for path in make_report(args.dirs, args.out):
        print(path)
    print((args.out / "results.md").read_text())


if __name__ == "__main__":
    main()
