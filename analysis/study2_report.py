"""Figures and tables of the second study (docs/results.md, part two) from the committed logs.

    .venv/bin/python -m analysis.study2_report docs/study2 --out docs --results docs/results.md

``docs/study2/q1`` (SAC, initial intervals), ``q2`` (DQN on MinAtar) and ``q3`` (reward scales,
DQN CartPole and SAC Pendulum) hold one directory per run with its ``run.json`` and CSV scalars
(``scripts/study2.sh export``). Only complete runs count (their last evaluation at the run's
``collector.total_frames``); the others are listed, not scored. Statistics are rliable's
(Agarwal et al. 2021, "Deep RL at the Edge of the Statistical Precipice"): the IQM and mean of
normalised scores with 95% stratified bootstrap intervals (seeds resampled within each task),
performance profiles, and the probability of improvement. Scores are normalised as in part one
(:func:`analysis.study_report.normalised_scores`: D4RL's random and expert returns on MuJoCo,
otherwise the mean first evaluation, an early policy after ``eval_every`` frames rather than
the untrained one, and the task's best final return).

Under ``--out/figures/study2/<question>/`` this writes :mod:`analysis.report`'s learning curves
with bands, interval and projection-error plots and per-task table, and the profiles; with
``--results`` it fills the ``<!-- report2:NAME -->`` blocks of the page (``BLOCKS``).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rliable import library as rly  # noqa: E402
from rliable import metrics  # noqa: E402

from analysis.report import (  # noqa: E402
    _figure,
    _finish_panel,
    _info,
    _save,
    _tasks,
    complete,
    curves,
    find_runs,
    make_report,
    on_common_frames,
    plot_runs,
)
from analysis.study_report import (  # noqa: E402
    _fmt,
    _split_tag,
    fill_blocks,
    normalisation_note,
    normalised_scores,
)

REPS = 2000  # bootstrap resamples (--reps)
# decimals of normalised scores: D4RL-normalised returns early in training are near 0.1, where two
# decimals hide differences the intervals resolve
SCORE = 3
MARKER = "report2"
QUESTIONS = {
    "q1": "Q1: SAC, the initial interval",
    "q2": "Q2: DQN on MinAtar, 100,000 frames",
    "q3": "Q3: reward scale",
}
LEARNED = ("two_sided", "ahl_gauss", "dysel")  # the supports that learn their interval
# every method whose interval moves with the targets or rewards (Q4, Q5)
MOVING = (*LEARNED, "target_scaled", "running_stats", "reward_range", "reward_norm")
GRID = "hl_gauss_pm"  # Q1's fixed-interval grid: the tuned oracle is its best cell per task
BLOCKS = (
    "q1_tasks", "q1_aggregate", "q1_claim", "q2_tasks", "q2_aggregate", "q3_tasks",
    "q3_aggregate", "q4_bins", "q5_dynamics", "runs",
)


Groups = dict[tuple[str, str, str], list[Path]]


def score_matrices(groups: Groups) -> dict[str, dict[str, np.ndarray]]:
    """method -> task -> normalised final scores, ordered by seed (see ``normalised_scores``)."""
    ordered = {k: sorted(v, key=lambda r: _info(r)["seed"]) for k, v in groups.items()}
    return normalised_scores(ordered)


def as_matrix(per_task: dict[str, np.ndarray], tasks: list[str]) -> np.ndarray | None:
    """``runs x tasks`` for rliable: the first ``n`` seeds of every task, ``n`` the fewest a task
    has (``None`` when a task has none); the aggregate table names the seeds left out."""
    if any(t not in per_task or not len(per_task[t]) for t in tasks):
        return None
    n = min(len(per_task[t]) for t in tasks)
    return np.stack([per_task[t][:n] for t in tasks], axis=1)


def _iqm_mean(x: np.ndarray) -> np.ndarray:
    return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])


def interval_estimates(matrices: dict, func, reps: int = REPS, seed: int = 0):
    """rliable's point estimates and stratified-bootstrap 95% intervals, each method's bootstrap
    seeded on its own (rliable draws from NumPy's global generator), so that the report is
    byte-identical and a method's interval does not move when another method is added."""
    points, cis = {}, {}
    for name, scores in matrices.items():
        np.random.seed(seed)
        p, c = rly.get_interval_estimates({name: scores}, func, reps=reps)
        points[name], cis[name] = p[name], c[name]
    return points, cis


def aggregate_table(matrices: dict[str, np.ndarray], reps: int = REPS) -> str:
    points, cis = interval_estimates(matrices, _iqm_mean, reps)
    lines = [
        "| method | runs x tasks | IQM [95% CI] | mean [95% CI] |",
        "| --- | ---: | ---: | ---: |",
    ]
    for m in sorted(points, key=lambda k: -points[k][0]):
        x = matrices[m]
        lines.append(
            f"| {m} | {x.shape[0]} x {x.shape[1]} | {_fmt(points[m][0], *cis[m][:, 0], SCORE)} | "
            f"{_fmt(points[m][1], *cis[m][:, 1], SCORE)} |"
        )
    return "\n".join(lines) + "\n"


def oracle(scores: dict[str, dict[str, np.ndarray]], tasks: list[str]) -> tuple[np.ndarray, str]:
    """The tuned oracle: per task the grid cell (``hl_gauss_pm*``) of the highest mean score,
    chosen on the same runs it is scored on (an optimistic oracle)."""
    chosen, columns = [], []
    for t in tasks:
        cells = {m: s[t] for m, s in scores.items() if m.startswith(GRID) and t in s}
        best = max(sorted(cells), key=lambda m: cells[m].mean())
        chosen.append(f"{t.split('/', 1)[1]}: {best}")
        columns.append(cells[best])
    n = min(len(c) for c in columns)
    return np.stack([c[:n] for c in columns], axis=1), "; ".join(chosen)


def _final(run: Path, name: str) -> float | None:
    c = curves([run], name)
    return None if c is None else float(c[1][0, -1])


def width_ratio(run: Path) -> float | None:
    """Final support width over the range of the last logged batch of targets."""
    vals = [_final(run, f"train/{k}") for k in ("v_min", "v_max", "target_min", "target_max")]
    if any(v is None for v in vals):
        return None
    v_min, v_max, t_min, t_max = vals
    return (v_max - v_min) / max(t_max - t_min, 1e-12)


def claim_table(groups: Groups, scores, tasks: list[str], reps: int = REPS) -> str:
    """Q1's claim, per learned support and start: its IQM against the oracle's interval, the
    probability that it beats the oracle, and its final width over the targets' range, on the
    tasks where the HL-Gauss grid has complete runs."""
    tasks = [t for t in tasks if any(m.startswith(GRID) and t in s for m, s in scores.items())]
    if not tasks:
        return "(the HL-Gauss grid has no complete cell yet)\n"
    oracle_x, chosen = oracle(scores, tasks)
    cells = sorted(m for m in scores if _method(m) in LEARNED)
    matrices = {m: x for m in cells if (x := as_matrix(scores[m], tasks)) is not None}
    points, cis = interval_estimates({**matrices, "oracle": oracle_x}, _iqm_mean, reps)
    pairs = {m: (x, oracle_x) for m, x in matrices.items()}
    p_points, p_cis = interval_estimates(pairs, metrics.probability_of_improvement, reps)
    lo, hi = cis["oracle"][:, 0]
    missing = [m for m in cells if m not in matrices]
    lines = [
        f"Oracle (per task the HL-Gauss grid cell of the best mean score, chosen on these runs): "
        f"{chosen}; its IQM {_fmt(points['oracle'][0], lo, hi, SCORE)}."
        + (f" Not yet on every task: {', '.join(missing)}." if missing else ""),
        "",
        "| cell | IQM [95% CI] | IQM >= lower end of the oracle's CI | P(cell > oracle) [95% CI] | "
        "final width / targets' range: median (max) over runs |",
        "| --- | ---: | :---: | ---: | ---: |",
    ]
    for m in cells:
        if m not in matrices:
            continue
        ratios = [
            r for (_, _, label), runs in groups.items() if label == m for run in runs
            if (r := width_ratio(run)) is not None
        ]
        within = "yes" if points[m][0] >= lo else "no"
        ratio = f"{np.median(ratios):.2f} ({max(ratios):.2f})" if ratios else "-"
        lines.append(
            f"| {m} | {_fmt(points[m][0], *cis[m][:, 0], SCORE)} | {within} | "
            f"{_fmt(float(p_points[m]), *np.ravel(p_cis[m]))} | {ratio} |"
        )
    return "\n".join(lines) + "\n"


def performance_profiles(matrices: dict[str, np.ndarray], taus: np.ndarray, reps: int = REPS):
    """rliable's performance profiles and their bootstrap bands, each method's seeded on its
    own (as :func:`interval_estimates`): a method's band does not move when another method is
    added (with one seeding for all, each drew from where the previous one left NumPy's global
    generator)."""
    profiles, cis = {}, {}
    for name, scores in matrices.items():
        np.random.seed(0)
        one, ci = rly.create_performance_profile({name: scores}, taus, reps=reps)
        profiles[name], cis[name] = one[name], ci[name]
    return profiles, cis


def plot_profiles(
    matrices: dict[str, np.ndarray], path: Path, title: str, reps: int = REPS
) -> None:
    """rliable's performance profiles (fraction of runs above each normalised score)."""
    taus = np.linspace(-0.25, 1.25, 31)
    profiles, cis = performance_profiles(matrices, taus, reps)
    fig, axes = _figure(1, height=4.2)
    ax = axes[0]
    for i, m in enumerate(sorted(matrices)):
        color = f"C{i % 10}"
        ls = "-" if i < 10 else "--"
        ax.plot(taus, profiles[m], color=color, ls=ls,
                label=f"{m} (n={matrices[m].shape[0]}x{matrices[m].shape[1]})")
        ax.fill_between(taus, cis[m][0], cis[m][1], color=color, alpha=0.15)
    _finish_panel(ax, title, "fraction of runs with score > tau", 6)
    ax.set_xlabel("normalised score tau")
    fig.set_size_inches(7.5, 4.8)
    _save(fig, path)


def inside_fraction(run: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """Frames and the fraction of the support's width inside the logged targets' range."""
    series = [curves([run], f"train/{k}") for k in ("v_min", "v_max", "target_min", "target_max")]
    if any(s is None for s in series):
        return None
    grid = series[0][0]
    v_min, v_max, t_min, t_max = (np.interp(grid, s[0], s[1][0]) for s in series)
    inside = np.clip(np.minimum(v_max, t_max) - np.maximum(v_min, t_min), 0.0, None)
    return grid, inside / np.maximum(v_max - v_min, 1e-12)


def bins_table(groups: Groups) -> str:
    lines = [
        "| algorithm | environment | method | runs | width inside the targets' range: mean "
        "over training | at the end |",
        "| --- | --- | --- | ---: | ---: | ---: |",
    ]
    for (algo, env, label), runs in sorted(groups.items()):
        fr = [f for f in (inside_fraction(r) for r in runs) if f is not None]
        if not fr:
            continue
        lines.append(
            f"| {algo} | {env} | {label} | {len(fr)} | "
            f"{100 * np.mean([f[1].mean() for f in fr]):.1f}% | "
            f"{100 * np.mean([f[1][-1] for f in fr]):.1f}% |"
        )
    return "\n".join(lines) + "\n"


def plot_inside(groups: Groups, path: Path) -> None:
    by_task: dict[tuple[str, str], Groups] = defaultdict(dict)
    for key, runs in sorted(groups.items()):
        by_task[key[:2]][key] = runs
    fig, axes = _figure(len(by_task))
    for ax, ((algo, env), cells) in zip(axes, by_task.items(), strict=False):
        for i, ((_, _, label), runs) in enumerate(cells.items()):
            fr = [f for f in (inside_fraction(r) for r in runs) if f is not None]
            aligned = on_common_frames(fr)
            if aligned is None:
                continue
            grid, y = aligned
            ax.plot(grid, y.mean(0), color=f"C{i % 10}", label=f"{label} (n={len(fr)})")
            ax.fill_between(grid, y.min(0), y.max(0), color=f"C{i % 10}", alpha=0.15)
        ax.set_ylim(0, 1.05)
        _finish_panel(ax, f"{algo.upper()} on {env}", "width inside targets' range (band: "
                      "min-max)", 6)
    _save(fig, path)


def moves_back(values: np.ndarray, inward: int, width: np.ndarray, tol: float = 1e-3):
    """How often and how far one end moved back: the logged steps where it moved ``inward``
    (+1 for v_min, -1 for v_max) by more than ``tol`` of the width, and the total distance of
    those moves in final widths."""
    step = inward * np.diff(values)
    back = step > tol * width[1:]
    return int(back.sum()), float(step[back].sum() / max(width[-1], 1e-12))


def dynamics_table(groups: Groups) -> str:
    lines = [
        "| algorithm | environment | cell | runs | interval at the end (mean) | projection "
        "error: peak -> final | v_min moved back: times, distance | v_max moved back: times, "
        "distance |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for (algo, env, label), all_runs in sorted(groups.items()):
        runs = [r for r in all_runs if all(curves([r], f"train/{k}") is not None
                                           for k in ("v_min", "v_max", "projection_error"))]
        if not runs:
            continue
        lo, hi = curves(runs, "train/v_min"), curves(runs, "train/v_max")
        err = curves(runs, "train/projection_error")
        if lo is None or hi is None or err is None or lo[1].shape != hi[1].shape:
            continue
        width = hi[1] - lo[1]
        down = [moves_back(lo[1][i], +1, width[i]) for i in range(len(runs))]
        up = [moves_back(hi[1][i], -1, width[i]) for i in range(len(runs))]
        mean_err = err[1].mean(0)
        lines.append(
            f"| {algo} | {env} | {label} | {len(runs)} | [{lo[1][:, -1].mean():.3g}, "
            f"{hi[1][:, -1].mean():.3g}] | {mean_err.max():.3g} -> {mean_err[-1]:.3g} | "
            f"{np.mean([d[0] for d in down]):.1f}, {np.mean([d[1] for d in down]):.2f} | "
            f"{np.mean([u[0] for u in up]):.1f}, {np.mean([u[1] for u in up]):.2f} |"
        )
    return "\n".join(lines) + "\n"


def _method(label: str) -> str:
    """A cell's method: its label without the start tag (``_pm10``; ``_first``, the two-sided
    support placed on the first batch) and the reward scale (``_x100``)."""
    return _split_tag(label.split("_pm")[0])[0].removesuffix("_first")


def _moving(groups: Groups) -> Groups:
    """The cells of the methods in ``MOVING``, whatever their start and scale."""
    return {k: v for k, v in groups.items() if _method(k[2]) in MOVING}


def _aggregate(
    groups: Groups, title: str, profiles: Path, reps: int
) -> tuple[str, dict[str, dict[str, np.ndarray]], list[str]]:
    """The aggregate table of ``groups`` over all their tasks (a method missing from a task is
    left out, and named), its performance profiles at ``profiles``, and the scores and tasks."""
    scores = score_matrices(groups)
    tasks = sorted({t for s in scores.values() for t in s})
    matrices = {m: x for m, s in scores.items() if (x := as_matrix(s, tasks)) is not None}
    partial = sorted(set(scores) - set(matrices))
    # as_matrix keeps every task's first n seeds, n the fewest: the complete runs beyond are
    # named, not dropped silently
    cut = [
        f"{m} on {t}: {len(scores[m][t]) - matrices[m].shape[0]}"
        for m in sorted(matrices)
        for t in tasks
        if len(scores[m][t]) > matrices[m].shape[0]
    ]
    table = aggregate_table(matrices, reps) + (
        f"\nNot in the aggregate (no complete run yet on some of the {len(tasks)} tasks): "
        f"{', '.join(partial)}.\n" if partial else "") + (
        "\nSeeds beyond the fewest a method has on a task, left out of its aggregate (rliable "
        f"takes a runs x tasks matrix): {'; '.join(cut)}.\n" if cut else "") + (
        normalisation_note(tasks))
    plot_profiles(matrices, profiles, f"{title} ({len(tasks)} tasks)", reps)
    return table, scores, tasks


def question(
    name: str, groups: Groups, figures: Path, named: dict[str, str], reps: int = REPS
) -> None:
    """Figures and tables of one question (its complete runs in ``groups``)."""
    out = figures / name
    # Q3 plots its cells one panel per reward scale, below (each table row draws its interval
    # from its own generator, so the table does not depend on what was plotted)
    make_report([], out, groups=groups, stable_rows=True, plots=name != "q3")
    named[f"{name}_tasks"] = (out / "results.md").read_text()
    if name != "q3":
        table, scores, tasks = _aggregate(groups, QUESTIONS[name], out / "profiles.png", reps)
        named[f"{name}_aggregate"] = table
        if name == "q1":
            named["q1_claim"] = claim_table(groups, scores, tasks, reps)
        return
    # Q3: one task per reward scale, aggregated per environment (CartPole's and Pendulum's
    # method lists differ: C51 is DQN only), with a profile figure per environment
    by_env: dict[str, Groups] = {}
    for (algo, env, label), runs in groups.items():
        method, scale = _split_tag(label)
        by_env.setdefault(env, {})[(algo, f"{env} x{scale[1:]}", method)] = runs
    # the figures with one panel per reward scale (a dozen methods each, not every cell of the
    # environment in one panel); the table above keeps one row per cell
    by_scale = {key: runs for env_groups in by_env.values() for key, runs in env_groups.items()}
    plot_runs(_tasks(by_scale), out, np.random.default_rng(0))
    parts = []
    for env, env_groups in sorted(by_env.items()):
        title = f"{QUESTIONS[name]}, {env}"
        table, _, _ = _aggregate(env_groups, title, out / f"profiles_{env}.png", reps)
        parts.append(f"{env}, over its reward scales:\n\n{table}")
    named["q3_aggregate"] = "\n".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", type=Path, help="the second study's logs (docs/study2)")
    parser.add_argument("--out", type=Path, default=Path("docs"))
    parser.add_argument("--results", type=Path, default=None,
                        help="a page whose <!-- report2:NAME --> blocks get the tables")
    parser.add_argument("--reps", type=int, default=REPS,
                        help=f"bootstrap resamples per interval (default {REPS})")
    args = parser.parse_args()
    if args.reps < 100:
        parser.error(f"--reps {args.reps}: must be at least 100 for a 95% interval")
    if args.results is not None:
        if not args.results.is_file():
            parser.error(f"--results {args.results}: no such file")
        try:  # a misspelt block fails before any work
            fill_blocks(args.results.read_text(), dict.fromkeys(BLOCKS, ""), MARKER)
        except ValueError as e:
            parser.error(f"--results {args.results}: {e}")
    figures = args.out / "figures" / "study2"
    named = dict.fromkeys(BLOCKS, "(no complete runs yet)\n")
    unfinished: list[Path] = []
    counted = 0
    moving: Groups = {}
    for name in QUESTIONS:
        root = args.logs / name
        if not root.is_dir():
            continue
        groups, left = complete(find_runs([root]))
        unfinished += left
        counted += sum(map(len, groups.values()))
        if groups:
            question(name, groups, figures, named, args.reps)
            moving.update(_moving(groups))
    if moving:
        (figures / "q4").mkdir(parents=True, exist_ok=True)
        named["q4_bins"] = bins_table(moving)
        plot_inside(moving, figures / "q4" / "inside_fraction.png")
        named["q5_dynamics"] = dynamics_table(moving)
    named["runs"] = (
        f"{counted} complete runs; {len(unfinished)} unfinished (not scored) among the runs "
        "exported here (runs still in study2/ are not)"
        + "".join(f"\n- `{p.relative_to(args.logs)}`" for p in sorted(unfinished)) + "\n"
    )
    (figures).mkdir(parents=True, exist_ok=True)
    (figures / "tables.md").write_text(
        "".join(f"## {k}\n\n{v}\n" for k, v in named.items())
    )
    print(figures / "tables.md")
    if args.results is not None:
        args.results.write_text(fill_blocks(args.results.read_text(), named, MARKER))
        print(args.results)
    plt.close("all")


if __name__ == "__main__":
    main()
