"""The house: the README stays a short guide, the docs cover the public API from its
docstrings, the version is said one way, and no text speaks of the order the work was done in.

`mkdocs build --strict` itself runs in .ci/run (it needs the `.[docs]` extra); these checks
need nothing but the repository.
"""

import os
import pathlib
import re
import sys


import dcjax
from dcjax.commands.cli import main

REPO = pathlib.Path(__file__).resolve().parents[1]
README_MAX_LINES = 250
# Words about how the project was made, which a user does not know. Built from pieces so that
# this file does not match its own pattern.
ORDINALS = ("first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|"
            "twelfth")
HISTORY = re.compile("(" + ORDINALS + ") " + "stop|" + "round" + " [0-9]|" + "lent to"
                     + " this task|" + "the issue" + "'s|" + "issue" + r" [0-9]+\b",
                     re.IGNORECASE)
SCANNED = ("README.md", "CHANGELOG.md", "docs", "dcjax", "tests", "benchmarks", "sweeps",
           "configs", "mkdocs.yml")


def _text_files():
    for name in SCANNED:
        path = REPO / name
        files = [path] if path.is_file() else sorted(path.rglob("*"))
        for f in files:
            if f.is_file() and f.suffix in {".md", ".py", ".toml", ".yml", ".txt", ""} \
                    and "__pycache__" not in f.parts:
                yield f


def test_no_text_speaks_of_the_order_the_work_was_done_in():
    hits = [f"{f.relative_to(REPO)}:{n}: {line.strip()[:80]}"
            for f in _text_files()
            for n, line in enumerate(f.read_text(errors="replace").splitlines(), 1)
            if HISTORY.search(line)]
    assert not hits, hits


def test_the_readme_is_a_short_guide_whose_links_exist():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= README_MAX_LINES
    targets = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text)
    assert any(t.startswith("docs/") for t in targets)
    missing = [t for t in targets if "://" not in t and not (REPO / t).exists()]
    assert not missing, missing
    for command in ("reproduce", "sweep", "tune", "margin", "identify", "vehicle", "bench"):
        assert f"dcjax {command}" in text, command


def test_the_version_is_the_newest_changelog_entry_and_the_cli_says_it(capsys):
    newest = re.search(r"^## \[(\d+\.\d+\.\d+)\] - \d{4}-\d{2}-\d{2}$",
                       (REPO / "CHANGELOG.md").read_text(), re.MULTILINE)
    assert newest and newest.group(1) == dcjax.__version__
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"dcjax {dcjax.__version__}"


def test_every_public_name_has_a_docstring_and_a_place_on_the_api_page():
    api = (REPO / "docs" / "api.md").read_text()
    documented = set(re.findall(r"^::: dcjax\.(\w+)$", api, re.MULTILINE))
    callables = [n for n in dcjax.__all__ if callable(getattr(dcjax, n))]
    assert set(callables) == documented, set(callables) ^ documented
    undocumented = [n for n in callables if not (getattr(dcjax, n).__doc__ or "").strip()]
    assert not undocumented, undocumented


def test_every_docs_page_is_in_the_site_navigation():
    nav = (REPO / "mkdocs.yml").read_text()
    pages = {p.name for p in (REPO / "docs").glob("*.md")}
    assert pages == set(re.findall(r"(\w+\.md)", nav)), pages


def test_the_package_tree_on_the_api_page_lists_every_module():
    """docs/api.md's tree names every module of the package, in its folder."""
    text = (REPO / "docs" / "api.md").read_text()
    tree = text[text.index("```text\ndcjax/"):].split("```", 2)[1]
    listed, folder = set(), ""
    for line in tree.splitlines()[2:]:
        name = line.strip().split()[0] if line.strip() else ""
        if name.endswith("/"):
            folder = name
        elif name.endswith(".py"):
            listed.add((folder if line.startswith("    ") else "") + name)
    modules = {str(p.relative_to(REPO / "dcjax")) for p in (REPO / "dcjax").rglob("*.py")
               if p.name != "__init__.py" or p.parent == REPO / "dcjax"}
    assert modules <= listed, sorted(modules - listed)


def test_no_rendered_api_row_takes_another_field_for_its_type():
    """Google-style docstrings give one name per row: "a, b: ..." would render with "b" as the
    type of "a". Every Args/Attributes row of the objects on the API page names one field."""
    import importlib

    from griffe import Docstring

    text = (REPO / "docs" / "api.md").read_text()
    bad = []
    for path in re.findall(r"^::: ([\w.]+)$", text, re.MULTILINE):
        module, _, name = path.rpartition(".")
        obj = getattr(importlib.import_module(module), name)
        sections = Docstring(obj.__doc__ or "").parse("google")
        for section in sections:
            for item in section.value if isinstance(section.value, list) else []:
                annotation = str(getattr(item, "annotation", "") or "")
                if "," in getattr(item, "name", "") or (annotation.isidentifier()
                                                         and annotation.islower()):
                    bad.append(f"{path}: {item.name} ({annotation})")
    assert not bad, bad


def _documented(obj, kind: str) -> set[str] | None:
    """The names a Google-style docstring's `kind` section lists (None: no such section)."""
    from griffe import Docstring

    sections = [s for s in Docstring(obj.__doc__ or "").parse("google") if s.kind.value == kind]
    if not sections:
        return None
    return {item.name.lstrip("*") for s in sections for item in s.value}


def test_every_public_function_documents_its_arguments_and_what_it_returns():
    """Each public function has an Args section naming every parameter and a Returns section;
    each public class an Attributes section naming every field."""
    import dataclasses
    import inspect

    missing = []
    for name in dcjax.__all__:
        obj = getattr(dcjax, name)
        if inspect.isclass(obj):
            if issubclass(obj, Exception):
                continue
            fields = {f.name for f in dataclasses.fields(obj)         # every public class is one
                      if not f.name.startswith("_")}
            listed = _documented(obj, "attributes") or set()
            if fields - listed:
                missing.append(f"{name}: attributes {sorted(fields - listed)}")
        elif callable(obj):
            params = set(inspect.signature(obj).parameters)
            listed = _documented(obj, "parameters")
            if params and (listed is None or params - listed):
                missing.append(f"{name}: args {sorted(params - (listed or set()))}")
            if _documented(obj, "returns") is None:
                missing.append(f"{name}: no Returns")
    assert not missing, missing


def test_every_page_mention_in_the_docs_is_a_link():
    """`docs/model.md §3` in running text is a link on the site (code spans and blocks aside)."""
    bare = []
    for page in sorted((REPO / "docs").rglob("*.md")):
        fence = False
        for n, line in enumerate(page.read_text().splitlines(), 1):
            if line.lstrip().startswith("```"):
                fence = not fence
            if fence:
                continue
            for m in re.finditer(r"docs/[a-z_/]+\.md", line):
                before = line[:m.start()]
                if not (before.endswith(("](", "[")) or before.count("`") % 2):
                    bare.append(f"{page.relative_to(REPO)}:{n}: {m.group(0)}")
    assert not bare, bare


def test_the_api_page_renders_each_docstring_as_written(tmp_path):
    """The built site: no docstring line turned into a block quote (a line starting with '>'),
    and each Returns section one row (not one row per line that holds a colon)."""
    import subprocess

    built = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                            str(tmp_path / "site")], cwd=REPO, capture_output=True, text=True,
                           env={**os.environ, "NO_MKDOCS_2_WARNING": "1"}, timeout=300)
    assert built.returncode == 0, built.stderr[-2000:]
    html = (tmp_path / "site" / "api" / "index.html").read_text()
    assert "<blockquote>" not in html
    tables = re.findall(r'doc-section-title">Returns:</span>(.*?)</table>', html, re.S)
    assert tables and all(t.count('<tr class="doc-section-item">') == 1 for t in tables)
