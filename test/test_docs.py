"""docs/interfaces.md matches the code: every module, `module.name` and file it names exists, its equation index
lists every equation the code cites (and every numbered equation of the paper, (1)-(39)), and the repository
does not point at files outside itself. Read from the sources (ast), without importing the package."""
import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "loglio2_ros"
DOC = ROOT / "docs" / "interfaces.md"
N_PAPER_EQS = 39

TOKEN = re.compile(r"`([^`]+)`")
DOTTED = re.compile(r"^([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+)\s*(\(.*)?$")
CALL = re.compile(r"^([A-Za-z_]\w*)\(")
FOLDERS = ("core/", "ros/", "io/", "sim/", "bench/", "loglio2_ros/", "test/", "docs/", "config/", "launch/")
CITE = re.compile(r"eqs?\.\s*((?:\(?\d+\)?(?:\s*(?:,|-|–|/|and)\s*)?)+)")


def _modules():
    """dotted module path relative to the package (e.g. 'core.plane') -> file; also the bare basename."""
    mods = {}
    for f in PKG.rglob("*.py"):
        rel = f.relative_to(PKG).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        for i in range(len(parts)):
            mods.setdefault(".".join(parts[i:]), []).append(f)
    mods["loglio2_ros"] = [PKG / "__init__.py"]
    return mods


def _names(node):
    """Names defined in a module or class body: functions, classes, assignments, imports, annotated fields."""
    out = {}
    for n in node.body:
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out[n.name] = n
        elif isinstance(n, ast.Assign):
            for t in n.targets:
                for e in (t.elts if isinstance(t, ast.Tuple) else [t]):
                    if isinstance(e, ast.Name):
                        out[e.id] = n
        elif isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name):
            out[n.target.id] = n
        elif isinstance(n, ast.ImportFrom):
            for a in n.names:
                out[a.asname or a.name] = n
        elif isinstance(n, ast.If):  # e.g. names defined under a guard
            out.update(_names(n))
    return out


_TREES = {}


def _tree(path):
    if path not in _TREES:
        _TREES[path] = ast.parse(path.read_text())
    return _TREES[path]


def _resolves(path, attrs):
    """attrs (a list of names) found in the module at path: a top-level name, then class members."""
    scope = _tree(path)
    for i, a in enumerate(attrs):
        names = _names(scope)
        if a not in names:
            return False
        node = names[a]
        if not isinstance(node, ast.ClassDef):
            return i == len(attrs) - 1 or isinstance(node, ast.Assign)  # a namedtuple's fields: not checked
        scope = node
    return True


def _doc_tokens():
    """Inline code spans, line by line, outside fenced blocks."""
    text = re.sub(r"^```.*?^```", "", DOC.read_text(), flags=re.S | re.M)
    return [t for line in text.splitlines() for t in TOKEN.findall(line)]


def _all_defined():
    out = set()
    for f in PKG.rglob("*.py"):
        for n in ast.walk(_tree(f)):
            if isinstance(n, (ast.FunctionDef, ast.ClassDef)):
                out.add(n.name)
    return out


def test_named_modules_and_functions_exist():
    mods = _modules()
    missing = []
    for tok in _doc_tokens():
        m = DOTTED.match(tok.strip())
        if not m:
            continue
        parts = m.group(1).split(".")
        if parts[0] == "loglio2_ros" and len(parts) > 1 and ".".join(parts[1:]) in mods:
            parts = parts[1:]
        for k in range(len(parts), 0, -1):  # longest module prefix
            files = mods.get(".".join(parts[:k]))
            if files:
                if k < len(parts) and not any(_resolves(f, parts[k:]) for f in files):
                    missing.append(tok)
                break
    assert not missing, f"docs/interfaces.md names what the package does not define: {missing}"


def test_named_calls_and_files_exist():
    defined = _all_defined()
    missing = []
    for tok in _doc_tokens():
        tok = tok.strip()
        m = CALL.match(tok)
        if m and m.group(1) not in defined:
            missing.append(tok)
        path = tok.split("(")[0].split(":")[0].strip()
        if path.startswith(FOLDERS) and "*" not in path and path.endswith((".py", ".md", ".yaml", ".png", "/")):
            if not ((ROOT / path).exists() or (PKG / path).exists()):
                missing.append(tok)
    assert not missing, f"docs/interfaces.md names calls or files that do not exist: {missing}"


def _cited(text):
    """Equation numbers in `eq. (N)`, `eqs. (N), (M)`, `eqs. (N)-(M)`, `eq. N`."""
    out = set()
    for m in CITE.finditer(text):
        g = m.group(1)
        for a, b in re.findall(r"(\d+)\)?\s*[-–]\s*\(?(\d+)", g):
            out.update(range(int(a), int(b) + 1))
        out.update(int(x) for x in re.findall(r"\d+", g))
    return out


def _index():
    listed = set()
    for line in DOC.read_text().splitlines():
        m = re.match(r"^\|\s*\((\d+)\)(?:\s*-\s*\((\d+)\))?\s*\|", line)
        if m:
            a = int(m.group(1))
            listed.update(range(a, int(m.group(2) or a) + 1))
    return listed


def test_cite_parser():
    assert _cited("eqs. (12), (14)-(20) and eq. 9) and eq. (5)") == {5, 9, 12, 14, 15, 16, 17, 18, 19, 20}
    assert _cited("eqs. 22, 23") == {22, 23}


def test_equation_index_lists_the_paper_and_every_citation():
    listed = _index()
    assert listed == set(range(1, N_PAPER_EQS + 1)), sorted(set(range(1, N_PAPER_EQS + 1)) ^ listed)
    unlisted = {}
    for f in list(PKG.rglob("*.py")) + list((ROOT / "test").rglob("*.py")):
        for n in _cited(f.read_text()) - listed:
            unlisted.setdefault(n, []).append(str(f.relative_to(ROOT)))
    assert not unlisted, f"the code cites equations the index does not list: {unlisted}"


# the words are assembled so that this file does not itself contain them
@pytest.mark.parametrize("word", ["../" + "shared", "anchors" + ".md"])
def test_no_reference_outside_the_repository(word):
    files = [ROOT / "README.md"] + [f for d in ("loglio2_ros", "test", "docs") for f in (ROOT / d).rglob("*")
                                    if f.is_file() and f.suffix in (".py", ".md", ".yaml", ".txt", ".cfg")]
    hits = [str(f.relative_to(ROOT)) for f in files if f != Path(__file__) and word in f.read_text()]
    assert not hits, f"{word!r} in {hits}"
