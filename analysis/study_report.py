"""Figures and tables of the reproduction study (docs/results.md) from the committed logs.

    .venv/bin/python -m analysis.study_report docs/study --out docs

``docs/study/q1`` (SAC, initial intervals), ``q2`` (DQN on MinAtar), ``q2_long`` (the same at
five times the frames), ``q3`` (DQN on CartPole, reward scales) hold one directory per run
with its ``run.json`` and CSV scalars (copied from the study's run directories by
``scripts/study.sh export``). For each question this writes, under
``--out/figures/<question>/``, what :mod:`analysis.report` makes (returns, interval and
projection-error plots, per-task table), and into ``--out/figures/tables.md`` the aggregates:

- Q1, Q2: a normalised score per run. MuJoCo tasks use the D4RL normalisation (Fu et al. 2020,
  "D4RL": ``(R - R_random) / (R_expert - R_random)`` with their reference returns); other
  tasks ``(R - R_0) / (R_top - R_0)`` with ``R_0`` the mean first evaluation of the task over
  all its runs and ``R_top`` the best final return of any run on the task (0: the first
  evaluations' level, 1: the best run here). The first evaluation comes after ``eval_every``
  frames (3,000 on CartPole, 4,000 or 10,000 on MinAtar), after the first hundreds of updates:
  ``R_0`` is an early policy, not the untrained one, and depends on the methods of the
  question. A run whose final evaluation is not finite (it diverged) scores 0, ``R_0`` and
  ``R_top`` are taken over finite returns, and a task where no run ends above ``R_0`` is
  refused (its scale would be zero or negative). Unfinished runs (last evaluation before their
  total frames) are left out and listed. Per method the
  IQM and mean over all tasks and
  seeds, with 95% bootstrap intervals that resample seeds within each task (Agarwal et al.
  2021);
- Q3: final return per method and reward scale, and the IQM over all scales and seeds;
- Q4: for every AHL-Gaussian cell, how the interval and the projection error evolved
  (``figures/q4/interval_runs.png`` and ``projection_error_runs.png`` show every run).

With ``--results docs/results.md`` the tables also go into that (hand-written) page: every block
between ``<!-- report:NAME -->`` and ``<!-- /report:NAME -->`` is replaced by the table NAME
(``q1_tasks``, ``q1_aggregate``, ``q2_tasks``, ``q2_aggregate``, ``q2_long_tasks``,
``q2_long_aggregate``, ``q3_tasks``, ``q3_scales``, ``q4_dynamics``), so the page's numbers
are always the ones the committed logs give.
"""

from __future__ import annotations

import argparse
import re
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402

from analysis.report import (  # noqa: E402
    BOOTSTRAP_SAMPLES,
    _figure,
    _finish_panel,
    _save,
    bootstrap_ci,
    complete,
    curves,
    find_runs,
    iqm,
    make_report,
    plot_metric,
    read_scalar,
)

# D4RL's reference returns (random policy, expert), d4rl/infos.py (Fu et al. 2020)
D4RL_REFERENCE = {
    "HalfCheetah": (-280.178953, 12135.0),
    "Hopper": (-20.272305, 3234.3),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}

QUESTIONS = {
    "q1": "Q1: SAC, robustness to the initial interval",
    "q2": "Q2: DQN on MinAtar",
    "q2_long": "Q2 at 100,000 frames: DQN on MinAtar",
    "q3": "Q3: DQN on CartPole, reward scales",
}


def _last(run: Path, name: str) -> float | None:
    s = read_scalar(run, name)
    return None if s is None else float(s[1][-1])


def _first(run: Path, name: str) -> float | None:
    s = read_scalar(run, name)
    return None if s is None else float(s[1][0])


def _fmt(x: float, lo: float, hi: float, digits: int = 2) -> str:
    return f"{x:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def stratified_bootstrap(
    scores: dict[str, np.ndarray], stat, rng: np.random.Generator
) -> tuple[float, float]:
    """95% interval of ``stat`` over all tasks' scores, resampling seeds within each task."""
    draws = []
    for _ in range(BOOTSTRAP_SAMPLES):
        sample = [x[rng.integers(0, len(x), len(x))] for x in scores.values()]
        draws.append(stat(np.concatenate(sample)))
    return float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


def d4rl_reference(task: str) -> tuple[float, float] | None:
    """D4RL's (random, expert) returns for ``task`` (``algo/Env-vN``), ``None`` without one."""
    return D4RL_REFERENCE.get(task.split("/", 1)[1].split("-")[0])


def normalisation_note(tasks: list[str]) -> str:
    """The line under an aggregate table saying how each task's scores were normalised: a
    MuJoCo task without a D4RL reference falls back to its own runs' range, which is not
    comparable with another study's, and the table says so rather than leave it implied."""
    d4rl = [t for t in tasks if d4rl_reference(t) is not None]
    own = [t for t in tasks if d4rl_reference(t) is None]
    parts = [f"D4RL's random and expert returns on {', '.join(d4rl)}"] if d4rl else []
    if own:
        parts.append(
            "the task's own runs (R_0 their mean first evaluation, R_top the best final "
            f"return) on {', '.join(own)}"
        )
    return f"\nScores normalised by {'; by '.join(parts)}.\n" if parts else ""


def normalised_scores(groups) -> dict[str, dict[str, np.ndarray]]:
    """method -> task -> per-seed normalised final scores (see the module docstring)."""
    by_task: dict[str, dict[str, list[Path]]] = defaultdict(dict)
    for (algo, env, label), runs in groups.items():
        by_task[f"{algo}/{env}"][label] = runs
    out: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    for task, methods in by_task.items():
        finals = {
            m: np.array([v for v in (_last(r, "eval/return") for r in runs) if v is not None])
            for m, runs in methods.items()
        }
        reference = d4rl_reference(task)
        if reference is not None:
            r0, top = reference
        else:
            firsts = [_first(r, "eval/return") for runs in methods.values() for r in runs]
            r0 = float(np.mean([f for f in firsts if f is not None and np.isfinite(f)]))
            top = max((float(v[np.isfinite(v)].max()) for v in finals.values()
                       if np.isfinite(v).any()), default=r0)
        if not top - r0 > 1e-8 * max(1.0, abs(r0)):
            # no run ended above the first evaluations: (R - R_0) / (R_top - R_0) would divide
            # by zero or flip its sign (worse runs scoring higher)
            raise ValueError(
                f"{task}: no run's final return ({top:.4g} at best) exceeds R_0 = {r0:.4g}, the "
                "mean first evaluation, so the normalised score is undefined: leave the task "
                "out of the aggregate or give it a reference score (D4RL_REFERENCE)"
            )
        scale = top - r0
        for m, v in finals.items():
            # a diverged run (a non-finite final return) scores as no learning at all
            out[m][task] = np.where(np.isfinite(v), (v - r0) / scale, 0.0)
    return out


def aggregate_table(groups, rng: np.random.Generator) -> str:
    """Each method's normalised scores over the question's tasks: IQM and mean with stratified
    bootstrap intervals. Only methods with runs on every task of the question are ranked (a
    method on an easy task alone would rank above the others); the rest are listed under the
    table with the tasks they miss, as in part two."""
    scores = normalised_scores(groups)
    tasks = sorted({task for per_task in scores.values() for task in per_task})
    lines = [
        "| method | tasks x seeds | normalised score IQM [95% CI] | mean [95% CI] |",
        "| --- | ---: | ---: | ---: |",
    ]
    missing = {m: [t for t in tasks if t not in per_task] for m, per_task in scores.items()}
    rows = []
    for method, per_task in scores.items():
        if missing[method]:
            continue
        allx = np.concatenate(list(per_task.values()))
        q = float(iqm(allx))
        q_ci = stratified_bootstrap(per_task, lambda x: float(iqm(x)), rng)
        m_ci = stratified_bootstrap(per_task, np.mean, rng)
        rows.append((q, f"| {method} | {len(allx)} | {_fmt(q, *q_ci)} | "
                        f"{_fmt(float(allx.mean()), *m_ci)} |"))
    lines += [row for _, row in sorted(rows, key=lambda r: -r[0])]
    left = [f"{m} (no runs on {', '.join(t)})" for m, t in sorted(missing.items()) if t]
    if left:
        lines.append("")
        lines.append("Left out, not on every task: " + "; ".join(left))
    return "\n".join(lines) + "\n" + normalisation_note(tasks)


def _split_tag(label: str) -> tuple[str, str]:
    """``ahl_gauss_x100`` -> (``ahl_gauss``, ``x100``)."""
    method, _, tag = label.rpartition("_x")
    return (method, f"x{tag}") if method else (label, "")


def reward_scale_table(groups, rng: np.random.Generator) -> str:
    cells: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    for (_, _, label), runs in groups.items():
        method, scale = _split_tag(label)
        cells[method][scale] = np.array(
            [v for v in (_last(r, "eval/return") for r in runs) if v is not None]
        )
    scales = sorted({s for m in cells.values() for s in m}, key=lambda s: -float(s[1:]))
    lines = [
        "| method | " + " | ".join(f"reward x{s[1:]}: mean [95% CI]" for s in scales)
        + " | IQM over all scales [95% CI] |",
        "| --- | " + " | ".join("---:" for _ in scales) + " | ---: |",
    ]
    rows = []
    for method, per_scale in cells.items():
        parts = []
        for s in scales:
            x = per_scale.get(s)
            parts.append("-" if x is None or not len(x) else
                         f"{_fmt(float(x.mean()), *bootstrap_ci(x, rng), digits=1)} (n={len(x)})")
        allx = np.concatenate([x for x in per_scale.values() if len(x)])
        q = float(iqm(allx))
        q_ci = stratified_bootstrap(per_scale, lambda x: float(iqm(x)), rng)
        rows.append((q, f"| {method} | " + " | ".join(parts) + f" | {_fmt(q, *q_ci, digits=1)} |"))
    lines += [row for _, row in sorted(rows, key=lambda r: -r[0])]
    return "\n".join(lines) + "\n"


def plot_by_scale(groups, path: Path, rng: np.random.Generator) -> None:
    """Q3's returns with one panel per reward scale (four methods each)."""
    tasks: dict[tuple[str, str], dict[str, list[Path]]] = defaultdict(dict)
    for (algo, env, label), runs in sorted(groups.items()):
        method, scale = _split_tag(label)
        tasks[(algo, f"{env}, reward {scale}")][method] = runs
    order = sorted(tasks, key=lambda k: -float(k[1].rsplit(" x", 1)[1]))
    plot_metric({k: tasks[k] for k in order}, "eval/return", "evaluation return (unscaled)",
                path, rng)


def ahl_cells(roots: dict[str, Path]) -> dict[tuple[str, str, str], list[Path]]:
    """The AHL-Gaussian cells of every question, ``(algo, env, label)`` -> runs; the label gets
    the question's ``CELL_SUFFIX`` so two questions' cells on one task stay apart."""
    return {
        (algo, env, label + CELL_SUFFIX.get(q, "")): runs
        for q, root in roots.items()
        for (algo, env, label), runs in complete(find_runs([root]))[0].items()
        if label.startswith("ahl_gauss")
    }


def dynamics_table(cells) -> str:
    lines = [
        "| algorithm | environment | cell | seeds | v_max first log -> final (mean) | "
        "v_max change over the last quarter | targets outside the interval at the end | "
        "projection error: peak (at frame) -> final |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for (algo, env, label), runs in sorted(cells.items()):
        vmax = curves(runs, "train/v_max")
        err = curves(runs, "train/projection_error")
        out = curves(runs, "train/out_of_range_fraction")
        if vmax is None or err is None:
            continue
        grid, v = vmax
        quarter = int(np.searchsorted(grid, grid[-1] * 0.75))
        change = np.abs(v[:, -1] - v[:, quarter]) / np.abs(v[:, -1])
        mean_err = err[1].mean(0)
        peak = int(np.argmax(mean_err))
        frac = "-" if out is None else f"{100 * out[1][:, -1].mean():.2f}%"
        lines.append(
            f"| {algo} | {env} | {label} | {len(runs)} | {v[:, 0].mean():.3g} -> "
            f"{v[:, -1].mean():.3g} | {100 * change.mean():.1f}% | {frac} | "
            f"{mean_err[peak]:.3g} (at {int(err[0][peak])}) -> {mean_err[-1]:.3g} |"
        )
    return "\n".join(lines) + "\n"


def plot_runs(cells, name: str, ylabel: str, path: Path, *, log: bool, overlay: str | None = None):
    """One panel per task, every AHL run as a thin line, one colour per cell."""
    by_task: dict[tuple[str, str], dict[str, list[Path]]] = defaultdict(dict)
    for (algo, env, label), runs in sorted(cells.items()):
        by_task[(algo, env)][label] = runs
    fig, axes = _figure(len(by_task))
    for ax, ((algo, env), labels) in zip(axes, by_task.items(), strict=False):
        for i, (label, runs) in enumerate(labels.items()):
            color = f"C{i}"
            for j, run in enumerate(runs):
                s = read_scalar(run, name)
                if s is None:
                    continue
                y = np.maximum(np.abs(s[1]), 1e-12) if log else s[1]
                ax.plot(s[0], y, color=color, lw=0.9, alpha=0.8,
                        label=f"{label} (n={len(runs)})" if j == 0 else None)
                t = read_scalar(run, overlay) if overlay else None
                if t is not None:
                    ax.plot(t[0], np.abs(t[1]) if log else t[1], color=color, lw=0.6,
                            ls=":", alpha=0.8)
        ax.set_yscale("log" if log else "symlog")
        _finish_panel(ax, f"{algo.upper()} on {env}", ylabel, 7)
    _save(fig, path)


# the tables main() makes, by name: per question its per-task table and its aggregate (Q3: the
# reward-scale table), then Q4's
BLOCKS = (
    *(f"{q}_{t}" for q in QUESTIONS for t in ("tasks", "scales" if q == "q3" else "aggregate")),
    "q4_dynamics",
)
# how Q4 tells a question's AHL cells from another's on the same task
CELL_SUFFIX = {"q2_long": " (100k frames)"}
def fill_blocks(page: str, tables: dict[str, str], marker: str = "report") -> str:
    """Replace each ``<!-- MARKER:NAME -->`` ... ``<!-- /MARKER:NAME -->`` block of ``page``
    by ``tables[NAME]``; a NAME the report did not make raises ValueError naming those it did.
    Each study's report owns one marker (``report``: the first study, ``report2``: the
    second), so the two fill one page without touching each other's blocks."""
    block = re.compile(rf"(<!-- {marker}:(\w+) -->\n)(.*?)(<!-- /{marker}:\2 -->)", re.S)
    unknown = sorted({m.group(2) for m in block.finditer(page)} - tables.keys())
    if unknown:
        raise ValueError(
            f"results page has {marker} blocks {unknown} that the logs do not give; "
            f"accepted: {sorted(tables)}"
        )
    return block.sub(lambda m: m.group(1) + tables[m.group(2)] + m.group(4), page)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", type=Path, help="the study's logs (docs/study)")
    parser.add_argument("--out", type=Path, default=Path("docs"))
    parser.add_argument("--results", type=Path, default=None,
                        help="a page whose <!-- report:NAME --> blocks get the tables")
    args = parser.parse_args()
    if args.results is not None:
        if not args.results.is_file():
            parser.error(f"--results {args.results}: no such file")
        try:  # a misspelt block fails before any work
            fill_blocks(args.results.read_text(), dict.fromkeys(BLOCKS, ""))
        except ValueError as e:
            parser.error(f"--results {args.results}: {e}")
    rng = np.random.default_rng(0)
    figures = args.out / "figures"
    tables = []
    named: dict[str, str] = {}
    for q, title in QUESTIONS.items():
        root = args.logs / q
        if not root.is_dir():
            continue
        written = make_report([root], figures / q)
        print(*written, sep="\n")
        per_task = (figures / q / "results.md").read_text()
        named[f"{q}_tasks"] = per_task
        tables.append(f"## {title}\n\nFinal evaluation return per task:\n\n{per_task}")
        groups, _ = complete(find_runs([root]))  # make_report lists the unfinished ones
        if q == "q3":
            plot_by_scale(groups, figures / q / "returns_by_scale.png", rng)
            named["q3_scales"] = reward_scale_table(groups, rng)
            tables.append("Final return by reward scale (evaluation rewards unscaled):\n\n"
                          + named["q3_scales"])
        else:
            named[f"{q}_aggregate"] = aggregate_table(groups, rng)
            tables.append("Aggregate over tasks:\n\n" + named[f"{q}_aggregate"])
    cells = ahl_cells({q: args.logs / q for q in QUESTIONS if (args.logs / q).is_dir()})
    if cells:
        (figures / "q4").mkdir(parents=True, exist_ok=True)
        plot_runs(cells, "train/v_max", "v_max (solid); largest target (dotted)",
                  figures / "q4" / "interval_runs.png", log=False, overlay="train/target_max")
        plot_runs(cells, "train/projection_error", "mean |projection error| of the targets",
                  figures / "q4" / "projection_error_runs.png", log=True)
        named["q4_dynamics"] = dynamics_table(cells)
        tables.append("## Q4: interval dynamics of every AHL-Gaussian cell\n\n"
                      + named["q4_dynamics"])
    (figures / "tables.md").write_text("\n".join(tables))
    print(figures / "tables.md")
    if args.results is not None:
        args.results.write_text(fill_blocks(args.results.read_text(), named))
        print(args.results)


if __name__ == "__main__":
    main()
