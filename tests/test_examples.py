"""The README's example is the file the suite runs, and both examples run."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RL_WARNINGS": "False"}


def test_readme_example_is_examples_sac_update():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert (ROOT / "examples" / "sac_update.py").read_text() in blocks


def test_sac_update_example_runs():
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "sac_update.py")],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
        check=True,
    ).stdout
    assert "'v_max': 1.01" in out  # one AHL step: the targets lie outside, the interval grows


def test_adaptive_support_demo_runs():
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "adaptive_support_demo.py")],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    last = out.strip().splitlines()[-1].split()
    assert last[0] == "3000" and float(last[3]) == 1.0  # every target covered at the end


def test_readme_map_names_every_module_of_the_tree():
    """The README's table of the package ("How the pieces fit") names every module, recipe,
    analysis script, benchmark, example and script of the tree, and nothing that is gone."""
    readme = (ROOT / "README.md").read_text()
    start = readme.index("## How the pieces fit")
    table = readme[start : readme.index("\n## ", start + 1)]
    named = set(re.findall(r"`([\w.]+)`", table))
    tree = {f"torchrl_ahl.{p.stem}" for p in (ROOT / "torchrl_ahl").glob("*.py")} - {
        "torchrl_ahl.__init__"
    }
    for folder, pattern in (
        ("recipes", "*.py"), ("analysis", "*.py"), ("benchmarks", "*.py"),
        ("examples", "*.py"), ("scripts", "*.sh"),
    ):
        tree |= {p.name for p in (ROOT / folder).glob(pattern)} - {"__init__.py"}
    assert tree - named == set(), "modules missing from the README's map"
    files = {n for n in named if n.endswith((".py", ".sh")) or n.startswith("torchrl_ahl.")}
    assert files - tree == set(), "the README's map names files that do not exist"
