"""Every third-party module the scripts, tools, benchmarks and tests import is installed by requirements.txt.

CI installs into a machine that has more packages than a user's, so a missing requirement would pass there and
fail on a fresh install: this reads the imports themselves. The two optional packages (wandb for --track,
moviepy for --capture-video) are imported only inside the function that needs them, never at module level.
"""

import ast
import importlib.metadata
import re
import sys

from conftest import ROOT

OPTIONAL = {"wandb", "moviepy"}  # installed by hand for --track and --capture-video (README)


def project_files():
    return sorted(
        [*ROOT.glob("*.py"), *ROOT.glob("tools/*.py"), *ROOT.glob("benchmarks/*.py"), *ROOT.glob("tests/*.py")]
    )


def imports(path):
    """(module's top-level name, at module level?) of every import in the file."""
    tree = ast.parse(path.read_text())
    top = set(map(id, tree.body))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name.split(".")[0], id(node) in top
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0], id(node) in top


def requirement_names():
    names = set()
    for line in (ROOT / "requirements.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            names.add(re.split(r"[<>=!~\[; ]", line, maxsplit=1)[0].lower().replace("_", "-"))
    return names


def third_party_imports(files=None):
    files = project_files() if files is None else files
    local = {p.stem for p in project_files()} | {"conftest"}
    found = {}
    for path in files:
        for module, top_level in imports(path):
            if module not in sys.stdlib_module_names and module not in local:
                found.setdefault(module, []).append((path.name, top_level))
    return found


def test_every_imported_module_comes_from_requirements_txt():
    distributions = importlib.metadata.packages_distributions()
    required = requirement_names()
    found = third_party_imports()
    assert {"torch", "numpy", "gymnasium", "tyro", "pytest"} <= found.keys()  # the scan sees the imports
    missing = {}
    for module, places in sorted(found.items()):
        if module in OPTIONAL:
            continue
        dists = {d.lower().replace("_", "-") for d in distributions.get(module, [])}
        if not dists & required:
            missing[module] = (sorted(dists) or ["not installed"], [str(p) for p, _ in places][:3])
    assert not missing, f"imported but not in requirements.txt: {missing}"


def test_optional_packages_are_imported_only_where_they_are_used():
    for module, places in third_party_imports().items():
        if module in OPTIONAL:
            assert not any(top for _, top in places), f"{module} is imported at module level in {places}"


def test_the_requirements_scan_finds_a_missing_one(tmp_path):
    """The scan sees nested imports, and scipy (installed on this machine, not required) is not a requirement."""
    probe = tmp_path / "probe.py"
    probe.write_text("import numpy\n\n\ndef f():\n    from scipy import stats\n")
    assert third_party_imports([probe]) == {"numpy": [("probe.py", True)], "scipy": [("probe.py", False)]}
    assert "scipy" not in requirement_names() and "numpy" in requirement_names()
