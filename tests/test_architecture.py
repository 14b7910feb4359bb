"""The architecture as tests (docs/architecture.md, "Layout and data flow"): one installed name, stages that
import only downwards and without circles, and no function-local imports except the documented ones.

The import graph is read from the source with ``ast`` (not from ``sys.modules``), so a circle hidden behind an
import inside a function cannot pass: such an import is either moved to the top (and then seen here) or carries a
``# deferred:`` comment saying why it must stay local (an optional dependency, CLI start-up).
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.evidence("contract")

REPO = Path(__file__).resolve().parents[1]
#: Folder of each subpackage of the one installed name (pyproject.toml [tool.setuptools.package-dir]).
STAGE_FOLDERS: dict[str, str] = {
    "lumbarload": "lumbarload",
    "lumbarload.landmarks": "landmarks",
    "lumbarload.phantom": "phantom",
    "lumbarload.musclemodel": "musclemodel",
    "lumbarload.solvers": "solvers",
    "lumbarload.pipeline": "pipeline",
    "lumbarload.cohorts": "cohorts",
    "lumbarload.diagnosis": "diagnosis",
    "lumbarload.risk": "risk",
    "lumbarload.blindcheck": "blindcheck",
}
#: Which stages each stage may import (the data flow runs one way: landmarks and solvers at the bottom, the
#: pipeline above the model, cohorts and diagnosis on top of the pipeline and independent of each other, the
#: blind check on top of the diagnosis it validates: the diagnosis never imports it).
#: ``lumbarload`` is the shell: its ``atomic`` helpers are used by every stage; only its ``cli`` imports stages.
ALLOWED_STAGE_IMPORTS: dict[str, frozenset[str]] = {
    "lumbarload.solvers": frozenset(),
    "lumbarload.landmarks": frozenset({"lumbarload"}),
    "lumbarload.phantom": frozenset({"lumbarload", "lumbarload.landmarks"}),
    "lumbarload.musclemodel": frozenset({"lumbarload", "lumbarload.landmarks", "lumbarload.solvers"}),
    "lumbarload.risk": frozenset({"lumbarload", "lumbarload.landmarks"}),
    "lumbarload.pipeline": frozenset({"lumbarload", "lumbarload.landmarks", "lumbarload.phantom",
                                      "lumbarload.musclemodel", "lumbarload.solvers", "lumbarload.risk"}),
    "lumbarload.cohorts": frozenset({"lumbarload", "lumbarload.landmarks", "lumbarload.phantom",
                                     "lumbarload.musclemodel", "lumbarload.solvers", "lumbarload.risk",
                                     "lumbarload.pipeline"}),
    "lumbarload.diagnosis": frozenset({"lumbarload", "lumbarload.landmarks", "lumbarload.phantom",
                                       "lumbarload.musclemodel", "lumbarload.solvers", "lumbarload.risk",
                                       "lumbarload.pipeline"}),
    "lumbarload.blindcheck": frozenset({"lumbarload", "lumbarload.landmarks", "lumbarload.phantom",
                                        "lumbarload.musclemodel", "lumbarload.solvers", "lumbarload.risk",
                                        "lumbarload.pipeline", "lumbarload.diagnosis"}),
}
#: Modules of the shell that only the console script reaches (they may import any stage).
SHELL_ENTRY_MODULES = frozenset({"lumbarload.cli", "lumbarload.__main__"})
DEFERRED_MARK = "# deferred:"


def _modules() -> dict[str, Path]:
    """Every module of the installed package: dotted name -> source file."""
    out: dict[str, Path] = {}
    for package, folder in STAGE_FOLDERS.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            parts = list(path.relative_to(REPO / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([package, *parts])] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The package module that ``import name`` loads (longest known prefix), or None outside the package."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imported(module: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    """Package modules an import statement of ``module`` loads."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        if node.level:
            package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
            anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
            base = ".".join([*anchor, base] if base else anchor)
        names = [base] + [f"{base}.{alias.name}" for alias in node.names]
    found = {_resolve(n) for n in names if n == "lumbarload" or n.startswith("lumbarload.")}
    return sorted(m for m in found if m and m != module)


def _imports(module: str) -> tuple[list[str], list[tuple[int, ast.stmt]]]:
    """(package modules imported at module level, function-local import statements with their line)."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    top: list[str] = []
    local: list[tuple[int, ast.stmt]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and not in_function and _is_type_checking(child):
                continue
            if isinstance(child, ast.Import | ast.ImportFrom):
                if in_function:
                    local.append((child.lineno, child))
                else:
                    top.extend(_imported(module, child))
            visit(child, in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda))

    visit(tree, False)
    return top, local


GRAPH = {m: sorted(set(_imports(m)[0])) for m in MODULES}


def _stage(module: str) -> str:
    """The subpackage a module belongs to (``lumbarload`` for the shell's own modules)."""
    head = ".".join(module.split(".")[:2])
    return head if head in STAGE_FOLDERS else "lumbarload"


def _cycles(graph: dict[str, list[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (or a self-import), Tarjan's algorithm."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph.get(v, ()):
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def test_cycle_finder_finds_a_known_circle():
    """The finder itself: a three-module circle and a self-import are found, a diamond is not a circle."""
    graph = {"a": ["b"], "b": ["c"], "c": ["a"], "d": ["d"], "e": ["f", "g"], "f": ["h"], "g": ["h"], "h": []}
    assert sorted(_cycles(graph)) == [["a", "b", "c"], ["d"]]


def test_every_stage_is_found():
    assert {_stage(m) for m in MODULES} == set(STAGE_FOLDERS)
    assert len(MODULES) > 60
    # a known top-level edge is seen (the graph is not empty by accident)
    assert "lumbarload.landmarks.labels" in GRAPH["lumbarload.pipeline.mechanics"]


def test_no_import_circles():
    assert _cycles(GRAPH) == []


def test_stages_import_only_downwards():
    wrong = [f"{m} imports {t}" for m, targets in GRAPH.items() if m not in SHELL_ENTRY_MODULES
             for t in targets if _stage(t) != _stage(m)
             and _stage(t) not in ALLOWED_STAGE_IMPORTS.get(_stage(m), frozenset())]
    assert wrong == []


#: The diagnosis product's size (issue 23 item 3, "Product and harness apart"): ``wc -l diagnosis/*.py``.
DIAGNOSIS_MAX_LINES = 2500


def test_diagnosis_never_imports_the_blind_check():
    """No diagnosis module imports ``lumbarload.blindcheck``, at module level or inside a function (the stage
    rule above sees module-level imports only): the product stands without its validation harness."""
    wrong = [f"{m} imports {t}" for m in MODULES if _stage(m) == "lumbarload.diagnosis"
             for t in {*GRAPH[m], *(t for _, node in _imports(m)[1] for t in _imported(m, node))}
             if _stage(t) == "lumbarload.blindcheck"]
    assert wrong == []


@pytest.mark.xfail(strict=True, reason="issue 23 item 3 open: diagnosis/*.py hold 2906 lines, not 2500")
def test_diagnosis_stays_within_its_line_budget():
    """diagnosis/*.py (the product: measurements, model, effects, localisation, attribution, the report, the
    CLI and the uncertainty pool shared with the blind check) hold at most ``DIAGNOSIS_MAX_LINES`` lines."""
    lines = {p.name: p.read_bytes().count(b"\n") for p in sorted((REPO / "diagnosis").glob("*.py"))}
    assert "diagnose.py" in lines and "attribution.py" in lines
    assert sum(lines.values()) <= DIAGNOSIS_MAX_LINES, lines


#: Third-party packages whose objects stay inside one stage (the others get plain numpy and dataclasses).
CONFINED_IMPORTS: dict[str, str] = {"pinocchio": "lumbarload.musclemodel"}


def test_pinocchio_stays_inside_musclemodel():
    """Only musclemodel builds and poses the Pinocchio model; other stages use its functions and dataclasses."""
    outside = []
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                owner = CONFINED_IMPORTS.get(name.split(".")[0])
                if owner and _stage(module) != owner:
                    outside.append(f"{module} imports {name}")
    assert outside == []


#: What the phantom may take from landmarks: label maps, names, dataclasses, errors and vector helpers, never
#: an extractor or the mass rule, so its truth stays independent of the code it judges (docs/testing.md); and
#: the shell's file helpers (atomic writes, output-folder ownership).
PHANTOM_LANDMARK_IMPORTS = frozenset({*(f"lumbarload.landmarks.{m}" for m in ("labels", "names", "types", "errors",
                                                                            "vectors")),
                                      "lumbarload.atomic", "lumbarload.outdir", "lumbarload.errors"})


def test_phantom_truth_uses_no_extractor_or_model_code():
    used = {(m, dep) for m in MODULES if _stage(m) == "lumbarload.phantom" for dep in GRAPH[m]
            if _stage(dep) != "lumbarload.phantom"}
    bad = sorted((m, dep) for m, dep in used if dep not in PHANTOM_LANDMARK_IMPORTS)
    assert bad == [], bad


def _deferred_comment(lines: list[str], lineno: int) -> bool:
    """Whether a ``# deferred:`` comment stands above ``lineno`` (1-based), with only other imports of the same
    block, a ``try:``, blank lines or the comment's own continuation lines in between."""
    i = lineno - 2
    while i >= 0:
        text = lines[i].strip()
        if text.startswith(DEFERRED_MARK):
            return True
        is_import_line = text.startswith(("import ", "from ")) or text in ("try:", ")") or (
            text.endswith(",") and not text.startswith("#"))
        if text and not is_import_line and not text.startswith("#"):
            return False
        i -= 1
    return False


def test_function_local_imports_are_documented():
    """A function-local import stays only for an optional dependency or CLI start-up, with a ``# deferred:``
    comment saying so (directly above its block of imports)."""
    undocumented = []
    documented = 0
    for module, path in MODULES.items():
        lines = path.read_text(encoding="utf-8").splitlines()
        for lineno, node in _imports(module)[1]:
            if _deferred_comment(lines, lineno):
                documented += 1
            else:
                undocumented.append(f"{path.relative_to(REPO)}:{lineno}: {ast.unparse(node)}")
    assert undocumented == []
    assert documented < 120, f"{documented} deferred imports: defer only optional dependencies and CLI handlers"


#: Scripts beside the package that follow the same import rule (benchmarks and one-off derivation tools).
SCRIPT_FOLDERS = ("bench", "tools")


def test_benchmarks_and_tools_import_at_the_top():
    undocumented = []
    for folder in SCRIPT_FOLDERS:
        for path in sorted((REPO / folder).rglob("*.py")):
            lines = path.read_text(encoding="utf-8").splitlines()
            for node in ast.walk(ast.parse("\n".join(lines))):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    undocumented += [f"{path.relative_to(REPO)}:{n.lineno}" for n in ast.walk(node)
                                     if isinstance(n, ast.Import | ast.ImportFrom)
                                     and not _deferred_comment(lines, n.lineno)]
    assert undocumented == []


def test_deferred_comment_detection():
    src = ["def f():", "    # deferred: opensim is optional", "    import opensim", "    from a import (",
           "        b,", "    )", "    from c import d", "    x = 1", "    import e"]
    assert _deferred_comment(src, 3) and _deferred_comment(src, 4) and _deferred_comment(src, 7)
    assert not _deferred_comment(src, 9)
    two_lines = ["def g():", "    # deferred: pandas is heavy and", "    # only the reader needs it", "    import pandas"]
    assert _deferred_comment(two_lines, 4)
    plain = ["def h():", "    x = 1", "    # read the table", "    import pandas"]
    assert not _deferred_comment(plain, 4)


#: What the wheel build does not need from the checkout (and must not write into it: setuptools builds in place).
_NOT_SOURCES = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "lumbarload-output",
                                      "__pycache__", ".pytest_cache", ".hypothesis", ".ruff_cache", "results")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The project's wheel, built by pip from a copy of this checkout (build isolation from the registry)."""
    source = tmp_path_factory.mktemp("source") / "lumbarload"
    shutil.copytree(REPO, source, ignore=_NOT_SOURCES)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir", str(out),
                    str(source)], check=True, capture_output=True, text=True, timeout=600)
    (path,) = out.glob("lumbarload-*.whl")
    return path


def test_wheel_installs_one_top_level_name(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert top == {"lumbarload", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    for folder in STAGE_FOLDERS.values():
        if folder != "lumbarload":
            assert f"lumbarload/{folder}/__init__.py" in names
    # the data files travel with their stage
    assert "lumbarload/pipeline/data/load_cases.toml" in names
    assert any(n.startswith("lumbarload/musclemodel/data/") and n.endswith(".csv") for n in names)


def test_wheel_imports_beside_an_unrelated_pipeline_package(wheel, tmp_path):
    """In a fresh environment that also holds an unrelated top-level ``pipeline`` (and ``solvers``) package,
    both work: ``import pipeline`` is the other one, every ``lumbarload.*`` module imports from the wheel and
    the console entry point answers."""
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-compile", "--target",
                    str(site), str(wheel)], check=True, capture_output=True, text=True, timeout=600)
    for other in ("pipeline", "solvers"):
        (site / other).mkdir()
        (site / other / "__init__.py").write_text(f"OWNER = 'someone else: {other}'\n")
    probe = (
        "import importlib, pkgutil, pipeline, solvers, lumbarload\n"
        "assert pipeline.OWNER.endswith('pipeline') and solvers.OWNER.endswith('solvers')\n"
        "names = [m.name for m in pkgutil.walk_packages(lumbarload.__path__, 'lumbarload.')\n"
        "         if m.name != 'lumbarload.__main__']\n"
        "for n in names: importlib.import_module(n)\n"
        "import lumbarload.pipeline.run as run\n"
        f"assert run.__file__.startswith({str(site)!r}), run.__file__\n"
        "from lumbarload.cli import build_parser\n"
        "assert 'run' in build_parser().format_help()\n"
        "print(len(names))\n"
    )
    # python -S: no site-packages and no .pth files, so this checkout's editable install is not seen; the
    # dependencies come from this environment's site-packages, after the fresh one
    deps = [p for p in sys.path if p.endswith("site-packages")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), *deps]), "PYTHONNOUSERSITE": "1"}
    hook = "import cmeel_pth\n" if _has_cmeel() else ""
    result = subprocess.run([sys.executable, "-S", "-c", hook + probe],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    # every module but lumbarload itself and its __main__
    assert int(result.stdout.split()[-1]) == len(MODULES) - 2


def _has_cmeel() -> bool:
    """Pinocchio's PyPI wheel (``pin``) puts its modules on sys.path with a ``cmeel`` .pth hook."""
    try:
        import cmeel_pth  # noqa: F401
    except ImportError:
        return False
    return True


#: Packages that ``lumbarload --help`` must not load: the CLI handlers defer them (``# deferred: CLI start-up``).
HEAVY_FOR_HELP = ("pinocchio", "cvxpy", "clarabel", "pandas", "matplotlib", "SimpleITK", "dask")


def test_help_loads_no_model_solver_or_table_stack():
    """Building the parser (what ``lumbarload --help`` does) imports none of the heavy packages, so the deferred
    imports of the CLI handlers do what their comments say."""
    probe = ("import sys\nfrom lumbarload.cli import build_parser\nbuild_parser().format_help()\n"
             f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY_FOR_HELP!r})))\n")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, check=True)
    assert result.stdout.strip() == "[]"


#: Packages that the per-patient pipeline and the cohort runner (what each worker and each make target imports)
#: must not load at import: they serve table readers, the aggregation, figures, DICOM input and Dask runs.
DEFERRED_FOR_RUN = ("pandas", "matplotlib", "SimpleITK", "dask")


def test_patient_pipeline_import_defers_readers_figures_dicom_and_dask():
    probe = ("import sys\nimport lumbarload.pipeline.run, lumbarload.cohorts.runner\n"
             f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({DEFERRED_FOR_RUN!r})))\n")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, check=True)
    assert result.stdout.strip() == "[]"
