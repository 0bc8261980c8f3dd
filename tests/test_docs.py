"""The documentation cannot rot: every ``python -m cuer_jax.train ...`` and
``python -m cuer_jax.experiment ...`` command in README.md and docs/ composes a valid config
(its launcher's too; nothing is trained), and every relative link in the Markdown files
resolves."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from cuer_jax import config as C
from cuer_jax import experiment as X
from cuer_jax import launchers

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", ROOT / "BENCHMARKS.md", ROOT / "RESULTS.md",
         *sorted((ROOT / "docs").glob("*.md"))]
# Shell variables in the multi-host examples stand for a process index or count.
SHELL_VARS = {"$P": "0", "$SLURM_PROCID": "0", "$SLURM_NTASKS": "2"}


def commands(module: str) -> list[tuple[str, list[str]]]:
    """(page:line, arguments) of every ``python -m MODULE ...`` line in a code block."""
    found = []
    for page in PAGES[:1] + PAGES[3:]:  # README and docs/ (results pages quote past runs)
        in_code, pending, start = False, "", 0
        for number, line in enumerate(page.read_text().splitlines(), 1):
            if line.startswith("```"):
                in_code = not in_code
                continue
            if not in_code:
                continue
            text = pending + line.split(" #")[0].strip()
            if text.endswith("\\"):  # a continued command
                pending, start = text[:-1] + " ", start or number
                continue
            pending = ""
            if f"python -m {module}" in text:
                for var, value in SHELL_VARS.items():
                    text = text.replace(var, value)
                args = shlex.split(text.split(f"python -m {module}", 1)[1].split("&&")[0])
                found.append((f"{page.name}:{start or number}", args))
            start = 0
    return found


TRAIN, EXPERIMENT = commands("cuer_jax.train"), commands("cuer_jax.experiment")


def test_the_pages_show_commands() -> None:
    assert len(TRAIN) >= 10 and len(EXPERIMENT) >= 3  # the parser finds them


@pytest.mark.parametrize("where,args", TRAIN, ids=[w for w, _ in TRAIN])
def test_train_commands_compose(where: str, args: list[str]) -> None:
    # A resume's run directory is the user's; the overrides beside it must be valid keys.
    overrides = [a for a in args if not a.startswith("resume=")]
    C.load(overrides)


@pytest.mark.parametrize("where,args", EXPERIMENT, ids=[w for w, _ in EXPERIMENT])
def test_experiment_commands_compose(where: str, args: list[str]) -> None:
    own, extra = X.parse_args(args)
    path = X.experiment_file(own["experiment"])
    spec = X.parse_spec(path.read_text(), str(path))
    cells = X.select(X.grid(spec, extra), own.get("only"))
    assert cells
    X.cell_config(Path("/tmp/unused"), spec, cells[0])
    launchers.from_args(own)  # launcher=NAME and launcher.KEY=VALUE load and type-check


def test_relative_links_resolve() -> None:
    broken = []
    for page in [*PAGES, *sorted(ROOT.glob("reports/**/*.md"))]:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a URL or an anchor in the same page
            if not (page.parent / target.split("#")[0]).exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, broken


def test_named_repository_files_exist() -> None:
    """Every ``reports/...`` path a page names (a glob matches something; a command's ``--out``
    aside) is in the checkout: a report's data the text points to must be committed, not left
    ignored."""
    missing = []
    for page in PAGES:
        for name in set(re.findall(r"(?<![\w/<])(?<!--out )reports/[\w.*/-]+", page.read_text())):
            name = name.rstrip(".,")
            if not (list(ROOT.glob(name)) if "*" in name else (ROOT / name).exists()):
                missing.append(f"{page.relative_to(ROOT)}: {name}")
    assert not missing, missing
