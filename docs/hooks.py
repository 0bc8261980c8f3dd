"""MkDocs hooks (mkdocs.yml ``hooks:``): the repository's Markdown as one site.

The pages are written for GitHub, where a link is a path in the repository (README.md links to
``docs/replay.md``, docs/replay.md to ``../BENCHMARKS.md``). The site keeps those links true:

* README.md becomes the home page (``index.md``), BENCHMARKS.md and RESULTS.md become
  ``benchmarks.md`` and ``results.md``, and docs/X stays X;
* any other repository file a page links to comes along at its own path (a report's page and
  figures, a CSV, the notebook); a linked ``.py`` file becomes a page showing its source;
* every relative link is rewritten from its repository path to that file's place in the site.

A link to a file the repository does not have is left as written, so ``mkdocs build --strict``
fails on it (``validation:`` in mkdocs.yml).
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File, Files, InclusionLevel

ROOT = Path(__file__).resolve().parent.parent
TOP_PAGES = {"README.md": "index.md", "BENCHMARKS.md": "benchmarks.md",
             "RESULTS.md": "results.md"}
LINK = re.compile(r"(\]\()([^)\s]+)(\))")
FENCE = re.compile(r"^(```|~~~)")


def site_path(repo_path: str) -> str:
    """Where a repository file lives in the site (paths relative to the repository root)."""
    if repo_path in TOP_PAGES:
        return TOP_PAGES[repo_path]
    if repo_path.startswith("docs/"):
        return repo_path[len("docs/"):]
    if repo_path.endswith(".py"):
        return repo_path[:-len(".py")] + ".md"
    return repo_path


def relative_links(text: str) -> list[str]:
    """The relative link targets of a Markdown text, outside fenced code."""
    found, in_code = [], False
    for line in text.splitlines():
        if FENCE.match(line.lstrip()):
            in_code = not in_code
        elif not in_code:
            found += [m.group(2) for m in LINK.finditer(line) if is_relative(m.group(2))]
    return found


def is_relative(target: str) -> bool:
    return not (re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith(("#", "/")))


def resolve(source: str, target: str) -> str | None:
    """The repository path a link of page ``source`` points to, or None if it leaves it."""
    path = posixpath.normpath(posixpath.join(posixpath.dirname(source), target.split("#")[0]))
    return None if path.startswith("..") else path


def source_page(code: str, repo_path: str) -> str:
    """A page showing a linked source file."""
    return f"# `{repo_path}`\n\n```python\n{code.rstrip()}\n```\n"


def on_files(files: Files, config) -> Files:
    """Add the top-level pages and, transitively, every repository file a page links to."""
    docs = Path(config["docs_dir"])
    todo = [f"docs/{f.src_uri}" for f in files if f.src_uri.endswith(".md")]
    todo += list(TOP_PAGES)
    seen: set[str] = set()
    while todo:
        repo_path = todo.pop()
        if repo_path in seen:
            continue
        seen.add(repo_path)
        full = ROOT / repo_path
        if not full.is_file():
            continue  # a broken link: left to mkdocs' validation
        if not repo_path.startswith("docs/"):
            target = site_path(repo_path)
            if files.get_file_from_path(target) is None:
                content = source_page(full.read_text(), repo_path) \
                    if repo_path.endswith(".py") else None
                files.append(File.generated(
                    config, target, content=content,
                    abs_src_path=None if content is not None else str(full),
                    inclusion=InclusionLevel.INCLUDED))
        elif not (docs / repo_path[len("docs/"):]).is_file():
            continue
        if repo_path.endswith(".md"):
            for link in relative_links(full.read_text()):
                resolved = resolve(repo_path, link)
                if resolved is not None:
                    todo.append(resolved)
    return files


def on_page_markdown(markdown: str, page, config, files: Files) -> str:
    """Rewrite a page's repository links to the site's paths."""
    page_path = page.file.src_uri
    if page.file.generated_by is None:
        source = f"docs/{page_path}"
    else:
        source = next((repo for repo, site in TOP_PAGES.items() if site == page_path),
                      page_path)

    def rewrite(match: re.Match) -> str:
        target = match.group(2)
        if not is_relative(target):
            return match.group(0)
        resolved = resolve(source, target)
        if resolved is None or not (ROOT / resolved).is_file():
            return match.group(0)  # broken: mkdocs reports it
        anchor = target[len(target.split("#")[0]):]
        new = posixpath.relpath(site_path(resolved), posixpath.dirname(page_path) or ".")
        return f"{match.group(1)}{new}{anchor}{match.group(3)}"

    out, in_code = [], False
    for line in markdown.splitlines(keepends=True):
        if FENCE.match(line.lstrip()):
            in_code = not in_code
        out.append(line if in_code else LINK.sub(rewrite, line))
    return "".join(out)
