"""The README and the pages under docs/: every relative link and image resolves, every #anchor into a
Markdown file names one of its headings (GitHub's slugs), every repository path they name exists, every
`python SCRIPT.py --flag` command uses flags its script has, every page is in the README's index, and
the README stays short. Reads text only (the scripts' flags through ast, no torch), in about a second."""

import ast
import functools
import pathlib
import re
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").glob("*.md"))
DOCS = [README, *PAGES]
README_LIMIT = 13_000  # bytes: issue 19 asks for a README of at most about 12 KB

FENCE = re.compile(r"^ {0,3}(```|~~~).*?^ {0,3}\1[^\n]*$", re.S | re.M)
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.S)
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_DEF = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.M)
HTML_ATTR = re.compile(r"<(?:a|img)\b[^>]*?\b(?:href|src)\s*=\s*[\"']([^\"']+)[\"']", re.I)
HEADING = re.compile(r"^ {0,3}(#{1,6})[ \t]+(.*?)[ \t]*#*[ \t]*$", re.M)
SCHEME = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)
# paths into the repository named in prose or commands (`tests/test_x.py`, `python tools/sweep.py ...`)
REPO_PATH = re.compile(r"(?<![\w./{}-])((?:tests|tools|benchmarks|results|docs)/[\w./-]*|\w+_hadamax\.py)(?![\w{}])")
# a command's output folder (`--results results/runs/atari3`) exists only once the command has run
OUTPUT_FLAG = re.compile(r"--(?:results|out|root|carry|csv-out|csv-runs-out)[ =]$")


def without_code(text: str) -> str:
    """The Markdown with its fenced blocks and code spans blanked, so `[x](y)` inside code is no link."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return CODE_SPAN.sub(" ", text)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: the rendered text, lower-cased, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading anchors on its text
    text = re.sub(r"<[^>]+>", "", text).lower()
    text = re.sub(r"[^\w\- ]", "", text)  # \w keeps letters, digits and _ of any script, as GitHub does
    return text.replace(" ", "-")


def anchors(path: pathlib.Path) -> set[str]:
    """Every anchor GitHub gives the headings of a Markdown file, duplicates numbered -1, -2, ..."""
    seen: dict[str, int] = {}
    out = set()
    for match in HEADING.finditer(FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), path.read_text())):
        base = slug(match.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: pathlib.Path) -> list[str]:
    text = without_code(path.read_text())
    return [m.group(1) for pattern in (INLINE_LINK, REFERENCE_DEF, HTML_ATTR) for m in pattern.finditer(text)]


def broken_links(path: pathlib.Path) -> list[str]:
    """Each relative link or image of `path` that does not resolve, with the reason."""
    problems = []
    for target in links(path):
        if not target or SCHEME.match(target) or target.startswith("//"):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.is_relative_to(ROOT):
            problems.append(f"{target}: leaves the repository")
        elif not dest.exists():
            problems.append(f"{target}: no such file {dest.relative_to(ROOT)}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    return problems


SCRIPTS = sorted(p.name for p in ROOT.glob("*_hadamax.py"))
COMMAND = re.compile(r"^(?:\w+=\S+\s+)*python\s+((?:[\w-]+/)*[\w-]+\.py)(?=\s|$)(.*)$")
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
OTHER_PROGRAMS_FLAGS = {
    "--help",
    "--logdir",
    "--target",
    "--no-deps",
    "--native",
}  # argparse/tyro's own, `tensorboard --logdir runs`, `pip install --target DIR --no-deps`, `py-spy record --native`


@functools.cache
def flags_of(script: str) -> frozenset[str]:
    """The flags a script or tool takes, read from its source: tyro's `Args` fields (`--no-x` for a bool)
    and argparse's add_argument options."""
    out = {"--help"}
    for node in ast.walk(ast.parse((ROOT / script).read_text())):
        if isinstance(node, ast.ClassDef) and node.name == "Args":
            for field in node.body:
                if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name):
                    name = field.target.id.replace("_", "-")
                    out.add(f"--{name}")
                    if isinstance(field.annotation, ast.Name) and field.annotation.id == "bool":
                        out.add(f"--no-{name}")
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument":
            out.update(a.value for a in node.args if isinstance(a, ast.Constant) and str(a.value).startswith("--"))
    return frozenset(out)


def commands(path: pathlib.Path) -> list[str]:
    """Every command of a page: the lines of its fenced blocks (joined across trailing backslashes,
    comments dropped) and its code spans."""
    text = path.read_text()
    lines = []
    for block in FENCE.finditer(text):
        body = re.sub(r"\\\n\s*", " ", block.group(0))
        lines += [re.sub(r"\s#\s.*$", "", line).strip() for line in body.split("\n")[1:-1]]
    return lines + [m.group(0).strip("`").strip() for m in CODE_SPAN.finditer(FENCE.sub("", text))]


def unknown_flags(path: pathlib.Path) -> list[str]:
    """`script: --flag` for each flag a `python script.py ...` command passes that the script does not
    take; after a bare `--` (tools/sweep.py passing flags on to the runs) the flags are the scripts'."""
    problems = []
    for command in commands(path):
        match = COMMAND.match(command)
        if not match or not (ROOT / match.group(1)).is_file():
            continue  # a missing script is reported by test_every_repository_path_named_exists
        own, _, passed_on = f" {match.group(2)} ".partition(" -- ")
        known = flags_of(match.group(1))
        problems += [f"{match.group(1)}: {f}" for f in FLAG.findall(own) if f not in known]
        on = set().union(*(flags_of(s) for s in SCRIPTS))
        problems += [f"{match.group(1)} -- (the runs): {f}" for f in FLAG.findall(passed_on) if f not in on]
    return problems


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_passes_flags_its_script_takes(path):
    problems = unknown_flags(path)
    assert not problems, "unknown flags in " + path.name + ":\n" + "\n".join(problems)


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_flag_named_exists_in_some_script_or_tool(path):
    """A flag named in prose or a table (`--checkpoint-every STEPS`) is one that some script or tool takes."""
    programs = [
        *SCRIPTS,
        *(str(p.relative_to(ROOT)) for p in [*ROOT.glob("tools/*.py"), *ROOT.glob("benchmarks/*.py")]),
    ]
    known = set(OTHER_PROGRAMS_FLAGS).union(*(flags_of(p) for p in programs))
    named = {f for f in FLAG.findall(path.read_text()) if not (f.endswith("-") and any(k.startswith(f) for k in known))}
    assert sorted(named - known) == []


def test_there_are_docs_pages():
    assert PAGES, "docs/*.md is empty"


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_image_resolves(path):
    problems = broken_links(path)
    assert not problems, "broken in " + path.name + ":\n" + "\n".join(problems)


def missing_paths(text: str) -> list[str]:
    """Repository paths the text names that do not exist, except the output folders of its commands and
    what lies in them, wherever the text names them (`--carry results/carry/atari3`, then
    `results/carry/atari3/{run_id}.tar.xz`: the folder holds archives only while a run is in flight)."""
    named = [(m.group(1).rstrip("."), m.start()) for m in REPO_PATH.finditer(text)]
    outputs = {path.rstrip("/") for path, start in named if OUTPUT_FLAG.search(text[max(0, start - 20) : start])}
    return sorted(
        {
            path
            for path, _ in named
            if not any(path.rstrip("/") == out or path.startswith(out + "/") for out in outputs)
            and not (ROOT / path).exists()
        }
    )


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_repository_path_named_exists(path):
    """Paths in prose, code spans and commands (`tools/sweep.py`, `results/runs/pong_pqn_2M`) exist;
    from docs/ a path is named from the repository root, as the commands run there."""
    missing = missing_paths(path.read_text())
    assert not missing, f"{path.name} names paths that do not exist: {missing}"


def test_the_path_checker_allows_only_a_commands_output_folder_to_be_missing():
    text = (
        "`tools/sweep.py --results results/runs/not_yet` then `python tools/atari_report.py "
        "results/runs/not_yet --out results/report_not_yet` and `tools/no_such_tool.py`"
    )
    assert missing_paths(text) == ["tools/no_such_tool.py"]  # the report reads what the sweep writes
    text = (
        "`git add results/no_such/x` after `tools/sweep.py ... --carry results/no_such/x`: "
        "`results/no_such/x/run.tar.xz`, not `results/no_such/y` nor `results/no_such`"
    )
    assert missing_paths(text) == ["results/no_such", "results/no_such/y"]


def test_the_readme_indexes_every_page():
    linked = {(README.parent / t.partition("#")[0]).resolve() for t in links(README)}
    assert [p.name for p in PAGES if p.resolve() not in linked] == []


def test_the_readme_stays_short():
    size = README.stat().st_size
    assert size <= README_LIMIT, f"README.md is {size} bytes; move detail into docs/ (limit {README_LIMIT})"


def test_the_checker_finds_broken_links(tmp_path, monkeypatch):
    """The checks above would fail: a missing file, a missing anchor, a link out of the repository."""
    tmp_path = tmp_path.resolve()
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "img.png").write_bytes(b"")
    page = tmp_path / "docs" / "page.md"
    page.write_text(
        "# A page\n\n## The `--save-model` flag (and more)\n\n"
        "[ok](#a-page) [ok](#the---save-model-flag-and-more) ![ok](../img.png) [ok](https://x.org/y)\n"
        "`[not a link](nowhere.md)`\n\n```\n[not a link](nowhere.md)\n```\n"
        "[gone](missing.md) ![gone](img.png) [gone](#no-such-heading) [out](../../outside.md)\n"
    )
    assert broken_links(page) == [
        "missing.md: no such file docs/missing.md",
        "img.png: no such file docs/img.png",
        "#no-such-heading: no heading #no-such-heading in docs/page.md",
        "../../outside.md: leaves the repository",
    ]
